"""Rotation and scale search for FMRT (options ``rotation_search`` / ``scale_search`` of the
inference path, :mod:`fmrt_sfm.inference`; not in the paper): the pretrained trunk's coarse
descriptors propose a quarter turn of image 1 and a rescale of one image; docs/design.md,
"Rotation search" and "Scale search". Pure functions of an :class:`FMRT` and tensors; the network
then decides between the proposed views (:func:`fmrt_sfm.inference.core.match_views`).
"""
from __future__ import annotations

from typing import Any, Dict, Optional

import numpy as np
import torch

from ..model.fmrt import FMRT


# -- rotation search (conf ``rotation_search``) ------------------------------------------------
def rotation_descriptors(model: FMRT, image: torch.Tensor, mask: torch.Tensor,
                         turns: int = 4, upright: Optional[torch.Tensor] = None) -> Dict[str, torch.Tensor]:
    """The frozen trunk's 1/8 descriptors of ``image`` (1×1×Hp×Wp) turned by 0, 1, 2 and 3 quarter
    turns (``torch.rot90``; only upright for ``turns`` = 1), averaged over 2×2 cells and
    L2-normalised (a 4× smaller similarity matrix for the choice): ``rot_desc`` 4×C×N and
    ``rot_mask`` 4×N (N = ⌈Hp/16⌉·⌈Wp/16⌉). ``upright``: the upright map if already computed
    (:meth:`FMRT.extract` with ``search_map``), so the trunk does not run on it twice."""
    return dict(zip(("rot_desc", "rot_mask"), _turned_descriptors(model, image, mask, turns, upright)))


def _turned_descriptors(model: FMRT, image: torch.Tensor, mask: torch.Tensor, turns: int,
                        upright: Optional[torch.Tensor] = None):
    trunk = getattr(model.backbone, "trunk", None)
    # the pretrained trunk's 1/8 descriptors; a preset without one (paper: ResNet-FPN) uses its
    # backbone's coarse map C̄ instead
    coarse = (lambda x: trunk(x)[2]) if trunk is not None else (lambda x: model.backbone(x)[0])  # noqa: E731
    descs, masks = [], []
    for k in range(turns):
        x8 = upright if k == 0 and upright is not None else coarse(torch.rot90(image, k, (-2, -1)))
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


def search_descriptors(model: FMRT, image: torch.Tensor, mask: torch.Tensor, rotation: bool,
                       scale: bool, upright: Optional[torch.Tensor] = None) -> Dict[str, torch.Tensor]:
    """The trunk descriptors one image needs for the searches that are on (per image, cached
    with its features by the matcher plugin); ``upright``: as :func:`rotation_descriptors`."""
    out = rotation_descriptors(model, image, mask, turns=4 if rotation else 1, upright=upright)
    if scale:
        out.update(scale_descriptors(model, image, mask, turns=4 if rotation else 1))
    return out


def search_views(feats0: Dict[str, Any], feats1: Dict[str, Any], rotation: bool, scale: bool) -> list:
    """The views (turns, shrink0, shrink1) to run the network on for the searches that are on."""
    if scale:
        return candidate_views(feats0, feats1)
    return [(choose_turns(feats0, feats1) if rotation else 0, 0, 0)]


def _descs(feats: Dict[str, Any], shrink: int):
    if shrink == 0:
        return feats["rot_desc"], feats["rot_mask"]
    return feats[f"scale_desc_{shrink}"], feats[f"scale_mask_{shrink}"]


def _ratio_mnn_count(d0, m0, d1, m1, ratio: float, both_ways: bool) -> int:
    """Mutual nearest neighbours of unit descriptors d0 (C×N0) and d1 (C×N1), valid where m0 /
    m1, that pass Lowe's ratio test from image 0's side, and with ``both_ways`` from image 1's
    side too: a one-sided test is easier for the side with fewer candidates, which would bias
    a count across image sizes (the scale search); the rotation search compares equal sizes."""
    sim = d0.T @ d1
    sim[~m0] = -2
    sim[:, ~m1] = -2
    if min(sim.shape) < 2:
        return 0
    dist = lambda v: (2 - 2 * v.clamp(-1, 1)).clamp(min=0).sqrt()  # noqa: E731 (unit vectors: ‖a − b‖² = 2 − 2·a·b)
    r = sim.topk(2, dim=1)
    j = r.indices[:, 0]
    i = torch.arange(sim.shape[0], device=sim.device)
    d_r = dist(r.values)
    ok = (sim.argmax(0)[j] == i) & (d_r[:, 0] < ratio * d_r[:, 1]) & m0 & m1[j]
    if both_ways:
        c = sim.topk(2, dim=0)
        d_c = dist(c.values)
        ok &= d_c[0][j] < ratio * d_c[1][j]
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
            out[(k, s0, s1)] = _ratio_mnn_count(d0[0], m0[0], d1[k], m1[k], ratio, both_ways=True) / max(norm, 1.0)
    return out


def candidate_views(feats0: Dict[str, Any], feats1: Dict[str, Any], ratio: float = 0.9,
                    scale_margin: float = 1.3) -> list:
    """The views to run the network on: the pair as given (at :func:`pick_turn`'s turn), and the
    trunk's proposal (:func:`choose_view`) when that is a rescaled one."""
    return candidates_from_scores(view_scores(feats0, feats1, ratio), feats1["rot_desc"].shape[0], scale_margin)


def candidates_from_scores(scores: Dict[tuple, float], n_turns: int, scale_margin: float = 1.3) -> list:
    """:func:`candidate_views` from :func:`view_scores` already computed (``n_turns`` of image 1)."""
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


def turn_scores(feats0: Dict[str, Any], feats1: Dict[str, Any], ratio: float = 0.9, turns: int = 4,
                both_ways: bool = False) -> list:
    """For 0–3 quarter turns of image 1: the number of its trunk descriptors' mutual nearest
    neighbours with image 0's upright ones that also pass Lowe's ratio test (distance to the
    nearest / to the second nearest < ``ratio``). Plain mutual-NN counts hardly separate the right
    turn from the wrong ones (on the validation pairs the right one scores a median 1.19× the best
    wrong one; with the ratio test 2.0×), docs/design.md "Rotation search". ``both_ways``: the
    ratio test from both sides, as :func:`view_scores` (the scale search) counts."""
    d0, m0 = feats0["rot_desc"][0], feats0["rot_mask"][0]
    return [_ratio_mnn_count(d0, m0, feats1["rot_desc"][k], feats1["rot_mask"][k], ratio, both_ways)
            for k in range(turns)]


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
