"""Plain image folder: images only, no ground truth (pairs for matching / reconstruction).

ROOT holds images (recursively; names are POSIX paths relative to ROOT, as in hloc). Pairs:
"sequential" (each image with the next ``window``; default window 1), "all", or a pairs file.
"""
from __future__ import annotations

import zlib
from pathlib import Path
from typing import List, Optional, Tuple

from ..pairs import list_images
from .common import DatasetError, PairDataset, PathLike, Problem, load_image, pair_indices, read_pairs_file


def split_photos(root: PathLike, val_fraction: float = 0.1) -> Tuple[List[Path], List[Path]]:
    """Deterministic (train, validation) split of a photo pool by a hash of the file name (the
    homographic and rendered training sources share it, so validation photos stay unseen)."""
    photos = [Path(root) / n for n in list_images(root, allow_empty=True)]
    if not photos:
        raise DatasetError(f"{root}: no photos found for the training sources")
    val = [p for p in photos if zlib.crc32(p.name.encode()) % 1000 < val_fraction * 1000]
    train = [p for p in photos if p not in val]
    return train, val


class FolderDataset(PairDataset):
    format = "folder"

    def __init__(self, root: PathLike, pairs: str = "sequential", window: int = 1, recursive: bool = True,
                 grayscale: bool = False, resize_max: Optional[int] = None):
        super().__init__(root, resize_max)
        self.grayscale = grayscale
        self.images = list_images(self.root, recursive=recursive, allow_empty=True)
        if not self.images:
            raise DatasetError(f"{self.root}: no images (.jpg, .png, .ppm, …) found")
        if pairs in ("all", "sequential"):
            self.items = [(self.images[i], self.images[j]) for i, j in pair_indices(len(self.images), pairs, window)]
        else:
            p = Path(pairs) if Path(pairs).is_absolute() else self.root / pairs
            known = set(self.images)
            for a, b in read_pairs_file(p):
                for n in (a, b):
                    if n not in known:
                        raise DatasetError(f"{p}: image {n!r} not found under {self.root}")
                self.items.append((a, b))

    def _load(self, item):
        a, b = item
        return {"name0": a, "name1": b, "image0": load_image(self.root / a, self.grayscale),
                "image1": load_image(self.root / b, self.grayscale), "meta": {"scene": self.root.name}}


def _rule_pairs(root: Path, rep, max_decode=None, pairs: str = "sequential", **opts) -> List[Problem]:
    if pairs in ("all", "sequential"):
        return []
    p = Path(pairs) if Path(pairs).is_absolute() else root / pairs
    try:
        lst = read_pairs_file(p)
    except DatasetError as e:
        return [Problem(str(p), str(e).split(": ", 1)[-1])]
    return [Problem(str(root / n), f"image named in {p.name} not found") for a, b in lst for n in (a, b)
            if not (root / n).is_file()]


RULES = {"folder_pairs_exist": _rule_pairs}
