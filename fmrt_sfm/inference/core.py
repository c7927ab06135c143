"""The one FMRT inference path: images → matches in the caller's pixels.

Every front end runs FMRT through :class:`FMRTInference`: the matcher plugin
(:class:`fmrt_sfm.matchers.fmrt.FMRTMatcher`, which the match stage and ``match_images`` with a
conf name use), the hloc adapter (:mod:`fmrt_sfm.hloc_adapter`) and ``fmrt_sfm.match_images``
with an FMRT network. Per image (:meth:`FMRTInference.extract`, cached by the match stage):

1. the network's per-image stage (:meth:`FMRT.extract`: backbone, AWPE, the RTB's first step);
2. with a search on, the trunk descriptors the searches compare (:mod:`.search`).

Per pair (:meth:`FMRTInference.match`):

3. view choice: the trunk proposes a quarter turn of image 1 and / or a rescale of one image
   (:func:`.search.search_views`);
4. the network (RTB → CMB → FMB) on each proposed view; the one with the larger share of matched
   cells is kept (:func:`match_views`), then, with ``guided_matching``, the epipolar-guided second
   pass on it (:mod:`.guided`);
5. the sub-pixel step on image 1's points (``subpixel``; :mod:`.subpixel`);
6. finalisation: network → output pixels (the ``scale`` given to :meth:`~FMRTInference.extract`;
   none: network pixels, as hloc wants), image-1 points clipped to image 1, the most confident
   ``max_num_matches`` kept (:func:`finalize_matches`).

With every option off (:class:`InferenceOptions` ``()``) this is the paper's network alone.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, fields
from pathlib import Path
from types import MappingProxyType
from typing import Any, Dict, Mapping, Optional, Tuple

import torch

from ..image import ImageLike, Preprocessed, preprocess, resized_size, to_gray_float
from ..model.fmrt import FMRT, to_original
from .guided import epipolar_guided_pass, guide_options
from .search import SEARCH_SCALES, rescaled, search_descriptors, search_views, unturn_points
from .subpixel import check_step

PRECISIONS = ("fp32", "bf16")  # FMRT compute precisions (option ``precision``)


@dataclass(frozen=True)
class InferenceOptions:
    """What runs around the network; the ``fmrt`` matcher conf's keys of the same names
    (the named confs: fmrt_sfm.matchers.registry; docs/design.md "Inference after the network").

    * ``rotation_search``: also try image 1 turned by 90°, 180°, 270° (docs/design.md "Rotation search");
    * ``scale_search``: also try one image shrunk by 1/√2 or 1/2 ("Scale search");
    * ``subpixel``: ``"photometric"`` or None ("Sub-pixel refinement");
    * ``guided_matching``: None, ``"epipolar"`` or a dict of ``band``, ``max_error``,
      ``min_inliers`` ("Epipolar-guided second pass"); held normalised (a read-only dict or None);
    * ``max_num_matches``: keep only the most confident matches (None: all);
    * ``precision``: ``"fp32"`` or ``"bf16"`` ("bfloat16").

    Bad values are one ``ValueError`` naming the key."""

    rotation_search: bool = False
    scale_search: bool = False
    subpixel: Optional[str] = None
    guided_matching: Any = None
    max_num_matches: Optional[int] = None
    precision: str = "fp32"

    def __post_init__(self):
        check_step(self.subpixel)
        guide = guide_options(self.guided_matching)
        object.__setattr__(self, "guided_matching", None if guide is None else MappingProxyType(guide))
        if self.precision not in PRECISIONS:
            raise ValueError(f"fmrt conf precision must be 'fp32' or 'bf16', got {self.precision!r}")

    @classmethod
    def from_conf(cls, conf: Mapping[str, Any]) -> "InferenceOptions":
        """The options of an ``fmrt`` model conf (its other keys, ``name``, ``weights``,
        ``match_threshold``, ``preprocessing``, belong to the front end)."""
        return cls(**{f.name: conf[f.name] for f in fields(cls) if f.name in conf})


def finalize_matches(kpts0: torch.Tensor, kpts1: torch.Tensor, scores: torch.Tensor, size1: Tuple[int, int],
                     max_num_matches: Optional[int] = None) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The one post-processing of FMRT's matches: refined image-1 points may leave the image by a
    fraction of the fine window, so they are clipped to image 1 of size ``size1`` = (W, H)
    (pixel-centre convention: [−0.5, W − 0.5]); with ``max_num_matches`` only the most confident
    are kept, in their order."""
    w1, h1 = size1
    kpts1 = torch.stack([kpts1[:, 0].clamp(-0.5, w1 - 0.5), kpts1[:, 1].clamp(-0.5, h1 - 0.5)], -1)
    if max_num_matches is not None and len(scores) > max_num_matches:
        keep = torch.sort(torch.argsort(-scores, stable=True)[:max_num_matches]).values
        kpts0, kpts1, scores = kpts0[keep], kpts1[keep], scores[keep]
    return kpts0, kpts1, scores


