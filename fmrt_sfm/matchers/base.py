"""Matcher plugin contract (hloc's BaseModel pattern, with glue-factory's strict, frozen confs).

A matcher is a class with

* ``default_conf``: a dict of every option it knows. The user's conf is merged into it
  recursively (also across base classes); an unknown key raises, so a typo fails loudly instead
  of being ignored. The merged conf is frozen (read-only mappings).
* ``required_inputs``: keys that ``forward`` checks before calling ``_forward``.
* ``_init(conf)``: builds networks / detectors from the merged conf.
* ``_forward(data)``: one image pair → a new dict (the input is left alone).

On top of hloc's two methods, the pipeline stage (fmrt_sfm.match) uses a split that lets it run
the per-image work once per image and reuse it across all pairs of that image:

* ``load_image(path)`` → the per-image input (read + the matcher's own preprocessing);
* ``extract(image_data)`` → per-image features (cached by the stage, in memory or on disk);
* ``match(feats0, feats1)`` → the pair result.

Unified pair output schema (numpy arrays, original-image pixels, hloc's pixel-centre convention:
the centre of the top-left pixel is (0, 0))::

    keypoints0: M×2 float32   (x, y) in image 0
    keypoints1: M×2 float32   (x, y) in image 1
    scores:     M   float32   match confidence, higher is better

Detector-based matchers (``detector_free = False``) additionally give, per image, ``keypoints``
(N×2), ``descriptors`` (N×D) and optional ``scores`` from ``extract`` and, per pair, ``matches0``
(N0 int32, index into image 1's keypoints or -1) and ``matching_scores0`` (N0) from ``match``, so
that their features are written once per image and need no quantization. Detector-free matchers
(``detector_free = True``) give only the M×2 arrays; the stage quantizes them into per-image
keypoints (fmrt_sfm.quantize).
"""
from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path
from types import MappingProxyType
from typing import Any, Dict, List, Mapping, Optional, Tuple

import numpy as np
import torch
from torch import nn

from ..errors import UserError
from ..io.atomic import file_sha256  # noqa: F401 (re-exported: matchers hash their weight files)


