"""One home for rotations and angular errors (pycolmap does the rotation algebra).

Quaternions are (w, x, y, z) as in COLMAP's text files and hloc's pose files; pycolmap's
``Rotation3d.quat`` is (x, y, z, w), converted here once. pycolmap is imported where a function
needs it, never at import: the training path imports this module and runs where pycolmap is not
installed (a GPU machine with only torch, numpy, h5py and OpenCV; docs/training.md, "The GPU window").
"""
from __future__ import annotations

from typing import Sequence

import numpy as np


def qvec_to_rotmat(q: Sequence[float]) -> np.ndarray:
    """Quaternion (w, x, y, z), normalised first → 3×3 rotation matrix."""
    import pycolmap

    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(np.asarray(q, np.float64))
    return np.asarray(pycolmap.Rotation3d(np.array([x, y, z, w])).matrix(), np.float64)


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """3×3 rotation matrix → unit quaternion (w, x, y, z) with w ≥ 0."""
    import pycolmap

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
    import pycolmap

    opts = pycolmap.RANSACOptions()
    opts.max_error = float(max_error)
    opts.random_seed = int(seed)
    opts.confidence = 0.9999
    opts.max_num_trials = 10000
    r = pycolmap.estimate_fundamental_matrix(pts0, pts1, opts)
    if r is None:
        return None
    return np.asarray(r["F"], np.float64), int(r["num_inliers"])


# -- COLMAP camera models without pycolmap ---------------------------------------------------------
# (model name → number of params); the distortion functions below follow COLMAP's
# src/colmap/sensor/models.h (same parameter order and pixel convention: the top-left pixel's
# centre is (0.5, 0.5)).
NUMPY_CAMERA_MODELS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8}


class CameraModelName(str):
    """A camera model's name with pycolmap's ``camera.model.name`` spelling."""

    @property
    def name(self) -> str:
        return str(self)


