"""Format name → reader class. Every reader is a :class:`~fmrt_sfm.datasets.common.PairDataset`:
``len(ds)``, ``ds[i]`` and ``iter(ds)`` give pair samples (schema in fmrt_sfm.datasets.base).

>>> from fmrt_sfm.datasets import open_dataset
>>> ds = open_dataset("hpatches", "/data/hpatches-sequences-release", resize_max=640)
>>> for sample in ds: ...
"""
from __future__ import annotations

import importlib
from typing import Dict, Iterator

from .base import PairSample
from .common import DatasetError, PairDataset, PathLike

READERS: Dict[str, str] = {
    "megadepth": "fmrt_sfm.datasets.megadepth:MegaDepthDataset",
    "scannet": "fmrt_sfm.datasets.scannet:ScanNetDataset",
    "hpatches": "fmrt_sfm.datasets.hpatches:HPatchesDataset",
    "oxford": "fmrt_sfm.datasets.hpatches:OxfordDataset",
    "evd": "fmrt_sfm.datasets.hpatches:EVDDataset",
    "inloc": "fmrt_sfm.datasets.inloc:InLocDataset",
    "colmap": "fmrt_sfm.datasets.colmap:ColmapDataset",
    "folder": "fmrt_sfm.datasets.folder:FolderDataset",
    "7scenes": "fmrt_sfm.datasets.rgbd7scenes:SevenScenesDataset",
    "multiview": "fmrt_sfm.datasets.multiview:MultiViewDataset",
    "multiview_folder": "fmrt_sfm.datasets.sfm_labels:MultiViewFolderDataset",
    "sfm_labels": "fmrt_sfm.datasets.sfm_labels:SfMLabelsDataset",
}


def reader_class(fmt: str):
    if fmt not in READERS:
        raise DatasetError(f"unknown dataset format {fmt!r}; known: {', '.join(sorted(READERS))}")
    mod, cls = READERS[fmt].split(":")
    return getattr(importlib.import_module(mod), cls)


def open_dataset(fmt: str, root: PathLike, **opts) -> PairDataset:
    """Open ``root`` with the reader of ``fmt`` (options: see datasets_spec/<fmt>.json)."""
    cls = reader_class(fmt)
    try:
        return cls(root, **opts)
    except TypeError as e:
        raise DatasetError(f"{fmt} reader: bad option ({e})") from e


def iter_pairs(fmt: str, root: PathLike, **opts) -> Iterator[PairSample]:
    """Iterate the pair samples of a dataset root."""
    return iter(open_dataset(fmt, root, **opts))
