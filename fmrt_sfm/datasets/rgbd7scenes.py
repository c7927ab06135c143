"""Microsoft 7-Scenes RGB-D reader (one scene per root, e.g. DATA/eval/rgbd/7scenes_stairs).

Layout: ROOT/seq-XX/frame-NNNNNN.color.{png,jpg} (640×480), frame-NNNNNN.depth.png (uint16
millimetres, 0 and 65535 = invalid), frame-NNNNNN.pose.txt (4×4 camera→world, metres);
optional ROOT/TrainSplit.txt / TestSplit.txt ("sequence1" per line: mapping / query sequences).

Colour intrinsics fx = fy = 525, (cx, cy) = (320, 240); the depth camera has f = 585 and is not
registered to the colour camera. ``depth="registered"`` (default) resamples depth into the colour
camera assuming both cameras share centre and orientation (only the focal length differs — the
usual approximation, ignoring the few-cm Kinect baseline), so depth0/1 align with image0/1 and K.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Union

import cv2
import numpy as np

from .common import (DatasetError, PairDataset, PathLike, Problem, check_rigid, inv_rigid, load_image, pair_indices,
                     read_matrix_text, read_pairs_file, text_lines)

COLOR_K = np.array([[525.0, 0, 320.0], [0, 525.0, 240.0], [0, 0, 1]])
DEPTH_K = np.array([[585.0, 0, 320.0], [0, 585.0, 240.0], [0, 0, 1]])
INVALID_DEPTH = 65535
_FRAME = re.compile(r"frame-(\d+)\.color\.(png|jpg)")


@dataclass(frozen=True)
class Frame:
    name: str  # "seq-01/frame-000000.color.png", relative to ROOT
    seq: int
    index: int
    color: Path
    depth: Path
    pose: Path


def read_split(root: Path, which: str) -> Optional[List[int]]:
    """Sequence numbers listed in ROOT/{Train,Test}Split.txt, or None if the file is absent."""
    p = root / f"{which}Split.txt"
    if not p.is_file():
        return None
    out = []
    for n, line in enumerate(text_lines(p, "pose list"), 1):
        s = line.strip()
        if not s:
            continue
        m = re.fullmatch(r"sequence(\d+)", s)
        if not m:
            raise DatasetError(f"{p}:{n}: expected 'sequenceN', got {s!r}")
        out.append(int(m.group(1)))
    return out


def list_frames(root: PathLike, split: Optional[str] = None) -> List[Frame]:
    """All frames (sorted by sequence, index); ``split`` = "train" | "test" filters by the split
    files (error if the file is missing)."""
    root = Path(root)
    seqs = sorted(p for p in root.glob("seq-*") if p.is_dir())
    if split is not None:
        want = read_split(root, split.capitalize())
        if want is None:
            raise DatasetError(f"{root / (split.capitalize() + 'Split.txt')}: split file not found")
        seqs = [s for s in seqs if int(s.name[4:]) in want]
    frames = []
    for s in seqs:
        for c in sorted(s.iterdir()):
            m = _FRAME.fullmatch(c.name)
            if not m:
                continue
            stem = f"frame-{m.group(1)}"
            frames.append(Frame(f"{s.name}/{c.name}", int(s.name[4:]), int(m.group(1)), c,
                                s / f"{stem}.depth.png", s / f"{stem}.pose.txt"))
    if not frames:
        raise DatasetError(f"{root}: no 7-Scenes frames (seq-XX/frame-NNNNNN.color.png) found")
    return frames


def read_depth_mm(path: Path) -> np.ndarray:
    """uint16 mm PNG → float32 metres; 0 and 65535 → 0 (unknown)."""
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None:
        raise DatasetError(f"{path}: depth PNG not found or not decodable")
    if d.dtype != np.uint16 or d.ndim != 2:
        raise DatasetError(f"{path}: depth PNG must be single-channel 16-bit (millimetres), got {d.dtype} {d.shape}")
    d = d.astype(np.float32)
    d[d >= INVALID_DEPTH] = 0
    return d / 1000.0


def register_depth(depth: np.ndarray, K_depth: np.ndarray = DEPTH_K, K_color: np.ndarray = COLOR_K,
                   size: Optional[tuple] = None) -> np.ndarray:
    """Resample a depth map into the colour camera (same centre and orientation, other K);
    nearest neighbour, 0 where the colour ray leaves the depth image."""
    w, h = size or (depth.shape[1], depth.shape[0])
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K_color).T
    p = rays @ K_depth.T
    mx, my = (p[..., 0] / p[..., 2]).astype(np.float32), (p[..., 1] / p[..., 2]).astype(np.float32)
    return cv2.remap(depth, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def read_pose(path: Path) -> np.ndarray:
    """4×4 camera→world pose (metres)."""
    return check_rigid(read_matrix_text(path, (4, 4), what="pose"), str(path))


def load_frame(root: PathLike, frame: Union[Frame, str], depth: str = "registered",
               grayscale: bool = False) -> Dict[str, np.ndarray]:
    """One frame: image, K (colour), depth (per ``depth`` mode, or absent for "none"),
    cam_from_world and world_from_cam (4×4, metres)."""
    root = Path(root)
    if isinstance(frame, str):
        fr = [f for f in list_frames(root) if f.name == frame]
        if not fr:
            raise DatasetError(f"{root / frame}: frame not found")
        frame = fr[0]
    img = load_image(frame.color, grayscale)
    c2w = read_pose(frame.pose)
    out = {"image": img, "K": COLOR_K.copy(), "world_from_cam": c2w, "cam_from_world": inv_rigid(c2w)}
    if depth != "none":
        d = read_depth_mm(frame.depth)
        if depth == "registered":
            d = register_depth(d, size=(img.shape[1], img.shape[0]))
        elif depth != "raw":
            raise DatasetError(f"depth={depth!r}: expected 'registered', 'raw' or 'none'")
        out["depth"] = d
    return out


class SevenScenesDataset(PairDataset):
    """7-Scenes pairs with K, T_0to1 (metres) and depth.

    ``pairs``: "sequential" (consecutive frames of each sequence, default), "all" (every pair
    within a sequence), "query-to-map" (every TestSplit frame × every TrainSplit frame), or a
    pairs-file path (names relative to ROOT). ``depth``: "registered" | "raw" (as stored, in the
    depth camera with K = 585; meta["K_depth"]) | "none".
    """

    format = "7scenes"

    def __init__(self, root: PathLike, pairs: str = "sequential", depth: str = "registered", grayscale: bool = False,
                 resize_max: Optional[int] = None):
        super().__init__(root, resize_max)
        if depth not in ("registered", "raw", "none"):
            raise DatasetError(f"depth={depth!r}: expected 'registered', 'raw' or 'none'")
        self.depth, self.grayscale = depth, grayscale
        frames = list_frames(self.root)
        by_name = {f.name: f for f in frames}
        if pairs in ("sequential", "all"):
            for s in sorted({f.seq for f in frames}):
                fs = [f for f in frames if f.seq == s]
                self.items += [(fs[i], fs[j]) for i, j in pair_indices(len(fs), pairs)]
        elif pairs == "query-to-map":
            q, m = list_frames(self.root, "test"), list_frames(self.root, "train")
            self.items = [(a, b) for a in q for b in m]
        else:
            p = Path(pairs) if Path(pairs).is_absolute() else self.root / pairs
            for a, b in read_pairs_file(p):
                for n in (a, b):
                    if n not in by_name:
                        raise DatasetError(f"{p}: frame {n!r} not found under {self.root}")
                self.items.append((by_name[a], by_name[b]))

    def _names(self, item):
        return item[0].name, item[1].name

    def _load(self, item):
        out = {"meta": {"scene": self.root.name, "seq0": item[0].seq, "seq1": item[1].seq}}
        w2c = []
        for i, fr in enumerate(item):
            f = load_frame(self.root, fr, self.depth, self.grayscale)
            out[f"name{i}"], out[f"image{i}"], out[f"K{i}"] = fr.name, f["image"], f["K"]
            if "depth" in f:
                out[f"depth{i}"] = f["depth"]
            w2c.append(f["cam_from_world"])
        if self.depth == "raw":
            out["meta"]["K_depth"] = DEPTH_K.tolist()
        out["T_0to1"] = w2c[1] @ inv_rigid(w2c[0])
        return out


def _rule_frames(root: Path, rep, max_decode=None, **opts) -> List[Problem]:
    out = []
    try:
        frames = list_frames(root)
    except DatasetError as e:
        return [Problem(str(root), str(e).split(": ", 1)[-1])]
    for f in frames:
        for p, what in ((f.depth, "depth PNG"), (f.pose, "pose")):
            if not p.is_file():
                out.append(Problem(str(p), f"missing {what} of {f.name}"))
    for which in ("Train", "Test"):
        try:
            seqs = read_split(root, which)
        except DatasetError as e:
            out.append(Problem(*str(e).split(": ", 1)))
            continue
        for s in seqs or []:
            if not (root / f"seq-{s:02d}").is_dir():
                out.append(Problem(str(root / f"seq-{s:02d}"), f"sequence{s} listed in {which}Split.txt not found"))
    return out


RULES = {"7scenes_frames_complete": _rule_frames}
