"""Matcher registry: built-in matchers, programmatic registration, and third-party plugins.

Third-party packages expose matchers through the entry-point group ``fmrt_sfm.matchers``; the
entry point's name is the matcher name and its value a :class:`~fmrt_sfm.matchers.base.BaseMatcher`
subclass, e.g. in the plugin's ``pyproject.toml``::

    [project.entry-points."fmrt_sfm.matchers"]
    my-matcher = "my_package.matcher:MyMatcher"

Named confs are plain dicts in hloc's layout::

    {"output": "matches-fmrt",                       # stem used in logs / by pipelines
     "model": {"name": "fmrt", ...},                  # the matcher's own options (its default_conf)
     "preprocessing": {"resize_max": 840, ...},       # merged into the matcher's "preprocessing"
     "cell_size": 4, "max_error": 2,                  # dense → sparse quantization (detector-free)
     "keypoint_adjustment": "photometric"}            # track-level keypoint adjustment after it (or None)

:func:`get_conf` always returns a fresh copy, so callers may edit it.
"""
from __future__ import annotations

import copy
import importlib
from importlib import metadata
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Type, Union

from ..errors import UserError
from ..inference import PRECISIONS  # noqa: F401 (FMRT compute precisions, FMRTMatcher conf "precision")
from .base import BaseMatcher, ConfError, to_plain

ENTRY_POINT_GROUP = "fmrt_sfm.matchers"

_BUILTIN: Dict[str, str] = {
    "fmrt": "fmrt_sfm.matchers.fmrt:FMRTMatcher",
    "sift": "fmrt_sfm.matchers.sift:SIFTMatcher",
    "disk+lightglue": "fmrt_sfm.matchers.disk_lightglue:DiskLightGlueMatcher",
    "trunk-mnn": "fmrt_sfm.matchers.trunk_mnn:TrunkMNNMatcher",
}
_REGISTERED: Dict[str, Type[BaseMatcher]] = {}

# Quantization defaults (detector-free matchers; ignored by detector-based ones): cells of 4 px,
# one keypoint per cell, matches farther than 2 px from their cell's keypoint dropped.
DEFAULT_CELL_SIZE = 4.0
DEFAULT_MAX_ERROR = 2.0
ADJUSTMENTS = ("photometric", "none")  # --keypoint-adjustment (conf "keypoint_adjustment": the method or None)


# The one table of named confs: the hloc adapter derives its confs from the fmrt ones
# (fmrt_sfm.hloc_adapter.HLOC_ALIASES: hloc's names with underscores)
_CONFS: Dict[str, Dict[str, Any]] = {
    "fmrt": {  # with the scale search (one image shrunk by 1/√2 or 1/2 where the trunk agrees best)
        "output": "matches-fmrt",
        "model": {"name": "fmrt", "weights": None, "scale_search": True, "subpixel": "photometric"},
        "preprocessing": {"resize_max": 840},
        "cell_size": DEFAULT_CELL_SIZE,
        "max_error": DEFAULT_MAX_ERROR,
        "keypoint_adjustment": "photometric",  # fmrt_sfm.keypoint_adjustment
    },
    "fmrt-guided": {  # fmrt with the epipolar-guided second pass (docs/design.md): two-view pose
        "output": "matches-fmrt-guided",
        "model": {"name": "fmrt", "weights": None, "scale_search": True, "subpixel": "photometric",
                  "guided_matching": "epipolar"},
        "preprocessing": {"resize_max": 840},
        "cell_size": DEFAULT_CELL_SIZE,
        "max_error": DEFAULT_MAX_ERROR,
        "keypoint_adjustment": "photometric",  # fmrt_sfm.keypoint_adjustment
    },
    "fmrt-fast": {  # 640 px, no scale search
        "output": "matches-fmrt-r640",
        "model": {"name": "fmrt", "weights": None, "subpixel": "photometric"},
        "preprocessing": {"resize_max": 640},
        "cell_size": DEFAULT_CELL_SIZE,
        "max_error": DEFAULT_MAX_ERROR,
        "keypoint_adjustment": "photometric",  # fmrt_sfm.keypoint_adjustment
    },
    "fmrt-rot": {  # fmrt that also tries image 1 turned by 90°, 180°, 270° (photos of unknown orientation)
        "output": "matches-fmrt-rot",
        "model": {"name": "fmrt", "weights": None, "rotation_search": True, "scale_search": True,
                  "subpixel": "photometric"},
        "preprocessing": {"resize_max": 840},
        "cell_size": DEFAULT_CELL_SIZE,
        "max_error": DEFAULT_MAX_ERROR,
        "keypoint_adjustment": "photometric",  # fmrt_sfm.keypoint_adjustment
    },
    "trunk-mnn": {  # FMRT's frozen trunk alone (mutual NN at 1/8): what the trained layers add to
        "output": "matches-trunk-mnn",
        "model": {"name": "trunk-mnn", "weights": None},
        "preprocessing": {"resize_max": 840},
        "cell_size": DEFAULT_CELL_SIZE,
        "max_error": DEFAULT_MAX_ERROR,
    },
    "sift": {
        "output": "matches-sift-nn-ratio",
        "model": {"name": "sift", "backend": "pycolmap", "max_num_features": 8192, "ratio_threshold": 0.8,
                  "mutual_check": True},
        "preprocessing": {"resize_max": 1600},
    },
    "sift-opencv": {
        "output": "matches-sift-opencv-nn-ratio",
        "model": {"name": "sift", "backend": "opencv", "max_num_features": 8192, "ratio_threshold": 0.8,
                  "mutual_check": True},
        "preprocessing": {"resize_max": 1600},
    },
    "disk+lightglue": {
        "output": "matches-disk-lightglue",
        "model": {"name": "disk+lightglue", "max_num_keypoints": 2048, "filter_threshold": 0.1},
        "preprocessing": {"resize_max": 1024},
    },
}
_TOP_LEVEL_DEFAULTS = {"output": None, "model": {}, "preprocessing": {}, "cell_size": DEFAULT_CELL_SIZE,
                       "max_error": DEFAULT_MAX_ERROR, "keypoint_adjustment": None}


