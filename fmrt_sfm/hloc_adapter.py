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

One inference path, one conf table: the model runs FMRT through
:class:`fmrt_sfm.inference.FMRTInference`, as fmrt-sfm's matcher plugin and ``match_images`` do,
and the confs are fmrt-sfm's named ``fmrt`` confs (fmrt_sfm.matchers.registry) under hloc's names
(:data:`HLOC_ALIASES`), so a conf searches, refines and finalises exactly as its fmrt-sfm namesake.
hloc resizes and quantizes itself: ``preprocessing.resize_max`` is the namesake's, and
``max_error`` / ``cell_size`` are those of hloc's LoFTR confs (hloc's aggregation, not fmrt-sfm's).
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
from .matchers.fmrt import FMRTMatcher, load_fmrt
from .matchers.registry import get_conf

# hloc conf name → (fmrt-sfm conf it is, hloc's quantization: LoFTR's `loftr` / `loftr_aachen`)
HLOC_ALIASES: Dict[str, tuple] = {
    "fmrt": ("fmrt", {"max_error": 1, "cell_size": 1}),
    "fmrt_aachen": ("fmrt", {"max_error": 2, "cell_size": 8}),
    "fmrt_fast": ("fmrt-fast", {"max_error": 1, "cell_size": 1}),
    "fmrt_rot": ("fmrt-rot", {"max_error": 1, "cell_size": 1}),
    "fmrt_guided": ("fmrt-guided", {"max_error": 1, "cell_size": 1}),
}

# the plugin's model conf without its own preprocessing (hloc preprocesses)
MODEL_DEFAULTS: Dict[str, Any] = {k: v for k, v in FMRTMatcher.default_conf.items() if k != "preprocessing"}


def hloc_conf(name: str) -> Dict[str, Any]:
    """hloc's conf ``name`` (a key of :data:`HLOC_ALIASES`), in hloc.match_dense's layout, from
    fmrt-sfm's conf of the same meaning."""
    if name not in HLOC_ALIASES:
        raise UserError(f"unknown hloc conf {name!r}; available: {', '.join(HLOC_ALIASES)}")
    ours, quantization = HLOC_ALIASES[name]
    conf = get_conf(ours)
    return {"output": f"matches-{name}",
            "model": dict(MODEL_DEFAULTS, **{k: v for k, v in conf["model"].items() if k in MODEL_DEFAULTS}),
            "preprocessing": {"grayscale": True, "resize_max": conf["preprocessing"]["resize_max"], "dfactor": 8},
            **quantization}


class FMRTHlocMixin:
    """The hloc model body (combined with hloc's BaseModel by :func:`make_hloc_model_class`)."""

    default_conf = MODEL_DEFAULTS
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
    hloc confs (:data:`HLOC_ALIASES`: ``fmrt``, ``fmrt_aachen``, ``fmrt_fast``, ``fmrt_rot``,
    ``fmrt_guided``), also added to ``<hloc_package>.match_dense.confs``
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
    confs = {name: hloc_conf(name) for name in HLOC_ALIASES}
    if weights is not None:
        for c in confs.values():
            c["model"]["weights"] = str(weights)
    try:
        match_dense = importlib.import_module(f"{hloc_package}.match_dense")
        match_dense.confs.update(copy.deepcopy(confs))
    except ImportError:
        pass
    return confs