def match_views(model: FMRT, x0: Dict[str, torch.Tensor], x1: Dict[str, torch.Tensor],
                view0: tuple, view1: tuple, views: list, max_num_matches=None,
                guide: Optional[Mapping[str, float]] = None):
    """Run the network on each of ``views`` and keep the one where the larger share of the coarse
    cells that could match does (matches / the smaller image's valid cell count): the trunk only
    proposes a view, the network decides (docs/design.md "Scale search").

    ``x0`` / ``x1``: :meth:`FMRT.extract` outputs of the two images as given; ``view0`` /
    ``view1``: (image, 1/8 mask) of each, network size, to rescale or turn; ``views``: (turns,
    shrink0, shrink1) as :func:`.search.search_views` gives. ``guide`` (``band``, ``max_error``,
    ``min_inliers``): run :func:`.guided.epipolar_guided_pass` on the kept view. Returns
    (matches, f0): ``keypoints0`` in the pixels of image 0 rescaled by f0 = (x, y) factor (old /
    new valid size; multiply a Preprocessed ``scale`` by it), ``keypoints1`` in image 1's own
    network pixels, ``confidence``, ``std`` — or (None, f0) when the kept view has no match.
    """
    best, best_share, turned, kept = None, -1.0, {}, None
    for turns, shrink0, shrink1 in views:
        xa, f0 = x0, None
        # a shrink of image 1 is done as the inverse enlargement of image 0: image 1 carries the
        # refined points, and shrinking it would coarsen them
        f = SEARCH_SCALES[shrink0] if shrink0 else 1.0 / SEARCH_SCALES[shrink1] if shrink1 else 1.0
        if f != 1.0:
            img0, mask0, f0 = rescaled(view0[0], view0[1], f)
            xa = model.extract(img0, mask0)
        xb = x1
        if turns:  # image 1 turned by turns·90° counter-clockwise, through the whole network
            if turns not in turned:
                turned[turns] = model.extract(torch.rot90(view1[0], turns, (-2, -1)),
                                              torch.rot90(view1[1], turns, (-2, -1)))
            xb = turned[turns]
        cells = min(int(xa["mask_c"].sum()), int(xb["mask_c"].sum()))
        coarse = model.transform(xa, xb)  # 2. RTB
        m = model.cmb(coarse[0], coarse[1], xa["mask_c"], xb["mask_c"])  # 3. CMB
        out = model.matches(xa, xb, m, model.refine(xa, xb, coarse, m))  # 4. FMB
        n = out["keypoints0"].shape[0]
        share = min(n, max_num_matches if max_num_matches is not None else n) / max(cells, 1)
        if share > best_share:
            if guide is not None and n:
                kept = (xa, xb, coarse, dict(out), turns)  # keypoints1 still in xb's pixels
            if n and turns:
                out["keypoints1"] = unturn_points(out["keypoints1"], turns, tuple(view1[0].shape[-2:]))
            best, best_share = ((out if n else None), f0), share
    if guide is not None and best[0] is not None:
        xa, xb, coarse, first, turns = kept
        second = epipolar_guided_pass(model, xa, xb, coarse, first, **guide)
        if second is not None:
            if turns:
                second["keypoints1"] = unturn_points(second["keypoints1"], turns, tuple(view1[0].shape[-2:]))
            best = (second, best[1])
    return best


def cpu_has_native_bf16() -> Optional[bool]:
    """Whether this CPU runs bfloat16 products natively (x86 AVX512-BF16 or AMX-BF16, Arm BF16),
    read from /proc/cpuinfo; None where that cannot be told (not Linux)."""
    try:
        flags = set(Path("/proc/cpuinfo").read_text().split())
    except OSError:
        return None
    return bool(flags & {"avx512_bf16", "amx_bf16", "bf16"})