def register_matcher(name: str, cls: Type[BaseMatcher]) -> None:
    """Register a matcher class under ``name`` for this process (plugins use the entry point)."""
    if not (isinstance(cls, type) and issubclass(cls, BaseMatcher)):
        raise TypeError(f"{cls!r} is not a BaseMatcher subclass")
    _REGISTERED[name] = cls


def _entry_points() -> Dict[str, metadata.EntryPoint]:
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def available_matchers() -> Dict[str, str]:
    """name → where it comes from ("builtin", "registered", or the plugin's ``module:attr``)."""
    out = {name: "builtin" for name in _BUILTIN}
    for name, ep in _entry_points().items():
        out.setdefault(name, ep.value)
    for name in _REGISTERED:
        out[name] = "registered"
    return out


def available_confs() -> Dict[str, str]:
    """Named confs (built-in presets plus one plain conf per plugin matcher) → matcher name."""
    out = {k: v["model"]["name"] for k, v in _CONFS.items()}
    for name in available_matchers():
        out.setdefault(name, name)
    return out


def get_matcher_class(name: str) -> Type[BaseMatcher]:
    """The class of matcher ``name`` (built-in, registered, or from the entry-point group)."""
    if name in _REGISTERED:
        return _REGISTERED[name]
    if name in _BUILTIN:
        mod, attr = _BUILTIN[name].split(":")
        return getattr(importlib.import_module(mod), attr)
    eps = _entry_points()
    if name in eps:
        try:
            cls = eps[name].load()
        except Exception as e:  # noqa: BLE001 - a broken plugin must not look like a missing one
            raise UserError(f"matcher plugin {name!r} ({eps[name].value}) failed to load: "
                            f"{type(e).__name__}: {e}; reinstall or fix that package") from e
        if not (isinstance(cls, type) and issubclass(cls, BaseMatcher)):
            raise UserError(f"matcher plugin {name!r} ({eps[name].value}) is not a fmrt_sfm BaseMatcher subclass")
        return cls
    raise UserError(f"unknown matcher {name!r}; available: {', '.join(sorted(available_matchers()))} "
                    f"(third-party matchers register through the {ENTRY_POINT_GROUP!r} entry-point group)")


def get_conf(name_or_conf: Union[str, Mapping[str, Any]]) -> Dict[str, Any]:
    """A fresh, complete conf dict from a conf name (see :func:`available_confs`) or a conf dict.

    A conf dict may be partial: missing top-level keys take their defaults, and if its
    ``model.name`` names a built-in preset, that preset's values fill in what it leaves out.
    """
    if isinstance(name_or_conf, str):
        name = name_or_conf
        if name in _CONFS:  # the one place a conf's missing top-level keys get their defaults
            conf = copy.deepcopy(_CONFS[name])
            for k, v in _TOP_LEVEL_DEFAULTS.items():
                conf.setdefault(k, copy.deepcopy(v))
            return conf
        if name in available_matchers():
            return {"output": f"matches-{name}", "model": {"name": name}, "preprocessing": {},
                    "cell_size": DEFAULT_CELL_SIZE, "max_error": DEFAULT_MAX_ERROR, "keypoint_adjustment": None}
        raise UserError(f"unknown matcher {name!r}; available: {', '.join(sorted(available_confs()))}")
    conf = to_plain(name_or_conf)
    model = conf.get("model") or {}
    mname = model.get("name")
    if not mname:
        raise ConfError("matcher conf: 'model.name' is required (e.g. {'model': {'name': 'fmrt'}})")
    base = copy.deepcopy(_CONFS.get(mname, {**_TOP_LEVEL_DEFAULTS, "output": f"matches-{mname}",
                                            "model": {"name": mname}}))
    for k, v in _TOP_LEVEL_DEFAULTS.items():
        base.setdefault(k, copy.deepcopy(v))
    unknown = set(conf) - set(base)
    if unknown:
        raise ConfError(f"matcher conf: unknown top-level keys {sorted(unknown)}; known: {sorted(base)}")
    for k, v in conf.items():
        base[k] = {**base[k], **v} if isinstance(base[k], dict) and isinstance(v, Mapping) else v
    return base