class NumpyCamera:
    """The COLMAP camera models a label file holds (:data:`NUMPY_CAMERA_MODELS`), in numpy: the
    part of ``pycolmap.Camera``'s interface the label readers and the training sources use
    (``img_from_cam``, ``cam_from_img``, ``calibration_matrix``, ``mean_focal_length``,
    ``focal_length_x/y``, ``width``, ``height``, ``params``, ``model.name``). It stands in for
    pycolmap where pycolmap is not installed (:func:`colmap_camera`); tests check it against
    pycolmap on every committed label file's cameras."""

    def __init__(self, model: str, width: int, height: int, params):
        model = str(model)
        if model not in NUMPY_CAMERA_MODELS:
            raise ValueError(f"camera model {model!r} needs pycolmap (without it: "
                             f"{', '.join(NUMPY_CAMERA_MODELS)})")
        self.params = np.asarray(params, np.float64).reshape(-1)
        if len(self.params) != NUMPY_CAMERA_MODELS[model]:
            raise ValueError(f"camera model {model} takes {NUMPY_CAMERA_MODELS[model]} params, got {len(self.params)}")
        self.model = CameraModelName(model)
        self.width, self.height = int(width), int(height)

    def _focal_centre(self):
        p = self.params
        if self.model in ("PINHOLE", "OPENCV"):
            return p[0], p[1], p[2], p[3]
        return p[0], p[0], p[1], p[2]

    @property
    def focal_length_x(self) -> float:
        return float(self._focal_centre()[0])

    @property
    def focal_length_y(self) -> float:
        return float(self._focal_centre()[1])

    def mean_focal_length(self) -> float:
        fx, fy, _, _ = self._focal_centre()
        return float((fx + fy) / 2)

    def calibration_matrix(self) -> np.ndarray:
        fx, fy, cx, cy = self._focal_centre()
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    def _distortion(self, u: np.ndarray, v: np.ndarray):
        """(du, dv) of normalised coordinates (COLMAP's ``Distortion``)."""
        p, m = self.params, self.model
        if m in ("SIMPLE_PINHOLE", "PINHOLE"):
            return np.zeros_like(u), np.zeros_like(v)
        r2 = u * u + v * v
        if m == "SIMPLE_RADIAL":
            radial = p[3] * r2
            return u * radial, v * radial
        if m == "RADIAL":
            radial = p[3] * r2 + p[4] * r2 * r2
            return u * radial, v * radial
        k1, k2, p1, p2 = p[4:8]  # OPENCV
        radial = k1 * r2 + k2 * r2 * r2
        uv = u * v
        return (u * radial + 2 * p1 * uv + p2 * (r2 + 2 * u * u),
                v * radial + 2 * p2 * uv + p1 * (r2 + 2 * v * v))

    def img_from_cam(self, X) -> np.ndarray:
        """Camera-frame points (N×3; or N×2 normalised) → COLMAP pixels (N×2), distortion applied;
        NaN for points not in front of the camera."""
        X = np.asarray(X, np.float64)
        if X.ndim == 1:
            X = X[None]
        if X.shape[-1] == 3:  # as pycolmap: NaN for points not in front of the camera
            z = np.where(X[:, 2] < np.finfo(np.float64).eps, np.nan, X[:, 2])
            u, v = X[:, 0] / z, X[:, 1] / z
        else:
            u, v = X[:, 0], X[:, 1]
        du, dv = self._distortion(u, v)
        fx, fy, cx, cy = self._focal_centre()
        return np.stack([fx * (u + du) + cx, fy * (v + dv) + cy], -1)

    def cam_from_img(self, pts) -> np.ndarray:
        """COLMAP pixels (N×2) → normalised camera coordinates (N×2), distortion removed; NaN where
        no undistorted point maps there, as pycolmap. Radial models: the radius solved on the
        branch where the distortion is monotonic (bisection, then Newton to round-off); OPENCV:
        Newton's method on the distortion as COLMAP's ``IterativeUndistortion`` (≤ 100 steps)."""
        pts = np.asarray(pts, np.float64).reshape(-1, 2)
        fx, fy, cx, cy = self._focal_centre()
        x0 = np.stack([(pts[:, 0] - cx) / fx, (pts[:, 1] - cy) / fy], -1)
        if self.model in ("SIMPLE_PINHOLE", "PINHOLE"):
            return x0
        if self.model in ("SIMPLE_RADIAL", "RADIAL"):
            return self._undistort_radial(x0)
        return self._undistort_newton(x0)

    def _undistort_radial(self, x0: np.ndarray) -> np.ndarray:
        k1 = self.params[3]
        k2 = self.params[4] if self.model == "RADIAL" else 0.0
        rd = np.linalg.norm(x0, axis=1)

        def g(r):  # distorted radius of the undistorted radius r
            r2 = r * r
            return r * (1 + k1 * r2 + k2 * r2 * r2)

        # the first fold: g'(r) = 1 + 3 k1 r² + 5 k2 r⁴ = 0 (a quadratic in r²)
        s = np.roots([5 * k2, 3 * k1, 1.0]) if (k1 or k2) else np.zeros(0)
        s = [float(v.real) for v in np.atleast_1d(s) if abs(v.imag) < 1e-12 and v.real > 0]
        r_fold = np.sqrt(min(s)) if s else np.inf
        ok = np.isfinite(rd) & (rd < g(r_fold) if np.isfinite(r_fold) else np.isfinite(rd))
        hi = np.full(len(rd), r_fold if np.isfinite(r_fold) else 1.0)
        if not np.isfinite(r_fold):  # monotonic everywhere: grow the bracket until it holds rd
            for _ in range(64):
                short = ok & (g(hi) < rd)
                if not short.any():
                    break
                hi[short] *= 2
        lo = np.zeros(len(rd))
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            below = g(mid) < rd
            lo = np.where(below, mid, lo)
            hi = np.where(below, hi, mid)
        r = 0.5 * (lo + hi)
        for _ in range(3):  # Newton polish: the bracket is tiny and g' > 0 inside it
            r2 = r * r
            with np.errstate(divide="ignore", invalid="ignore"):
                r = r - (g(r) - rd) / (1 + 3 * k1 * r2 + 5 * k2 * r2 * r2)
        with np.errstate(divide="ignore", invalid="ignore"):
            out = np.where((rd > 0)[:, None], x0 * (r / rd)[:, None], x0)
        out[~ok] = np.nan
        return out

    def _undistort_newton(self, x0: np.ndarray) -> np.ndarray:
        x = x0.copy()
        active = np.ones(len(x), bool)
        converged = np.zeros(len(x), bool)
        for _ in range(100):
            if not active.any():
                break
            idx = np.nonzero(active)[0]
            u, v = x[idx, 0], x[idx, 1]
            (j00, j01, j10, j11), (du, dv) = self._jacobian(u, v)
            r0, r1 = u + du - x0[idx, 0], v + dv - x0[idx, 1]
            det = j00 * j11 - j01 * j10
            with np.errstate(divide="ignore", invalid="ignore"):
                s0 = (j11 * r0 - j01 * r1) / det
                s1 = (j00 * r1 - j10 * r0) / det
            x[idx, 0] = u - s0
            x[idx, 1] = v - s1
            done = s0 * s0 + s1 * s1 < 1e-10
            converged[idx[done]] = True
            active[idx[done | ~np.isfinite(s0 * s1)]] = False
        x[~converged] = np.nan
        return x

    def _jacobian(self, u: np.ndarray, v: np.ndarray):
        """(d(x + Δ)/dx entries j00, j01, j10, j11; (du, dv)) at normalised (u, v), by central
        differences as COLMAP computes them."""
        eps = np.finfo(np.float64).eps
        h0 = np.maximum(eps, np.abs(1e-6 * u))
        h1 = np.maximum(eps, np.abs(1e-6 * v))
        du, dv = self._distortion(u, v)
        du_u0, dv_u0 = self._distortion(u - h0, v)
        du_u1, dv_u1 = self._distortion(u + h0, v)
        du_v0, dv_v0 = self._distortion(u, v - h1)
        du_v1, dv_v1 = self._distortion(u, v + h1)
        return ((1 + (du_u1 - du_u0) / (2 * h0), (du_v1 - du_v0) / (2 * h1),
                 (dv_u1 - dv_u0) / (2 * h0), 1 + (dv_v1 - dv_v0) / (2 * h1)), (du, dv))

    def __repr__(self) -> str:
        return f"NumpyCamera({self.model}, {self.width}x{self.height}, {self.params.tolist()})"


def colmap_camera(model: str, width: int, height: int, params):
    """A COLMAP camera: ``pycolmap.Camera`` where pycolmap is installed, else a
    :class:`NumpyCamera` (the models a label file holds), so reading SfM labels and training on
    them need no pycolmap."""
    try:
        import pycolmap
    except ImportError:
        return NumpyCamera(model, width, height, params)
    return pycolmap.Camera(model=str(model), width=int(width), height=int(height), params=[float(x) for x in params])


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
    import pycolmap

    from .errors import UserError

    names = [n for n in pycolmap.CameraModelId.__members__ if n != "INVALID"]
    if model not in names:
        raise UserError(f"{where}: unknown camera model {model!r}; COLMAP's models are {', '.join(names)}")
    return model
