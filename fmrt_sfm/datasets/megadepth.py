"""MegaDepth reader (LoFTR / D2-Net scene-info files + undistorted images + depth HDF5) and the
``megadepth`` training source.

Scene-info files (``*.npz``; real zip archives or pickled dicts, both loaded with the restricted
unpickler of :mod:`fmrt_sfm.datasets.safe_pickle`) hold, per scene:

* ``image_paths`` (N, str or None) and ``depth_paths`` (N, str or None), relative to the data root;
* ``intrinsics`` (N × 3×3, pixels, for the stored image size);
* ``poses`` (N × 4×4, world→camera; T_0to1 = T1 · T0⁻¹);
* pairs: LoFTR's ``pair_infos`` (list of ((i, j), overlap, central_matches)) or D2-Net's
  ``overlap_matrix`` (N×N) [+ ``scale_ratio_matrix``].

Depth (HDF5 dataset ``depth``, float H×W, same size as the image, 0 = unknown) is in the units of
the scene's SfM model, the same units as the pose translations (MegaDepth is not metric).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from ..log import logger
from .base import to_network_sample
from .common import (DatasetError, PairDataset, PathLike, Problem, check_K, check_rigid, load_image, problem_of,
                     validate_depth)
from .safe_pickle import load_npz_or_pickle

SCENE_INFO_DIRS = ("scene_info", "index")


def read_depth_h5(path: PathLike, dataset: str = "depth") -> np.ndarray:
    """Depth map from an HDF5 file → float32 H×W, 0 where unknown (NaN/negative are errors)."""
    import h5py

    from ..io import h5 as h5io

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: depth file not found")
    try:
        with h5io.open_file(path) as f:
            obj = h5io.safe_get(f, dataset, path)  # no external links / storage, no virtual datasets
            if not isinstance(obj, h5py.Dataset):
                raise DatasetError(f"{path}: HDF5 file has no dataset {dataset!r} (has {list(f.keys())})")
            d = h5io.read_dataset(obj, path, "depth")
    except h5io.H5FormatError as e:
        raise DatasetError(f"{str(e).replace('; re-run the stage that writes it', '')}; re-download it") from None
    if d.dtype.kind not in "fiu":
        raise DatasetError(f"{path}: depth dataset must be numeric, got {d.dtype}")
    return validate_depth(d, str(path))


def find_scene_infos(root: Path, scene_info: Union[None, str, Sequence[str]] = None) -> List[Path]:
    """Scene-info files: ``scene_info`` (file, folder or glob relative to ROOT; list allowed), else
    every *.npz under ROOT/scene_info/ or ROOT/index/ (recursive)."""
    if scene_info is not None:
        out: List[Path] = []
        for s in ([scene_info] if isinstance(scene_info, str) else scene_info):
            p = Path(s) if Path(s).is_absolute() else root / s
            if p.is_file():
                out.append(p)
            elif p.is_dir():
                out += sorted(p.rglob("*.npz"))
            else:
                hits = sorted(root.glob(s))
                if not hits:
                    raise DatasetError(f"{p}: scene-info file/folder not found")
                out += hits
        return out
    for d in SCENE_INFO_DIRS:
        if (root / d).is_dir():
            hits = sorted((root / d).rglob("*.npz"))
            if hits:
                return hits
    raise DatasetError(f"{root / 'scene_info'}: no scene-info *.npz found (looked in "
                       f"{', '.join(SCENE_INFO_DIRS)}/); pass scene_info=PATH")


def _as_str(x) -> Optional[str]:
    if x is None:
        return None
    if isinstance(x, bytes):
        return x.decode()
    s = str(x)
    return None if s in ("None", "") else s


class SceneInfo:
    """One validated scene-info file."""

    def __init__(self, path: Path):
        self.path = Path(path)
        d = load_npz_or_pickle(self.path)
        for k in ("image_paths", "intrinsics", "poses"):
            if k not in d:
                raise DatasetError(f"{self.path}: scene-info lacks {k!r} (has {sorted(d)})")
        self.image_paths = [_as_str(p) for p in list(d["image_paths"])]
        n = len(self.image_paths)
        dp = d.get("depth_paths")
        self.depth_paths = [_as_str(p) for p in list(dp)] if dp is not None else [None] * n
        if len(self.depth_paths) != n:
            raise DatasetError(f"{self.path}: depth_paths has {len(self.depth_paths)} entries, image_paths {n}")
        self.intrinsics = list(d["intrinsics"])
        self.poses = list(d["poses"])
        if len(self.intrinsics) != n or len(self.poses) != n:
            raise DatasetError(f"{self.path}: intrinsics ({len(self.intrinsics)}) / poses ({len(self.poses)}) "
                               f"must have one entry per image ({n})")
        self.pair_infos: List[Tuple[int, int, float]] = []
        if "pair_infos" in d:
            for k, p in enumerate(list(d["pair_infos"])):
                try:
                    (i, j), ov = p[0], p[1]
                    i, j, ov = int(i), int(j), float(ov)
                except (TypeError, ValueError, IndexError) as e:
                    raise DatasetError(f"{self.path}: pair_infos[{k}] is not ((i, j), overlap, ...) ({e})") from e
                self.pair_infos.append((i, j, ov))
            self.scale_ratio = None
        elif "overlap_matrix" in d:
            ovm = np.asarray(d["overlap_matrix"], np.float64)
            if ovm.shape != (n, n):
                raise DatasetError(f"{self.path}: overlap_matrix must be {n}x{n}, got {ovm.shape}")
            ii, jj = np.nonzero(np.triu(ovm, 1) > 0)
            self.pair_infos = [(int(i), int(j), float(ovm[i, j])) for i, j in zip(ii, jj)]
            sr = d.get("scale_ratio_matrix")
            self.scale_ratio = np.asarray(sr, np.float64) if sr is not None else None
        else:
            raise DatasetError(f"{self.path}: scene-info has neither 'pair_infos' (LoFTR) nor "
                               "'overlap_matrix' (D2-Net)")
        for i, j, _ in self.pair_infos:
            if not (0 <= i < n and 0 <= j < n):
                raise DatasetError(f"{self.path}: pair ({i}, {j}) indexes beyond the {n} images")

    def _matrix(self, values, i: int, key: str, shape) -> np.ndarray:
        v = values[i]
        try:
            return np.asarray(v, np.float64).reshape(shape)
        except (TypeError, ValueError) as e:
            raise DatasetError(f"{self.path}: {key}[{i}] must be a {shape[0]}x{shape[1]} matrix, got "
                               f"{type(v).__name__} {getattr(v, 'shape', '')}") from e

    def K(self, i: int) -> np.ndarray:
        return check_K(self._matrix(self.intrinsics, i, "intrinsics", (3, 3)), f"{self.path} intrinsics[{i}]")

    def pose(self, i: int) -> np.ndarray:
        return check_rigid(self._matrix(self.poses, i, "poses", (4, 4)), f"{self.path} poses[{i}]")


def scene_data_root(root: Path, si: "SceneInfo", data_root: Optional[str] = None) -> Path:
    """Folder the scene's image/depth paths are relative to: ``data_root`` (relative to ROOT or
    absolute) when given, else the first of ROOT, ROOT/train, ROOT/test (LoFTR's layout keeps
    index/ beside train/ and test/) that holds the scene's first image."""
    if data_root:
        return Path(data_root) if Path(data_root).is_absolute() else root / data_root
    first = next((p for p in si.image_paths if p), None)
    if first is not None:
        for cand in (root, root / "train", root / "test"):
            if (cand / first).is_file():
                return cand
    return root


