"""Ground-truth supervision (fmrt_sfm.training.supervision): known answers for homographies and for
depth + pose, and the exact sub-cell fine offsets.

Coordinates: network pixels, pixel-centre convention; coarse cell (y, x) has keypoint
8·(x, y) + 4.5 (docs/design.md).
"""
from __future__ import annotations

import itertools

import pytest
import torch

from fmrt_sfm.training.supervision import coarse_supervision, fine_targets, warp_depth


def _pairs(spv):
    return set(zip(spv["spv_b_ids"].tolist(), spv["spv_i_ids"].tolist(), spv["spv_j_ids"].tolist()))


def _images(b, h0, w0, h1=None, w1=None):
    return {"image0": torch.zeros(b, 1, h0, w0), "image1": torch.zeros(b, 1, h1 or h0, w1 or w0)}


def _translation_pairs(h0, w0, h1, w1, dx_cells, dy_cells, b=0, valid0=None):
    """Expected GT of a pure translation by whole cells: i=(y,x) ↔ j=(y+dy, x+dx) when both exist."""
    out = set()
    for y, x in itertools.product(range(h0), range(w0)):
        y1, x1 = y + dy_cells, x + dx_cells
        if 0 <= y1 < h1 and 0 <= x1 < w1 and (valid0 is None or valid0[y, x]):
            out.add((b, y * w0 + x, y1 * w1 + x1))
    return out


def test_identity_homography_matches_every_cell_to_itself():
    data = _images(2, 48, 64)
    data["H_0to1"] = torch.eye(3)[None].repeat(2, 1, 1)
    spv = coarse_supervision(data)
    n = 6 * 8
    assert _pairs(spv) == {(b, i, i) for b in range(2) for i in range(n)}
    assert spv["spv_num_gt"].tolist() == [n, n]
    # the warped centres are the cell centres themselves
    ys, xs = torch.meshgrid(torch.arange(6), torch.arange(8), indexing="ij")
    centres = torch.stack([xs, ys], -1).reshape(-1, 2).float() * 8 + 4.5
    torch.testing.assert_close(spv["spv_w_pt0"][0], centres)


@pytest.mark.parametrize("tx, ty, dx, dy", [(16.0, 8.0, 2, 1), (19.0, -11.0, 2, -1), (-3.0, 3.0, 0, 0)])
def test_translation_homography_known_pairs(tx, ty, dx, dy):
    h0, w0, h1, w1 = 6, 8, 5, 9  # different image sizes (48×64 and 40×72)
    data = _images(1, 8 * h0, 8 * w0, 8 * h1, 8 * w1)
    data["H_0to1"] = torch.tensor([[[1.0, 0.0, tx], [0.0, 1.0, ty], [0.0, 0.0, 1.0]]])
    spv = coarse_supervision(data)
    assert _pairs(spv) == _translation_pairs(h0, w0, h1, w1, dx, dy)
    # fine targets: exactly the sub-cell remainder of the translation
    k = spv["spv_i_ids"].numel()
    gt, off = fine_targets(spv["spv_w_pt0"], spv["spv_b_ids"], spv["spv_i_ids"], spv["spv_j_ids"], w1, 4.0)
    rem = torch.tensor([tx - 8 * dx, ty - 8 * dy]).expand(k, 2)
    torch.testing.assert_close(off, rem, rtol=0, atol=1e-4)
    torch.testing.assert_close(gt, rem / 4.0, rtol=0, atol=1e-5)


def test_scaling_homography_is_mutual_nearest_only():
    """×2 zoom about the origin: i → j is many-to-one backwards, only mutual pairs are GT."""
    h, w = 6, 8
    data = _images(1, 8 * h, 8 * w)
    data["H_0to1"] = torch.tensor([[[2.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 1.0]]])
    spv = coarse_supervision(data)
    # brute force: nearest cells both ways, keep mutual
    def cell(p, hh, ww):
        c = [round((v - 4.5) / 8) for v in p]
        return c[1] * ww + c[0] if 0 <= c[0] < ww and 0 <= c[1] < hh else None
    fwd = {y * w + x: cell((2 * (8 * x + 4.5), 2 * (8 * y + 4.5)), h, w) for y in range(h) for x in range(w)}
    bwd = {y * w + x: cell(((8 * x + 4.5) / 2, (8 * y + 4.5) / 2), h, w) for y in range(h) for x in range(w)}
    exp = {(0, i, j) for i, j in fwd.items() if j is not None and bwd[j] == i}
    assert _pairs(spv) == exp
    assert 0 < len(exp) < h * w


