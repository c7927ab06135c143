"""InLoc (indoor localization, DUC1/DUC2) layout and the helpers localization needs.

Layout (docs/conventions.md §6), names relative to ROOT as in hloc's InLoc pairs files:

* ``query/iphone7/*.JPG`` — queries (4032×3024).
* ``database/cutouts/<floor>/<scan>/<building>_cutout_<scan>_<yaw>_<pitch>.jpg`` with a sibling
  ``….jpg.mat`` holding ``XYZcut`` (H×W×3 double: per-pixel 3D points in the *scan* frame, NaN
  where unknown); floors DUC1, DUC2; building = the name prefix (``DUC``).
* ``database/alignments/<floor>/transformations/<building>_trans_<scan>.txt`` — the 4×4
  ``P_after_GICP`` on lines 7–10 (0-based, i.e. the 8th–11th lines; the reader also accepts the
  four lines after a 'P_after_GICP' header) mapping scan points to the floor frame:
  X_floor = P · [X_scan; 1].
* optional ``query/gt_poses.txt`` (fmrt-sfm extension for rendered sets with known cameras):
  hloc poses format ``name qw qx qy qz tx ty tz [floor]``, cam_from_world in the floor frame;
  ``name`` is the query basename (``IMG_0731.JPG``, as in hloc's InLoc results) or its
  ROOT-relative path.

Query camera: SIMPLE_PINHOLE, f = 4032·28/36 px scaled to the query width, principal point at the
image centre. :func:`query_camera` gives it in COLMAP's convention (cx = W/2), :func:`query_K` in
ours (cx = W/2 − 0.5).

MAT-files are read by :mod:`fmrt_sfm.datasets.matfile` (v5/v7 and v7.3; no SciPy needed).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from ..pairs import list_images
from ..poses import PosesFileError, read_poses
from .common import (DatasetError, PairDataset, PathLike, Problem, check_rigid, load_image, problem_of,
                     read_pairs_file, text_lines)
from .matfile import loadmat

QUERY_DIR = "query/iphone7"
CUTOUT_DIR = "database/cutouts"
ALIGN_DIR = "database/alignments"
FLOORS = ("DUC1", "DUC2")
FOCAL_35MM = 28.0
SENSOR_35MM = 36.0
QUERY_FULL_WIDTH = 4032
_CUTOUT = re.compile(r"(?P<building>[A-Za-z0-9]+)_cutout_(?P<scan>[^_]+)_(?P<yaw>-?\d+)_(?P<pitch>-?\d+)\.jpg")


@dataclass(frozen=True)
class Cutout:
    name: str  # relative to ROOT: database/cutouts/DUC1/024/DUC_cutout_024_0_0.jpg
    floor: str
    scan: str
    building: str
    yaw: int
    pitch: int


def parse_cutout(name: str) -> Cutout:
    """Split a cutout path (relative to ROOT or just ``<floor>/<scan>/<file>``) into its parts."""
    parts = Path(name).parts
    m = _CUTOUT.fullmatch(parts[-1])
    if m is None or len(parts) < 3:
        raise DatasetError(f"{name}: not an InLoc cutout name (<floor>/<scan>/<building>_cutout_<scan>_<yaw>_<pitch>.jpg)")
    floor, scan = parts[-3], parts[-2]
    if m.group("scan") != scan:
        raise DatasetError(f"{name}: cutout file names scan {m.group('scan')!r} but lies in folder {scan!r}")
    rel = name if name.startswith(CUTOUT_DIR) else f"{CUTOUT_DIR}/{floor}/{scan}/{parts[-1]}"
    return Cutout(rel, floor, scan, m.group("building"), int(m.group("yaw")), int(m.group("pitch")))


def list_queries(root: PathLike) -> List[str]:
    """Query image names relative to ROOT (``query/iphone7/IMG_0731.JPG``), sorted."""
    root = Path(root)
    d = root / QUERY_DIR
    if not d.is_dir():
        raise DatasetError(f"{d}: InLoc query folder not found")
    out = sorted(f"{QUERY_DIR}/{n}" for n in list_images(d, recursive=False, allow_empty=True))
    if not out:
        raise DatasetError(f"{d}: no query images")
    return out


def list_floors(root: PathLike) -> List[str]:
    d = Path(root) / CUTOUT_DIR
    if not d.is_dir():
        raise DatasetError(f"{d}: InLoc cutout folder not found")
    return sorted(p.name for p in d.iterdir() if p.is_dir())


def list_cutouts(root: PathLike, floor: Optional[str] = None) -> List[Cutout]:
    """Cutouts (sorted) of one floor (e.g. "DUC1") or of all floors."""
    root = Path(root)
    floors = [floor] if floor else list_floors(root)
    out = []
    for f in floors:
        d = root / CUTOUT_DIR / f
        if not d.is_dir():
            raise DatasetError(f"{d}: floor folder not found (floors: {list_floors(root)})")
        for p in sorted(d.glob("*/*.jpg")):
            if _CUTOUT.fullmatch(p.name):
                out.append(parse_cutout(p.relative_to(root).as_posix()))
    return out


def load_xyzcut(root: PathLike, cutout, dtype=np.float32) -> np.ndarray:
    """XYZcut of a cutout (H×W×3, scan frame, NaN where unknown) from its ``.jpg.mat``."""
    c = cutout if isinstance(cutout, Cutout) else parse_cutout(str(cutout))
    path = Path(root) / (c.name + ".mat")
    xyz = loadmat(path, ["XYZcut"])["XYZcut"]
    if not isinstance(xyz, np.ndarray) or xyz.ndim != 3 or xyz.shape[2] != 3:
        raise DatasetError(f"{path}: XYZcut must be an H×W×3 numeric array, got "
                           f"{getattr(xyz, 'shape', type(xyz).__name__)}")
    if np.isinf(xyz).any():
        raise DatasetError(f"{path}: XYZcut contains infinite values; unknown points must be NaN")
    return xyz.astype(dtype)


def read_alignment(path: PathLike) -> np.ndarray:
    """P_after_GICP (4×4) from an alignment file."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: InLoc alignment file not found")
    lines = text_lines(path, "alignment file")
    rows = None
    for k, line in enumerate(lines):
        if "after_gicp" in line.lower().replace(" ", "_"):
            rows = lines[k + 1:k + 5]
            break
    if rows is None:
        if len(lines) < 11:
            raise DatasetError(f"{path}: expected P_after_GICP on lines 8-11 (0-based 7-10), "
                               f"file has {len(lines)} lines")
        rows = lines[7:11]
    try:
        P = np.array([[float(t) for t in r.replace(",", " ").split()] for r in rows], np.float64)
    except ValueError as e:
        raise DatasetError(f"{path}: P_after_GICP rows (lines 8-11) are not numeric ({e})") from e
    if P.shape != (4, 4):
        raise DatasetError(f"{path}: P_after_GICP must be 4x4, got rows of {[len(r.split()) for r in rows]} numbers")
    return check_rigid(P, f"{path} (P_after_GICP)")


