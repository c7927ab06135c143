"""Training data sources and their mixture (``TrainConfig.sources``)."""
from __future__ import annotations

import zlib
from pathlib import Path
from typing import Any, Callable, Dict, List

import numpy as np
import torch

from ..datasets.folder import split_photos  # noqa: F401 (re-exported)
from .homographic import HomographicPairs


def photo_root(spec: Dict[str, Any], data=None) -> Path:
    """The homographic source's photo folder: its ``root``, else DATA/photos with DATA the shared
    data folder (``data``, the command's --data, else $FMRT_SHARED_DATA; fmrt_sfm.io.paths)."""
    if spec.get("root") is not None:
        return Path(spec["root"])
    from ..io.paths import require_data_dir

    return require_data_dir(data, "the homographic training source without a 'root'") / "photos"


def _homographic(spec: Dict[str, Any], cfg, seed: int):
    train, _ = split_photos(photo_root(spec))
    return HomographicPairs(train, size=tuple(cfg.size), length=cfg.epoch_steps * cfg.batch_size, seed=seed,
                            max_angle=spec.get("max_angle", 45.0),
                            photometric_strength=spec.get("photometric", 1.0))


def _sfm_labels(spec: Dict[str, Any], cfg, seed: int):
    from .real_pairs import SfMLabelPairs

    return SfMLabelPairs(Path(spec["labels"]), Path(spec["images"]), size=tuple(cfg.size),
                         length=cfg.epoch_steps * cfg.batch_size, seed=seed, split=spec.get("split", "train"),
                         scenes=spec.get("scenes"), min_overlap=spec.get("min_overlap", 0.1),
                         max_overlap=spec.get("max_overlap", 1.0), max_angle=spec.get("max_angle", 30.0),
                         scale_range=tuple(spec.get("scale_range", (0.7, 1.4))),
                         zoom_range=tuple(spec.get("zoom_range", (1.0, 2.4))),
                         photometric_strength=spec.get("photometric", 1.0))


def _lazy(target: str) -> Callable:
    """A factory that lives in a lower layer (datasets/, synthetic/), imported when first used;
    those modules never import training/."""
    def factory(spec, cfg, seed):
        import importlib

        mod, fn = target.split(":")
        return getattr(importlib.import_module(mod), fn)(spec, cfg, seed)

    factory.target = target
    return factory


# every training source, registered here (explicitly: no registration by import side effect)
SOURCES: Dict[str, Callable] = {
    "homographic": _homographic,
    "sfm_labels": _sfm_labels,
    "rendered": _lazy("fmrt_sfm.synthetic.source:training_source"),
    "megadepth": _lazy("fmrt_sfm.datasets.megadepth:training_source"),
}


def register_source(name: str, factory: Callable) -> None:
    """Add a data source: ``factory(spec, train_cfg, seed) -> torch Dataset`` of pair dicts."""
    SOURCES[name] = factory


class MixedPairs(torch.utils.data.Dataset):
    """Index i draws its source by weight (deterministically from seed, epoch, i // group).

    ``group`` = the batch size, so that every batch comes from one source (sources carry
    different ground-truth keys: homographies or depth + pose).
    """

    def __init__(self, datasets: List[torch.utils.data.Dataset], weights: List[float], length: int, seed: int,
                 group: int = 1):
        self.datasets = datasets
        w = np.asarray(weights, np.float64)
        self.p = w / w.sum()
        self.length = length
        self.seed = seed
        self.group = max(1, group)
        self.epoch = 0

    def __len__(self):
        return self.length

    def set_epoch(self, epoch: int):
        self.epoch = epoch
        for d in self.datasets:
            if hasattr(d, "set_epoch"):
                d.set_epoch(epoch)

    def __getitem__(self, i):
        if len(self.datasets) == 1:
            d = self.datasets[0]
            return d[i % len(d)]
        k = int(np.random.default_rng([self.seed, self.epoch, i // self.group, 7]).choice(len(self.datasets), p=self.p))
        d = self.datasets[k]
        return d[int(np.random.default_rng([self.seed, self.epoch, i, 11]).integers(len(d)))]


def source_kind(name: str) -> str:
    """``sources`` keys are a kind (``sfm_labels``) or ``KIND:TAG`` for a further source of that
    kind, e.g. a second label set: ``{"sfm_labels": {...}, "sfm_labels:photo_pool": {...}}``."""
    return name.split(":", 1)[0]


def build_sources(cfg, rank: int = 0, world: int = 1) -> MixedPairs:
    seed = cfg.seed * 1000 + rank  # every rank sees different pairs
    dsets, weights = [], []
    for name, spec in cfg.sources.items():
        kind = source_kind(name)
        if kind not in SOURCES:
            raise KeyError(f"unknown training source {name!r}; available: {sorted(SOURCES)} "
                           f"(a second source of one kind is named KIND:TAG, e.g. sfm_labels:photo_pool)")
        if spec.get("weight", 1.0) <= 0:
            continue
        # a tagged source draws its own pairs (the untagged ones keep the seeds earlier runs had)
        dsets.append(SOURCES[kind](spec, cfg, seed if kind == name else seed + zlib.crc32(name.encode()) % 100003))
        weights.append(float(spec.get("weight", 1.0)))
    if not dsets:
        raise ValueError("no training source with positive weight")
    return MixedPairs(dsets, weights, cfg.epoch_steps * cfg.batch_size, seed, group=cfg.batch_size)


def validation_batches(cfg) -> List[Dict[str, Any]]:
    """Fixed held-aside pairs: homographic pairs from the validation photos (never trained on)."""
    from .collate import collate

    spec = cfg.sources.get("homographic")
    if spec is None:
        return []
    _, val = split_photos(photo_root(spec))
    if not val:
        return []
    ds = HomographicPairs(val, size=tuple(cfg.size), length=cfg.val_pairs, seed=12345)
    items = [ds[i] for i in range(cfg.val_pairs)]
    bs = max(1, cfg.batch_size)
    return [collate(items[i:i + bs]) for i in range(0, len(items), bs)]
