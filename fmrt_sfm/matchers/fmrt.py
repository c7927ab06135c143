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

from pathlib import Path
from typing import Any, Dict, Mapping, Optional

import numpy as np
import torch

from ..image import Preprocessed, preprocess, read_image
from ..model.fmrt import FMRT, finalize_matches, to_original
from .base import BaseMatcher, empty_pair, file_sha256, state_dict_sha256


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
    """

    default_conf = {
        "name": "fmrt",
        "weights": None,
        "match_threshold": None,
        "max_num_matches": None,
        "preprocessing": {"resize_max": 840},
        "rotation_search": False,
        "scale_search": False,
    }
    detector_free = True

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
        self.model = model.eval()

    def _weights_path(self) -> Path:
        from ..weights import DEFAULT_WEIGHTS

        return Path(self.conf["weights"]) if self.conf["weights"] else DEFAULT_WEIGHTS

    def fingerprint(self) -> Dict[str, Any]:
        fp = super().fingerprint()
        fp["conf"].pop("weights", None)  # the file's hash identifies the weights, not its path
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
            from ..image import check_memory

            at = "its full size" if r is None else f"{r} px"
            check_memory(self.memory_estimate((w, h)), f"FMRT on a {w}×{h} image at {at}",
                         "pass a smaller --resize (e.g. 1600), or match on a machine with more memory")
        return preprocess(image, r)

    @torch.inference_mode()
    def extract(self, image_data: Preprocessed) -> Dict[str, Any]:
        """Backbone + AWPE on one image. Returns tensors (batch of 1) plus the rescaling info."""
        dev = self.device
        x = self.model.extract(image_data.image.to(dev), image_data.mask.to(dev))
        x["scale"] = image_data.scale.to(dev)
        x["image_size"] = image_data.original_size  # (W, H) of the stored image, as every extract()
        rot, scl = self.conf["rotation_search"], self.conf["scale_search"]
        if rot or scl:
            img, mask = image_data.image.to(dev), image_data.mask.to(dev)
            x.update(rotation_descriptors(self.model, img, mask, turns=4 if rot else 1))
            if scl:
                x.update(scale_descriptors(self.model, img, mask, turns=4 if rot else 1))
            x["image"], x["mask"] = img, mask
        return x

    # -- per pair ----------------------------------------------------------------------------
    @torch.inference_mode()
    def match(self, feats0: Dict[str, Any], feats1: Dict[str, Any]) -> Dict[str, np.ndarray]:
        """Pair stage on two :meth:`extract` outputs → unified schema (original pixels).

        ``keypoints0`` are coarse-cell centres of image 0 (unrefined); ``keypoints1`` are refined.
        """
        if self.conf["scale_search"]:
            # the trunk proposes a rescaled view; the network decides: a proposal is kept only
            # if more of the coarse cells that could match do (matches / the smaller image's
            # cell count), docs/design.md "Scale search"
            views = candidate_views(feats0, feats1)
        else:
            views = [(choose_turns(feats0, feats1) if self.conf["rotation_search"] else 0, 0, 0)]
        best, best_share = None, -1.0
        for view in views:
            out, cells = self._match_view(feats0, feats1, *view)
            share = out["keypoints0"].shape[0] / max(cells, 1)
            if share > best_share:
                best, best_share = out, share
        return best

    def _match_view(self, feats0, feats1, turns: int, shrink0: int, shrink1: int):
        """(matches, the smaller image's valid coarse-cell count) for one view of the pair."""
        keys = ("feat_c", "feat_f", "mask_c")
        x0, scale0 = {k: feats0[k] for k in keys}, feats0["scale"]
        # a shrink of image 1 is done as the inverse enlargement of image 0: image 1 carries the
        # refined points, and shrinking it would coarsen them (docs/design.md "Scale search")
        f0 = SEARCH_SCALES[shrink0] if shrink0 else 1.0 / SEARCH_SCALES[shrink1] if shrink1 else 1.0
        if f0 != 1.0:
            img0, mask0, f = rescaled(feats0["image"], feats0["mask"], f0)
            x0, scale0 = self.model.extract(img0, mask0), feats0["scale"] * f
        x1 = {k: feats1[k] for k in keys}
        if turns:  # image 1 turned by turns·90° counter-clockwise, through the whole network
            x1 = self.model.extract(torch.rot90(feats1["image"], turns, (-2, -1)),
                                    torch.rot90(feats1["mask"], turns, (-2, -1)))
        cells = min(int(x0["mask_c"].sum()), int(x1["mask_c"].sum()))
        out = self.model.match_extracted(x0, x1)
        if out["keypoints0"].shape[0] == 0:
            return empty_pair(), cells
        kpts1 = out["keypoints1"]
        if turns:
            kpts1 = unturn_points(kpts1, turns, tuple(feats1["image"].shape[-2:]))
        k0, k1, sc = finalize_matches(to_original(out["keypoints0"], scale0).float(),
                                      to_original(kpts1, feats1["scale"]).float(),
                                      out["confidence"].float(), feats1["image_size"],
                                      self.conf["max_num_matches"])
        k0, k1, sc = k0.cpu().numpy(), k1.cpu().numpy(), sc.cpu().numpy()
        return {"keypoints0": k0.astype(np.float32), "keypoints1": k1.astype(np.float32),
                "scores": sc.astype(np.float32)}, cells


# -- rotation search (conf ``rotation_search``) ------------------------------------------------
def rotation_descriptors(model: FMRT, image: torch.Tensor, mask: torch.Tensor,
                         turns: int = 4) -> Dict[str, torch.Tensor]:
    """The frozen trunk's 1/8 descriptors of ``image`` (1×1×Hp×Wp) turned by 0, 1, 2 and 3 quarter
    turns (``torch.rot90``; only upright for ``turns`` = 1), averaged over 2×2 cells and
    L2-normalised (a 4× smaller similarity matrix for the choice): ``rot_desc`` 4×C×N and
    ``rot_mask`` 4×N (N = ⌈Hp/16⌉·⌈Wp/16⌉)."""
    return dict(zip(("rot_desc", "rot_mask"), _turned_descriptors(model, image, mask, turns)))


def _turned_descriptors(model: FMRT, image: torch.Tensor, mask: torch.Tensor, turns: int):
    trunk = getattr(model.backbone, "trunk", None)
    # the pretrained trunk's 1/8 descriptors; a preset without one (paper: ResNet-FPN) uses its
    # backbone's coarse map C̄ instead
    coarse = (lambda x: trunk(x)[2]) if trunk is not None else (lambda x: model.backbone(x)[0])  # noqa: E731
    descs, masks = [], []
    for k in range(turns):
        x8 = coarse(torch.rot90(image, k, (-2, -1)))
        x16 = torch.nn.functional.avg_pool2d(x8, 2, ceil_mode=True)
        descs.append(torch.nn.functional.normalize(x16[0].flatten(1), dim=0))
        m = torch.rot90(mask, k, (-2, -1)).float()[:, None]
        masks.append(torch.nn.functional.max_pool2d(m, 2, ceil_mode=True)[0, 0].flatten() > 0)
    return torch.stack(descs), torch.stack(masks)


# -- scale search (conf ``scale_search``) ------------------------------------------------------
SEARCH_SCALES = (1.0, 2 ** -0.5, 0.5)  # shrink factors tried for the image that shows the scene larger


def rescaled(image: torch.Tensor, mask: torch.Tensor, factor: float):
    """(image, mask, scale factor) of ``image`` (1×1×Hp×Wp, valid region given by the 1/8 ``mask``)
    resized by ``factor`` to a multiple of 8 (antialiased when shrinking); the returned factor is
    per axis (x, y) = old valid size / new valid size, to multiply a Preprocessed ``scale`` by."""
    h, w = int(mask[0].any(1).sum()) * 8, int(mask[0].any(0).sum()) * 8
    nh, nw = max(8, int(round(h * factor / 8)) * 8), max(8, int(round(w * factor / 8)) * 8)
    out = torch.nn.functional.interpolate(image[..., :h, :w], size=(nh, nw), mode="bilinear",
                                          antialias=factor < 1, align_corners=False)
    new_mask = torch.ones(1, nh // 8, nw // 8, dtype=torch.bool, device=mask.device)
    return out, new_mask, torch.tensor([[w / nw, h / nh]], dtype=torch.float32, device=image.device)


def scale_descriptors(model: FMRT, image: torch.Tensor, mask: torch.Tensor, turns: int = 4) -> Dict[str, torch.Tensor]:
    """:func:`rotation_descriptors` of ``image`` shrunk by each of ``SEARCH_SCALES[1:]``:
    ``scale_desc_i`` / ``scale_mask_i`` for i = 1, 2 (index into SEARCH_SCALES)."""
    out = {}
    for i, f in enumerate(SEARCH_SCALES[1:], 1):
        img, m, _ = rescaled(image, mask, f)
        out[f"scale_desc_{i}"], out[f"scale_mask_{i}"] = _turned_descriptors(model, img, m, turns)
    return out


def _descs(feats: Dict[str, Any], shrink: int):
    if shrink == 0:
        return feats["rot_desc"], feats["rot_mask"]
    return feats[f"scale_desc_{shrink}"], feats[f"scale_mask_{shrink}"]


def _symmetric_count(d0, m0, d1, m1, ratio: float) -> int:
    """Mutual nearest neighbours that pass the ratio test in both directions: a one-sided test
    is easier for the side with fewer candidates, which would bias the count by image size."""
    sim = d0.T @ d1
    sim[~m0] = -2
    sim[:, ~m1] = -2
    if min(sim.shape) < 2:
        return 0
    dist = lambda v: (2 - 2 * v.clamp(-1, 1)).clamp(min=0).sqrt()  # noqa: E731 (unit vectors)
    r, c = sim.topk(2, dim=1), sim.topk(2, dim=0)
    j = r.indices[:, 0]
    i = torch.arange(sim.shape[0], device=sim.device)
    mutual = c.indices[0][j] == i
    d_r, d_c = dist(r.values), dist(c.values)
    ok = mutual & (d_r[:, 0] < ratio * d_r[:, 1]) & (d_c[0][j] < ratio * d_c[1][j]) & m0 & m1[j]
    return int(ok.sum())


def view_scores(feats0: Dict[str, Any], feats1: Dict[str, Any], ratio: float = 0.9) -> Dict[tuple, float]:
    """{(turns, shrink0, shrink1): score} for every quarter turn of image 1 (as many as were
    computed) and every shrink of one of the two images. Score = mutual-NN count of the trunk
    descriptors that pass the ratio test both ways, / √(the smaller descriptor count): shrinking
    an image leaves fewer cells that can match, and the raw count would favour full size."""
    out = {}
    n_turns = feats1["rot_desc"].shape[0]
    for s0, s1 in [(0, 0)] + [(i, 0) for i in range(1, len(SEARCH_SCALES))] + \
            [(0, i) for i in range(1, len(SEARCH_SCALES))]:
        d0, m0 = _descs(feats0, s0)
        d1, m1 = _descs(feats1, s1)
        norm = float(min(int(m0[0].sum()), int(m1[0].sum()))) ** 0.5
        for k in range(n_turns):
            out[(k, s0, s1)] = _symmetric_count(d0[0], m0[0], d1[k], m1[k], ratio) / max(norm, 1.0)
    return out


def candidate_views(feats0: Dict[str, Any], feats1: Dict[str, Any], ratio: float = 0.9,
                    scale_margin: float = 1.3) -> list:
    """The views to run the network on: the pair as given (at :func:`pick_turn`'s turn), and the
    trunk's proposal (:func:`choose_view`) when that is a rescaled one."""
    scores = view_scores(feats0, feats1, ratio)
    n_turns = feats1["rot_desc"].shape[0]
    full = (pick_turn([scores[(k, 0, 0)] for k in range(n_turns)]), 0, 0)
    best = _best_view(scores, n_turns, scale_margin)
    return [full] if best == full else [full, best]


def choose_view(feats0: Dict[str, Any], feats1: Dict[str, Any], ratio: float = 0.9,
                scale_margin: float = 1.3) -> tuple:
    """(turns, shrink0, shrink1) with the best :func:`view_scores`; a shrunk view must beat the
    best full-size one by ``scale_margin``, and among full-size views the turn rule is
    :func:`pick_turn`'s."""
    return _best_view(view_scores(feats0, feats1, ratio), feats1["rot_desc"].shape[0], scale_margin)


def _best_view(scores: Dict[tuple, float], n_turns: int, scale_margin: float) -> tuple:
    full = pick_turn([scores[(k, 0, 0)] for k in range(n_turns)])
    best = max(scores, key=lambda v: (scores[v], -v[1] - v[2], -v[0]))
    if best[1] or best[2]:
        if scores[best] > scale_margin * scores[(full, 0, 0)]:
            return best
    return (full, 0, 0)


def turn_scores(feats0: Dict[str, Any], feats1: Dict[str, Any], ratio: float = 0.9, turns: int = 4) -> list:
    """For 0–3 quarter turns of image 1: the number of its trunk descriptors' mutual nearest
    neighbours with image 0's upright ones that also pass Lowe's ratio test (distance to the
    nearest / to the second nearest < ``ratio``). Plain mutual-NN counts hardly separate the right
    turn from the wrong ones (on the validation pairs the right one scores a median 1.19× the best
    wrong one; with the ratio test 2.0×), docs/design.md "Rotation search"."""
    d0, m0 = feats0["rot_desc"][0], feats0["rot_mask"][0]
    counts = []
    for k in range(turns):
        sim = d0.T @ feats1["rot_desc"][k]
        sim[~m0] = -2
        sim[:, ~feats1["rot_mask"][k]] = -2
        top = sim.topk(2, dim=1)
        j = top.indices[:, 0]
        i = torch.arange(sim.shape[0], device=sim.device)
        dist = (2 - 2 * top.values.clamp(-1, 1)).clamp(min=0).sqrt()  # unit vectors: ‖a − b‖² = 2 − 2·a·b
        ok = (sim.argmax(0)[j] == i) & (dist[:, 0] < ratio * dist[:, 1]) & m0
        counts.append(int(ok.sum()))
    return counts


def choose_turns(feats0: Dict[str, Any], feats1: Dict[str, Any], ratio: float = 0.9,
                 upright_margin: float = 1.0) -> int:
    """Quarter turns of image 1 (0–3) with the most trunk matches (:func:`turn_scores`); a turn
    must beat upright by the factor ``upright_margin``; ties go to the fewest turns."""
    return pick_turn(turn_scores(feats0, feats1, ratio), upright_margin)


def pick_turn(counts, upright_margin: float = 1.0) -> int:
    """The turn (0–3) with the most matches in ``counts``, if it beats upright's by ``upright_margin``."""
    k = int(np.argmax(counts))
    return k if counts[k] > upright_margin * counts[0] else 0


def unturn_points(pts: torch.Tensor, turns: int, size_hw: tuple) -> torch.Tensor:
    """Points (x, y) of ``torch.rot90(image, turns)`` → the same points in the unturned image of
    size ``size_hw`` = (H, W); pixel-centre convention (network or original pixels alike)."""
    hp, wp = size_hw
    x, y = pts[:, 0], pts[:, 1]
    if turns % 4 == 1:  # B[i, j] = A[j, W−1−i]
        return torch.stack([wp - 1 - y, x], -1)
    if turns % 4 == 2:
        return torch.stack([wp - 1 - x, hp - 1 - y], -1)
    if turns % 4 == 3:  # B[i, j] = A[H−1−j, i]
        return torch.stack([y, hp - 1 - x], -1)
    return pts
