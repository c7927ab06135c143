"""Pose files — the one reader and writer (docs/conventions.md §3).

The format the visuallocalization.net / InLoc online benchmark takes, hloc's output::

    name qw qx qy qz tx ty tz [label]

one image per line, ``cam_from_world`` (world → camera: X_cam = R·X_world + t), unit quaternion
with w first (converted by :mod:`fmrt_sfm.geometry`, pycolmap's Rotation3d). An optional 9th
column is a label (the InLoc floor DUC1/DUC2 in rendered ground truth, a sequence name, ...).
Blank lines and ``#`` comments are skipped. Files are written atomically
(:func:`fmrt_sfm.io.atomic.write_text_atomic`).

It sits low in the layers (pyproject.toml) so that the dataset readers and the synthetic
writers use it as well as localization (:mod:`fmrt_sfm.localize.poses`, which re-exports it).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from .errors import UserError
from .geometry import qvec_to_rotmat, rotmat_to_qvec
from .io.atomic import write_text_atomic
from .io.text import read_lines

PathLike = Union[str, Path]


class PosesFileError(UserError, ValueError):
    """A poses file that cannot be read as ``name qw qx qy qz tx ty tz [label]`` lines."""


@dataclass
class Pose:
    """A camera pose as cam_from_world: X_cam = R·X_world + t."""

    R: np.ndarray
    t: np.ndarray

    @classmethod
    def from_matrix(cls, T: np.ndarray) -> "Pose":
        T = np.asarray(T, np.float64)
        return cls(T[:3, :3].copy(), T[:3, 3].copy())

    @classmethod
    def from_qt(cls, qvec: Sequence[float], tvec: Sequence[float]) -> "Pose":
        return cls(qvec_to_rotmat(qvec), np.asarray(tvec, np.float64).reshape(3))

    @property
    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T

    @property
    def centre(self) -> np.ndarray:
        """Camera centre in world coordinates, c = −Rᵀt."""
        return -self.R.T @ self.t

    @property
    def qvec(self) -> np.ndarray:
        return rotmat_to_qvec(self.R)


def as_pose(p: Union[Pose, np.ndarray]) -> Pose:
    return p if isinstance(p, Pose) else Pose.from_matrix(np.asarray(p))


def read_poses(path: PathLike, with_labels: bool = False
               ) -> Union[Dict[str, Pose], Tuple[Dict[str, Pose], Dict[str, str]]]:
    """{name: Pose} from a poses file (and {name: label} for lines with a 9th column when
    ``with_labels``). Raises :class:`PosesFileError` naming the file and line."""
    path = Path(path)
    if not path.is_file():
        raise PosesFileError(f"{path}: poses file not found")
    try:
        lines = read_lines(path, "poses file")
    except UserError as e:
        raise PosesFileError(str(e)) from None
    poses: Dict[str, Pose] = {}
    labels: Dict[str, str] = {}
    for n, line in enumerate(lines, 1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        if len(tok) not in (8, 9):
            raise PosesFileError(f"{path}:{n}: expected 'name qw qx qy qz tx ty tz [label]', found {len(tok)} "
                                 f"fields; fix or remove the line")
        try:
            v = np.array([float(x) for x in tok[1:8]])
        except ValueError as e:
            raise PosesFileError(f"{path}:{n}: non-numeric pose field ({e}); fix or remove the line") from e
        q = v[:4]
        if not np.all(np.isfinite(v[4:])):
            raise PosesFileError(f"{path}:{n}: the translation tx ty tz must be finite numbers (found "
                                 f"{' '.join(tok[5:8])}); fix or remove the line")
        if not np.all(np.isfinite(q)) or abs(np.linalg.norm(q) - 1.0) > 1e-3:
            raise PosesFileError(f"{path}:{n}: the quaternion must be finite and of unit norm "
                                 f"(|q| = {np.linalg.norm(q):.6g}); write qw qx qy qz of a rotation")
        if tok[0] in poses:
            raise PosesFileError(f"{path}:{n}: second pose for {tok[0]!r}; keep one line per query")
        poses[tok[0]] = Pose.from_qt(q / np.linalg.norm(q), v[4:])
        if len(tok) == 9:
            labels[tok[0]] = tok[8]
    return (poses, labels) if with_labels else poses


def format_pose_line(name: str, pose: Union[Pose, np.ndarray], label: Optional[str] = None) -> str:
    p = as_pose(pose)
    if _has_space(name):
        raise PosesFileError(f"query name {name!r} contains whitespace; poses files split on spaces")
    vals = " ".join(repr(float(x)) for x in (*p.qvec, *p.t))
    return f"{name} {vals}" + (f" {label}" if label else "")


def _has_space(s: str) -> bool:
    return any(c.isspace() for c in s)


def write_poses(path: PathLike, poses: Mapping[str, Union[Pose, np.ndarray]],
                labels: Optional[Mapping[str, str]] = None) -> Path:
    """Write a poses file atomically (a temporary file moved into place), names in given order."""
    text = "".join(format_pose_line(n, p, (labels or {}).get(n)) + "\n" for n, p in poses.items())
    return write_text_atomic(path, text)