class ConfError(UserError, KeyError):
    """A matcher conf names an option the matcher does not have."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


def freeze(d: Any) -> Any:
    """Recursively turn dicts into read-only mappings (lists into tuples)."""
    if isinstance(d, Mapping):
        return MappingProxyType({k: freeze(v) for k, v in d.items()})
    if isinstance(d, list):
        return tuple(freeze(v) for v in d)
    return d


def to_plain(d: Any) -> Any:
    """Inverse of :func:`freeze`: plain dicts/lists, JSON-serialisable where the values are."""
    if isinstance(d, Mapping):
        return {k: to_plain(v) for k, v in d.items()}
    if isinstance(d, tuple):
        return [to_plain(v) for v in d]
    if isinstance(d, Path):
        return str(d)
    return d


def merge_conf(default: Mapping, user: Optional[Mapping], where: str = "conf") -> Dict[str, Any]:
    """Recursive merge of ``user`` into a deep copy of ``default``; unknown keys raise ConfError."""
    out = copy.deepcopy(to_plain(default))
    for k, v in (user or {}).items():
        if k not in out:
            raise ConfError(f"{where}: unknown option {k!r}; known options: {sorted(out)}")
        if isinstance(out[k], dict) and isinstance(v, Mapping):
            out[k] = merge_conf(out[k], v, f"{where}.{k}")
        else:
            out[k] = to_plain(v)
    return out


def _deep_update(base: Dict[str, Any], new: Mapping) -> Dict[str, Any]:
    for k, v in new.items():
        if isinstance(v, Mapping) and isinstance(base.get(k), dict):
            _deep_update(base[k], v)
        else:
            base[k] = copy.deepcopy(to_plain(v))
    return base


def _class_default_conf(cls) -> Dict[str, Any]:
    """default_conf of ``cls`` merged over those of its base classes (subclasses may add keys)."""
    conf: Dict[str, Any] = {}
    for klass in reversed(cls.__mro__):
        dc = klass.__dict__.get("default_conf")
        if dc:
            _deep_update(conf, dc)
    return conf


class BaseMatcher(nn.Module):
    """Base class of all matchers. See the module docstring for the contract."""

    default_conf: Dict[str, Any] = {"name": None}
    required_inputs: List[str] = ["image0", "image1"]
    detector_free: bool = True
    #: Bump when this matcher's outputs change for the same conf and weights (an algorithm change
    #: or fix): a match stage started by the previous code then refuses to resume into a mix of
    #: both releases' pairs (fmrt_sfm.match).
    revision: int = 0
    #: What a pair costs: ``"per-image"`` (detector-based: features once per image, a pair is
    #: nearly free) or ``"per-pair"`` (detector-free: the network runs on every pair), with the
    #: seconds one pair takes on 2 CPU cores at the default resolution when known (for warnings
    #: and pair budgets; never a promise).
    cost_model: str = "per-image"
    seconds_per_pair: Optional[float] = None

    def __init__(self, conf: Optional[Mapping[str, Any]] = None):
        super().__init__()
        name = type(self).__name__
        self.conf = freeze(merge_conf(_class_default_conf(type(self)), conf, f"{name} conf"))
        self.required_inputs = list(self.required_inputs)
        self._init(self.conf)

    # -- hloc's contract --------------------------------------------------------------------
    def _init(self, conf: Mapping[str, Any]) -> None:
        raise NotImplementedError

    def forward(self, data: Dict[str, Any]) -> Dict[str, Any]:
        for key in self.required_inputs:
            if key not in data:
                raise KeyError(f"{type(self).__name__}: missing input {key!r} (required: {self.required_inputs})")
        return self._forward(data)

    def _forward(self, data: Dict[str, Any]) -> Dict[str, Any]:
        """``image0``/``image1``: image paths or uint8/float arrays → the unified pair schema."""
        f0 = self.extract(self.prepare(data["image0"]))
        f1 = self.extract(self.prepare(data["image1"]))
        return self.match(f0, f1)

    # -- the split the pipeline stage uses ---------------------------------------------------
    def memory_estimate(self, size: Tuple[int, int]) -> Optional[int]:
        """Bytes one pair of images of ``size`` (W, H, as stored) needs, or None when unknown."""
        return None

    def load_image(self, path: Path) -> Any:
        """Read one image file and apply this matcher's preprocessing."""
        from ..image import read_image

        return self.prepare(read_image(path, grayscale=False))

    def prepare(self, image: Any) -> Any:
        """Preprocess an in-memory image (path, H×W(×3) uint8 array or tensor)."""
        raise NotImplementedError

    def extract(self, image_data: Any) -> Dict[str, Any]:
        raise NotImplementedError

    def match(self, feats0: Dict[str, Any], feats1: Dict[str, Any]) -> Dict[str, Any]:
        raise NotImplementedError

    # -- identity of the results -----------------------------------------------------------
    def fingerprint(self) -> Dict[str, Any]:
        """What the results depend on (the conf, the code's ``revision``, plus e.g. a weights hash);
        stored with outputs."""
        return {"class": f"{type(self).__module__}.{type(self).__qualname__}", "conf": to_plain(self.conf),
                "revision": int(self.revision)}

    @property
    def device(self) -> torch.device:
        p = next(self.parameters(), None)
        if p is None:
            b = next(self.buffers(), None)
            return b.device if b is not None else torch.device("cpu")
        return p.device


def state_dict_sha256(module: nn.Module) -> str:
    h = hashlib.sha256()
    for k, v in sorted(module.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def empty_pair() -> Dict[str, np.ndarray]:
    return {"keypoints0": np.zeros((0, 2), np.float32), "keypoints1": np.zeros((0, 2), np.float32),
            "scores": np.zeros((0,), np.float32)}


def canonical_json(obj: Any) -> str:
    return json.dumps(to_plain(obj), sort_keys=True, separators=(",", ":"))
