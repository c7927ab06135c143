"""Known-answer tests for fmrt_sfm.eval.metrics (docs/conventions.md §3)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from fmrt_sfm.eval import metrics as M


def rot(axis, deg):
    axis = np.asarray(axis, np.float64)
    return cv2.Rodrigues(axis / np.linalg.norm(axis) * np.deg2rad(deg))[0]


def make_T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def synthetic_pose_scene(n=300, seed=0):
    rng = np.random.default_rng(seed)
    K0 = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    K1 = np.array([[480.0, 0, 300], [0, 470, 250], [0, 0, 1]])
    R = rot([0.3, 1.0, 0.1], 12.0)
    t = np.array([0.8, -0.1, 0.25])
    X0 = rng.uniform([-2, -1.5, 4], [2, 1.5, 9], (n, 3))
    X1 = X0 @ R.T + t
    x0 = X0 @ K0.T
    x1 = X1 @ K1.T
    return x0[:, :2] / x0[:, 2:], x1[:, :2] / x1[:, 2:], K0, K1, make_T(R, t)


# ------------------------------------------------------------------ relative pose
def test_exact_pose_gives_zero_error():
    k0, k1, K0, K1, T = synthetic_pose_scene()
    R, t, inl = M.estimate_pose(k0, k1, K0, K1, thresh=0.5, conf=0.99999)
    t_err, R_err = M.relative_pose_error(T, R, t)
    assert R_err < 0.05 and t_err < 0.05
    assert inl.mean() > 0.95


def test_pose_with_outliers_still_recovered():
    k0, k1, K0, K1, T = synthetic_pose_scene(n=400, seed=1)
    rng = np.random.default_rng(2)
    k1 = k1.copy()
    k1[:120] = rng.uniform([0, 0], [640, 480], (120, 2))  # 30 % outliers
    R, t, inl = M.estimate_pose(k0, k1, K0, K1)
    assert max(M.relative_pose_error(T, R, t)) < 0.5
    assert inl[:120].mean() < 0.1 and inl[120:].mean() > 0.9


def test_known_rotation_and_translation_perturbation():
    R_gt, t_gt = rot([1, 2, 3], 30), np.array([1.0, 0.0, 0.0])
    T = make_T(R_gt, t_gt)
    # rotation off by exactly 3°, translation direction off by exactly 7°
    R = rot([0, 0, 1], 3.0) @ R_gt
    t = rot([0, 0, 1], 7.0) @ t_gt * 2.5  # scale must not matter
    t_err, R_err = M.relative_pose_error(T, R, t)
    assert R_err == pytest.approx(3.0, abs=1e-6)
    assert t_err == pytest.approx(7.0, abs=1e-6)


def test_translation_fold_to_90_degrees():
    T = make_T(np.eye(3), [0.0, 0.0, 1.0])
    assert M.relative_pose_error(T, np.eye(3), [0, 0, -1])[0] == pytest.approx(0.0, abs=1e-6)
    t = rot([1, 0, 0], 120) @ np.array([0, 0, 1.0])
    assert M.relative_pose_error(T, np.eye(3), t)[0] == pytest.approx(60.0, abs=1e-6)
    assert M.relative_pose_error(T, np.eye(3), [0, 1.0, 0])[0] == pytest.approx(90.0, abs=1e-6)


def test_too_few_matches_is_failure():
    k0, k1, K0, K1, _ = synthetic_pose_scene(n=4)
    assert M.estimate_pose(k0, k1, K0, K1) is None
    assert M.estimate_pose(np.zeros((0, 2)), np.zeros((0, 2)), K0, K1) is None


def test_degenerate_zero_motion_is_failure_not_crash():
    # identical points in both images: OpenCV's 5-point solver raises; this must count as a failure
    K = np.array([[525.0, 0, 320], [0, 525, 240], [0, 0, 1]])
    p = np.random.default_rng(0).uniform(0, 600, (20, 2))
    assert M.estimate_pose(p, p.copy(), K, K) is None
    assert M.estimate_homography(np.zeros((10, 2)), np.zeros((10, 2))) is None


def test_pose_auc_hand_computed():
    # e = [0, 1, 3, 12, inf], recall = [0, .25, .5, .75, 1]
    # @5 : x=[0,1,3,5],    y=[0,.25,.5,.5]     → (0.125 + 0.75 + 1.0) / 5          = 0.375
    # @10: x=[0,1,3,10],   y=[0,.25,.5,.5]     → (0.125 + 0.75 + 3.5) / 10         = 0.4375
    # @20: x=[0,1,3,12,20],y=[0,.25,.5,.75,.75]→ (0.125 + 0.75 + 5.625 + 6.0) / 20 = 0.625
    auc = M.pose_auc([12.0, float("inf"), 1.0, 3.0])
    assert auc == pytest.approx({"auc@5": 0.375, "auc@10": 0.4375, "auc@20": 0.625})


def test_pose_auc_extremes_and_failures():
    assert M.pose_auc([0.0] * 7) == pytest.approx({"auc@5": 1.0, "auc@10": 1.0, "auc@20": 1.0})
    assert M.pose_auc([np.inf] * 3) == {"auc@5": 0.0, "auc@10": 0.0, "auc@20": 0.0}
    # a failure among good pairs lowers the AUC in proportion (it is not dropped)
    assert M.pose_auc([0.0, np.inf])["auc@5"] == pytest.approx(0.5)
    assert M.pose_auc([])["auc@20"] == 0.0


# ------------------------------------------------------------------ epipolar
def test_epipolar_distance_exact_and_known_offset():
    k0, k1, K0, K1, T = synthetic_pose_scene()
    assert np.max(M.symmetric_epipolar_distance(k0, k1, T, K0, K1)) < 1e-12
    # pure x-translation: E x0 = (0, -1, y0), Eᵀ x1 = (0, 1, -y1) → d = 2·(y0 − y1)²
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    T = make_T(np.eye(3), [1.0, 0, 0])
    p0 = np.array([[100.0, 200.0], [400.0, 50.0]])
    p1 = p0 + np.array([[-30.0, 5.0], [10.0, 0.0]])  # 5 px = 0.01 normalized off the line
    d = M.symmetric_epipolar_distance(p0, p1, T, K, K)
    assert d == pytest.approx([2e-4, 0.0], abs=1e-15)
    prec = M.epipolar_precision([d, np.zeros(0)])
    # pair 1: both < 5e-4, one < 1e-4; pair 2 has no matches → 0
    assert prec == pytest.approx({"prec@5e-04": 0.5, "prec@1e-04": 0.25})


# ------------------------------------------------------------------ homography
H_GT = np.array([[0.9, 0.05, 30.0], [-0.04, 1.1, -12.0], [1e-4, -5e-5, 1.0]])


def grid_points(w=640, h=480, n=20):
    xs, ys = np.meshgrid(np.linspace(5, w - 5, n), np.linspace(5, h - 5, n))
    return np.stack([xs.ravel(), ys.ravel()], 1)


def test_exact_homography_gives_zero_corner_error():
    p0 = grid_points()
    p1 = M.warp_points(p0, H_GT)
    H, inl = M.estimate_homography(p0, p1, np.ones(len(p0)))
    assert M.homography_corner_error(H, H_GT, (640, 480)) < 1e-4  # OpenCV LM refinement round-off
    assert inl.all()
    assert M.reprojection_errors(p0, p1, H_GT).max() < 1e-9


def test_known_corner_error():
    shift = np.array([[1.0, 0, 3.0], [0, 1.0, 4.0], [0, 0, 1.0]])  # every corner moves by 5 px
    assert M.homography_corner_error(shift @ H_GT, H_GT, (640, 480)) == pytest.approx(5.0, abs=1e-9)
    shift2 = np.array([[1.0, 0, 2.0], [0, 1.0, 0.0], [0, 0, 1.0]])
    errs = [M.homography_corner_error(shift2 @ H_GT, H_GT, (640, 480)),  # 2 px
            M.homography_corner_error(None, H_GT, (640, 480)),  # failure → ∞
            0.5, 4.0]
    assert errs[0] == pytest.approx(2.0) and errs[1] == float("inf")
    assert M.corner_accuracy(errs) == pytest.approx({"acc@1px": 0.25, "acc@3px": 0.5, "acc@5px": 0.75})


def test_corner_error_single_corner_known():
    # H_est differs from H_gt only in where the bottom-right corner goes: scale about the origin
    # moves corner (w-1,h-1) and the others differently — check against the explicit formula
    Hs = np.diag([1.01, 1.0, 1.0])
    w, h = 101, 51
    # corners x: 0, 100, 0, 100 → x errors 0, 1, 0, 1 → mean 0.5
    assert M.homography_corner_error(Hs, np.eye(3), (w, h)) == pytest.approx(0.5)


def test_homography_uses_top_1024_and_fails_below_4():
    rng = np.random.default_rng(0)
    p0 = rng.uniform([0, 0], [640, 480], (1500, 2))
    p1 = M.warp_points(p0, H_GT)
    scores = rng.uniform(0.5, 1, 1500)
    bad = np.argsort(scores)[:476]  # the 476 lowest-scored matches are garbage
    p1[bad] = rng.uniform([0, 0], [640, 480], (476, 2))
    k0, k1 = M.top_k_matches(p0, p1, scores, 1024)
    assert len(k0) == 1024 and M.reprojection_errors(k0, k1, H_GT).max() < 1e-9
    H, inl = M.estimate_homography(p0, p1, scores)
    assert len(inl) == 1024 and inl.all()
    assert M.estimate_homography(p0[:3], p1[:3]) is None


def test_mma_hand_computed():
    p0 = np.array([[10.0, 10], [20, 20], [30, 30], [40, 40]])
    H = np.eye(3)
    p1 = p0 + np.array([[0.5, 0], [0, 1.5], [1.5, 2.0], [20, 0]])  # errors .5, 1.5, 2.5, 20
    e = M.reprojection_errors(p0, p1, H)
    assert e == pytest.approx([0.5, 1.5, 2.5, 20.0])
    curve = M.mma([e], thresholds=(1, 2, 3, 10))
    assert curve == pytest.approx([0.25, 0.5, 0.75, 0.75])
    # a pair with no matches counts 0 in the mean over pairs
    assert M.mma([e, np.zeros(0)], thresholds=(3,)) == pytest.approx([0.375])
