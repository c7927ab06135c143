"""Query cameras and absolute pose (PnP) through pycolmap — no hand-written RANSAC.

Keypoints come in hloc's pixel-centre convention (top-left pixel centre = (0, 0)); pycolmap cameras
use COLMAP's (0.5, 0.5). :func:`absolute_pose` adds the 0.5 once, here.

Query cameras (first that applies):

1. per-query intrinsics from a list (``name MODEL W H params...``, hloc's query list format) or an
   ``--intrinsics`` file;
2. one camera for all queries given on the command line: ``"MODEL W H params..."``;
3. the mode's default: EXIF via :func:`pycolmap.infer_camera_from_image` (SfM-model mode) or
   InLoc's SIMPLE_PINHOLE (f = W·28/36, centre principal point; InLoc mode).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Optional

import numpy as np
import pycolmap

from ..errors import UserError


@dataclass
class PnPResult:
    success: bool
    cam_from_world: Optional[np.ndarray]  # 4×4
    inliers: np.ndarray  # bool mask over the given correspondences
    num_inliers: int
    reason: str = ""


def camera_from_string(spec: str, where: str = "--camera") -> pycolmap.Camera:
    """``"MODEL W H params..."`` (COLMAP camera model, principal point in COLMAP's convention)."""
    parts = spec.split()
    if len(parts) < 4:
        raise UserError(f"{where} {spec!r}: expected 'MODEL WIDTH HEIGHT params...', e.g. "
                        f"'SIMPLE_PINHOLE 640 480 500 320 240'")
    model, w, h, *params = parts
    from ..geometry import check_camera_model

    check_camera_model(model, f"{where} {spec!r}")
    try:
        cam = pycolmap.Camera(model=model, width=int(w), height=int(h), params=[float(p) for p in params])
    except Exception as e:  # noqa: BLE001 - pycolmap raises various types for bad models
        raise UserError(f"{where} {spec!r}: invalid camera ({e})") from e
    if not cam.verify_params():
        raise UserError(f"{where} {spec!r}: wrong number of parameters for camera model {model}")
    from ..geometry import check_camera

    check_camera(cam, f"{where} {spec!r}")
    return cam


def camera_to_string(cam: pycolmap.Camera) -> str:
    """The ``--camera`` / intrinsics-file spelling of ``cam`` (:func:`camera_from_string`'s
    inverse; ``repr`` keeps every float exact)."""
    return f"{cam.model.name} {int(cam.width)} {int(cam.height)} " + " ".join(repr(float(p)) for p in cam.params)


def camera_from_dict(d: Dict) -> pycolmap.Camera:
    return pycolmap.Camera(model=d["model"], width=int(d["width"]), height=int(d["height"]),
                           params=[float(p) for p in d["params"]])


def camera_to_dict(cam: pycolmap.Camera) -> Dict:
    return {"model": cam.model.name, "width": int(cam.width), "height": int(cam.height),
            "params": [float(p) for p in cam.params]}


def camera_from_exif(path: Path) -> pycolmap.Camera:
    """pycolmap's EXIF guess (SIMPLE_RADIAL; focal from EXIF, else 1.2 × the longer side)."""
    try:
        return pycolmap.infer_camera_from_image(str(path))
    except Exception as e:  # noqa: BLE001
        raise UserError(f"{path}: cannot infer a camera from the image ({e}); pass --camera or --intrinsics") from e


def check_camera_size(cam: pycolmap.Camera, size, name: str, source: str) -> None:
    w, h = size
    if (int(cam.width), int(cam.height)) != (int(w), int(h)):
        raise UserError(f"{source}: camera of {name} is {cam.width}x{cam.height} but the image is {w}x{h}; "
                        f"give intrinsics for the stored image size")


def absolute_pose(points2D: np.ndarray, points3D: np.ndarray, camera: pycolmap.Camera, max_error: float,
                  min_inliers: int = 12, seed: int = 0, refine: bool = True,
                  min_inlier_ratio: float = 0.0) -> PnPResult:
    """LO-RANSAC P3P + non-linear refinement (pycolmap.estimate_and_refine_absolute_pose).

    ``points2D`` in hloc's pixel convention (N×2), ``points3D`` N×3 in the world frame;
    ``max_error`` is the RANSAC inlier threshold in pixels. Fails (``success=False`` with a
    reason) on < 4 correspondences, no model, fewer than ``min_inliers`` inliers, or an inlier
    share below ``min_inlier_ratio`` (chance consensus among many wrong dense matches).
    """
    p2 = np.asarray(points2D, np.float64).reshape(-1, 2) + 0.5
    p3 = np.asarray(points3D, np.float64).reshape(-1, 3)
    n = len(p2)
    none = np.zeros(n, bool)
    if n < 4:
        return PnPResult(False, None, none, 0, f"{n} 2D-3D correspondences (< 4)")
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = float(max_error)
    est.ransac.random_seed = int(seed)
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = False
    ref.refine_extra_params = False
    if not refine:
        ref.max_num_iterations = 0
    ret = pycolmap.estimate_and_refine_absolute_pose(p2, p3, camera, est, ref)
    if ret is None:
        return PnPResult(False, None, none, 0, "no pose found by LO-RANSAC")
    inl = np.asarray(ret["inlier_mask"], bool).reshape(-1)
    T = np.eye(4)
    T[:3] = np.asarray(ret["cam_from_world"].matrix())
    k = int(inl.sum())
    if k < min_inliers:
        return PnPResult(False, T, inl, k, f"{k} inliers (< {min_inliers})")
    if k < min_inlier_ratio * n:
        return PnPResult(False, T, inl, k, f"{k} inliers of {n} correspondences ({k / n:.0%} < {min_inlier_ratio:.0%})")
    return PnPResult(True, T, inl, k)
