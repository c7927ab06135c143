"""Multi-view scene with reference poses in the openMVG/openMVS text form (Sceaux castle style).

ROOT/poses_openmvg.txt: '#' header lines, one of them ``# K = k11 … k33`` (9 numbers, the
intrinsics the poses were computed with), then one line per view: ``name R(9, row-major,
world→camera) C(3, camera centre in world)``. Camera-from-world is [R | −R·C]. ROOT/K.txt
(optional) holds the original camera's 3×3 intrinsics. Images are in ROOT.

Name resolution for a pose line's ``name``: ROOT/name if it exists, else ROOT/basename(name),
else — the openMVS sample convention, where ``images/000NN.jpg`` is the undistorted version of
the NN-th original photo — the NN-th image of ROOT in sorted order. Poses are a reconstruction
(arbitrary similarity frame), not survey ground truth: compare after a similarity alignment.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from ..pairs import list_images
from .common import (DatasetError, PairDataset, PathLike, Problem, check_K, load_image, pair_indices,
                     problem_of, read_matrix_text, read_pairs_file, text_lines)

POSES_FILE = "poses_openmvg.txt"


def read_openmvg_poses(path: PathLike) -> Tuple[Optional[np.ndarray], Dict[str, np.ndarray]]:
    """(K from the '# K =' header or None, {name: 4×4 cam_from_world})."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: poses file not found")
    K = None
    poses: Dict[str, np.ndarray] = {}
    for n, line in enumerate(text_lines(path, "poses file"), 1):
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            m = re.match(r"#\s*K\s*=\s*(.*)", s)
            if m:
                try:
                    K = check_K(np.array([float(t) for t in m.group(1).split()]).reshape(3, 3), f"{path}:{n}")
                except ValueError as e:
                    raise DatasetError(f"{path}:{n}: '# K =' must be followed by 9 numbers ({e})") from e
            continue
        tok = s.split()
        if len(tok) != 13:
            raise DatasetError(f"{path}:{n}: expected 'name R(9) C(3)' (13 fields), found {len(tok)}")
        try:
            v = np.array([float(t) for t in tok[1:]])
        except ValueError as e:
            raise DatasetError(f"{path}:{n}: non-numeric field ({e})") from e
        if not np.all(np.isfinite(v)):
            raise DatasetError(f"{path}:{n}: NaN or infinite value")
        R, C = v[:9].reshape(3, 3), v[9:]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise DatasetError(f"{path}:{n}: R is not a rotation matrix")
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, -R @ C
        poses[tok[0]] = T
    if not poses:
        raise DatasetError(f"{path}: no pose lines")
    return K, poses


def resolve_names(root: Path, names: List[str]) -> Dict[str, Path]:
    """Map pose-file names to image files (see module doc); error naming the unresolved one."""
    images = [root / n for n in list_images(root, recursive=False, allow_empty=True)]
    out = {}
    for name in names:
        for cand in (root / name, root / Path(name).name):
            if cand.is_file():
                out[name] = cand
                break
        else:
            m = re.search(r"(\d+)\D*$", Path(name).stem + "x")
            k = int(m.group(1)) if m else -1
            if not 0 <= k < len(images):
                raise DatasetError(f"{root / name}: image for pose entry {name!r} not found (neither the file, "
                                   f"its basename, nor image #{k} of the {len(images)} images in {root})")
            out[name] = images[k]
    return out


class MultiViewDataset(PairDataset):
    """Pairs of a multi-view scene with K and T_0to1 (reconstruction units), no depth.

    ``intrinsics``: "poses" (the '# K =' header, consistent with the poses; default) or "file"
    (ROOT/K.txt, the original camera). ``pairs``: "all" (default), "sequential" or a pairs-file
    path (image file names relative to ROOT).
    """

    format = "multiview"

    def __init__(self, root: PathLike, pairs: str = "all", intrinsics: str = "poses", poses_file: str = POSES_FILE,
                 grayscale: bool = False, resize_max: Optional[int] = None):
        super().__init__(root, resize_max)
        self.grayscale = grayscale
        Kp, poses = read_openmvg_poses(self.root / poses_file)
        if intrinsics == "poses":
            if Kp is None:
                raise DatasetError(f"{self.root / poses_file}: no '# K = …' header line; use intrinsics='file'")
            self.K = Kp
        elif intrinsics == "file":
            self.K = check_K(read_matrix_text(self.root / "K.txt", (3, 3), what="intrinsics"), str(self.root / "K.txt"))
        else:
            raise DatasetError(f"intrinsics={intrinsics!r}: expected 'poses' or 'file'")
        files = resolve_names(self.root, list(poses))
        self.views = sorted(((files[n].name, files[n], poses[n]) for n in poses), key=lambda v: v[0])
        if pairs in ("all", "sequential"):
            self.items = [(self.views[i], self.views[j]) for i, j in pair_indices(len(self.views), pairs)]
        else:
            by = {v[0]: v for v in self.views}
            p = Path(pairs) if Path(pairs).is_absolute() else self.root / pairs
            for a, b in read_pairs_file(p):
                for n in (a, b):
                    if n not in by:
                        raise DatasetError(f"{p}: image {n!r} has no pose in {poses_file}")
                self.items.append((by[a], by[b]))

    def cameras(self) -> Dict[str, Dict[str, np.ndarray]]:
        """{image name: {"K": 3×3, "cam_from_world": 4×4}} for every posed view."""
        return {n: {"K": self.K.copy(), "cam_from_world": T.copy()} for n, _, T in self.views}

    def _names(self, item):
        return item[0][0], item[1][0]

    def _load(self, item):
        (n0, p0, T0), (n1, p1, T1) = item
        return {"name0": n0, "name1": n1, "image0": load_image(p0, self.grayscale),
                "image1": load_image(p1, self.grayscale), "K0": self.K.copy(), "K1": self.K.copy(),
                "T_0to1": T1 @ np.linalg.inv(T0), "meta": {"scene": self.root.name}}


def _rule_poses(root: Path, rep, max_decode=None, poses_file: str = POSES_FILE, **opts) -> List[Problem]:
    try:
        _, poses = read_openmvg_poses(root / poses_file)
        resolve_names(root, list(poses))
    except DatasetError as e:
        return [problem_of(e, str(root))]
    return []


RULES = {"multiview_poses_resolve": _rule_poses}
