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

One inference path: the model runs FMRT through :class:`fmrt_sfm.inference.FMRTInference`, as
fmrt-sfm's matcher plugin and ``match_images`` do, so a conf searches, refines and finalises
exactly as the matcher conf with the same options.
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
from .inference import FMRTInference, InferenceOptions
from .matchers.fmrt import load_fmrt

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
        options = InferenceOptions.from_conf(conf)  # a bad option is one error before any weights load
        self.net = load_fmrt(conf.get("weights"), conf.get("match_threshold"))
        self.inference = FMRTInference(self.net, options, convert_in_place=True)
        self.net = self.inference.model

    def _forward(self, data):
        img0, img1 = data["image0"], data["image1"]
        if img0.shape[0] != 1 or img1.shape[0] != 1:
            raise ValueError("the FMRT hloc matcher takes one pair at a time (batch size 1), as hloc's match_dense")
        # swap: hloc's image1 is FMRT's image 0 (grid side), hloc's image0 is FMRT's image 1 (refined);
        # no scale: the points stay in hloc's input pixels (hloc rescales them)
        inf = self.inference
        fa = inf.extract(*_pad8(img1), None, tuple(img1.shape[-2:])[::-1])
        fb = inf.extract(*_pad8(img0), None, tuple(img0.shape[-2:])[::-1])
        r = inf.match(fa, fb)
        if r is None:
            empty = img0.new_zeros(0, 2)
            return {"keypoints0": empty, "keypoints1": empty.clone(), "scores": img0.new_zeros(0)}
        # swap back: refined points on image 0, as hloc expects
        return {"keypoints0": r["keypoints1"], "keypoints1": r["keypoints0"], "scores": r["scores"]}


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
