"""``fmrt``: the detector-free FMRT matcher as a plugin, a front end of the one inference path
(:class:`fmrt_sfm.inference.FMRTInference`).

The per-image stage (:meth:`FMRTInference.extract`: backbone + positional encoding, and the
searches' trunk descriptors) is exposed as :meth:`FMRTMatcher.extract` so that the pipeline stage
runs it once per image; the pair stage (:meth:`FMRTInference.match`: view choice, RecFormer,
coarse matching, fine refinement, the guided pass, the sub-pixel step, finalisation) is
:meth:`FMRTMatcher.match`.

Which side moves: FMRT's fine stage refines the points of **image 1** only; image-0 points stay on
the centres of the 8×8 coarse cells (network resolution), i.e. on a grid that repeats exactly
across all pairs in which an image is image 0. (hloc's LoFTR wrapper swaps the inputs so that the
refined points land on image 0; :mod:`fmrt_sfm.hloc_adapter` does the same for hloc. Our own stage
does not need to: quantization handles either side.)
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Union

import numpy as np
import torch

from ..image import Preprocessed, read_image
from ..inference import FMRTInference, InferenceOptions
from ..model.fmrt import FMRT
from .base import BaseMatcher, empty_pair, file_sha256, state_dict_sha256


def load_fmrt(weights: Union[str, Path, None], match_threshold: Optional[float] = None) -> FMRT:
    """The FMRT network of a weight file (None: the shipped ``fmrt_sfm/weights/fmrt_cpu.pt``), with
    ``match_threshold`` overriding the coarse confidence threshold ρ stored with the weights; in
    eval mode. What the matcher plugin and the hloc adapter build from their conf."""
    from ..weights import DEFAULT_WEIGHTS, load_model, read_weights

    path = Path(weights) if weights else DEFAULT_WEIGHTS
    cfg = None
    if match_threshold is not None:
        stored, _, _ = read_weights(path)
        cfg = stored.replace(match_threshold=float(match_threshold))
    return load_model(path, config=cfg).eval()


class FMRTMatcher(BaseMatcher):
    """FMRT on one image pair. Conf (``weights``, ``match_threshold`` and ``preprocessing`` are the
    plugin's; the others are the inference path's :class:`~fmrt_sfm.inference.InferenceOptions`):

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
      and the RecFormer layers with bfloat16 weights (:func:`fmrt_sfm.inference.bf16_transformers`); coarse matching
      (dual softmax, mutual NN, ρ) and the fine stage's window correlation and expectation stay
      float32. An opt-in for CPUs with native bf16 (AMX / AVX512-BF16: faster there; elsewhere
      emulated, expect it slower); the matches are close to, not equal to, float32's
      (docs/design.md "bfloat16").
    * ``subpixel``: ``"photometric"`` refines each image-1 point against image 0's pixels after the
      fine stage (:func:`~fmrt_sfm.inference.subpixel.refine_photometric`: an 11×11 patch pre-warped
      by the match field's local affine map, normalised cross-correlation, Gauss–Newton; image 0's
      cell centres never move), ``None`` keeps the fine stage's expectation (eq. 12) as it is. On
      in the ``fmrt`` confs, off in the class default (docs/design.md "Sub-pixel refinement").
    * ``guided_matching``: ``"epipolar"`` matches each pair twice: the fundamental matrix of the
      first pass's matches (pycolmap LO-RANSAC) restricts the second coarse matching to cells
      within 12 network pixels of each other's epipolar lines, so both softmaxes choose among
      geometrically possible candidates (:func:`~fmrt_sfm.inference.guided.epipolar_guided_pass`;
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
        options = InferenceOptions.from_conf(conf)  # a bad option is one error before any weights load
        model = self.__dict__.pop("_given_model", None)
        given = model is not None
        if model is None:
            model = load_fmrt(self._weights_path(), conf["match_threshold"])
            self._weights_sha = file_sha256(self._weights_path())
        else:
            if conf["match_threshold"] is not None:
                raise ValueError("match_threshold cannot be changed on a model passed in memory; "
                                 "build it with the desired config instead")
            self._weights_sha = state_dict_sha256(model)
        # a model passed in is copied for bf16, never converted in place
        self.inference = FMRTInference(model, options, convert_in_place=not given)
        self.model = self.inference.model.eval()

    def _autocast(self):
        """The inference path's autocast (bfloat16 for ``precision: bf16``, else nothing)."""
        return self.inference.autocast()

    def _weights_path(self) -> Path:
        from ..weights import DEFAULT_WEIGHTS

        return Path(self.conf["weights"]) if self.conf["weights"] else DEFAULT_WEIGHTS

    def fingerprint(self) -> Dict[str, Any]:
        fp = super().fingerprint()
        fp["conf"].pop("weights", None)  # the file's hash identifies the weights, not its path
        # keys at their class default are left out, so a conf that spells a default out and one
        # that omits it give one fingerprint (and resume one run)
        for key, default in (("subpixel", None), ("guided_matching", None), ("precision", "fp32")):
            if key in fp["conf"] and fp["conf"][key] == default:
                fp["conf"].pop(key)
        fp["weights_sha256"] = self._weights_sha
        fp["model_config"] = self.model.config.to_dict()
        return fp

    # -- per image ---------------------------------------------------------------------------
    BYTES_PER_PIXEL_PER_FINE_CHANNEL = FMRTInference.BYTES_PER_PIXEL_PER_FINE_CHANNEL

    def network_size(self, size) -> tuple:
        return self.inference.network_size(size, self.conf["preprocessing"]["resize_max"])

    def memory_estimate(self, size) -> int:
        return self.inference.memory_estimate(size, self.conf["preprocessing"]["resize_max"])

    def load_image(self, path: Path) -> Preprocessed:
        return self.prepare(read_image(path, grayscale=True))

    def prepare(self, image) -> Preprocessed:
        """Gray, longer side down to ``resize_max`` (never up, as hloc's resize_max), pad to /8."""
        return self.inference.prepare(image, self.conf["preprocessing"]["resize_max"])

    @torch.inference_mode()
    def extract(self, image_data: Preprocessed) -> Dict[str, Any]:
        """Backbone + AWPE on one image (and the searches' trunk descriptors). Returns tensors
        (batch of 1) plus the rescaling info."""
        return self.inference.extract_prepared(image_data)

    # -- per pair ----------------------------------------------------------------------------
    @torch.inference_mode()
    def match(self, feats0: Dict[str, Any], feats1: Dict[str, Any]) -> Dict[str, np.ndarray]:
        """Pair stage on two :meth:`extract` outputs → unified schema (original pixels).

        ``keypoints0`` are coarse-cell centres of image 0 (unrefined); ``keypoints1`` are refined.
        With a search on, the trunk proposes views and the network decides.
        """
        r = self.inference.match(feats0, feats1)
        if r is None:
            return empty_pair()
        return {k: r[k].cpu().numpy().astype(np.float32) for k in ("keypoints0", "keypoints1", "scores")}
