"""ScanNet relative-pose test pairs, two layouts (datasets_spec/scannet.json):

* ``superglue-pairs``: ROOT/pairs_with_gt.txt (``name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)``,
  SuperGlue's format) with the images under ROOT/images/ (or ROOT/). K is for the stored images,
  T_0to1 maps camera-0 points to camera-1 points in metres. ``rot0/rot1`` are EXIF-style
  counter-clockwise quarter turns; the reader applies them to image, K and T exactly as SuperGlue's
  ``match_pairs.py`` does.
* ``loftr-npz``: LoFTR's ScanNet-1500 layout: ROOT/<list>.npz whose ``name`` is N×4 integers
  (scene id, sub-scene, frame0, frame1), ROOT/intrinsics.npz (``sceneXXXX_YY`` → 3×3 for 640×480),
  and ROOT/sceneXXXX_YY/{color/F.jpg, depth/F.png (uint16 mm, 0 unknown), pose/F.txt (4×4
  camera→world, metres)}. Colour is resized to the depth resolution (640×480) like LoFTR, with
  ``scale0/1`` = original / stored; depth in metres.
"""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional, Tuple

import cv2
import numpy as np

from .common import (DatasetError, PairDataset, PathLike, Problem, check_K, check_rigid, inv_rigid, load_image,
                     problem_of, read_matrix_text, text_lines)
from .safe_pickle import load_npz_or_pickle

SG_TOKENS = 38


