"""Use FMRT inside hloc (cvg/Hierarchical-Localization) as a dense matcher, like its LoFTR.

>>> from fmrt_sfm.hloc_adapter import register
>>> confs = register()                      # makes `hloc.matchers.fmrt` importable
>>> from hloc import match_dense
>>> match_dense.main(confs["fmrt"], pairs, image_dir, export_dir, features_ref=...)

:func:`register` creates the module ``hloc.matchers.fmrt`` holding exactly one subclass of hloc's
``BaseModel`` (what ``hloc.utils.base_model.dynamic_load`` looks for), and adds the confs to
``hloc.match_dense.confs`` when that module is importable. hloc is not on PyPI: install it from
its repository; fmrt-sfm itself never needs it.

hloc's contract for dense matchers (docs/conventions.md §4, ``hloc/matchers/loftr.py``):
``image0``/``image1`` (1×1×H×W grayscale in [0, 1], sides multiples of ``dfactor``) in;
``keypoints0``, ``keypoints1`` (M×2, network pixels, pixel-centre convention) and ``scores`` (M)
out. hloc then rescales and quantizes them.

Which side moves: FMRT refines the points of its **image 1** and keeps image-0 points on the
coarse-cell grid. hloc wants the refined points on **image 0** (the query side of its pairs; the
grid side is the repeatable one), which is why its LoFTR wrapper swaps the images. This adapter
does the same: it feeds hloc's image1 to FMRT as image 0 and hloc's image0 as image 1, then swaps
the outputs back, so ``keypoints0`` are refined and ``keypoints1`` lie on image 1's grid (or on
the grid of image 1 rescaled, where the scale search rescales it).

The confs search as fmrt-sfm's matcher confs do (``scale_search`` in all three, plus
``rotation_search`` in ``fmrt_rot``), through the same functions (:mod:`fmrt_sfm.model.search`),
and refine the points as they do (``subpixel``, :mod:`fmrt_sfm.model.subpixel`).
"""
from __future__ import annotations

import copy
import importlib
import sys
import types
from typing import Any, Dict, Optional

import torch
import torch.nn.functional as F

from .errors import UserError

# Mirrors hloc.match_dense.confs["loftr"] / ["loftr_aachen"] (same keys, FMRT's resolution 840),
# with fmrt-sfm's `fmrt` conf's scale search and sub-pixel step (docs/design.md "Scale search");
# model conf "guided_matching": "epipolar" adds fmrt-guided's second pass
HLOC_CONFS: Dict[str, Dict[str, Any]] = {
    "fmrt": {
        "output": "matches-fmrt",
        "model": {"name": "fmrt", "weights": None, "match_threshold": None, "max_num_matches": None,
                  "scale_search": True, "subpixel": "photometric"},
        "preprocessing": {"grayscale": True, "resize_max": 840, "dfactor": 8},
        "max_error": 1,  # max error for assigned keypoints (in px)
        "cell_size": 1,  # size of quantization patch (max 1 kp/patch)
    },
    "fmrt_aachen": {
        "output": "matches-fmrt_aachen",
        "model": {"name": "fmrt", "weights": None, "match_threshold": None, "max_num_matches": None,
                  "scale_search": True, "subpixel": "photometric"},
        "preprocessing": {"grayscale": True, "resize_max": 840, "dfactor": 8},
        "max_error": 2,
        "cell_size": 8,
    },
    # fmrt-sfm's `fmrt-rot`: also tries the query turned by 90°, 180° and 270° (docs/design.md)
    "fmrt_rot": {
        "output": "matches-fmrt_rot",
        "model": {"name": "fmrt", "weights": None, "match_threshold": None, "max_num_matches": None,
                  "rotation_search": True, "scale_search": True, "subpixel": "photometric"},
        "preprocessing": {"grayscale": True, "resize_max": 840, "dfactor": 8},
        "max_error": 1,
        "cell_size": 1,
    },
}