class MegaDepthDataset(PairDataset):
    """MegaDepth pairs with K, T_0to1 and depth.

    Options: ``scene_info`` (see :func:`find_scene_infos`), ``data_root`` (where image/depth paths
    resolve; default: see :func:`scene_data_root`), ``min_overlap``/``max_overlap`` (pair overlap score filter, exclusive
    min like LoFTR), ``max_scale_ratio`` (D2-Net files), ``max_pairs_per_scene`` (deterministic
    subsample with ``seed``), ``load_depth``, ``grayscale``, ``resize_max``.
    """

    format = "megadepth"

    def __init__(self, root: PathLike, scene_info=None, data_root: Optional[str] = None, min_overlap: float = 0.0,
                 max_overlap: float = 1.0, max_scale_ratio: Optional[float] = None,
                 max_pairs_per_scene: Optional[int] = None, seed: int = 0, load_depth: bool = True,
                 grayscale: bool = False, resize_max: Optional[int] = None):
        super().__init__(root, resize_max)
        self.data_root_opt = data_root
        self.load_depth, self.grayscale = load_depth, grayscale
        self.scenes: List[SceneInfo] = []
        for p in find_scene_infos(self.root, scene_info):
            si = SceneInfo(p)
            pairs = [(i, j, ov) for i, j, ov in si.pair_infos
                     if (ov > min_overlap or min_overlap <= 0) and ov <= max_overlap]
            if max_scale_ratio is not None and si.scale_ratio is not None:
                pairs = [(i, j, ov) for i, j, ov in pairs if si.scale_ratio[i, j] <= max_scale_ratio]
            pairs = [(i, j, ov) for i, j, ov in pairs if si.image_paths[i] and si.image_paths[j]]
            if max_pairs_per_scene is not None and len(pairs) > max_pairs_per_scene:
                rng = np.random.default_rng([seed, len(self.scenes)])
                keep = np.sort(rng.choice(len(pairs), max_pairs_per_scene, replace=False))
                pairs = [pairs[k] for k in keep]
            k = len(self.scenes)
            si.data_root = scene_data_root(self.root, si, data_root)
            self.scenes.append(si)
            self.items += [(k, i, j, ov) for i, j, ov in pairs]
        logger.debug("megadepth: %d scenes, %d pairs", len(self.scenes), len(self.items))

    def _names(self, item):
        si = self.scenes[item[0]]
        return si.image_paths[item[1]], si.image_paths[item[2]]

    def _load(self, item):
        k, i, j, ov = item
        si = self.scenes[k]
        out: Dict[str, Any] = {"meta": {"scene": si.path.stem, "overlap": ov, "scene_info": str(si.path)}}
        for n, idx in ((0, i), (1, j)):
            ip = si.data_root / si.image_paths[idx]
            img = load_image(ip, self.grayscale)
            out[f"name{n}"] = si.image_paths[idx]
            out[f"image{n}"] = img
            out[f"K{n}"] = si.K(idx)
            if self.load_depth and si.depth_paths[idx]:
                dp = si.data_root / si.depth_paths[idx]
                depth = read_depth_h5(dp)
                if depth.shape != img.shape[:2]:
                    raise DatasetError(f"{dp}: depth is {depth.shape[1]}x{depth.shape[0]} but its image {ip} is "
                                       f"{img.shape[1]}x{img.shape[0]}; depth must match the image size")
                out[f"depth{n}"] = depth
        out["T_0to1"] = si.pose(j) @ np.linalg.inv(si.pose(i))
        return out


