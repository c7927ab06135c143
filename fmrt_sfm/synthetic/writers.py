"""Writers of rendered data to the standard on-disk formats, plus atomic output folders.

Formats (details in datasets_spec/<format>.json and docs/conventions.md):

- **MegaDepth** (:func:`write_megadepth_scene`): ``Undistorted_SfM/<scene>/images/*.jpg``,
  ``phoenix/S6/zl548/MegaDepth_v1/<scene>/dense0/depths/*.h5`` (dataset ``depth``, float32, 0 =
  unknown) and ``scene_info/<scene>.npz`` — a pickled dict (LoFTR style) with ``image_paths``,
  ``depth_paths`` (object arrays of paths relative to the root), ``intrinsics`` (N×3×3, pixel-
  centre convention), ``poses`` (N×4×4 world→camera) and ``pair_infos`` (list of
  ((i, j), overlap, central_matches)). Only numpy arrays and plain containers are pickled.
- **HPatches** (:func:`write_hpatches_sequence`): ``<seq>/1.ppm … N.ppm`` and ``H_1_k`` (3×3
  text, image-1 pixels → image-k pixels, pixel-centre convention).
- **InLoc** (:func:`write_inloc_cutout`, :func:`write_inloc_alignment`, :func:`fmrt_sfm.poses.write_poses`):
  cutouts ``database/cutouts/<floor>/<scan>/DUC_cutout_<scan>_<yaw>_<pitch>.jpg`` with a sibling
  ``.jpg.mat`` holding ``XYZcut`` (H×W×3, scan frame, NaN where no surface) and
  ``database/alignments/<floor>/transformations/DUC_trans_<scan>.txt`` whose lines 7–10
  (0-based, as hloc reads them: the building prefix ``DUC`` of the cutout name, not the floor)
  hold P_after_GICP (scan → floor); query ground truth ``query/gt_poses.txt``
  (``name qw qx qy qz tx ty tz floor``).
- **COLMAP** (:func:`write_colmap_model`): cameras/images/points3D (+ rigs/frames) in binary and
  text in one folder, via pycolmap. COLMAP puts the top-left pixel centre at (0.5, 0.5), so the
  principal point and every 2D observation are shifted by +0.5 from our pixel-centre values.

MAT-files are written by :func:`write_mat` (MATLAB Level 5 format, zlib-compressed elements, the
layout InLoc's own files use; readable by scipy.io.loadmat and fmrt_sfm.datasets.matfile).
"""
from __future__ import annotations

import contextlib
import os
import pickle
import shutil
import struct
import time
import uuid
import zlib
from pathlib import Path
from typing import Dict, Iterator, List, Sequence, Tuple

import cv2
import numpy as np

from ..log import logger
from ..datasets.inloc import format_matrix, inloc_cutout_name, write_inloc_alignment  # noqa: F401 (beside the reader)
from ..datasets.matfile import write_mat  # noqa: F401 (beside the reader)
from ..errors import UserError
from ..geometry import qvec_to_rotmat, rotmat_to_qvec  # noqa: F401 (re-exported)

MEGADEPTH_IMAGES = "Undistorted_SfM/{scene}/images"
MEGADEPTH_DEPTHS = "phoenix/S6/zl548/MegaDepth_v1/{scene}/dense0/depths"
MEGADEPTH_INFO = "scene_info"