def conf_for(name: Union[str, Mapping[str, Any]], weights: Union[str, Path, None] = None, resize: Optional[int] = None, *,
             weights_only_where_used: bool = False, precision: Optional[str] = None,
             keypoint_adjustment: Optional[str] = None) -> Dict[str, Any]:
    """The named conf (or a conf dict, completed by :func:`get_conf`) with a user's ``--weights``
    file and ``--resize`` longer side applied — the
    one place the CLI's matcher options reach a conf (match, reconstruct, localize, evaluate).

    ``weights`` is only valid for weight-file matchers (fmrt, trunk-mnn); with
    ``weights_only_where_used`` (several matchers evaluated side by side) it is ignored for the
    others. ``resize``: None keeps the conf's, 0 means the original size, > 0 the longer side.
    ``precision`` (``fp32`` / ``bf16``, None keeps the conf's): FMRT's compute precision, for the
    ``fmrt`` confs only (ignored for the others with ``weights_only_where_used``).
    ``keypoint_adjustment`` (``photometric`` / ``none``, None keeps the conf's): the match stage's
    track-level keypoint adjustment (fmrt_sfm.keypoint_adjustment; detector-free matchers only).
    """
    conf = get_conf(name)
    if weights:
        if "weights" not in conf["model"]:
            if not weights_only_where_used:
                raise UserError(f"--weights applies to weight-file matchers (fmrt, trunk-mnn); {name!r} has none")
        else:
            if not Path(weights).is_file():
                raise UserError(f"{weights}: FMRT weights file not found (--weights)")
            conf["model"]["weights"] = str(Path(weights).resolve())
    if resize is not None:
        if int(resize) < 0:
            raise UserError(f"--resize {resize}: must be ≥ 0 (0 keeps the original size)")
        conf.setdefault("preprocessing", {})["resize_max"] = int(resize) or None
    if precision is not None:
        if precision not in PRECISIONS:
            raise UserError(f"--precision {precision}: must be one of {', '.join(PRECISIONS)}")
        if conf["model"].get("name") == "fmrt":
            if precision == "fp32":  # the default: canonical confs leave it out
                conf["model"].pop("precision", None)
            else:
                conf["model"]["precision"] = precision
        elif not weights_only_where_used and precision != "fp32":
            raise UserError(f"--precision applies to the fmrt matchers; {name!r} has none")
    if keypoint_adjustment is not None:
        if keypoint_adjustment not in ADJUSTMENTS:
            raise UserError(f"--keypoint-adjustment {keypoint_adjustment}: must be one of {', '.join(ADJUSTMENTS)}")
        if (keypoint_adjustment != "none" and not weights_only_where_used
                and not get_matcher_class(conf["model"]["name"]).detector_free):
            raise UserError(f"--keypoint-adjustment {keypoint_adjustment} applies to detector-free matchers "
                            f"(such as fmrt and trunk-mnn); {conf['model']['name']!r} detects its own keypoints, "
                            f"which are never moved: leave the option out")
        conf["keypoint_adjustment"] = None if keypoint_adjustment == "none" else keypoint_adjustment
    return conf


def load_matcher(conf: Union[str, Mapping[str, Any]], device: Union[str, "torch.device", None] = None) -> BaseMatcher:
    """Build the matcher a conf (or conf name) describes, in eval mode, on ``device`` (default CPU)."""
    from ..device import resolve_device

    device = resolve_device(device)  # a bad --device is one line before any model is built
    conf = get_conf(conf)
    cls = get_matcher_class(conf["model"]["name"])
    mconf = dict(conf["model"])
    if conf.get("preprocessing"):
        mconf["preprocessing"] = conf["preprocessing"]  # merged (and checked) by BaseMatcher
    matcher = cls(mconf)
    if device is not None:
        matcher = matcher.to(device)
    return matcher.eval()