def resolve_precision(precision: str, device: Optional[str] = None) -> str:
    """``auto``: bf16 where the matcher runs on a CPU with native bfloat16, else fp32; fp32 and bf16
    as given; anything else is refused."""
    if precision != "auto":
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be 'auto', 'fp32' or 'bf16', got {precision!r}")
        return precision
    on_cpu = device is None or str(device).split(":")[0] == "cpu"  # a bad device is refused where it is opened
    return "bf16" if on_cpu and cpu_has_native_bf16() else "fp32"


def bf16_transformers(model: FMRT) -> FMRT:
    """``model`` with the weights of its RecFormer stacks (the RTB's and the FMB's) in bfloat16,
    converted in place: those layers then run their branches in bf16 while the residual stream
    keeps its dtype (:meth:`RecFormer.forward`), with one cast per layer instead of autocast's
    one per product. Backbone, AWPE, CMB and the FMB's projections and read-out keep float32
    weights (under the inference path's autocast)."""
    model.coarse_transformer.to(torch.bfloat16)
    if model.fmb is not None:
        model.fmb.recformer.to(torch.bfloat16)
    return model


def _valid(feats: Dict[str, Any]) -> tuple:
    """(W, H) of an :meth:`FMRTInference.extract` image's valid region at network size (the rest
    is the padding to multiples of 8)."""
    w, h = feats["image_size"]
    if feats.get("scale") is None:
        return (w, h)
    sx, sy = (float(v) for v in feats["scale"].reshape(-1)[:2])
    return (w / sx, h / sy)


