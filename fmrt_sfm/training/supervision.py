"""Ground-truth coarse matches and fine offsets (paper §III-F "Definition of Ground-truth Matches").

Cell-centre keypoints of image 0 are warped into image 1 — by a homography ``H_0to1`` or by
depth + intrinsics + relative pose ``T_0to1`` — and snapped to the nearest cell; the same is done
from image 1 to image 0; only mutual nearest pairs are ground truth (LoFTR's recipe). All
coordinates are network pixels in the pixel-centre convention (see fmrt_sfm.model.fmb).

Depth warps also apply LoFTR's 0.2 relative-depth consistency test, so occluded cells get no
positive label (LoFTR computes the test but ignores it for coarse GT; docs/design.md).
"""
from __future__ import annotations

from typing import Dict, Optional

import torch

from ..model.fmb import CELL_OFFSET, COARSE_STRIDE, coarse_grid


def warp_homography(pts: torch.Tensor, H: torch.Tensor) -> torch.Tensor:
    """pts: B×N×2, H: B×3×3 → B×N×2."""
    p = torch.cat([pts, torch.ones_like(pts[..., :1])], -1) @ H.transpose(1, 2)
    return p[..., :2] / p[..., 2:].clamp(min=1e-8)


def _sample_nearest(img: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """img: B×H×W, pts: B×N×2 (x, y) → B×N values at the nearest pixel (0 outside)."""
    b, h, w = img.shape
    x = pts[..., 0].round().long()
    y = pts[..., 1].round().long()
    inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    idx = (y.clamp(0, h - 1) * w + x.clamp(0, w - 1))
    v = img.reshape(b, -1).gather(1, idx)
    return torch.where(inside, v, torch.zeros_like(v))


def warp_depth(pts: torch.Tensor, depth0: torch.Tensor, depth1: torch.Tensor, T_0to1: torch.Tensor,
               K0: torch.Tensor, K1: torch.Tensor, consistency: float = 0.2):
    """Warp B×N×2 points of image 0 into image 1. Returns (points B×N×2, valid B×N)."""
    z0 = _sample_nearest(depth0, pts)
    valid = z0 > 0
    ones = torch.ones_like(pts[..., :1])
    rays = torch.cat([pts, ones], -1) @ torch.linalg.inv(K0).transpose(1, 2)
    X0 = rays * z0[..., None]
    X1 = X0 @ T_0to1[:, :3, :3].transpose(1, 2) + T_0to1[:, None, :3, 3]
    z1 = X1[..., 2]
    p1 = X1 @ K1.transpose(1, 2)
    p1 = p1[..., :2] / p1[..., 2:].clamp(min=1e-6)
    valid &= z1 > 1e-6
    if consistency > 0:
        z1_obs = _sample_nearest(depth1, p1)
        valid &= (z1_obs > 0) & ((z1_obs - z1).abs() / z1.clamp(min=1e-6) < consistency)
    return p1, valid


def _warp(data: Dict[str, torch.Tensor], pts: torch.Tensor, direction: int):
    """Warp points of image ``direction`` into the other image; returns (points, valid)."""
    if "H_0to1" in data:
        H = data["H_0to1"] if direction == 0 else torch.linalg.inv(data["H_0to1"])
        return warp_homography(pts, H), torch.ones(pts.shape[:2], dtype=torch.bool, device=pts.device)
    if direction == 0:
        return warp_depth(pts, data["depth0"], data["depth1"], data["T_0to1"], data["K0"], data["K1"])
    T = torch.linalg.inv(data["T_0to1"])
    return warp_depth(pts, data["depth1"], data["depth0"], T, data["K1"], data["K0"])


def _nearest_cell(p: torch.Tensor, h: int, w: int):
    c = ((p - CELL_OFFSET) / COARSE_STRIDE).round().long()
    inside = (c[..., 0] >= 0) & (c[..., 0] < w) & (c[..., 1] >= 0) & (c[..., 1] < h)
    idx = c[..., 1].clamp(0, h - 1) * w + c[..., 0].clamp(0, w - 1)
    return idx, inside


@torch.no_grad()
def coarse_supervision(data: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """Mutual-nearest GT coarse matches.

    Needs ``image0``/``image1`` (for sizes) and either ``H_0to1``, or depth0/1, K0/1, T_0to1 (all at
    network resolution), or sparse labels ``w_pt0``/``w_pt1`` (B×N×2 warped cell centres, NaN where
    a cell has no label; fmrt_sfm.training.real_pairs) — then ``spv_known0``/``spv_known1`` (B×N)
    mark the rows and columns whose negatives are known. Optional ``valid0``/``valid1`` (B×H×W) mark real image content (e.g. the
    black borders of a warped photo are invalid) and ``mask0``/``mask1`` the padding cells.
    Returns ``spv_b_ids``, ``spv_i_ids``, ``spv_j_ids`` and ``spv_w_pt0`` (B×N0×2 warped cell
    centres, NaN where invalid), ``spv_num_gt`` (B).
    """
    b = data["image0"].shape[0]
    dev = data["image0"].device
    h0, w0 = data["image0"].shape[-2] // 8, data["image0"].shape[-1] // 8
    h1, w1 = data["image1"].shape[-2] // 8, data["image1"].shape[-1] // 8
    g0 = coarse_grid(h0, w0, dev)[None].expand(b, -1, -1)
    g1 = coarse_grid(h1, w1, dev)[None].expand(b, -1, -1)

    def cell_valid(i: int, g):
        v = torch.ones(g.shape[:2], dtype=torch.bool, device=dev)
        if f"mask{i}" in data:
            v &= data[f"mask{i}"].flatten(1)
        if f"valid{i}" in data:
            v &= _sample_nearest(data[f"valid{i}"].float(), g) > 0.5
        return v

    v0, v1 = cell_valid(0, g0), cell_valid(1, g1)
    labelled = "w_pt0" in data
    if labelled:  # sparse labels (SfM): warped centres of the labelled cells, NaN elsewhere
        w_pt0, w_pt1 = data["w_pt0"].float(), data["w_pt1"].float()
        ok0, ok1 = torch.isfinite(w_pt0).all(-1), torch.isfinite(w_pt1).all(-1)
        w_pt0, w_pt1 = torch.nan_to_num(w_pt0, nan=-1e4), torch.nan_to_num(w_pt1, nan=-1e4)
    else:
        w_pt0, ok0 = _warp(data, g0, 0)
        w_pt1, ok1 = _warp(data, g1, 1)
    j_of_i, in1 = _nearest_cell(w_pt0, h1, w1)
    i_of_j, in0 = _nearest_cell(w_pt1, h0, w0)
    # the target pixel must itself be real content of the other image
    ok0 &= v0 & in1 & v1.gather(1, j_of_i)
    ok1 &= v1 & in0 & v0.gather(1, i_of_j)
    if "valid1" in data:
        ok0 &= _sample_nearest(data["valid1"].float(), w_pt0) > 0.5
    if "valid0" in data:
        ok1 &= _sample_nearest(data["valid0"].float(), w_pt1) > 0.5
    n0 = g0.shape[1]
    back = i_of_j.gather(1, j_of_i)  # i → j → i'
    mutual = ok0 & ok1.gather(1, j_of_i) & (back == torch.arange(n0, device=dev)[None])
    b_ids, i_ids = mutual.nonzero(as_tuple=True)
    j_ids = j_of_i[b_ids, i_ids]
    w_pt0 = torch.where(ok0[..., None], w_pt0, torch.full_like(w_pt0, float("nan")))
    out = {"spv_b_ids": b_ids, "spv_i_ids": i_ids, "spv_j_ids": j_ids, "spv_w_pt0": w_pt0,
           "spv_num_gt": mutual.sum(1)}
    if labelled:  # only the rows and columns of labelled matches have known negatives
        known0 = torch.zeros(b, n0, dtype=torch.bool, device=dev)
        known1 = torch.zeros(b, g1.shape[1], dtype=torch.bool, device=dev)
        known0[b_ids, i_ids] = True
        known1[b_ids, j_ids] = True
        out.update(spv_known0=known0, spv_known1=known1)
    return out


def fine_targets(spv_w_pt0: torch.Tensor, b_ids, i_ids, j_ids, w1: int, radius_px: float):
    """GT offsets σ_gt = warp(P_A) − P_B^c for fine samples, normalised by the window radius.

    Returns (expec_f_gt K×2, pixel offset K×2); NaN rows where the warp is invalid.
    """
    p_gt = spv_w_pt0[b_ids, i_ids]
    grid1 = torch.stack([(j_ids % w1).float(), torch.div(j_ids, w1, rounding_mode="floor").float()], -1)
    p_c = grid1 * COARSE_STRIDE + CELL_OFFSET
    off = p_gt - p_c
    return off / radius_px, off


def _epipolar_lines(ray0: torch.Tensor, ray1: torch.Tensor, E: torch.Tensor):
    """Lines E·x0 in image 1 (B×N0×3), Eᵀ·x1 in image 0 (B×N1×3) and |x1ᵀ E x0| (B×N0×N1)."""
    x0 = torch.cat([ray0, torch.ones_like(ray0[..., :1])], -1)
    x1 = torch.cat([ray1, torch.ones_like(ray1[..., :1])], -1)
    l1 = x0 @ E.transpose(1, 2)
    l0 = x1 @ E
    return l1, l0, torch.bmm(l1, x1.transpose(1, 2)).abs_()


@torch.no_grad()
def epipolar_distances(ray0: torch.Tensor, ray1: torch.Tensor, E: torch.Tensor, f0: torch.Tensor,
                       f1: torch.Tensor) -> torch.Tensor:
    """Symmetric-minimum epipolar distance (network px) of every cell pair: B×N0×N1.

    ``ray0`` B×N0×2, ``ray1`` B×N1×2 normalised coordinates; ``E`` B×3×3 with x1ᵀ E x0 = 0;
    ``f0``/``f1`` (B) network px per normalised unit. Entry (i, j) is the smaller of the distance
    of j to the epipolar line of i (in image 1) and of i to the line of j (in image 0) — a pair
    is far from the geometry only if both are. NaN where a ray is NaN or E is zero.
    """
    l1, l0, alg = _epipolar_lines(ray0, ray1, E)
    d1 = alg / torch.linalg.norm(l1[..., :2], dim=-1)[:, :, None] * f1[:, None, None]
    d0 = alg / torch.linalg.norm(l0[..., :2], dim=-1)[:, None, :] * f0[:, None, None]
    return torch.minimum(d0, d1)  # NaN propagates (0/0 where E is zero)


@torch.no_grad()
def epipolar_negatives(data: Dict[str, torch.Tensor], min_px: float) -> Optional[torch.Tensor]:
    """B×N0×N1: cell pairs whose epipolar distance (``epipolar_distances``: the smaller of the two
    point-to-line distances) exceeds ``min_px`` — known negatives in every row, labelled or not.
    None when the batch has no epipolar geometry. Computed as two comparisons of the one
    |x1ᵀEx0| buffer against per-row and per-column bounds, without the distance matrices."""
    if "E_0to1" not in data:
        return None
    l1, l0, alg = _epipolar_lines(data["epi_ray0"].float(), data["epi_ray1"].float(), data["E_0to1"].float())
    # d1 > t  ⇔  |alg| > t·‖l1‖/f1 ;  d0 > t  ⇔  |alg| > t·‖l0‖/f0  (NaN and E = 0 compare False)
    s1 = torch.linalg.norm(l1[..., :2], dim=-1) * (min_px / data["epi_f1"].float())[:, None]
    s0 = torch.linalg.norm(l0[..., :2], dim=-1) * (min_px / data["epi_f0"].float())[:, None]
    return (alg > s1[:, :, None]) & (alg > s0[:, None, :])
