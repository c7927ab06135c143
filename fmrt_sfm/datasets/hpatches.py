"""Planar-scene readers with exact homographies: HPatches sequences, Oxford affine (e.g. graffiti)
and EVD (Extreme View Dataset).

All three yield pair samples with ``H_0to1`` (3×3, maps image-0 pixels to image-1 pixels at the
stored resolution, normalised so H[2,2] = 1) and no K/T/depth. The benchmark files use the
pixel-index convention (integer pixel = its centre), the same as ours, so H is used unchanged.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import List, Optional, Sequence

from .common import (DatasetError, PairDataset, PathLike, Problem, check_homography, load_image,
                     read_matrix_text)

IMG_EXTS = (".ppm", ".png", ".jpg", ".jpeg", ".pgm")


def _find_image(folder: Path, stem: str) -> Optional[Path]:
    for ext in IMG_EXTS:
        p = folder / f"{stem}{ext}"
        if p.is_file():
            return p
    return None


def read_homography(path: PathLike) -> "np.ndarray":  # noqa: F821
    """3×3 homography text file (whitespace separated), normalised to H[2,2] = 1."""
    H = read_matrix_text(path, (3, 3), what="homography")
    H = check_homography(H, str(path))
    return H / H[2, 2] if abs(H[2, 2]) > 1e-12 else H


def _sample(root: Path, p0: Path, p1: Path, hp: Path, meta: dict, grayscale: bool) -> dict:
    return {"name0": p0.relative_to(root).as_posix(), "name1": p1.relative_to(root).as_posix(),
            "image0": load_image(p0, grayscale), "image1": load_image(p1, grayscale),
            "H_0to1": read_homography(hp), "meta": meta}


class HPatchesDataset(PairDataset):
    """HPatches sequences: ROOT/<seq>/1.ppm … 6.ppm and H_1_2 … H_1_6; pairs (1, k).

    ``meta``: {"scene": seq, "split": "illumination" (i_*) | "viewpoint" (v_*)}.
    """

    format = "hpatches"

    def __init__(self, root: PathLike, sequences: Optional[Sequence[str]] = None, exclude: Sequence[str] = (),
                 grayscale: bool = False, resize_max: Optional[int] = None):
        super().__init__(root, resize_max)
        self.grayscale = grayscale
        seqs = sorted(p for p in self.root.iterdir() if p.is_dir() and re.match(r"[iv]_", p.name))
        if sequences is not None:
            want = set(sequences)
            missing = want - {p.name for p in seqs}
            if missing:
                raise DatasetError(f"{self.root}: sequence(s) {sorted(missing)} not found")
            seqs = [p for p in seqs if p.name in want]
        seqs = [p for p in seqs if p.name not in set(exclude)]
        if not seqs:
            raise DatasetError(f"{self.root}: no HPatches sequence folders (i_* or v_*); point ROOT at "
                               "hpatches-sequences-release/")
        for s in seqs:
            ref = _find_image(s, "1")
            if ref is None:
                raise DatasetError(f"{s / '1.ppm'}: reference image of sequence {s.name} not found")
            for hp in sorted(s.glob("H_1_*")):
                k = hp.name[4:]
                img = _find_image(s, k)
                if img is None:
                    raise DatasetError(f"{s / (k + '.ppm')}: image {k} of sequence {s.name} not found (its {hp.name} exists)")
                self.items.append((ref, img, hp, s.name))

    def _names(self, item):
        return item[0].relative_to(self.root).as_posix(), item[1].relative_to(self.root).as_posix()

    def _load(self, item):
        ref, img, hp, seq = item
        split = "illumination" if seq.startswith("i_") else "viewpoint"
        return _sample(self.root, ref, img, hp, {"scene": seq, "split": split}, self.grayscale)


class OxfordDataset(PairDataset):
    """Oxford affine-covariant sequences (graffiti, wall, …): ROOT/img1.ppm … imgN.ppm and H1toNp
    (image 1 → image N); pairs (1, N) for every H1toNp present."""

    format = "oxford"

    def __init__(self, root: PathLike, grayscale: bool = False, resize_max: Optional[int] = None):
        super().__init__(root, resize_max)
        self.grayscale = grayscale
        ref = _find_image(self.root, "img1")
        if ref is None:
            raise DatasetError(f"{self.root / 'img1.ppm'}: reference image not found")
        hs = sorted(self.root.glob("H1to*p"), key=lambda p: int(re.sub(r"\D", "", p.name[4:]) or 0))
        if not hs:
            raise DatasetError(f"{self.root / 'H1to2p'}: no homography files H1to<N>p found")
        for hp in hs:
            k = hp.name[4:-1]
            img = _find_image(self.root, f"img{k}")
            if img is None:
                raise DatasetError(f"{self.root / f'img{k}.ppm'}: image {k} not found (its {hp.name} exists)")
            self.items.append((ref, img, hp))

    def _names(self, item):
        return item[0].name, item[1].name

    def _load(self, item):
        ref, img, hp = item
        return _sample(self.root, ref, img, hp, {"scene": self.root.name, "split": "viewpoint"}, self.grayscale)


class EVDDataset(PairDataset):
    """Extreme View Dataset: ROOT/1/NAME.png, ROOT/2/NAME.png, ROOT/h/NAME.txt (1 → 2)."""

    format = "evd"

    def __init__(self, root: PathLike, grayscale: bool = False, resize_max: Optional[int] = None):
        super().__init__(root, resize_max)
        self.grayscale = grayscale
        hdir = self.root / "h"
        hs = sorted(hdir.glob("*.txt")) if hdir.is_dir() else []
        if not hs:
            raise DatasetError(f"{hdir}: no homography files h/NAME.txt found")
        for hp in hs:
            p0, p1 = _find_image(self.root / "1", hp.stem), _find_image(self.root / "2", hp.stem)
            for p, d in ((p0, "1"), (p1, "2")):
                if p is None:
                    raise DatasetError(f"{self.root / d / (hp.stem + '.png')}: image not found (h/{hp.name} exists)")
            self.items.append((p0, p1, hp))

    def _names(self, item):
        return item[0].relative_to(self.root).as_posix(), item[1].relative_to(self.root).as_posix()

    def _load(self, item):
        p0, p1, hp = item
        return _sample(self.root, p0, p1, hp, {"scene": hp.stem, "split": "viewpoint"}, self.grayscale)


# --------------------------------------------------------------------------- check rules

def _rule_hpatches(root: Path, rep, max_decode=None, **opts) -> List[Problem]:
    out = []
    for s in sorted(p for p in root.iterdir() if p.is_dir() and re.match(r"[iv]_", p.name)):
        for hp in sorted(s.glob("H_1_*")):
            if _find_image(s, hp.name[4:]) is None:
                out.append(Problem(str(s / f"{hp.name[4:]}.ppm"), f"missing image for {hp.name}"))
        for img in sorted(s.iterdir()):
            if img.suffix.lower() in IMG_EXTS and img.stem != "1" and not (s / f"H_1_{img.stem}").is_file():
                out.append(Problem(str(s / f"H_1_{img.stem}"), f"missing homography for image {img.name}"))
    return out


def _rule_oxford(root: Path, rep, max_decode=None, **opts) -> List[Problem]:
    out = []
    for hp in sorted(root.glob("H1to*p")):
        k = hp.name[4:-1]
        if _find_image(root, f"img{k}") is None:
            out.append(Problem(str(root / f"img{k}.ppm"), f"missing image for {hp.name}"))
    return out


def _rule_evd(root: Path, rep, max_decode=None, **opts) -> List[Problem]:
    out = []
    for hp in sorted((root / "h").glob("*.txt")):
        for d in ("1", "2"):
            if _find_image(root / d, hp.stem) is None:
                out.append(Problem(str(root / d / f"{hp.stem}.png"), f"missing image for h/{hp.name}"))
    return out


RULES = {"hpatches_pairs_complete": _rule_hpatches, "oxford_pairs_complete": _rule_oxford,
         "evd_pairs_complete": _rule_evd}
