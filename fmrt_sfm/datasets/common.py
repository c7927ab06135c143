"""Helpers shared by the dataset readers: errors, small text formats, geometry checks, resizing.

Every reader raises :class:`DatasetError` (a :class:`~fmrt_sfm.errors.UserError`) whose message
starts with the offending file and says what to do, so the CLI prints one clear line.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterable, Iterator, List, Optional, Sequence, Tuple, Union

import cv2
import numpy as np

from ..errors import UserError
from ..image import read_image
from .base import PairSample, _scale_matrix

PathLike = Union[str, Path]


class DatasetError(UserError, ValueError):
    """A dataset file is missing or malformed; the message names the file and the fix."""


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a dataset root: the file (or expected file) and what is wrong."""

    path: str
    message: str

    def __str__(self) -> str:
        return f"{self.path}: {self.message}"


def problem_of(err: Exception, default_path: str = "?") -> Problem:
    """Turn a 'PATH: message' error into a :class:`Problem`."""
    msg = str(err)
    parts = msg.split(": ", 1)
    if len(parts) == 2 and parts[0]:
        return Problem(parts[0], parts[1])
    return Problem(default_path, msg)


# --------------------------------------------------------------------------- small text formats

def text_lines(path: PathLike, what: str = "text file") -> List[str]:
    """The lines of a dataset's text file (fmrt_sfm.io.text: bounded, UTF-8, BOM dropped)."""
    from ..io.text import TextFileError, read_lines

    try:
        return read_lines(path, what)
    except TextFileError as e:
        raise DatasetError(str(e)) from None