def alignment_path(root: PathLike, floor: str, scan: str, building: str = "DUC") -> Path:
    return Path(root) / ALIGN_DIR / floor / "transformations" / f"{building}_trans_{scan}.txt"


def load_alignment(root: PathLike, floor: str, scan: str, building: str = "DUC") -> np.ndarray:
    """4×4 P_after_GICP of a scan: X_floor = P · [X_scan; 1]."""
    return _load_alignment_cached(str(alignment_path(root, floor, scan, building)))


@lru_cache(maxsize=256)
def _load_alignment_cached(path: str) -> np.ndarray:
    return read_alignment(path)


def cutout_points(root: PathLike, cutout, frame: str = "floor") -> np.ndarray:
    """XYZcut in the floor frame (``frame="floor"``, alignment applied) or the scan frame."""
    c = cutout if isinstance(cutout, Cutout) else parse_cutout(str(cutout))
    xyz = load_xyzcut(root, c, np.float64)
    if frame == "scan":
        return xyz.astype(np.float32)
    if frame != "floor":
        raise DatasetError(f"frame={frame!r}: expected 'floor' or 'scan'")
    P = load_alignment(root, c.floor, c.scan, c.building)
    out = xyz @ P[:3, :3].T + P[:3, 3]
    return out.astype(np.float32)  # NaN stays NaN