def rotate_quarter(image: np.ndarray, K: np.ndarray, rot: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rotate an image ``rot`` quarter turns counter-clockwise (np.rot90) and adapt K.

    Returns (image', K', R) with R the 4×4 rotation of camera coordinates (X' = R X), so a pose
    T (world or camera-0 → this camera) becomes R @ T. Pixel-centre convention: pixel (x, y) of a
    W-wide image goes to (y, W-1-x) per turn.
    """
    R = np.eye(4)
    Rz = np.array([[0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float64)
    K = np.asarray(K, np.float64).copy()
    for _ in range(int(rot) % 4):
        w = image.shape[1]
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        K = np.array([[fy, 0, cy], [0, fx, w - 1 - cx], [0, 0, 1]], np.float64)
        image = np.ascontiguousarray(np.rot90(image, 1))
        R = Rz @ R
    return image, K, R


def parse_pairs_with_gt(path: Path) -> List[dict]:
    """Parse SuperGlue's pairs_with_gt.txt; errors name the file and line."""
    if not path.is_file():
        raise DatasetError(f"{path}: pairs file not found")
    out = []
    for n, line in enumerate(text_lines(path, "pairs file"), 1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        if len(tok) != SG_TOKENS:
            raise DatasetError(f"{path}:{n}: expected {SG_TOKENS} fields "
                               "(name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)), found {len(tok)}")
        try:
            vals = np.array([float(t) for t in tok[2:]], np.float64)
        except ValueError as e:
            raise DatasetError(f"{path}:{n}: non-numeric field ({e})") from e
        where = f"{path}:{n}"
        rot0, rot1 = int(vals[0]), int(vals[1])
        if vals[0] != rot0 or vals[1] != rot1 or not (0 <= rot0 <= 3 and 0 <= rot1 <= 3):
            raise DatasetError(f"{where}: rot0/rot1 must be integers 0..3, got {vals[0]}, {vals[1]}")
        K0 = check_K(vals[2:11].reshape(3, 3), where + " (K0)")
        K1 = check_K(vals[11:20].reshape(3, 3), where + " (K1)")
        T = check_rigid(vals[20:36].reshape(4, 4), where + " (T_0to1)")
        out.append({"name0": tok[0], "name1": tok[1], "rot0": rot0, "rot1": rot1, "K0": K0, "K1": K1,
                    "T_0to1": T, "line": n})
    if not out:
        raise DatasetError(f"{path}: no pairs in file")
    return out


def read_scannet_depth(path: Path) -> np.ndarray:
    """uint16 PNG in millimetres → float32 metres, 0 where unknown."""
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None:
        raise DatasetError(f"{path}: depth PNG not found or not decodable")
    if d.dtype != np.uint16 or d.ndim != 2:
        raise DatasetError(f"{path}: depth PNG must be single-channel 16-bit (millimetres), got {d.dtype} {d.shape}")
    return d.astype(np.float32) / 1000.0


def read_pose_c2w(path: Path) -> np.ndarray:
    """4×4 camera→world text pose (metres); validated as rigid (ScanNet's '-inf' poses fail here)."""
    return check_rigid(read_matrix_text(path, (4, 4), what="pose"), str(path))


class ScanNetDataset(PairDataset):
    """ScanNet pairs in either layout (see module doc). Options: ``pairs_file`` (superglue-pairs,
    default pairs_with_gt.txt), ``npz`` (loftr-npz list file, default the only non-intrinsics
    .npz in ROOT), ``image_dir`` (superglue-pairs, default images/ if present else ROOT),
    ``grayscale``, ``resize_max``."""

    format = "scannet"

    def __init__(self, root: PathLike, pairs_file: Optional[str] = None, npz: Optional[str] = None,
                 image_dir: Optional[str] = None, grayscale: bool = False, resize_max: Optional[int] = None):
        super().__init__(root, resize_max)
        self.grayscale = grayscale
        self.layout = layout_of(self.root, pairs_file, npz)
        if self.layout == "superglue-pairs":
            self.pairs_path = self.root / (pairs_file or "pairs_with_gt.txt")
            self.image_dir = self.root / image_dir if image_dir else (
                self.root / "images" if (self.root / "images").is_dir() else self.root)
            self.items = parse_pairs_with_gt(self.pairs_path)
            for it in self.items:
                for k in ("name0", "name1"):
                    if not (self.image_dir / it[k]).is_file():
                        raise DatasetError(f"{self.image_dir / it[k]}: image named on line {it['line']} of "
                                           f"{self.pairs_path} not found")
        else:
            self.npz_path = find_npz(self.root, npz)
            self.intrinsics = read_intrinsics(self.root / "intrinsics.npz")
            self.items = [tuple(int(x) for x in row) for row in read_npz_names(self.npz_path)]
            for s, ss, _, _ in self.items:
                scene = f"scene{s:04d}_{ss:02d}"
                if scene not in self.intrinsics:
                    raise DatasetError(f"{self.root / 'intrinsics.npz'}: no intrinsics for {scene} "
                                       f"(named in {self.npz_path})")

    def _names(self, item):
        if self.layout == "superglue-pairs":
            return item["name0"], item["name1"]
        s, ss, f0, f1 = item
        return f"scene{s:04d}_{ss:02d}/color/{f0}.jpg", f"scene{s:04d}_{ss:02d}/color/{f1}.jpg"

    def _load(self, item):
        if self.layout == "superglue-pairs":
            return self._load_sg(item)
        return self._load_npz(item)

    def _load_sg(self, it):
        out = {"name0": it["name0"], "name1": it["name1"], "meta": {"scene": it["name0"].split("_frame")[0],
                                                                     "layout": "superglue-pairs"}}
        R = []
        for i in (0, 1):
            img = load_image(self.image_dir / it[f"name{i}"], self.grayscale)
            img, K, Ri = rotate_quarter(img, it[f"K{i}"], it[f"rot{i}"])
            out[f"image{i}"], out[f"K{i}"] = img, K
            R.append(Ri)
        out["T_0to1"] = R[1] @ it["T_0to1"] @ np.linalg.inv(R[0])
        return out

    def _load_npz(self, item):
        s, ss, f0, f1 = item
        scene = f"scene{s:04d}_{ss:02d}"
        d = self.root / scene
        out = {"name0": f"{scene}/color/{f0}.jpg", "name1": f"{scene}/color/{f1}.jpg",
               "meta": {"scene": scene, "layout": "loftr-npz"}}
        T = []
        for i, f in ((0, f0), (1, f1)):
            depth = read_scannet_depth(d / "depth" / f"{f}.png")
            img = load_image(d / "color" / f"{f}.jpg", self.grayscale)
            h, w = depth.shape
            ih, iw = img.shape[:2]
            if (iw, ih) != (w, h):
                img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
            out[f"image{i}"], out[f"depth{i}"] = img, depth
            out[f"scale{i}"] = np.array([iw / w, ih / h])
            out[f"K{i}"] = self.intrinsics[scene].copy()
            T.append(inv_rigid(read_pose_c2w(d / "pose" / f"{f}.txt")))  # world→camera
        out["T_0to1"] = T[1] @ inv_rigid(T[0])
        return out


def layout_of(root: Path, pairs_file: Optional[str] = None, npz: Optional[str] = None) -> str:
    if pairs_file or (root / "pairs_with_gt.txt").is_file():
        return "superglue-pairs"
    if npz or (root / "intrinsics.npz").is_file():
        return "loftr-npz"
    raise DatasetError(f"{root}: not a ScanNet root: expected pairs_with_gt.txt (SuperGlue layout) or "
                       "intrinsics.npz + <list>.npz (LoFTR layout)")


def find_npz(root: Path, npz: Optional[str]) -> Path:
    if npz:
        p = root / npz
        if not p.is_file():
            raise DatasetError(f"{p}: pair-list .npz not found")
        return p
    cands = sorted(p for p in root.glob("*.npz") if p.name != "intrinsics.npz")
    if len(cands) != 1:
        raise DatasetError(f"{root}: expected exactly one pair-list .npz besides intrinsics.npz, found "
                           f"{[p.name for p in cands]}; pass npz=NAME")
    return cands[0]


def read_npz_names(path: Path) -> np.ndarray:
    d = load_npz_or_pickle(path)
    if "name" not in d:
        raise DatasetError(f"{path}: no 'name' array (LoFTR ScanNet list: N×4 scene, sub-scene, frame0, frame1)")
    names = np.asarray(d["name"])
    if names.ndim != 2 or names.shape[1] != 4 or names.dtype.kind not in "iu":
        raise DatasetError(f"{path}: 'name' must be an N×4 integer array, got {names.dtype} {names.shape}")
    return names


def read_intrinsics(path: Path) -> dict:
    d = load_npz_or_pickle(path)
    out = {}
    for k, v in d.items():
        out[k] = check_K(np.asarray(v, np.float64).reshape(3, 3), f"{path}[{k}]")
    return out


# --------------------------------------------------------------------------- check rules

def _rule_sg(root: Path, rep, max_decode=None, pairs_file=None, image_dir=None, **opts) -> List[Problem]:
    path = root / (pairs_file or "pairs_with_gt.txt")
    out = []
    try:
        items = parse_pairs_with_gt(path)
    except DatasetError as e:
        return [problem_of(e)]
    img_dir = root / image_dir if image_dir else (root / "images" if (root / "images").is_dir() else root)
    for it in items:
        for k in ("name0", "name1"):
            if not (img_dir / it[k]).is_file():
                out.append(Problem(str(img_dir / it[k]), f"missing image named on line {it['line']} of {path.name}"))
    return out


def _rule_npz(root: Path, rep, max_decode=None, npz=None, **opts) -> List[Problem]:
    out = []
    try:
        names = read_npz_names(find_npz(root, npz))
        intr = read_intrinsics(root / "intrinsics.npz")
    except DatasetError as e:
        return [problem_of(e)]
    for s, ss, f0, f1 in names.tolist():
        scene = f"scene{s:04d}_{ss:02d}"
        if scene not in intr:
            out.append(Problem(str(root / "intrinsics.npz"), f"no intrinsics for {scene}"))
        for f in (f0, f1):
            for sub, ext in (("color", "jpg"), ("depth", "png"), ("pose", "txt")):
                p = root / scene / sub / f"{f}.{ext}"
                if not p.is_file():
                    out.append(Problem(str(p), f"missing {sub} file of frame {f}"))
                elif sub == "pose":
                    try:
                        read_pose_c2w(p)
                    except DatasetError as e:
                        out.append(Problem(str(p), str(e).split(": ", 1)[1]))
    return out


RULES = {"scannet_pairs_images_exist": _rule_sg, "scannet_npz_frames_exist": _rule_npz}
