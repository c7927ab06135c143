"""Matching metrics, computed exactly as the field's reference code does (docs/conventions.md §3).

Pure numpy / OpenCV functions, no torch, no files. Conventions:

* keypoints are N×2 float pixel coordinates (hloc pixel-centre convention, the same frame as K / H);
* ``T_0to1`` (4×4) maps camera-0 points to camera-1; ``H_0to1`` (3×3) maps image-0 pixels to image-1;
* a failure (too few matches, no model found) is an error of ``np.inf`` — it is never dropped, so
  it lowers every AUC / accuracy.

Relative pose follows LoFTR's ``src/utils/metrics.py`` (itself SuperGlue's ``utils.py``):
:func:`estimate_pose`, :func:`relative_pose_error`, :func:`pose_auc`, :func:`symmetric_epipolar_distance`,
:func:`epipolar_precision`. Homography follows Patch2Pix / LoFTR's HPatches protocol
(:func:`estimate_homography`, :func:`homography_corner_error`, :func:`corner_accuracy`) and the MMA of
D2-Net (:func:`reprojection_errors`, :func:`mma`).
"""
from __future__ import annotations

from typing import Dict, Iterable, Optional, Sequence, Tuple

import cv2
import numpy as np

from ..geometry import angle_error_mat, angle_error_vec  # noqa: F401 (one home: fmrt_sfm.geometry)

POSE_THRESHOLDS = (5, 10, 20)  # degrees, AUC@5/10/20
EPI_THRESHOLDS = (5e-4, 1e-4)  # symmetric epipolar distance (normalized coordinates, squared form)
CORNER_THRESHOLDS = (1, 3, 5)  # px, HPatches corner accuracy
MMA_THRESHOLDS = tuple(range(1, 11))  # px, MMA curve

__all__ = [
    "POSE_THRESHOLDS", "EPI_THRESHOLDS", "CORNER_THRESHOLDS", "MMA_THRESHOLDS",
    "angle_error_mat", "angle_error_vec", "relative_pose_error", "estimate_pose", "pose_auc",
    "essential_from_pose", "symmetric_epipolar_distance", "epipolar_precision",
    "estimate_homography", "warp_points", "homography_corner_error", "corner_accuracy",
    "reprojection_errors", "mma", "top_k_matches",
]


# ----------------------------------------------------------------------------------------------
# relative pose
# ----------------------------------------------------------------------------------------------
def relative_pose_error(T_0to1: np.ndarray, R: np.ndarray, t: np.ndarray,
                        ignore_gt_t_thr: float = 0.0) -> Tuple[float, float]:
    """(t_err, R_err) in degrees, as LoFTR's ``relative_pose_error``.

    The translation error is the angle between t and t_gt folded to ≤ 90° (E fixes t only up to
    sign): ``min(e, 180 − e)``. If ‖t_gt‖ < ``ignore_gt_t_thr`` the translation error is 0 (pure
    rotation; LoFTR uses 0.0, i.e. never). The pose error used for AUC is ``max(t_err, R_err)``.
    """
    T_0to1 = np.asarray(T_0to1, np.float64)
    t_gt = T_0to1[:3, 3]
    t_err = angle_error_vec(t, t_gt)
    t_err = min(t_err, 180.0 - t_err)
    if np.linalg.norm(t_gt) < ignore_gt_t_thr:
        t_err = 0.0
    R_err = angle_error_mat(R, T_0to1[:3, :3])
    return t_err, R_err


def _normalize(kpts: np.ndarray, K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, np.float64)
    return (np.asarray(kpts, np.float64) - K[[0, 1], [2, 2]][None]) / K[[0, 1], [0, 1]][None]


