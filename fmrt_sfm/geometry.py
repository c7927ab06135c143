"""One home for rotations and angular errors (pycolmap does the rotation algebra).

Quaternions are (w, x, y, z) as in COLMAP's text files and hloc's pose files; pycolmap's
``Rotation3d.quat`` is (x, y, z, w), converted here once.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import pycolmap


def qvec_to_rotmat(q: Sequence[float]) -> np.ndarray:
    """Quaternion (w, x, y, z), normalised first → 3×3 rotation matrix."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(np.asarray(q, np.float64))
    return np.asarray(pycolmap.Rotation3d(np.array([x, y, z, w])).matrix(), np.float64)


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """3×3 rotation matrix → unit quaternion (w, x, y, z) with w ≥ 0."""
    x, y, z, w = np.asarray(pycolmap.Rotation3d(np.asarray(R, np.float64)).quat, np.float64)
    q = np.array([w, x, y, z])
    q = -q if q[0] < 0 else q
    return q / np.linalg.norm(q)


def angle_error_mat(R1: np.ndarray, R2: np.ndarray) -> float:
    """Angle (degrees) of the rotation R1ᵀ·R2: arccos((trace − 1) / 2), clipped for round-off."""
    cos = (np.trace(np.asarray(R1, np.float64).T @ np.asarray(R2, np.float64)) - 1.0) / 2.0
    return float(np.rad2deg(np.abs(np.arccos(np.clip(cos, -1.0, 1.0)))))


def angle_error_vec(v1: np.ndarray, v2: np.ndarray) -> float:
    """Angle (degrees) between two vectors (0–180). ∞ if either is zero-length."""
    v1, v2 = np.asarray(v1, np.float64).ravel(), np.asarray(v2, np.float64).ravel()
    n = np.linalg.norm(v1) * np.linalg.norm(v2)
    if n == 0:
        return float("inf")
    return float(np.rad2deg(np.arccos(np.clip(np.dot(v1, v2) / n, -1.0, 1.0))))


def fundamental_matrix(pts0: np.ndarray, pts1: np.ndarray, max_error: float, seed: int = 0):
    """(F, inlier count) of matches pts0 ↔ pts1 (N×2 pixels, either convention as long as both
    share it) by pycolmap's LO-RANSAC with Sampson refinement, seeded (the same matches give the
    same F); None with fewer than 8 matches or no model. F maps image-0 points to image-1 lines."""
    pts0, pts1 = np.asarray(pts0, np.float64).reshape(-1, 2), np.asarray(pts1, np.float64).reshape(-1, 2)
    if len(pts0) < 8:
        return None
    opts = pycolmap.RANSACOptions()
    opts.max_error = float(max_error)
    opts.random_seed = int(seed)
    opts.confidence = 0.9999
    opts.max_num_trials = 10000
    r = pycolmap.estimate_fundamental_matrix(pts0, pts1, opts)
    if r is None:
        return None
    return np.asarray(r["F"], np.float64), int(r["num_inliers"])


def check_camera(cam, where: str) -> None:
    """Refuse, with one line naming ``where``, a camera (pycolmap.Camera) that cannot be a real
    one: a non-positive size, non-finite parameters, or a focal length ≤ 0 (a negative focal
    length gives a pose turned by 180°, NaN a failed PnP, neither says why)."""
    from .errors import UserError

    params = np.asarray(cam.params, np.float64)
    if int(cam.width) <= 0 or int(cam.height) <= 0:
        raise UserError(f"{where}: camera size {int(cam.width)}×{int(cam.height)} must be positive")
    if not np.all(np.isfinite(params)):
        raise UserError(f"{where}: camera parameters {params.tolist()} must be finite numbers")
    focal = params[list(cam.focal_length_idxs())]
    if np.any(focal <= 0):
        raise UserError(f"{where}: focal length {focal.tolist()} must be positive (pixels)")


def check_camera_model(model: str, where: str) -> str:
    """``model`` if it names a COLMAP camera model, else one line listing the names."""
    from .errors import UserError

    names = [n for n in pycolmap.CameraModelId.__members__ if n != "INVALID"]
    if model not in names:
        raise UserError(f"{where}: unknown camera model {model!r}; COLMAP's models are {', '.join(names)}")
    return model