# ---------------------------------------------------------------------------------------------
# atomic output folders
@contextlib.contextmanager
def atomic_dir(out: Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a fresh temporary folder next to ``out``; on success it replaces ``out`` (only with
    ``overwrite``), on error it is deleted — ``out`` is never left half-written."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise UserError(f"{out}: output already exists; choose another --out or pass --overwrite to replace it")
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a folder; remove it or choose another --out")
    parent = out.parent if str(out.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"{parent}: cannot create the output's parent folder ({e})") from e
    tmp = parent / f".{out.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if out.exists():
        old = parent / f".{out.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        os.replace(out, old)
    os.replace(tmp, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


# ---------------------------------------------------------------------------------------------
# small files
def write_image(path: Path, rgb: np.ndarray, quality: int = 95) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img = rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if path.suffix.lower() in (".jpg", ".jpeg") else []
    if not cv2.imwrite(str(path), img, params):
        raise UserError(f"{path}: cannot write image (unsupported extension or disk full)")


def write_depth_h5(path: Path, depth: np.ndarray) -> None:
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        f.create_dataset("depth", data=np.asarray(depth, np.float32), compression="gzip", compression_opts=4)


def write_matrix_text(path: Path, M: np.ndarray) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(format_matrix(M))


# ---------------------------------------------------------------------------------------------
# MATLAB Level 5 MAT-file: written beside its reader, fmrt_sfm.datasets.matfile.write_mat


# ---------------------------------------------------------------------------------------------
# MegaDepth
def megadepth_paths(scene: str, name: str) -> Tuple[str, str]:
    """(image path, depth path) relative to the dataset root for image ``name`` (e.g. 0003.jpg)."""
    stem = Path(name).stem
    return (f"{MEGADEPTH_IMAGES.format(scene=scene)}/{name}", f"{MEGADEPTH_DEPTHS.format(scene=scene)}/{stem}.h5")


def write_megadepth_scene(root: Path, scene: str, names: Sequence[str], images: Sequence[np.ndarray],
                          depths: Sequence[np.ndarray], Ks: Sequence[np.ndarray], poses: Sequence[np.ndarray],
                          pair_infos: Sequence[Tuple[Tuple[int, int], float, np.ndarray]]) -> Path:
    """Write one scene (images, depth HDF5, scene-info) under ``root``; returns the scene-info path."""
    root = Path(root)
    ipaths, dpaths = [], []
    for name, img, dep in zip(names, images, depths):
        ip, dp = megadepth_paths(scene, name)
        write_image(root / ip, img)
        write_depth_h5(root / dp, dep)
        ipaths.append(ip)
        dpaths.append(dp)
    info = {
        "image_paths": np.array(ipaths, dtype=object),
        "depth_paths": np.array(dpaths, dtype=object),
        "intrinsics": np.stack([np.asarray(K, np.float64) for K in Ks]),
        "poses": np.stack([np.asarray(T, np.float64) for T in poses]),
        "pair_infos": [((int(i), int(j)), float(ov), np.asarray(cm, np.float32)) for (i, j), ov, cm in pair_infos],
    }
    p = root / MEGADEPTH_INFO / f"{scene}.npz"
    p.parent.mkdir(parents=True, exist_ok=True)
    with open(p, "wb") as f:
        pickle.dump(info, f, protocol=4)
    return p


# ---------------------------------------------------------------------------------------------
# HPatches
def write_hpatches_sequence(root: Path, seq: str, images: Sequence[np.ndarray], Hs: Sequence[np.ndarray],
                            ext: str = ".ppm") -> Path:
    """``root/seq/1{ext} … N{ext}`` and ``H_1_k`` for k = 2..N (Hs[k-2] maps image 1 → image k)."""
    if len(Hs) != len(images) - 1:
        raise ValueError(f"{seq}: need one homography per non-reference image ({len(images) - 1}), got {len(Hs)}")
    d = Path(root) / seq
    for k, img in enumerate(images, 1):
        write_image(d / f"{k}{ext}", img)
    for k, H in enumerate(Hs, 2):
        write_matrix_text(d / f"H_1_{k}", np.asarray(H, np.float64) / H[2, 2])
    return d


# ---------------------------------------------------------------------------------------------
# InLoc
def write_inloc_cutout(root: Path, floor: str, scan: str, yaw: int, pitch: int, rgb: np.ndarray,
                       xyz_scan: np.ndarray, dtype=np.float32) -> str:
    """Cutout image + ``.jpg.mat`` with XYZcut (scan frame); returns the path relative to root."""
    rel = f"database/cutouts/{floor}/{scan}/{inloc_cutout_name(scan, yaw, pitch)}"
    write_image(Path(root) / rel, rgb)
    write_mat(Path(root) / (rel + ".mat"), {"XYZcut": np.asarray(xyz_scan, dtype)})
    return rel


# ---------------------------------------------------------------------------------------------
# COLMAP
def write_colmap_model(model_dir: Path, cameras, points3D: np.ndarray, colors: np.ndarray,
                       tracks: Sequence[Sequence[Tuple[int, np.ndarray]]], text: bool = True,
                       binary: bool = True):
    """Write a COLMAP model of pinhole ``cameras`` (fmrt_sfm.synthetic.Camera, one COLMAP camera
    each, PINHOLE), 3D points with colours and tracks (per point: list of (camera index, pixel in
    our pixel-centre convention)). Returns the pycolmap.Reconstruction."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    per_image: List[List[Tuple[np.ndarray, int]]] = [[] for _ in cameras]
    for pid, tr in enumerate(tracks):
        for ci, uv in tr:
            per_image[ci].append((np.asarray(uv, np.float64) + 0.5, pid))
    idx_of: Dict[Tuple[int, int], int] = {}
    for ci, cam in enumerate(cameras):
        K = cam.K
        rec.add_camera_with_trivial_rig(pycolmap.Camera(
            model="PINHOLE", width=cam.width, height=cam.height,
            params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5], camera_id=ci + 1))
        pts = []
        for k, (xy, pid) in enumerate(per_image[ci]):
            pts.append(pycolmap.Point2D(xy))
            idx_of[(ci, pid)] = k
        img = pycolmap.Image(name=cam.name, points2D=pycolmap.Point2DList(pts), camera_id=ci + 1, image_id=ci + 1)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(np.hstack([cam.R, cam.t[:, None]])))
    for pid, tr in enumerate(tracks):
        track = pycolmap.Track([pycolmap.TrackElement(ci + 1, idx_of[(ci, pid)]) for ci, _ in tr])
        rec.add_point3D(np.asarray(points3D[pid], np.float64), track, np.asarray(colors[pid], np.uint8))
    model_dir = Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    if binary:
        rec.write_binary(str(model_dir))
    if text:
        rec.write_text(str(model_dir))
    logger.debug("COLMAP model %s: %d images, %d points", model_dir, rec.num_images(), rec.num_points3D())
    return rec