def query_focal(width: int) -> float:
    return QUERY_FULL_WIDTH * FOCAL_35MM / SENSOR_35MM * (width / QUERY_FULL_WIDTH)


def query_camera(width: int, height: int) -> Dict:
    """COLMAP camera dict for a query of this size: SIMPLE_PINHOLE (f, cx = W/2, cy = H/2)."""
    return {"model": "SIMPLE_PINHOLE", "width": int(width), "height": int(height),
            "params": [query_focal(width), width / 2.0, height / 2.0]}


def query_K(width: int, height: int) -> np.ndarray:
    """3×3 K of a query in the pixel-centre convention (cx = W/2 − 0.5)."""
    f = query_focal(width)
    return np.array([[f, 0, width / 2.0 - 0.5], [0, f, height / 2.0 - 0.5], [0, 0, 1]])


def read_gt_poses(root: PathLike) -> Dict[str, Dict]:
    """Optional ground truth (query/gt_poses.txt): {name: {"qvec", "tvec", "cam_from_world" 4×4,
    "floor" or None}}; {} when the file is absent."""
    path = Path(root) / "query" / "gt_poses.txt"
    if not path.is_file():
        return {}
    try:  # the one pose-file reader (fmrt_sfm.poses)
        poses, floors = read_poses(path, with_labels=True)
    except PosesFileError as e:
        raise DatasetError(str(e)) from None
    return {n: {"qvec": p.qvec, "tvec": p.t, "cam_from_world": p.matrix, "floor": floors.get(n)}
            for n, p in poses.items()}


def gt_pose_of(gt: Dict[str, Dict], query: str) -> Optional[Dict]:
    """GT entry of a query given by its ROOT-relative name or basename (hloc's InLoc poses use
    basenames, e.g. IMG_0731.JPG); None when absent."""
    for key in (query, Path(query).name, Path(query).relative_to("query").as_posix()
                if query.startswith("query/") else query):
        if key in gt:
            return gt[key]
    return None


class InLocDataset(PairDataset):
    """(query, cutout) pairs from a retrieval pairs file (hloc format, names relative to ROOT).

    Samples: image0 = query with K0 (:func:`query_K`), image1 = cutout with ``xyz1`` (its XYZcut in
    the floor frame, NaN unknown); when query/gt_poses.txt has the query: ``T_world0`` in meta
    (cam_from_world of the query). No K1/T_0to1 (cutout cameras are not part of the dataset).
    """

    format = "inloc"

    def __init__(self, root: PathLike, pairs: Optional[str] = None, load_xyz: bool = True, grayscale: bool = False,
                 resize_max: Optional[int] = None):
        super().__init__(root, resize_max)
        self.load_xyz, self.grayscale = load_xyz, grayscale
        self.gt = read_gt_poses(self.root)
        if pairs is None:
            raise DatasetError(f"{self.root}: the InLoc reader needs a retrieval pairs file (pairs=PATH, "
                               "'query/iphone7/X.JPG database/cutouts/DUC1/…/…jpg' per line)")
        p = Path(pairs) if Path(pairs).is_absolute() else self.root / pairs
        for a, b in read_pairs_file(p):
            for n in (a, b):
                if not (self.root / n).is_file():
                    raise DatasetError(f"{self.root / n}: image named in {p} not found")
            self.items.append((a, parse_cutout(b)))

    def _names(self, item):
        return item[0], item[1].name

    def _load(self, item):
        q, c = item
        img0 = load_image(self.root / q, self.grayscale)
        img1 = load_image(self.root / c.name, self.grayscale)
        out = {"name0": q, "name1": c.name, "image0": img0, "image1": img1,
               "K0": query_K(img0.shape[1], img0.shape[0]),
               "meta": {"floor": c.floor, "scan": c.scan, "building": c.building, "yaw": c.yaw, "pitch": c.pitch}}
        if self.load_xyz:
            xyz = cutout_points(self.root, c, "floor")
            if xyz.shape[:2] != img1.shape[:2]:
                raise DatasetError(f"{self.root / (c.name + '.mat')}: XYZcut is {xyz.shape[1]}x{xyz.shape[0]} but the "
                                   f"cutout image is {img1.shape[1]}x{img1.shape[0]}")
            out["xyz1"] = xyz
        gt = gt_pose_of(self.gt, q)
        if gt is not None:
            out["meta"]["T_world0"] = gt["cam_from_world"]
            out["meta"]["gt_floor"] = gt["floor"]
        return out