def estimate_pose(kpts0: np.ndarray, kpts1: np.ndarray, K0: np.ndarray, K1: np.ndarray,
                  thresh: float = 0.5, conf: float = 0.99999
                  ) -> Optional[Tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Relative pose from matches, LoFTR's ``estimate_pose``; ``None`` on failure.

    Points are normalized by K; the RANSAC threshold ``thresh`` (pixels) is divided by
    mean(K0[0,0], K1[1,1], K0[0,0], K1[1,1]); ``cv2.findEssentialMat`` (RANSAC, prob ``conf``)
    may return several stacked 3×3 solutions — each is passed to ``cv2.recoverPose`` and the one
    with most cheirality inliers is kept (OpenCV narrows the shared inlier mask in place, exactly
    as in LoFTR's loop). Returns (R 3×3, t (3,), inlier mask (N,) bool).
    Fewer than 5 matches, no E, or a degenerate configuration on which OpenCV raises (e.g. all
    points unmoved; LoFTR would crash there) → ``None``.
    """
    kpts0 = np.asarray(kpts0, np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, np.float64).reshape(-1, 2)
    if len(kpts0) < 5:
        return None
    K0, K1 = np.asarray(K0, np.float64), np.asarray(K1, np.float64)
    k0, k1 = _normalize(kpts0, K0), _normalize(kpts1, K1)
    ransac_thr = thresh / np.mean([K0[0, 0], K1[1, 1], K0[0, 0], K1[1, 1]])
    try:
        E, mask = cv2.findEssentialMat(k0, k1, np.eye(3), threshold=ransac_thr, prob=conf, method=cv2.RANSAC)
        if E is None or mask is None or E.size == 0:
            return None
        best, ret = 0, None
        for _E in np.split(E, len(E) // 3):
            # as in LoFTR, ``mask`` is passed (and updated in place by OpenCV) across solutions
            n, R, t, _ = cv2.recoverPose(_E, k0, k1, np.eye(3), 1e9, mask=mask)
            if n > best:
                ret = (R, t[:, 0], mask.ravel() > 0)
                best = n
    except cv2.error:  # degenerate input (e.g. zero motion: OpenCV's 5-point solver asserts) → no E
        return None
    return ret


def pose_auc(errors: Iterable[float], thresholds: Sequence[float] = POSE_THRESHOLDS) -> Dict[str, float]:
    """SuperGlue / LoFTR ``error_auc``: area under the recall-vs-error curve up to each threshold.

    ``e = [0] + sorted(errors)``, recall ``r = linspace(0, 1, N + 1)``; for threshold τ the curve is
    cut at τ (the last recall is held flat to τ), integrated with the trapezoid rule and divided
    by τ. ∞ errors (failures) never enter the integral but count in N. Returns
    ``{"auc@5": ..., ...}`` as fractions in [0, 1]; an empty list gives 0.
    """
    errors = [float(e) for e in errors]
    if not errors:
        return {f"auc@{t:g}": 0.0 for t in thresholds}
    errs = [0.0] + sorted(errors)
    recall = list(np.linspace(0, 1, len(errs)))
    out = {}
    for thr in thresholds:
        last = int(np.searchsorted(errs, thr))
        y = recall[:last] + [recall[last - 1]]
        x = errs[:last] + [float(thr)]
        out[f"auc@{thr:g}"] = float(np.trapezoid(y, x) / thr) if hasattr(np, "trapezoid") \
            else float(np.trapz(y, x) / thr)
    return out


def essential_from_pose(T_0to1: np.ndarray) -> np.ndarray:
    """E = [t]ₓ·R for the pose T_0to1 (x1ᵀ E x0 = 0 for normalized points)."""
    T = np.asarray(T_0to1, np.float64)
    t = T[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]], np.float64)
    return tx @ T[:3, :3]


def symmetric_epipolar_distance(kpts0: np.ndarray, kpts1: np.ndarray, T_0to1: np.ndarray,
                                K0: np.ndarray, K1: np.ndarray) -> np.ndarray:
    """Per-match symmetric epipolar distance in normalized coordinates (LoFTR / SuperGlue form).

    ``d = (x1ᵀ E x0)² · (1 / ((E x0)₀² + (E x0)₁²) + 1 / ((Eᵀ x1)₀² + (Eᵀ x1)₁²))`` with E from the GT
    pose. Note this is the *squared* distance summed over both images, exactly what the reference
    thresholds 5e-4 / 1e-4 are applied to.
    """
    kpts0 = np.asarray(kpts0, np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, np.float64).reshape(-1, 2)
    if len(kpts0) == 0:
        return np.zeros(0, np.float64)
    E = essential_from_pose(T_0to1)
    p0 = np.concatenate([_normalize(kpts0, K0), np.ones((len(kpts0), 1))], 1)
    p1 = np.concatenate([_normalize(kpts1, K1), np.ones((len(kpts1), 1))], 1)
    Ep0 = p0 @ E.T
    p1Ep0 = np.sum(p1 * Ep0, -1)
    Etp1 = p1 @ E
    with np.errstate(divide="ignore", invalid="ignore"):
        d = p1Ep0 ** 2 * (1.0 / (Ep0[:, 0] ** 2 + Ep0[:, 1] ** 2) + 1.0 / (Etp1[:, 0] ** 2 + Etp1[:, 1] ** 2))
    return np.nan_to_num(d, nan=np.inf)


def epipolar_precision(per_pair_errors: Iterable[np.ndarray],
                       thresholds: Sequence[float] = EPI_THRESHOLDS) -> Dict[str, float]:
    """LoFTR ``epidist_prec``: mean over pairs of the share of matches with distance < threshold.

    A pair with no matches contributes a precision of 0. Returns ``{"prec@5e-04": ...}``.
    """
    per_pair = [np.asarray(e, np.float64) for e in per_pair_errors]
    out = {}
    for thr in thresholds:
        precs = [float(np.mean(e < thr)) if len(e) else 0.0 for e in per_pair]
        out[f"prec@{thr:.0e}"] = float(np.mean(precs)) if precs else 0.0
    return out


# ----------------------------------------------------------------------------------------------
# homography
# ----------------------------------------------------------------------------------------------
def top_k_matches(kpts0: np.ndarray, kpts1: np.ndarray, scores: Optional[np.ndarray], k: int
                  ) -> Tuple[np.ndarray, np.ndarray]:
    """The ``k`` matches with the highest scores (stable order; all of them if fewer)."""
    kpts0, kpts1 = np.asarray(kpts0).reshape(-1, 2), np.asarray(kpts1).reshape(-1, 2)
    if k is None or len(kpts0) <= k:
        return kpts0, kpts1
    if scores is None:
        idx = np.arange(k)
    else:
        idx = np.argsort(-np.asarray(scores, np.float64), kind="stable")[:k]
    return kpts0[idx], kpts1[idx]


def estimate_homography(kpts0: np.ndarray, kpts1: np.ndarray, scores: Optional[np.ndarray] = None,
                        thresh: float = 3.0, max_matches: Optional[int] = 1024
                        ) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """H (image 0 → image 1) by ``cv2.findHomography`` RANSAC with ``thresh`` px on the top
    ``max_matches`` matches by score. Returns (H 3×3, inlier mask over those matches) or ``None``
    (fewer than 4 matches or no H)."""
    k0, k1 = top_k_matches(kpts0, kpts1, scores, max_matches)
    if len(k0) < 4:
        return None
    try:
        H, mask = cv2.findHomography(k0.astype(np.float64), k1.astype(np.float64), cv2.RANSAC, thresh)
    except cv2.error:  # degenerate input → no H
        return None
    if H is None or H.shape != (3, 3) or not np.all(np.isfinite(H)):
        return None
    return H, mask.ravel() > 0


def warp_points(pts: np.ndarray, H: np.ndarray) -> np.ndarray:
    """Apply a 3×3 homography to N×2 points (points mapped to infinity become ∞)."""
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    ph = np.concatenate([pts, np.ones((len(pts), 1))], 1) @ np.asarray(H, np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        out = ph[:, :2] / ph[:, 2:]
    return np.nan_to_num(out, nan=np.inf)


def homography_corner_error(H_est: Optional[np.ndarray], H_gt: np.ndarray, size0: Tuple[int, int]) -> float:
    """Mean distance (px, in image 1) between the 4 corners of image 0 warped by H_est and by H_gt.

    ``size0`` = (W, H) of image 0; corners are (0,0), (W−1,0), (0,H−1), (W−1,H−1) (Patch2Pix's
    HPatches evaluation). ``H_est`` None (failure) → ∞.
    """
    if H_est is None:
        return float("inf")
    w, h = size0
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], np.float64)
    d = np.linalg.norm(warp_points(corners, H_est) - warp_points(corners, H_gt), axis=1)
    m = float(np.mean(d))
    return m if np.isfinite(m) else float("inf")


def corner_accuracy(errors: Iterable[float], thresholds: Sequence[float] = CORNER_THRESHOLDS) -> Dict[str, float]:
    """Share of pairs whose mean corner error is below each threshold (∞ = failure = wrong)."""
    e = np.asarray(list(errors), np.float64)
    return {f"acc@{t:g}px": float(np.mean(e < t)) if len(e) else 0.0 for t in thresholds}


def reprojection_errors(kpts0: np.ndarray, kpts1: np.ndarray, H_gt: np.ndarray) -> np.ndarray:
    """‖H_gt·p0 − p1‖ per match (px in image 1), D2-Net's HPatches MMA error."""
    kpts0 = np.asarray(kpts0, np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, np.float64).reshape(-1, 2)
    if len(kpts0) == 0:
        return np.zeros(0, np.float64)
    return np.linalg.norm(warp_points(kpts0, H_gt) - kpts1, axis=1)


def mma(per_pair_errors: Iterable[np.ndarray], thresholds: Sequence[float] = MMA_THRESHOLDS) -> np.ndarray:
    """Mean matching accuracy curve: for each threshold, the mean over pairs of the share of a
    pair's matches with reprojection error below it (a pair with no matches scores 0)."""
    per_pair = [np.asarray(e, np.float64) for e in per_pair_errors]
    if not per_pair:
        return np.zeros(len(thresholds))
    return np.array([np.mean([np.mean(e < t) if len(e) else 0.0 for e in per_pair]) for t in thresholds])