# --------------------------------------------------------------------------- training source

def to_padded_network_sample(sample: Dict[str, Any], size: Tuple[int, int]) -> Dict[str, torch.Tensor]:
    """LoFTR-style: resize keeping the aspect ratio to fit ``size`` = (W, H) (sides floored to /8),
    zero-pad bottom-right; ``mask0/1`` mark the coarse cells holding real pixels, ``valid0/1``
    the real pixels; K/depth adapted by :func:`~fmrt_sfm.datasets.base.to_network_sample`."""
    W, H = size
    fitted = []
    for i in (0, 1):
        h, w = sample[f"image{i}"].shape[:2]
        s = min(W / w, H / h)
        fitted.append((max(8, int(w * s) // 8 * 8), max(8, int(h * s) // 8 * 8)))
    outs = [to_network_sample({"image0": sample[f"image{i}"], "image1": sample[f"image{i}"],
                               **({"K0": sample[f"K{i}"]} if sample.get(f"K{i}") is not None else {}),
                               **({"depth0": sample[f"depth{i}"]} if sample.get(f"depth{i}") is not None else {})},
                              fitted[i]) for i in (0, 1)]
    out: Dict[str, torch.Tensor] = {}
    for i in (0, 1):
        fw, fh = fitted[i]
        o = outs[i]
        img = torch.zeros(1, H, W)
        img[:, :fh, :fw] = o["image0"]
        out[f"image{i}"] = img
        valid = torch.zeros(H, W, dtype=torch.bool)
        valid[:fh, :fw] = True
        out[f"valid{i}"] = valid
        mask = torch.zeros(H // 8, W // 8, dtype=torch.bool)
        mask[:fh // 8, :fw // 8] = True
        out[f"mask{i}"] = mask
        if "K0" in o:
            out[f"K{i}"] = o["K0"]
        if "depth0" in o:
            d = torch.zeros(H, W)
            d[:fh, :fw] = o["depth0"]
            out[f"depth{i}"] = d
    if sample.get("T_0to1") is not None:
        out["T_0to1"] = torch.from_numpy(np.asarray(sample["T_0to1"], np.float64)).float()
    return out


class MegaDepthTraining(torch.utils.data.Dataset):
    """Network-resolution training dicts from MegaDepth pairs: image0/1 (1×H×W), mask0/1 (coarse
    cells), valid0/1 (pixels), depth0/1, K0/1, T_0to1 and ``source: "megadepth"``."""

    def __init__(self, pairs: MegaDepthDataset, size: Tuple[int, int], keep_aspect: bool = True):
        if len(pairs) == 0:
            raise DatasetError(f"{pairs.root}: no MegaDepth pairs after filtering; check min_overlap/max_overlap")
        self.pairs, self.size, self.keep_aspect = pairs, tuple(size), keep_aspect
        self.epoch = 0

    def __len__(self):
        return len(self.pairs)

    def set_epoch(self, epoch: int):
        self.epoch = epoch

    def __getitem__(self, idx: int) -> Dict[str, Any]:
        s = self.pairs[idx]
        net = to_padded_network_sample(s, self.size) if self.keep_aspect else to_network_sample(s, self.size)
        for k in ("depth0", "depth1"):
            if k not in net:
                raise DatasetError(f"{s['meta']['scene_info']}: pair {s['name0']} / {s['name1']} has no depth; "
                                   "MegaDepth training needs depth_paths")
        net["source"] = "megadepth"
        return net


TRAIN_KEYS = {"root", "weight", "scene_info", "data_root", "min_overlap", "max_overlap", "max_scale_ratio",
              "max_pairs_per_scene", "keep_aspect"}


def training_source(spec: Dict[str, Any], cfg, seed: int) -> MegaDepthTraining:
    """Factory for ``TrainConfig.sources["megadepth"] = {"root": ..., "weight": ..., ...}``; other
    keys: scene_info, data_root, min_overlap, max_overlap, max_scale_ratio, max_pairs_per_scene,
    keep_aspect (default True: resize + pad like LoFTR)."""
    unknown = set(spec) - TRAIN_KEYS
    if unknown:
        raise DatasetError(f"training source megadepth: unknown keys {sorted(unknown)}; known: {sorted(TRAIN_KEYS)}")
    if "root" not in spec:
        raise DatasetError("training source megadepth: needs 'root' (the MegaDepth dataset root)")
    opts = {k: spec[k] for k in ("scene_info", "data_root", "min_overlap", "max_overlap", "max_scale_ratio",
                                 "max_pairs_per_scene") if k in spec}
    pairs = MegaDepthDataset(spec["root"], seed=seed, **opts)
    return MegaDepthTraining(pairs, tuple(cfg.size), keep_aspect=spec.get("keep_aspect", True))


# --------------------------------------------------------------------------- check rules

def _rule_scene_infos(root: Path, rep, max_decode=None, scene_info=None, data_root=None, **opts) -> List[Problem]:
    """Every scene-info file loads safely; every referenced image/depth exists; K/poses valid;
    depth shape equals image shape (for up to max_decode images per scene)."""
    out: List[Problem] = []
    try:
        files = find_scene_infos(root, scene_info)
    except DatasetError as e:
        return [problem_of(e)]
    rep.counts["scene_info_files"] = len(files)
    for f in files:
        try:
            si = SceneInfo(f)
        except DatasetError as e:
            out.append(problem_of(e))
            continue
        droot = scene_data_root(root, si, data_root)
        used = sorted({i for p in si.pair_infos for i in p[:2]})
        decoded = 0
        for i in used:
            if not si.image_paths[i]:
                continue
            try:
                si.K(i), si.pose(i)
            except DatasetError as e:
                out.append(Problem(str(f), str(e).split(": ", 1)[1]))
            ip = droot / si.image_paths[i]
            if not ip.is_file():
                out.append(Problem(str(ip), f"missing image (image_paths[{i}] of {f.name})"))
                continue
            dp = droot / si.depth_paths[i] if si.depth_paths[i] else None
            if dp is not None and not dp.is_file():
                out.append(Problem(str(dp), f"missing depth (depth_paths[{i}] of {f.name})"))
                continue
            if dp is not None and (max_decode is None or decoded < max_decode):
                decoded += 1
                try:
                    d = read_depth_h5(dp)
                    img = load_image(ip, grayscale=True)
                    if d.shape != img.shape:
                        out.append(Problem(str(dp), f"depth is {d.shape[1]}x{d.shape[0]}, image {ip.name} is "
                                                    f"{img.shape[1]}x{img.shape[0]}"))
                except DatasetError as e:
                    out.append(problem_of(e))
        rep.decoded["depth"] = rep.decoded.get("depth", 0) + decoded
    return out


RULES = {"megadepth_scene_infos": _rule_scene_infos}