# --------------------------------------------------------------------------- check rules

def _rule_cutouts(root: Path, rep, max_decode=None, pairs=None, **opts) -> List[Problem]:
    """Every cutout has its .jpg.mat; every scan with cutouts has an alignment file that parses;
    up to max_decode .mat files decode to an H×W×3 XYZcut matching the image size."""
    from .common import image_size

    out: List[Problem] = []
    try:
        cutouts = list_cutouts(root)
    except DatasetError as e:
        return [problem_of(e, str(root))]
    seen_scans = set()
    decoded = 0
    for c in cutouts:
        mat = root / (c.name + ".mat")
        if not mat.is_file():
            out.append(Problem(str(mat), f"missing XYZcut file of cutout {Path(c.name).name}"))
        elif max_decode is None or decoded < max_decode:
            decoded += 1
            try:
                xyz = load_xyzcut(root, c)
                w, h = image_size(root / c.name)
                if xyz.shape[:2] != (h, w):
                    out.append(Problem(str(mat), f"XYZcut is {xyz.shape[1]}x{xyz.shape[0]}, cutout image is {w}x{h}"))
            except DatasetError as e:
                out.append(problem_of(e, str(mat)))
        key = (c.floor, c.scan, c.building)
        if key not in seen_scans:
            seen_scans.add(key)
            try:
                read_alignment(alignment_path(root, *key))
            except DatasetError as e:
                out.append(problem_of(e, str(alignment_path(root, *key))))
    rep.decoded["xyzcut"] = decoded
    try:
        gt = read_gt_poses(root)
        queries = set(list_queries(root)) if gt else set()
        names = {Path(q).name for q in queries} | queries | {q[len("query/"):] for q in queries}
        for name in gt:
            if name not in names:
                out.append(Problem(str(root / "query" / "gt_poses.txt"), f"pose for unknown query {name!r}"))
    except DatasetError as e:
        out.append(problem_of(e))
    if pairs:
        p = Path(pairs) if Path(pairs).is_absolute() else root / pairs
        try:
            for a, b in read_pairs_file(p):
                for n in (a, b):
                    if not (root / n).is_file():
                        out.append(Problem(str(root / n), f"image named in {p.name} not found"))
        except DatasetError as e:
            out.append(problem_of(e))
    return out


RULES = {"inloc_cutouts_complete": _rule_cutouts}


# -- writing (the layout read above; the renderer and the RGB-D-as-InLoc adapter use it) -------------
def inloc_cutout_name(scan: str, yaw: int, pitch: int) -> str:
    return f"DUC_cutout_{scan}_{yaw}_{pitch}.jpg"


def format_matrix(M: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.17g}" for v in row) + "\n" for row in np.asarray(M, np.float64))


def write_inloc_alignment(root: Path, floor: str, scan: str, P_after: np.ndarray, P_before: np.ndarray) -> str:
    """``database/alignments/<floor>/transformations/DUC_trans_<scan>.txt``: P_before_GICP on
    lines 1–4 and P_after_GICP (scan → floor, the one to use) on lines 7–10 (0-based)."""
    rel = f"database/alignments/{floor}/transformations/DUC_trans_{scan}.txt"
    text = (f"{floor} scan {scan} -> {floor} floor frame, P_before_GICP\n" + format_matrix(P_before) + "\n"
            + "P_after_GICP\n" + format_matrix(P_after))
    p = Path(root) / rel
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)
    return rel