class FMRTInference:
    """FMRT at inference: an :class:`FMRT` in eval mode and the :class:`InferenceOptions` around
    it (see the module docstring for the steps).

    ``convert_in_place``: with ``precision: bf16`` the model's RecFormer weights are converted
    (:func:`bf16_transformers`) in place (a model the caller built for this) instead of on a copy
    (a model the caller keeps using); ``model`` is then the converted one. The caller puts the
    model in eval mode."""

    # measured peak of one pair on CPU, per network pixel and fine channel (≈ 800 B/px for the
    # cpu preset, 1500 for the paper preset): feature maps at 1/2 dominate
    BYTES_PER_PIXEL_PER_FINE_CHANNEL = 13

    def __init__(self, model: FMRT, options: InferenceOptions = InferenceOptions(), *, convert_in_place: bool = False):
        if options.precision == "bf16":
            model = bf16_transformers(model if convert_in_place else copy.deepcopy(model))
        self.model = model
        self.options = options
        self._bf16_checked = False

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    # -- the input side --------------------------------------------------------------------
    @staticmethod
    def network_size(size: Tuple[int, int], resize_max: Optional[int]) -> Tuple[int, int]:
        """(W, H) at the network of an image of ``size`` (W, H): the longer side down to
        ``resize_max`` (never up, as hloc's resize_max; None/0: the original size), floored to /8."""
        w, h = size
        r = resize_max or None
        if r is not None and max(w, h) <= r:
            r = None
        return resized_size(int(w), int(h), r)

    def memory_estimate(self, size: Tuple[int, int], resize_max: Optional[int]) -> int:
        """Bytes one pair of images of ``size`` (W, H) needs at ``resize_max``."""
        nw, nh = self.network_size(size, resize_max)
        return int(self.BYTES_PER_PIXEL_PER_FINE_CHANNEL * self.model.config.d_fine * nw * nh)

    def prepare(self, image: ImageLike, resize_max: Optional[int]) -> Preprocessed:
        """Any image (path, array, tensor) → gray, the longer side down to ``resize_max`` (never up),
        padded to /8; refused in one line where a pair of such images would not fit in memory."""
        from ..image import check_memory

        t = to_gray_float(image)
        h, w = t.shape[-2:]
        r = resize_max or None
        if r is not None and max(h, w) <= r:
            r = None
        at = "its full size" if r is None else f"{r} px"
        check_memory(self.memory_estimate((w, h), r), f"FMRT on a {w}×{h} image at {at}",
                     "pass a smaller --resize (e.g. 1600), or match on a machine with more memory")
        return preprocess(t, r)

    def autocast(self):
        """bfloat16 autocast for ``precision: bf16``, else nothing (warns once where a CPU run would
        emulate bf16)."""
        bf16, dev = self.options.precision == "bf16", self.device.type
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

    # -- per image -------------------------------------------------------------------------
    @torch.no_grad()
    def extract(self, image: torch.Tensor, mask: torch.Tensor, scale: Optional[torch.Tensor],
                size: Tuple[int, int]) -> Dict[str, Any]:
        """Everything of one image that does not depend on the other: ``image`` 1×1×Hp×Wp (sides
        multiples of 8) with its coarse validity ``mask`` 1×Hp/8×Wp/8, on the model's device;
        ``scale``: 1×2 output / network pixels per axis (None: the output is in network pixels);
        ``size``: (W, H) of the image in output pixels (image-1 points are clipped to it)."""
        o = self.options
        rot, scl = o.rotation_search, o.scale_search
        with self.autocast():
            x = self.model.extract(image, mask, search_map=rot or scl)
            if rot or scl:  # the search's upright map comes from the backbone pass above
                x.update(search_descriptors(self.model, image, mask, rot, scl, upright=x.pop("search_c")))
        if o.precision != "fp32":  # cached, spilled and sent features are float32 whatever the precision
            x = {k: v.float() if torch.is_tensor(v) and v.is_floating_point() else v for k, v in x.items()}
        if rot or scl or o.subpixel:  # the searches and the sub-pixel step read the image
            x["image"], x["mask"] = image, mask
        if scale is not None:
            x["scale"] = scale
        x["image_size"] = (int(size[0]), int(size[1]))
        return x

    def extract_prepared(self, image_data: Preprocessed) -> Dict[str, Any]:
        """:meth:`extract` of a :meth:`prepare` output (output pixels: the original image's)."""
        dev = self.device
        return self.extract(image_data.image.to(dev), image_data.mask.to(dev), image_data.scale.to(dev),
                            image_data.original_size)

    # -- per pair --------------------------------------------------------------------------
    @torch.no_grad()
    def match(self, feats0: Dict[str, Any], feats1: Dict[str, Any]) -> Optional[Dict[str, torch.Tensor]]:
        """Two :meth:`extract` outputs → ``keypoints0``, ``keypoints1`` (M×2 float32, output pixels,
        pixel-centre convention) and ``scores`` (M), or None without a match. ``keypoints0`` are
        image 0's coarse-cell centres (of image 0 rescaled, where the scale search rescaled it),
        ``keypoints1`` the refined points of image 1."""
        o = self.options
        rot, scl = o.rotation_search, o.scale_search
        views = search_views(feats0, feats1, rot, scl) if rot or scl else [(0, 0, 0)]
        with self.autocast():
            out, f0 = match_views(self.model, feats0, feats1, (feats0.get("image"), feats0.get("mask")),
                                  (feats1.get("image"), feats1.get("mask")), views, o.max_num_matches,
                                  guide=o.guided_matching)
        return self.finish(out, f0, feats0, feats1)

    @torch.no_grad()
    def finish(self, out: Optional[Dict[str, torch.Tensor]], f0: Optional[torch.Tensor], feats0: Dict[str, Any],
               feats1: Dict[str, Any]) -> Optional[Dict[str, torch.Tensor]]:
        """Steps 5–6 (the sub-pixel step, finalisation) on :func:`match_views`' (matches, f0) of two
        :meth:`extract` outputs → :meth:`match`'s result."""
        o = self.options
        if out is None:
            return None
        if o.subpixel == "photometric":
            from .subpixel import refine_photometric

            k0 = out["keypoints0"] if f0 is None else to_original(out["keypoints0"], f0)  # image 0 as given
            out = dict(out, keypoints1=refine_photometric(feats0["image"], feats1["image"], k0.float(),
                                                          out["keypoints1"].float(), valid0=_valid(feats0),
                                                          valid1=_valid(feats1))[0])
        s0, s1 = feats0.get("scale"), feats1.get("scale")
        scale0 = f0 if s0 is None else s0 if f0 is None else s0 * f0
        k0 = out["keypoints0"] if scale0 is None else to_original(out["keypoints0"], scale0)
        k1 = out["keypoints1"] if s1 is None else to_original(out["keypoints1"], s1)
        k0, k1, sc = finalize_matches(k0.float(), k1.float(), out["confidence"].float(), feats1["image_size"],
                                      o.max_num_matches)
        return {"keypoints0": k0, "keypoints1": k1, "scores": sc}
