"""RGB-D frames with known poses as an InLoc-layout database (for :func:`localize_inloc`).

An InLoc cutout is an image with a per-pixel 3D point map (XYZcut, in its scan's frame) and a
scan → world transform; a posed RGB-D frame is the same thing: XYZcut = the depth back-projected
in the camera frame, P_after_GICP = world_from_cam. :func:`write_rgbd_database` writes frames in
that layout, so that RGB-D mapping sequences (7-Scenes, ScanNet) are localized against with the
InLoc mode's XYZcut lookup and pooled PnP, in metric units.

Layout written under ``root`` (one "floor" per scene, one "scan" per frame)::

    database/cutouts/<floor>/<scan>/DUC_cutout_<scan>_0_0.jpg        (a copy of the colour file)
    database/cutouts/<floor>/<scan>/DUC_cutout_<scan>_0_0.jpg.mat    (XYZcut, float32, NaN = no depth)
    database/alignments/<floor>/transformations/DUC_trans_<scan>.txt (P_after_GICP = world_from_cam)
"""
from __future__ import annotations

import re
import shutil
from pathlib import Path
from typing import Dict, Iterable, Tuple

import numpy as np

from ..errors import UserError


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """H×W×3 camera-frame points of a z-depth map (metres; ≤ 0 or non-finite = unknown → NaN).
    Pixel (i, j) has its centre at x = j, y = i (the keypoint convention)."""
    d = np.asarray(depth, np.float64)
    h, w = d.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(np.asarray(K, np.float64)).T
    X = rays * d[..., None]
    X[~(np.isfinite(d) & (d > 0))] = np.nan
    return X


def scan_id(name: str) -> str:
    """A cutout-name-safe scan id for a frame name (InLoc scan ids hold no '_' or '/')."""
    s = re.sub(r"[^A-Za-z0-9-]+", "-", Path(name).as_posix().rsplit(".", 1)[0]).strip("-")
    if not s:
        raise UserError(f"frame name {name!r} gives an empty scan id")
    return s


def write_rgbd_database(root: Path, frames: Iterable[Tuple[str, Path, np.ndarray, np.ndarray, np.ndarray]],
                        floor: str = "scene") -> Dict[str, str]:
    """Write posed RGB-D frames as InLoc cutouts under ``root``.

    ``frames``: (name, colour image file, depth H×W in metres registered to the colour image,
    3×3 K of the colour image, 4×4 world_from_cam). Returns {frame name: cutout name relative to
    ``root``}. The colour file is copied byte for byte (no re-encoding).
    """
    from ..datasets.inloc import parse_cutout
    from ..image import read_image
    from ..datasets.inloc import inloc_cutout_name, write_inloc_alignment
    from ..datasets.matfile import write_mat

    root = Path(root)
    if "_" in floor or "/" in floor:
        raise UserError(f"floor name {floor!r}: use letters, digits and '-' only")
    out: Dict[str, str] = {}
    for name, color, depth, K, world_from_cam in frames:
        scan = scan_id(name)
        rel = f"database/cutouts/{floor}/{scan}/{inloc_cutout_name(scan, 0, 0)}"
        parse_cutout(rel)  # the name must read back as a cutout
        if rel in out.values():
            raise UserError(f"frames {name!r} and another map to the same scan id {scan!r}; rename one")
        h, w = read_image(color, grayscale=True).shape
        if np.asarray(depth).shape != (h, w):
            raise UserError(f"{color}: depth is {np.asarray(depth).shape[1]}x{np.asarray(depth).shape[0]} but the "
                            f"image is {w}x{h}; register the depth to the colour image first")
        dst = root / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(color, dst)
        write_mat(root / (rel + ".mat"), {"XYZcut": backproject(depth, K).astype(np.float32)})
        T = np.asarray(world_from_cam, np.float64)
        write_inloc_alignment(root, floor, scan, T, T)
        out[name] = rel
    return out