class FMRTHlocMixin:
    """The hloc model body (combined with hloc's BaseModel by :func:`make_hloc_model_class`)."""

    default_conf = {"name": "fmrt", "weights": None, "match_threshold": None, "max_num_matches": None,
                    "rotation_search": False, "scale_search": False, "subpixel": None, "guided_matching": None}
    required_inputs = ["image0", "image1"]

    def _init(self, conf):
        from .weights import load_model, read_weights

        path = conf.get("weights") or _default_weights()
        cfg = None
        if conf.get("match_threshold") is not None:
            stored, _, _ = read_weights(path)
            cfg = stored.replace(match_threshold=float(conf["match_threshold"]))
        self.net = load_model(path, config=cfg)
        from .model.subpixel import check_step

        check_step(conf.get("subpixel"))
        from .model.search import guide_options

        self._guide = guide_options(conf.get("guided_matching"))

    def _forward(self, data):
        img0, img1 = data["image0"], data["image1"]
        if img0.shape[0] != 1 or img1.shape[0] != 1:
            raise ValueError("the FMRT hloc matcher takes one pair at a time (batch size 1), as hloc's match_dense")
        # swap: hloc's image1 is FMRT's image 0 (grid side), hloc's image0 is FMRT's image 1 (refined)
        a, mask_a = _pad8(img1)
        b, mask_b = _pad8(img0)
        rot, scl = bool(self.conf.get("rotation_search")), bool(self.conf.get("scale_search"))
        if rot or scl or self._guide:  # the fmrt matcher's searches (turn / rescale, and the network
            # decides) and its epipolar-guided second pass
            from .model.fmrt import to_original
            from .model.search import match_views, search_descriptors, search_views

            if rot or scl:
                x_a, x_b = self.net.extract(a, mask_a, search_map=True), self.net.extract(b, mask_b, search_map=True)
                views = search_views(search_descriptors(self.net, a, mask_a, rot, scl, upright=x_a.pop("search_c")),
                                     search_descriptors(self.net, b, mask_b, rot, scl, upright=x_b.pop("search_c")),
                                     rot, scl)
            else:
                x_a, x_b, views = self.net.extract(a, mask_a), self.net.extract(b, mask_b), [(0, 0, 0)]
            pred, f_a = match_views(self.net, x_a, x_b, (a, mask_a), (b, mask_b), views,
                                    self.conf.get("max_num_matches"), guide=self._guide)
            if pred is None:
                empty = img0.new_zeros(0, 2)
                return {"keypoints0": empty, "keypoints1": empty.clone(), "scores": img0.new_zeros(0)}
            if f_a is not None:  # grid points of a rescaled hloc image1 → its own network pixels
                pred["keypoints0"] = to_original(pred["keypoints0"], f_a)
        else:
            pred = self.net({"image0": a, "image1": b, "mask0": mask_a, "mask1": mask_b})
        if self.conf.get("subpixel") == "photometric":  # as the fmrt matcher (fmrt_sfm.model.subpixel)
            from .model.subpixel import refine_photometric

            pred = dict(pred, keypoints1=refine_photometric(a, b, pred["keypoints0"].float(),
                                                            pred["keypoints1"].float(),
                                                            valid0=tuple(img1.shape[-2:])[::-1],
                                                            valid1=tuple(img0.shape[-2:])[::-1])[0])
        from .model.fmrt import finalize_matches

        h0, w0 = img0.shape[-2:]
        kp_grid, kp_refined, scores = finalize_matches(pred["keypoints0"], pred["keypoints1"], pred["confidence"],
                                                       (w0, h0), self.conf.get("max_num_matches"))
        # swap back: refined points on image 0, as hloc expects
        return {"keypoints0": kp_refined, "keypoints1": kp_grid, "scores": scores}


def _default_weights():
    from .weights import DEFAULT_WEIGHTS

    return DEFAULT_WEIGHTS


def _pad8(img: torch.Tensor):
    """Zero-pad bottom/right to multiples of 8, with the coarse validity mask FMRT expects."""
    h, w = img.shape[-2:]
    ph, pw = -h % 8, -w % 8
    mask = torch.zeros(img.shape[0], (h + ph) // 8, (w + pw) // 8, dtype=torch.bool, device=img.device)
    mask[:, : -(-h // 8), : -(-w // 8)] = True
    if ph or pw:
        img = F.pad(img, (0, pw, 0, ph))
    return img, mask


def make_hloc_model_class(base_model: type, module_name: str = "hloc.matchers.fmrt") -> type:
    """FMRT as a subclass of ``base_model`` (hloc's ``BaseModel``), defined in ``module_name``."""
    return type("FMRT", (FMRTHlocMixin, base_model), {"__module__": module_name, "__qualname__": "FMRT",
                                                      "__doc__": FMRTHlocMixin.__doc__})


def register(hloc_package: str = "hloc", weights: Optional[str] = None) -> Dict[str, Dict[str, Any]]:
    """Make ``<hloc_package>.matchers.fmrt`` importable (one call per process) and return the
    hloc confs (``fmrt``, ``fmrt_aachen``, ``fmrt_rot``), also added to ``<hloc_package>.match_dense.confs``
    when that imports. ``weights`` sets the FMRT weight file in the returned confs."""
    try:
        matchers = importlib.import_module(f"{hloc_package}.matchers")
        base_model = importlib.import_module(f"{hloc_package}.utils.base_model")
    except ModuleNotFoundError as e:
        raise UserError(f"{hloc_package!r} is not importable ({e}); install hloc from its repository "
                        f"(git clone --recursive cvg/Hierarchical-Localization, then pip install -e .)") from e
    module_name = f"{matchers.__name__}.fmrt"
    module = types.ModuleType(module_name, "FMRT matcher for hloc, registered by fmrt_sfm.hloc_adapter.register")
    module.FMRT = make_hloc_model_class(base_model.BaseModel, module_name)
    sys.modules[module_name] = module
    setattr(matchers, "fmrt", module)
    confs = copy.deepcopy(HLOC_CONFS)
    if weights is not None:
        for c in confs.values():
            c["model"]["weights"] = str(weights)
    try:
        match_dense = importlib.import_module(f"{hloc_package}.match_dense")
        match_dense.confs.update(copy.deepcopy(confs))
    except ImportError:
        pass
    return confs