def read_matrix_text(path: PathLike, shape: Tuple[int, int], lines: Optional[Sequence[int]] = None,
                     what: str = "matrix") -> np.ndarray:
    """Read a whitespace-separated float matrix of ``shape`` (optionally only the given 0-based
    ``lines``). Accepts Fortran-style exponents ('1e+000') and trailing tabs."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: {what} file not found")
    rows = text_lines(path, f"{what} file")
    if lines is not None:
        if max(lines) >= len(rows):
            raise DatasetError(f"{path}: {what} expected on lines {lines[0] + 1}-{lines[-1] + 1}, "
                               f"but the file has only {len(rows)} lines")
        rows = [rows[i] for i in lines]
    try:
        vals = [float(t) for t in " ".join(rows).replace(",", " ").split()]
    except ValueError as e:
        raise DatasetError(f"{path}: {what} has a non-numeric entry ({e})") from e
    n = shape[0] * shape[1]
    if len(vals) != n:
        raise DatasetError(f"{path}: {what} must have {shape[0]}x{shape[1]} = {n} numbers, found {len(vals)}")
    M = np.asarray(vals, np.float64).reshape(shape)
    if not np.all(np.isfinite(M)):
        raise DatasetError(f"{path}: {what} contains NaN or infinite values")
    return M


def check_rigid(T: np.ndarray, where: str, tol: float = 1e-3) -> np.ndarray:
    """Validate a 4×4 rigid transform (orthonormal rotation, det +1, last row 0 0 0 1)."""
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4):
        raise DatasetError(f"{where}: pose must be 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise DatasetError(f"{where}: pose contains NaN or infinite values")
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1], atol=tol):
        raise DatasetError(f"{where}: pose last row must be 0 0 0 1, got {T[3].tolist()}")
    if not np.allclose(R @ R.T, np.eye(3), atol=tol) or np.linalg.det(R) < 0:
        raise DatasetError(f"{where}: pose rotation is not a proper rotation matrix (RRᵀ≠I or det<0)")
    return T


def check_K(K: np.ndarray, where: str) -> np.ndarray:
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3):
        raise DatasetError(f"{where}: intrinsics must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise DatasetError(f"{where}: intrinsics are not a valid camera matrix "
                           f"(need fx, fy > 0, finite, last row 0 0 1), got {K.tolist()}")
    return K


def check_homography(H: np.ndarray, where: str) -> np.ndarray:
    H = np.asarray(H, np.float64)
    if H.shape != (3, 3) or not np.all(np.isfinite(H)):
        raise DatasetError(f"{where}: homography must be a finite 3x3 matrix")
    if abs(np.linalg.det(H)) < 1e-12:
        raise DatasetError(f"{where}: homography is singular (det≈0)")
    return H


def inv_rigid(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


# --------------------------------------------------------------------------- images / depth

def load_image(path: PathLike, grayscale: bool = False) -> np.ndarray:
    """uint8 RGB (or gray) image; a :class:`DatasetError` naming the file if it cannot be read."""
    try:
        return read_image(path, grayscale=grayscale)
    except UserError as e:
        raise DatasetError(str(e)) from e


def image_size(path: PathLike) -> Tuple[int, int]:
    """(W, H) of an image file (decodes it: OpenCV has no header-only reader)."""
    img = load_image(path, grayscale=True)
    return img.shape[1], img.shape[0]


def validate_depth(depth: np.ndarray, where: str, invalid: Optional[float] = None) -> np.ndarray:
    """Depth as float32 metres with 0 where unknown; NaN/inf/negative values are errors."""
    d = np.asarray(depth)
    if d.ndim != 2:
        raise DatasetError(f"{where}: depth must be a 2-D H×W array, got shape {d.shape}")
    d = d.astype(np.float32)
    if invalid is not None:
        d[d == invalid] = 0
    if not np.all(np.isfinite(d)):
        n = int((~np.isfinite(d)).sum())
        raise DatasetError(f"{where}: depth contains {n} NaN/infinite values; "
                           "unknown depth must be stored as 0")
    if (d < 0).any():
        raise DatasetError(f"{where}: depth contains negative values; unknown depth must be stored as 0")
    return d


def resize_sample(sample: PairSample, max_side: Optional[int]) -> PairSample:
    """Downscale both images so the longer side is ≤ ``max_side`` (aspect kept), adapting K, H,
    depth and valid masks; records ``scale0/1`` = original / stored size per axis (x, y)."""
    if not max_side:
        return sample
    S = []
    for i in (0, 1):
        img = sample[f"image{i}"]
        h, w = img.shape[:2]
        s = min(1.0, max_side / max(h, w))
        nw, nh = max(1, int(round(w * s))), max(1, int(round(h * s)))
        sx, sy = nw / w, nh / h
        S.append(_scale_matrix(sx, sy))
        if (nw, nh) != (w, h):
            sample[f"image{i}"] = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA)
            for k in (f"depth{i}", f"xyz{i}"):
                if sample.get(k) is not None:
                    sample[k] = cv2.resize(sample[k], (nw, nh), interpolation=cv2.INTER_NEAREST)
            if sample.get(f"valid{i}") is not None:
                sample[f"valid{i}"] = cv2.resize(sample[f"valid{i}"].astype(np.uint8), (nw, nh),
                                                 interpolation=cv2.INTER_NEAREST) > 0
        if sample.get(f"K{i}") is not None:
            sample[f"K{i}"] = S[i] @ sample[f"K{i}"]
        prev = np.asarray(sample.get(f"scale{i}", (1.0, 1.0)), np.float64)
        sample[f"scale{i}"] = prev / np.array([sx, sy])
    if sample.get("H_0to1") is not None:
        Hn = S[1] @ sample["H_0to1"] @ np.linalg.inv(S[0])
        sample["H_0to1"] = Hn / Hn[2, 2]
    return sample


# --------------------------------------------------------------------------- pair-list helpers

def read_pairs_file(path: PathLike) -> List[Tuple[str, str]]:
    """hloc pairs file: 'name0 name1' per line — the one reader (fmrt_sfm.pairs.read_pairs_file:
    exactly two names per line, '#' comments and blank lines skipped), errors as DatasetError."""
    from ..pairs import read_pairs_file as _read

    try:
        return _read(path)
    except UserError as e:
        raise DatasetError(str(e)) from None


def pair_indices(n: int, mode: str, window: int = 1) -> List[Tuple[int, int]]:
    if mode == "all":
        return list(itertools.combinations(range(n), 2))
    if mode == "sequential":
        return [(i, j) for i in range(n) for j in range(i + 1, min(n, i + 1 + window))]
    raise DatasetError(f"pairs={mode!r}: expected 'all', 'sequential' or a pairs file path")


class PairDataset:
    """Base of all readers: a list of pair descriptions + ``load(i) -> PairSample``.

    ``len(ds)``, ``ds[i]`` and ``iter(ds)`` work; ``ds.names()`` lists (name0, name1).
    Subclasses set ``self.root``, ``self.items`` and implement ``_load(item)``.
    """

    format: str = "?"

    def __init__(self, root: PathLike, resize_max: Optional[int] = None):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: dataset root is not a directory")
        self.resize_max = resize_max
        self.items: List[Any] = []

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> PairSample:
        if not -len(self.items) <= i < len(self.items):
            raise IndexError(i)
        sample = self._load(self.items[i])
        sample.setdefault("meta", {}).setdefault("format", self.format)
        return resize_sample(sample, self.resize_max)

    def __iter__(self) -> Iterator[PairSample]:
        for i in range(len(self)):
            yield self[i]

    def names(self) -> List[Tuple[str, str]]:
        return [self._names(it) for it in self.items]

    def _names(self, item) -> Tuple[str, str]:
        return item[0], item[1]

    def _load(self, item) -> PairSample:  # pragma: no cover - abstract
        raise NotImplementedError


def first_existing(root: Path, candidates: Iterable[str]) -> Optional[Path]:
    for c in candidates:
        p = root / c
        if p.exists():
            return p
    return None


def as_str_list(x) -> List[str]:
    return [x] if isinstance(x, str) else list(x)


def jsonable(d: Dict[str, Any]) -> Dict[str, Any]:
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()}
