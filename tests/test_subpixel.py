"""Photometric sub-pixel refinement (fmrt_sfm/inference/subpixel.py) and its use by the fmrt matcher."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fmrt_sfm.matchers.fmrt import FMRTMatcher
from fmrt_sfm.matchers.registry import conf_for, load_matcher
from fmrt_sfm.inference.subpixel import local_affine, refine_photometric


def _photo(test_data, name="berlin__01.jpg"):
    return cv2.imread(str(test_data / "photos" / name), cv2.IMREAD_GRAYSCALE)


def _warp(img, H):
    return cv2.warpPerspective(img, H, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR)


def _project(H, p):
    return cv2.perspectiveTransform(p[None].astype(np.float64), H)[0]


def _about_centre(img, deg, scale, shift=(0.0, 0.0)):
    h, w = img.shape
    a = np.deg2rad(deg)
    c = np.array([[1, 0, (w - 1) / 2], [0, 1, (h - 1) / 2], [0, 0, 1.0]])
    r = np.array([[scale * np.cos(a), -scale * np.sin(a), shift[0]], [scale * np.sin(a), scale * np.cos(a), shift[1]],
                  [0, 0, 1.0]])
    return c @ r @ np.linalg.inv(c)


def _grid(img, step=16, margin=24):
    h, w = img.shape
    ys, xs = np.mgrid[margin:h - margin:step, margin:w - margin:step]
    return np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float64)


def test_local_affine_recovers_the_affine_of_the_match_field_despite_outliers():
    rng = np.random.default_rng(0)
    k0 = torch.from_numpy(rng.uniform(0, 300, (400, 2))).float()
    a = torch.tensor([[0.8, -0.3], [0.25, 1.1]])
    k1 = k0 @ a.T + torch.tensor([5.0, -7.0])
    bad = torch.from_numpy(rng.random(400) < 0.15)
    k1[bad] += torch.from_numpy(rng.uniform(-40, 40, (int(bad.sum()), 2))).float()
    est, ok = local_affine(k0, k1, knn=12)
    good = ok & ~bad
    assert good.float().mean() > 0.7
    err = (est[good] - a).abs().amax((1, 2))
    assert float(err.median()) < 0.02, float(err.median())
    assert local_affine(k0[:3], k1[:3])[1].sum() == 0  # too few matches: nothing is trusted
    line = torch.arange(20.0, 220.0, 8.0)[:, None].repeat(1, 2)  # all matches on one diagonal line
    est, ok = local_affine(line, line + 1.3)
    assert not ok.any() and torch.equal(est, torch.eye(2).expand_as(est))


@pytest.mark.parametrize("deg,scale,gain", [(0.0, 1.0, 1.0), (20.0, 1.0, 1.0), (0.0, 0.75, 1.0), (-15.0, 1.25, 0.6)])
def test_refinement_recovers_known_homographies_under_rotation_scale_and_gain(test_data, deg, scale, gain):
    """Image 1 = image 0 warped by a known H (and darkened by `gain`); points displaced by up to
    1.2 px from the truth come back to within a small fraction of a pixel."""
    img0 = _photo(test_data)
    H = _about_centre(img0, deg, scale, shift=(3.3, -2.6))
    img1 = np.clip(_warp(img0, H).astype(np.float32) * gain + 10, 0, 255).astype(np.uint8)
    k0 = _grid(img0)
    truth = _project(H, k0)
    h, w = img1.shape
    inside = (truth[:, 0] > 12) & (truth[:, 0] < w - 13) & (truth[:, 1] > 12) & (truth[:, 1] < h - 13)
    k0, truth = k0[inside], truth[inside]
    rng = np.random.default_rng(1)
    start = truth + rng.uniform(-1.2, 1.2, truth.shape)
    out, moved = refine_photometric(torch.from_numpy(img0), torch.from_numpy(img1), torch.from_numpy(k0).float(),
                                    torch.from_numpy(start).float())
    out, moved = out.numpy(), moved.numpy()
    before = np.linalg.norm(start - truth, axis=1)
    after = np.linalg.norm(out - truth, axis=1)
    assert moved.mean() > 0.6, moved.mean()
    assert np.median(after[moved]) < 0.15, np.median(after[moved])
    assert np.median(after) < 0.3 * np.median(before)
    assert np.array_equal(out[~moved], start[~moved].astype(np.float32))  # the rest keep their positions


def test_refinement_leaves_flat_patches_and_far_starts_alone(test_data):
    img0 = _photo(test_data)
    k0 = _grid(img0)
    # flat image 1: no texture to fit, nothing moves
    flat = np.full_like(img0, 128)
    out, moved = refine_photometric(torch.from_numpy(img0), torch.from_numpy(flat), torch.from_numpy(k0).float(),
                                    torch.from_numpy(k0).float())
    assert not moved.any() and torch.equal(out, torch.from_numpy(k0).float())
    # starts 6 px off: a move of more than max_move (2 px) is refused
    out, moved = refine_photometric(torch.from_numpy(img0), torch.from_numpy(img0), torch.from_numpy(k0).float(),
                                    torch.from_numpy(k0 + 6.0).float())
    assert (out - torch.from_numpy(k0 + 6.0).float()).norm(dim=1).max() < 2.0
    empty, m = refine_photometric(torch.from_numpy(img0), torch.from_numpy(img0), torch.zeros(0, 2), torch.zeros(0, 2))
    assert empty.shape == (0, 2) and m.shape == (0,)
    with pytest.raises(ValueError, match="radius"):
        refine_photometric(torch.from_numpy(img0), torch.from_numpy(img0), torch.zeros(1, 2), torch.zeros(1, 2),
                           radius=0)


def test_fmrt_conf_refines_image_1_only_and_more_precisely(test_data):
    """The `fmrt` conf has the step on, the class default off; image 0's cell centres are the
    same with and without it, image 1's points move by under max_move and land closer to the
    truth on a photo shifted by a fraction of a pixel."""
    img0 = _photo(test_data)
    H = np.array([[1, 0, 2.6], [0, 1, -1.4], [0, 0, 1.0]])
    img1 = _warp(img0, H)
    assert conf_for("fmrt")["model"]["subpixel"] == "photometric"
    assert FMRTMatcher.default_conf["subpixel"] is None
    conf = conf_for("fmrt", resize=320)
    on = load_matcher(conf)
    conf["model"]["subpixel"] = None
    off = load_matcher(conf)
    a = on({"image0": img0, "image1": img1})
    b = off({"image0": img0, "image1": img1})
    assert np.array_equal(a["keypoints0"], b["keypoints0"]) and np.array_equal(a["scores"], b["scores"])
    shift = np.linalg.norm(a["keypoints1"] - b["keypoints1"], axis=1)
    assert shift.max() < 2.0 * max(img0.shape) / 320 and (shift > 0).mean() > 0.3
    err_on = np.linalg.norm(a["keypoints1"] - _project(H, a["keypoints0"]), axis=1)
    err_off = np.linalg.norm(b["keypoints1"] - _project(H, b["keypoints0"]), axis=1)
    assert np.median(err_on) < 0.5 * np.median(err_off), (np.median(err_on), np.median(err_off))
    with pytest.raises(ValueError, match="subpixel"):
        FMRTMatcher({"subpixel": "lk"})


def test_near_flat_and_edge_only_patches_do_not_break_or_move(test_data):
    """Patches of image 1 that are almost flat (one gray level of noise) or hold a single straight
    edge (its position along the edge is undetermined) stay where the network put them, and the
    textured rest of the image is still refined."""
    img0 = _photo(test_data).astype(np.float32) / 255  # the matcher's network images: float in [0, 1]
    img1 = img0.copy()
    h, w = img1.shape
    a, b = w // 3, 2 * w // 3
    ys, xs = np.mgrid[:h, :a]
    img1[:, :a] = 0.5 + 1e-6 * (xs + ys)  # near-flat third: a faint diagonal ramp (rank-1, tiny JᵀJ)
    img1[:, a:b] = np.where(np.arange(b - a) < (b - a) // 2, 0.2, 0.8)[None]  # one vertical edge
    k0 = _grid(img0)
    start = k0 + 0.4
    out, moved = refine_photometric(torch.from_numpy(img0), torch.from_numpy(img1), torch.from_numpy(k0).float(),
                                    torch.from_numpy(start).float())
    assert torch.isfinite(out).all()
    left, middle = k0[:, 0] < w // 3 - 12, (k0[:, 0] > w // 3 + 12) & (k0[:, 0] < 2 * w // 3 - 12)
    right = k0[:, 0] > 2 * w // 3 + 12
    assert not moved.numpy()[left | middle].any()
    assert moved.numpy()[right].mean() > 0.6


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from(["noise", "flat", "ramp", "edge"]), n=st.integers(0, 40),
       layout=st.sampled_from(["random", "line", "duplicates", "outside"]), seed=st.integers(0, 2 ** 16))
def test_any_image_and_points_give_finite_points_within_max_move(kind, n, layout, seed):
    """Whatever the patches (noise, flat, a faint ramp, one edge) and the points (random, all on
    one line, duplicated, partly outside the image), the step returns finite points, moves none
    by max_move or more and leaves the unmoved ones exactly where they were."""
    rng = np.random.default_rng(seed)
    h, w = 48, 64
    ys, xs = np.mgrid[:h, :w].astype(np.float32)
    img = {"noise": rng.random((h, w), dtype=np.float32), "flat": np.full((h, w), 0.5, np.float32),
           "ramp": 0.5 + 1e-6 * (xs + ys), "edge": (xs > w / 2).astype(np.float32)}[kind]
    if layout == "line":
        k0 = np.repeat(np.linspace(0, 40, max(n, 1))[:n, None], 2, 1)
    elif layout == "duplicates":
        k0 = np.repeat(rng.uniform(0, 40, (1, 2)), n, 0)
    else:
        k0 = rng.uniform(-20 if layout == "outside" else 0, 80 if layout == "outside" else 40, (n, 2))
    k0 = torch.from_numpy(k0).float()
    k1 = k0 + torch.from_numpy(rng.uniform(-1.5, 1.5, (n, 2))).float()
    out, moved = refine_photometric(torch.from_numpy(img), torch.roll(torch.from_numpy(img), 1, 1), k0, k1)
    assert out.shape == (n, 2) and moved.shape == (n,) and torch.isfinite(out).all()
    assert ((out - k1).norm(dim=1) < 2.0).all()
    assert torch.equal(out[~moved], k1[~moved])


def test_patches_that_leave_an_image_or_reach_its_padding_do_not_move(test_data):
    """Image 1 = image 0 shifted by 20 px: points whose 11×11 patch would reach beyond image 0,
    beyond image 1 or into the region past ``valid1`` (padding) keep the network's position;
    interior points are refined."""
    full = _photo(test_data)
    img0, img1 = full[:, :-20], full[:, 20:]  # x1 = x0 − 20
    h, w = img0.shape
    ys, xs = np.mgrid[2:h - 2:6, 2:w - 2:6]
    k0 = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float64)
    truth = k0 - [20.0, 0.0]
    keep = truth[:, 0] >= 2
    k0, truth = k0[keep], truth[keep]
    start = truth + np.random.default_rng(0).uniform(-0.7, 0.7, truth.shape)
    t = torch.from_numpy
    out, moved = refine_photometric(t(img0), t(img1), t(k0).float(), t(start).float(), valid1=(w - 40, h))
    moved = moved.numpy()
    r = 5
    near0 = (k0[:, 0] < r) | (k0[:, 0] > w - 1 - r) | (k0[:, 1] < r) | (k0[:, 1] > h - 1 - r)
    near1 = (truth[:, 0] < r + 2) | (truth[:, 0] > w - 41 - r + 2) | (truth[:, 1] < r + 2) | (truth[:, 1] > h - 1 - r - 2)
    assert not moved[near0].any()
    assert not moved[truth[:, 0] > w - 41 - r + 2].any()  # the patch would reach into the "padding"
    interior = ~near0 & ~near1
    assert moved[interior].mean() > 0.6
    err = np.linalg.norm(out.numpy() - truth, axis=1)
    assert np.median(err[moved]) < 0.1 and err[moved].max() < 1.0


def test_every_fmrt_conf_with_the_step_keeps_the_image_it_needs(test_data):
    img = _photo(test_data)
    for name in ("fmrt", "fmrt-fast", "fmrt-rot"):
        conf = conf_for(name, resize=160)
        assert conf["model"]["subpixel"] == "photometric", name
        m = load_matcher(conf)
        assert "image" in m.extract(m.prepare(img)), name
