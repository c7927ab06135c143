"""COLMAP sparse model + image folder → posed pairs (K, T_0to1; no depth).

ROOT/images/ (option ``image_dir``) and a model folder with cameras, images and points3D as
.bin or .txt (pycolmap 4 may add rigs/frames): ROOT/sparse/0, ROOT/sparse or ROOT (option
``model``). COLMAP's pixel convention puts the top-left pixel centre at (0.5, 0.5); ours at
(0, 0), so the reader subtracts 0.5 from the principal point. Cameras with distortion
parameters are refused unless ``allow_distorted=True`` (then K ignores the distortion; the
camera model and parameters are in ``meta``).
"""
from __future__ import annotations

import itertools
from collections import Counter
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from ..log import logger
from .common import DatasetError, PairDataset, PathLike, Problem, load_image, problem_of, read_pairs_file

MODEL_DIRS = ("sparse/0", "sparse", ".")
_PINHOLE = {"SIMPLE_PINHOLE", "PINHOLE"}


def find_model(root: Path, model: Optional[str] = None) -> Path:
    cands = [model] if model else MODEL_DIRS
    for c in cands:
        d = root / c
        if any((d / f"cameras{ext}").is_file() for ext in (".bin", ".txt")):
            return d
    raise DatasetError(f"{root / (model or 'sparse/0')}: no COLMAP model (cameras.bin/.txt, images.bin/.txt, "
                       f"points3D.bin/.txt) found in {', '.join(cands)}; pass model=SUBDIR")


def read_model(path: PathLike):
    """pycolmap.Reconstruction of a model folder, with a clear error if it does not load."""
    from ..io.colmap_model import read_model as read_colmap_model

    path = Path(path)
    for base in ("cameras", "images", "points3D"):
        if not any((path / f"{base}{ext}").is_file() for ext in (".bin", ".txt")):
            raise DatasetError(f"{path / (base + '.bin')}: missing COLMAP model file ({base}.bin or {base}.txt)")
    return read_colmap_model(path, DatasetError)  # every file checked before pycolmap trusts its counts


def camera_K(camera) -> np.ndarray:
    """3×3 K in our pixel-centre convention (COLMAP principal point − 0.5)."""
    K = np.asarray(camera.calibration_matrix(), np.float64).copy()
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def _distorted(camera) -> bool:
    name = camera.model.name if hasattr(camera.model, "name") else str(camera.model)
    if name in _PINHOLE:
        return False
    extra = [camera.params[i] for i in camera.extra_params_idxs()]
    return any(abs(v) > 0 for v in extra)


def cam_from_world(image) -> np.ndarray:
    cfw = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
    T = np.eye(4)
    T[:3, :4] = np.asarray(cfw.matrix(), np.float64)
    return T


class ColmapDataset(PairDataset):
    """Pairs of registered images of a COLMAP model.

    ``pairs``: "covisible" (default: pairs sharing ≥ ``min_covisible`` 3D points), "all", or a
    pairs-file path (names as in the model). ``max_pairs``: keep the most covisible ones.
    """

    format = "colmap"

    def __init__(self, root: PathLike, model: Optional[str] = None, image_dir: str = "images", pairs: str = "covisible",
                 min_covisible: int = 15, max_pairs: Optional[int] = None, allow_distorted: bool = False,
                 grayscale: bool = False, resize_max: Optional[int] = None):
        super().__init__(root, resize_max)
        self.grayscale = grayscale
        self.model_dir = find_model(self.root, model)
        self.image_dir = self.root / image_dir
        rec = read_model(self.model_dir)
        self.cams: Dict[str, Dict] = {}
        for iid in sorted(rec.reg_image_ids()):
            im = rec.images[iid]
            cam = rec.cameras[im.camera_id]
            if _distorted(cam) and not allow_distorted:
                raise DatasetError(f"{self.model_dir}: camera {im.camera_id} ({cam.model.name}) of image {im.name} has "
                                   "distortion; undistort the model (colmap image_undistorter) or pass allow_distorted=True")
            self.cams[im.name] = {"K": camera_K(cam), "cam_from_world": cam_from_world(im), "image_id": iid,
                                  "model": cam.model.name, "params": np.asarray(cam.params).tolist(),
                                  "size": (cam.width, cam.height)}
        if not self.cams:
            raise DatasetError(f"{self.model_dir}: model has no registered images")
        names = sorted(self.cams)
        if pairs == "covisible":
            counts: Counter = Counter()
            for p in rec.points3D.values():
                ids = sorted({el.image_id for el in p.track.elements})
                counts.update(itertools.combinations(ids, 2))
            id2name = {c["image_id"]: n for n, c in self.cams.items()}
            cand = [(c, id2name[a], id2name[b]) for (a, b), c in counts.items()
                    if c >= min_covisible and a in id2name and b in id2name]
            cand.sort(key=lambda x: (-x[0], x[1], x[2]))
            if max_pairs:
                cand = cand[:max_pairs]
            self.items = sorted((tuple(sorted((a, b))) + (c,) for c, a, b in cand))
        elif pairs == "all":
            self.items = [(a, b, None) for a, b in itertools.combinations(names, 2)]
        else:
            p = Path(pairs) if Path(pairs).is_absolute() else self.root / pairs
            for a, b in read_pairs_file(p):
                for n in (a, b):
                    if n not in self.cams:
                        raise DatasetError(f"{p}: image {n!r} is not registered in {self.model_dir}")
                self.items.append((a, b, None))
        logger.debug("colmap: %d registered images, %d pairs", len(self.cams), len(self.items))

    def cameras(self) -> Dict[str, Dict]:
        """{image name: {"K", "cam_from_world", "image_id", "model", "params", "size"}}."""
        return self.cams

    def _load(self, item):
        a, b, cov = item
        out = {"name0": a, "name1": b, "meta": {"covisible": cov}}
        for i, n in ((0, a), (1, b)):
            c = self.cams[n]
            img = load_image(self.image_dir / n, self.grayscale)
            if (img.shape[1], img.shape[0]) != tuple(c["size"]):
                raise DatasetError(f"{self.image_dir / n}: image is {img.shape[1]}x{img.shape[0]} but its camera in "
                                   f"{self.model_dir} is {c['size'][0]}x{c['size'][1]}")
            out[f"image{i}"], out[f"K{i}"] = img, c["K"].copy()
            out["meta"][f"camera{i}"] = {"model": c["model"], "params": c["params"]}
        out["T_0to1"] = self.cams[b]["cam_from_world"] @ np.linalg.inv(self.cams[a]["cam_from_world"])
        return out


def _rule_images(root: Path, rep, max_decode=None, model=None, image_dir="images", **opts) -> List[Problem]:
    try:
        rec = read_model(find_model(root, model))
    except DatasetError as e:
        return [problem_of(e, str(root))]
    out = []
    for iid in sorted(rec.reg_image_ids()):
        n = rec.images[iid].name
        if not (root / image_dir / n).is_file():
            out.append(Problem(str(root / image_dir / n), "missing image registered in the model"))
    return out


RULES = {"colmap_images_exist": _rule_images}