def test_padding_mask_and_valid_maps_remove_cells():
    data = _images(1, 48, 64)
    data["H_0to1"] = torch.eye(3)[None]
    mask0 = torch.ones(1, 6, 8, dtype=torch.bool)
    mask0[:, :, 6:] = False  # two padded columns in image 0
    valid1 = torch.ones(1, 48, 64)
    valid1[:, :16] = 0  # top 16 px of image 1 are black border (e.g. a warped photo)
    spv = coarse_supervision({**data, "mask0": mask0, "valid1": valid1})
    exp = {(0, i, i) for i in range(48) if (i % 8) < 6 and (i // 8) >= 2}
    assert _pairs(spv) == exp
    assert torch.isnan(spv["spv_w_pt0"][0, ~mask0.flatten()]).all()


def _pinhole(f, cx, cy):
    return torch.tensor([[[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]]])


def test_depth_pose_fronto_parallel_translation():
    """Plane at Z = 4 m, camera translated parallel to it: every point shifts by f·t/Z px."""
    h, w = 6, 8
    data = _images(1, 8 * h, 8 * w)
    f, z = 100.0, 4.0
    K = _pinhole(f, 31.5, 23.5)
    T = torch.eye(4)[None].clone()
    # X1 = X0 + t, so image points move by f·t/Z = (-18.6, -8.3) px (not a half-integer shift, so
    # that no warped centre falls exactly on the image edge, where nearest-pixel rounding decides)
    T[0, 0, 3] = -18.6 * z / f
    T[0, 1, 3] = -8.3 * z / f
    data.update(depth0=torch.full((1, 8 * h, 8 * w), z), depth1=torch.full((1, 8 * h, 8 * w), z),
                K0=K, K1=K, T_0to1=T)
    # analytic: p1 = p0 + f·t/Z
    pts = torch.tensor([[[4.5, 4.5], [20.5, 36.5]]])
    p1, ok = warp_depth(pts, data["depth0"], data["depth1"], T, K, K)
    torch.testing.assert_close(p1, pts - torch.tensor([18.6, 8.3]), rtol=0, atol=1e-4)
    assert ok.tolist() == [[False, True]]  # the first point leaves image 1: no depth there, no GT
    spv = coarse_supervision(data)
    assert _pairs(spv) == _translation_pairs(h, w, h, w, -2, -1)
    gt, off = fine_targets(spv["spv_w_pt0"], spv["spv_b_ids"], spv["spv_i_ids"], spv["spv_j_ids"], w, 4.0)
    assert off.shape[0] == len(_translation_pairs(h, w, h, w, -2, -1))
    torch.testing.assert_close(off, torch.tensor([-2.6, -0.3]).expand_as(off), rtol=0, atol=1e-4)


def test_depth_pose_forward_motion_and_occlusion():
    """Camera moves 2 m towards a plane at 4 m: image 1 = ×2 zoom about the principal point.
    An occluder in image 1 (depth 1 m, inconsistent with the plane) removes its cells from GT."""
    h, w = 8, 8
    f, z, tz = 60.0, 4.0, 2.0
    cx = cy = 31.5  # principal point at the image centre (pixel-centre convention)
    K = _pinhole(f, cx, cy)
    T = torch.eye(4)[None].clone()
    T[0, 2, 3] = -tz  # X1 = X0 - (0, 0, 2): the plane is at Z = 2 m in camera 1
    depth0 = torch.full((1, 64, 64), z)
    depth1 = torch.full((1, 64, 64), z - tz)
    data = {**_images(1, 64, 64), "depth0": depth0, "depth1": depth1, "K0": K, "K1": K, "T_0to1": T}
    spv = coarse_supervision(data)

    def cell(p):
        c = [round((v - 4.5) / 8) for v in p]
        return c[1] * w + c[0] if 0 <= c[0] < w and 0 <= c[1] < h else None

    def zoom(p, s):
        return (cx + s * (p[0] - cx), cy + s * (p[1] - cy))

    centres = {y * w + x: (8 * x + 4.5, 8 * y + 4.5) for y in range(h) for x in range(w)}
    fwd = {i: cell(zoom(p, z / (z - tz))) for i, p in centres.items()}
    bwd = {i: cell(zoom(p, (z - tz) / z)) for i, p in centres.items()}
    exp = {(0, i, j) for i, j in fwd.items() if j is not None and bwd[j] == i}
    assert _pairs(spv) == exp and len(exp) >= 4

    # occluder: the left half of image 1 sees something at 1 m
    depth1_occ = depth1.clone()
    depth1_occ[:, :, :32] = 1.0
    spv2 = coarse_supervision({**data, "depth1": depth1_occ})
    exp2 = {(b, i, j) for (b, i, j) in exp if centres[j][0] >= 32}
    assert _pairs(spv2) == exp2 and exp2 != exp


def test_fine_targets_exact_subcell_offset():
    w1 = 5
    spv_w_pt0 = torch.tensor([[[4.5, 4.5], [23.0, 14.0], [float("nan"), float("nan")]]])
    b = torch.tensor([0, 0, 0])
    i = torch.tensor([0, 1, 2])
    j = torch.tensor([0, 1 * w1 + 2, 3])  # cell (0,0); cell (y=1, x=2) centre (20.5, 12.5); any
    gt, off = fine_targets(spv_w_pt0, b, i, j, w1, 4.0)
    torch.testing.assert_close(off[:2], torch.tensor([[0.0, 0.0], [2.5, 1.5]]))
    torch.testing.assert_close(gt[:2], torch.tensor([[0.0, 0.0], [0.625, 0.375]]))
    assert torch.isnan(gt[2]).all() and torch.isnan(off[2]).all()
