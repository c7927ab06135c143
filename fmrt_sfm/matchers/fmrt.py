"""``fmrt``: the detector-free FMRT matcher as a plugin.

The per-image stage (:meth:`FMRT.extract`: backbone + positional encoding) is exposed as
:meth:`FMRTMatcher.extract` so that the pipeline stage runs it once per image; the pair stage
(:meth:`FMRT.match_extracted`: RecFormer, coarse matching, fine refinement) is
:meth:`FMRTMatcher.match`.

Which side moves: FMRT's fine stage refines the points of **image 1** only; image-0 points stay on
the centres of the 8×8 coarse cells (network resolution), i.e. on a grid that repeats exactly
across all pairs in which an image is image 0. (hloc's LoFTR wrapper swaps the inputs so that the
refined points land on image 0; :mod:`fmrt_sfm.hloc_adapter` does the same for hloc. Our own stage
does not need to: quantization handles either side.)
"""
from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Dict, Mapping, Optional

import numpy as np
import torch

from ..image import Preprocessed, preprocess, read_image
from ..model.fmrt import FMRT, finalize_matches, to_original
from ..model.search import (SEARCH_SCALES, candidate_views, choose_turns, choose_view, guide_options, match_views,  # noqa: F401
                            pick_turn, rescaled, rotation_descriptors, scale_descriptors, search_descriptors,
                            search_views, turn_scores, unturn_points, view_scores)
from .base import BaseMatcher, empty_pair, file_sha256, state_dict_sha256


def cpu_has_native_bf16() -> Optional[bool]:
    """Whether this CPU runs bfloat16 products natively (x86 AVX512-BF16 or AMX-BF16, Arm BF16),
    read from /proc/cpuinfo; None where that cannot be told (not Linux)."""
    try:
        flags = set(Path("/proc/cpuinfo").read_text().split())
    except OSError:
        return None
    return bool(flags & {"avx512_bf16", "amx_bf16", "bf16"})


def bf16_transformers(model: FMRT) -> FMRT:
    """``model`` with the weights of its RecFormer stacks (the RTB's and the FMB's) in bfloat16,
    converted in place: those layers then run their branches in bf16 while the residual stream
    keeps its dtype (:meth:`RecFormer.forward`), with one cast per layer instead of autocast's
    one per product. Backbone, AWPE, CMB and the FMB's projections and read-out keep float32
    weights (under the matcher's autocast)."""
    model.coarse_transformer.to(torch.bfloat16)
    if model.fmb is not None:
        model.fmb.recformer.to(torch.bfloat16)
    return model


def _valid(feats: Dict[str, Any]) -> tuple:
    """(W, H) of an :meth:`FMRTMatcher.extract` image's valid region at network size (the rest is
    the padding to multiples of 8)."""
    w, h = feats["image_size"]
    sx, sy = (float(v) for v in feats["scale"].reshape(-1)[:2])
    return (w / sx, h / sy)


class FMRTMatcher(BaseMatcher):
    """FMRT on one image pair. Conf:

    * ``weights``: FMRT weight file (None: the shipped ``fmrt_sfm/weights/fmrt_cpu.pt``);
    * ``match_threshold``: override the coarse confidence threshold ρ stored with the weights;
    * ``max_num_matches``: keep only the most confident matches (None: all);
    * ``preprocessing.resize_max``: longer image side at the network (None/0: original size);
    * ``rotation_search``: also try image 1 turned by 90°, 180° and 270° and match at the turn whose
      trunk descriptors agree best with image 0's (ratio-tested mutual nearest neighbours); for photo
      sets with unknown in-plane orientation (no EXIF, aerial, documents). Off by default: it
      costs three trunk passes per image and one backbone pass per turned pair.
    * ``scale_search``: also try the pair with one image shrunk by 1/√2 or 1/2 (the one that shows
      the scene larger) and match at the scale whose trunk descriptors agree best; for zoom and
      distance changes beyond the ≈ 0.6–1.7× the network was trained on. Combines with
      ``rotation_search`` (conf ``fmrt-rot``). On in the ``fmrt`` conf, off in the class default.
      Costs trunk passes at the two smaller scales per image and a backbone pass on the rescaled
      image per rescaled pair. Presets without a pretrained trunk (``paper``) search with their
      backbone's coarse map instead.
    * ``precision``: ``"fp32"`` (default) or ``"bf16"``: the backbone runs under bfloat16 autocast
      and the RecFormer layers with bfloat16 weights (:func:`bf16_transformers`); coarse matching
      (dual softmax, mutual NN, ρ) and the fine stage's window correlation and expectation stay
      float32. An opt-in for CPUs with native bf16 (AMX / AVX512-BF16: faster there; elsewhere
      emulated, expect it slower); the matches are close to, not equal to, float32's
      (docs/design.md "bfloat16").
    * ``subpixel``: ``"photometric"`` refines each image-1 point against image 0's pixels after the
      fine stage (:func:`~fmrt_sfm.model.subpixel.refine_photometric`: an 11×11 patch pre-warped
      by the match field's local affine map, normalised cross-correlation, Gauss–Newton; image 0's
      cell centres never move), ``None`` keeps the fine stage's expectation (eq. 12) as it is. On
      in the ``fmrt`` confs, off in the class default (docs/design.md "Sub-pixel refinement").
    * ``guided_matching``: ``"epipolar"`` matches each pair twice: the fundamental matrix of the
      first pass's matches (pycolmap LO-RANSAC) restricts the second coarse matching to cells
      within 12 network pixels of each other's epipolar lines, so both softmaxes choose among
      geometrically possible candidates (:func:`~fmrt_sfm.model.search.epipolar_guided_pass`;
      the RTB runs once). A dict overrides ``band``, ``max_error`` (RANSAC, network pixels) and
      ``min_inliers`` (fewer: the first pass is kept). None: one pass (class default)
      (docs/design.md "Epipolar-guided second pass")."""

    default_conf = {
        "name": "fmrt",
        "weights": None,
        "match_threshold": None,
        "max_num_matches": None,
        "preprocessing": {"resize_max": 840},
        "rotation_search": False,
        "scale_search": False,
        "precision": "fp32",
        "subpixel": None,
        "guided_matching": None,
    }
    detector_free = True
    cost_model = "per-pair"
    seconds_per_pair = 1.05  # 840 px, backbone cached per image, 2 cores (docs/results.md, speed)

    def __init__(self, conf: Optional[Mapping[str, Any]] = None, model: Optional[FMRT] = None):
        object.__setattr__(self, "_given_model", model)  # before nn.Module.__init__ runs
        super().__init__(conf)

    @classmethod
    def from_model(cls, model: FMRT, conf: Optional[Mapping[str, Any]] = None) -> "FMRTMatcher":
        """Wrap an FMRT instance already in memory (conf ``weights`` is then ignored)."""
        return cls(conf, model=model)

    def _init(self, conf):
        from ..weights import load_model, read_weights

        model = self.__dict__.pop("_given_model", None)
        given = model is not None
        if model is None:
            cfg = None
            if conf["match_threshold"] is not None:
                stored, _, _ = read_weights(self._weights_path())
                cfg = stored.replace(match_threshold=float(conf["match_threshold"]))
            model = load_model(self._weights_path(), config=cfg)
            self._weights_sha = file_sha256(self._weights_path())
        else:
            if conf["match_threshold"] is not None:
                raise ValueError("match_threshold cannot be changed on a model passed in memory; "
                                 "build it with the desired config instead")
            self._weights_sha = state_dict_sha256(model)
        from .registry import PRECISIONS

        from ..model.subpixel import check_step

        check_step(conf["subpixel"])
        self._guide = guide_options(conf["guided_matching"])
        if conf["precision"] not in PRECISIONS:
            raise ValueError(f"fmrt conf precision must be 'fp32' or 'bf16', got {conf['precision']!r}")
        if conf["precision"] == "bf16":  # a model passed in is copied, never converted in place
            model = bf16_transformers(copy.deepcopy(model) if given else model)
        self.model = model.eval()
        self._bf16_checked = False

    def _autocast(self):
        """bfloat16 autocast for ``precision: bf16``, else nothing (warns once where a CPU run would
        emulate bf16)."""
        bf16, dev = self.conf["precision"] == "bf16", self.device.type
        if bf16 and not self._bf16_checked:
            self._bf16_checked = True
            if dev == "cuda" and not torch.cuda.is_bf16_supported():
                from ..errors import UserError

                raise UserError(f"fmrt precision bf16: {torch.cuda.get_device_name(self.device)} has no "
                                "bfloat16; use --precision fp32")
            if dev == "cpu" and cpu_has_native_bf16() is False:
                from ..log import logger

                logger.warning("fmrt precision bf16: this CPU has no native bfloat16 (AVX512-BF16 / AMX); "
                               "expect it to be slower than fp32")
        return torch.autocast(device_type=dev, dtype=torch.bfloat16, enabled=bf16)

    def _weights_path(self) -> Path:
        from ..weights import DEFAULT_WEIGHTS

        return Path(self.conf["weights"]) if self.conf["weights"] else DEFAULT_WEIGHTS

    def fingerprint(self) -> Dict[str, Any]:
        fp = super().fingerprint()
        fp["conf"].pop("weights", None)  # the file's hash identifies the weights, not its path
        if fp["conf"].get("subpixel", "") is None:  # off (the class default): outputs of releases before the key resume
            fp["conf"].pop("subpixel")
        if fp["conf"].get("guided_matching", "") is None:  # off (the class default): earlier outputs resume
            fp["conf"].pop("guided_matching")
        if fp["conf"].get("precision") == "fp32":  # the default: outputs of releases before the key resume
            fp["conf"].pop("precision")
        fp["weights_sha256"] = self._weights_sha
        fp["model_config"] = self.model.config.to_dict()
        return fp

    # -- per image ---------------------------------------------------------------------------
    # measured peak of one pair on CPU, per network pixel and fine channel (≈ 800 B/px for the
    # cpu preset, 1500 for the paper preset): feature maps at 1/2 dominate
    BYTES_PER_PIXEL_PER_FINE_CHANNEL = 13

    def network_size(self, size) -> tuple:
        from ..image import resized_size

        w, h = size
        r = self.conf["preprocessing"]["resize_max"] or None
        if r is not None and max(w, h) <= r:
            r = None
        return resized_size(int(w), int(h), r)

    def memory_estimate(self, size) -> int:
        nw, nh = self.network_size(size)
        return int(self.BYTES_PER_PIXEL_PER_FINE_CHANNEL * self.model.config.d_fine * nw * nh)

    def load_image(self, path: Path) -> Preprocessed:
        return self.prepare(read_image(path, grayscale=True))

    def prepare(self, image) -> Preprocessed:
        """Gray, longer side down to ``resize_max`` (never up, as hloc's resize_max), pad to /8."""
        r = self.conf["preprocessing"]["resize_max"] or None
        h, w = (image.shape[:2] if hasattr(image, "shape") and getattr(image, "ndim", 0) in (2, 3)
                and not hasattr(image, "dim") else (None, None))
        if r is not None and h is not None and max(h, w) <= r:
            r = None
        if h is not None:
            from ..memory import check_memory

            at = "its full size" if r is None else f"{r} px"
            check_memory(self.memory_estimate((w, h)), f"FMRT on a {w}×{h} image at {at}",
                         "pass a smaller --resize (e.g. 1600), or match on a machine with more memory")
        return preprocess(image, r)

    @torch.inference_mode()
    def extract(self, image_data: Preprocessed) -> Dict[str, Any]:
        """Backbone + AWPE on one image. Returns tensors (batch of 1) plus the rescaling info."""
        dev = self.device
        rot, scl = self.conf["rotation_search"], self.conf["scale_search"]
        img, mask = image_data.image.to(dev), image_data.mask.to(dev)
        with self._autocast():
            x = self.model.extract(img, mask, search_map=rot or scl)
            if rot or scl:  # the search's upright map comes from the backbone pass above
                x.update(search_descriptors(self.model, img, mask, rot, scl, upright=x.pop("search_c")))
        if self.conf["precision"] != "fp32":  # cached, spilled and sent features are float32 whatever the precision
            x = {k: v.float() if torch.is_tensor(v) and v.is_floating_point() else v for k, v in x.items()}
        if rot or scl or self.conf["subpixel"]:  # the searches and the sub-pixel step read the image
            x["image"], x["mask"] = img, mask
        x["scale"] = image_data.scale.to(dev)
        x["image_size"] = image_data.original_size  # (W, H) of the stored image, as every extract()
        return x

    # -- per pair ----------------------------------------------------------------------------
    @torch.inference_mode()
    def match(self, feats0: Dict[str, Any], feats1: Dict[str, Any]) -> Dict[str, np.ndarray]:
        """Pair stage on two :meth:`extract` outputs → unified schema (original pixels).

        ``keypoints0`` are coarse-cell centres of image 0 (unrefined); ``keypoints1`` are refined.
        With a search on, the trunk proposes views and the network decides (:func:`match_views`).
        """
        rot, scl = self.conf["rotation_search"], self.conf["scale_search"]
        views = search_views(feats0, feats1, rot, scl) if rot or scl else [(0, 0, 0)]
        # the pair stage reads only the network's keys (and computes seq_c where features spilled
        # by an older release lack it)
        with self._autocast():
            out, f0 = match_views(self.model, feats0, feats1, (feats0.get("image"), feats0.get("mask")),
                                  (feats1.get("image"), feats1.get("mask")), views, self.conf["max_num_matches"],
                                  guide=self._guide)
        return self.pair_output(out, f0, feats0, feats1)

    def pair_output(self, out: Optional[Dict[str, torch.Tensor]], f0, feats0: Dict[str, Any],
                    feats1: Dict[str, Any]) -> Dict[str, np.ndarray]:
        """:func:`match_views`' (matches, f0) of two :meth:`extract` outputs → the unified schema
        (original pixels; see :meth:`match`)."""
        if out is None:
            return empty_pair()
        if self.conf["subpixel"] == "photometric":
            from ..model.subpixel import refine_photometric

            k0 = out["keypoints0"] if f0 is None else to_original(out["keypoints0"], f0)  # image 0 as given
            out = dict(out, keypoints1=refine_photometric(feats0["image"], feats1["image"], k0.float(),
                                                          out["keypoints1"].float(), valid0=_valid(feats0),
                                                          valid1=_valid(feats1))[0])
        scale0 = feats0["scale"] if f0 is None else feats0["scale"] * f0
        k0, k1, sc = finalize_matches(to_original(out["keypoints0"], scale0).float(),
                                      to_original(out["keypoints1"], feats1["scale"]).float(),
                                      out["confidence"].float(), feats1["image_size"],
                                      self.conf["max_num_matches"])
        k0, k1, sc = k0.cpu().numpy(), k1.cpu().numpy(), sc.cpu().numpy()
        return {"keypoints0": k0.astype(np.float32), "keypoints1": k1.astype(np.float32),
                "scores": sc.astype(np.float32)}
