"""A fixed-seed, HPatches-style homography set made from the *evaluation* photos of the shared data.

The real homography pairs we may use are few (Oxford graffiti) or extreme (EVD), so this builds a
larger, reproducible set in the spirit of HPatches (Balntas et al. 2017): sequences of one
reference image and five targets of increasing difficulty, split into

* ``i_*`` **illumination** sequences — same geometry (H = identity), photometric change only:
  gain, gamma, colour cast, a smooth illumination field (gradient + light spot), sensor noise,
  slight blur;
* ``v_*`` **viewpoint** sequences — a random homography (rotation, anisotropic scale, perspective
  corner jitter growing with the index 2..6) with only mild photometric jitter.

The ``rotation-scale`` variant (evaluate's ``hpatches-rs`` dataset) makes every sequence an
``r_*`` sequence of strong in-plane rotation and scale change: target k = 2..6 is rotated by
±(18·(k−2) … 18·(k−1))° (up to ±90°) and scaled by up to 2^(±(k−1)/5) (0.5–2×), with light
perspective jitter and mild photometric change — the changes real photo pairs have and that
HPatches' viewpoint sequences rarely reach.

Sources are the eval/ photographs only (never the training pool ``photos/``): eval/scannet/images,
eval/multiview/sceaux, eval/rgbd/7scenes_stairs colour frames. ``sources="validation"`` builds the
same kind of set from the photos of the declared *validation* scenes of train_multiview/
(fmrt_sfm.datasets.sfm_labels.VALIDATION_SCENES) instead: the set designs are chosen on, never a
test set. Each source photo becomes one
sequence; the reference is the central 80 % crop of the source (resized to a longer side of at
most 1000 px), and targets are rendered from the *whole* source so that moderate warps keep image
content up to the borders (regions warped from outside the source are black, as in any warp).

Everything is a pure function of (source photo, seed, sequence index): the same seed gives
bit-identical images and homographies on every machine with the same OpenCV build, and
:data:`GENERATOR_VERSION` is bumped whenever the recipe changes.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Tuple

import cv2
import numpy as np

from ..errors import UserError
from ..image import read_image

GENERATOR_VERSION = 1
DEFAULT_SEED = 0
SOURCE_GLOBS = (
    "eval/scannet/images/*.jpg",
    "eval/multiview/sceaux/*.JPG",
    "eval/rgbd/7scenes_stairs/seq-*/*.color.jpg",
)
SOURCE_MAX_SIDE = 1000
CROP = 0.8  # reference = central CROP × source
TARGETS = (2, 3, 4, 5, 6)  # HPatches names: 1 = reference, 2..6 = targets of growing difficulty


@dataclass(frozen=True)
class Sequence:
    name: str  # e.g. "v_scannet_scene0711_00_frame-001680"
    split: str  # "illumination" | "viewpoint"
    source: str  # path relative to the shared-data root
    seed: int  # per-sequence seed


SOURCE_SETS = ("eval", "validation")


def source_globs(sources: str = "eval") -> Tuple[str, ...]:
    if sources not in SOURCE_SETS:
        raise UserError(f"hpatches-synth sources must be one of {', '.join(SOURCE_SETS)}, got {sources!r}")
    if sources == "eval":
        return SOURCE_GLOBS
    from ..datasets.sfm_labels import VALIDATION_SCENES

    return tuple(f"train_multiview/{s}/images/*.jpg" for s in VALIDATION_SCENES)


def find_sources(root: Path, sources: str = "eval") -> List[str]:
    """Relative paths (sorted) of the photos used as sources; error if none are there."""
    root = Path(root)
    globs = source_globs(sources)
    out: List[str] = []
    for g in globs:
        out += sorted(str(p.relative_to(root).as_posix()) for p in root.glob(g))
    if not out:
        raise UserError(f"{root}: no {sources} photos found for hpatches-synth (expected e.g. "
                        f"{root / globs[0]}); pass the shared data folder (the one holding eval/)")
    if any(s.startswith("photos/") for s in out):  # never the training pool
        raise AssertionError("hpatches-synth must not use training photos")
    return out


def _short_name(rel: str) -> str:
    p = Path(rel)
    if rel.startswith("eval/scannet/"):
        return "scannet_" + p.stem
    if rel.startswith("eval/multiview/sceaux/"):
        return "sceaux_" + p.stem
    if rel.startswith("eval/rgbd/"):
        return "7scenes_" + p.parent.name + "_" + p.name.split(".")[0]
    if rel.startswith("train_multiview/"):
        return p.parent.parent.name + "_" + p.stem.replace(".", "_")
    return p.stem


def _int_seed(*parts) -> int:
    h = hashlib.sha256("|".join(str(x) for x in parts).encode()).digest()
    return int.from_bytes(h[:8], "little")


VARIANTS = ("hpatches", "rotation-scale")


def plan(root: Path, seed: int = DEFAULT_SEED, max_sequences: Optional[int] = None,
         variant: str = "hpatches", sources: str = "eval") -> List[Sequence]:
    """The sequence list: sources shuffled by ``seed``, splits alternating illumination /
    viewpoint in that order (so any prefix is balanced), truncated to ``max_sequences``; the
    ``rotation-scale`` variant has only rotation-scale sequences."""
    if variant not in VARIANTS:
        raise UserError(f"hpatches-synth variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
    source_set, sources = sources, find_sources(root, sources)
    order = np.random.default_rng(_int_seed("order", seed, GENERATOR_VERSION,
                                            *([source_set] if source_set != "eval" else []))).permutation(len(sources))
    seqs = []
    for rank, i in enumerate(order):
        split = "illumination" if rank % 2 == 0 else "viewpoint"
        if variant == "rotation-scale":
            split = "rotation-scale"
        rel = sources[i]
        seqs.append(Sequence(f"{split[0]}_{_short_name(rel)}", split, rel,
                             _int_seed("seq", seed, GENERATOR_VERSION, rel, *([variant] if variant != "hpatches"
                                                                               else []))))
    return seqs[:max_sequences] if max_sequences else seqs


# ---------------------------------------------------------------------------------------------
# geometry and photometry
# ---------------------------------------------------------------------------------------------
def _translation(tx: float, ty: float) -> np.ndarray:
    return np.array([[1, 0, tx], [0, 1, ty], [0, 0, 1]], np.float64)


def random_viewpoint_homography(rng: np.random.Generator, size: Tuple[int, int], level: int) -> np.ndarray:
    """H (reference → target) for difficulty ``level`` 1..5 about the image centre: rotation up to
    ±6·level°, scale in 1 ± 0.07·level (anisotropy ±3 %), corner jitter up to 3.5·level % of the
    shorter side, and a small shift. Always orientation-preserving with a convex image quad."""
    w, h = size
    c = np.array([(w - 1) / 2, (h - 1) / 2])
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
    for _ in range(100):
        ang = np.deg2rad(rng.uniform(-6, 6) * level)
        s = np.exp(rng.uniform(-1, 1) * np.log1p(0.07 * level))
        an = 1 + rng.uniform(-0.03, 0.03)
        A = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]]) @ np.diag([s * an, s / an])
        jitter = rng.uniform(-1, 1, (4, 2)) * 0.035 * level * min(w, h)
        shift = rng.uniform(-1, 1, 2) * 0.02 * level * min(w, h)
        dst = (corners - c) @ A.T + c + jitter + shift
        H = cv2.getPerspectiveTransform(corners.astype(np.float32), dst.astype(np.float32)).astype(np.float64)
        # convex, same orientation as the source quad, no point of the image near the horizon
        e = [dst[(k + 1) % 4] - dst[k] for k in range(4)]
        cross = [e[k][0] * e[(k + 1) % 4][1] - e[k][1] * e[(k + 1) % 4][0] for k in range(4)]
        den = (np.concatenate([corners, np.ones((4, 1))], 1) @ H.T)[:, 2]
        if all(x > 0 for x in cross) and np.all(den > 0.3):
            return H / H[2, 2]
    raise RuntimeError("could not draw a valid homography")  # pragma: no cover - 100 draws always suffice


def rotation_scale_homography(rng: np.random.Generator, size: Tuple[int, int], level: int) -> np.ndarray:
    """H for rotation-scale level 1..5 about the image centre: |rotation| in [18·(level−1), 18·level]°
    (random sign), scale 2^(±u·level/5) with u ∈ [0.5, 1], corner jitter ≤ 2 % of the shorter side."""
    w, h = size
    c = np.array([(w - 1) / 2, (h - 1) / 2])
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
    ang = np.deg2rad(rng.choice([-1, 1]) * rng.uniform(18 * (level - 1), 18 * level))
    s = 2.0 ** (rng.choice([-1, 1]) * rng.uniform(0.5, 1.0) * level / 5)
    A = s * np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    dst = (corners - c) @ A.T + c + rng.uniform(-1, 1, (4, 2)) * 0.02 * min(w, h)
    H = cv2.getPerspectiveTransform(corners.astype(np.float32), dst.astype(np.float32)).astype(np.float64)
    return H / H[2, 2]


def photometric(img: np.ndarray, rng: np.random.Generator, strength: float) -> np.ndarray:
    """Illumination change of ``strength`` in [0, 1] (1 = the hardest HPatches-like change)."""
    f = img.astype(np.float32) / 255.0
    h, w = f.shape[:2]
    gain = np.exp(rng.uniform(-1, 1) * 0.9 * strength)  # up to ×2.5 / ×0.4
    gamma = np.exp(rng.uniform(-1, 1) * 0.7 * strength)
    cast = 1 + rng.uniform(-1, 1, 3) * 0.2 * strength
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    d = rng.normal(size=2)
    d /= np.linalg.norm(d) + 1e-9
    grad = ((xx / w - 0.5) * d[0] + (yy / h - 0.5) * d[1]) * 1.2 * strength
    cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0.2, 0.5) * max(w, h)
    spot = rng.uniform(-1, 1) * 0.8 * strength * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * r * r))
    field = np.exp(grad + spot)[..., None]
    f = np.clip(f, 0, 1) ** gamma * gain * cast[None, None] * field
    sigma = 0.5 + 1.5 * strength * rng.uniform()
    if sigma > 0.6:
        f = cv2.GaussianBlur(f, (0, 0), sigma - 0.5)
    f = f + rng.normal(0, (1 + 6 * strength * rng.uniform()) / 255.0, f.shape).astype(np.float32)
    return (np.clip(f, 0, 1) * 255 + 0.5).astype(np.uint8)


def _load_source(root: Path, rel: str) -> np.ndarray:
    img = read_image(Path(root) / rel)
    h, w = img.shape[:2]
    s = min(1.0, SOURCE_MAX_SIDE / max(w, h))
    if s < 1:
        img = cv2.resize(img, (int(round(w * s)), int(round(h * s))), interpolation=cv2.INTER_AREA)
    return img


def render_sequence(root: Path, seq: Sequence) -> Tuple[np.ndarray, List[Tuple[np.ndarray, np.ndarray]]]:
    """(reference image, [(target image, H_1toK), ...] for K = 2..6) of one sequence."""
    src = _load_source(root, seq.source)
    sh, sw = src.shape[:2]
    w, h = int(sw * CROP) // 8 * 8, int(sh * CROP) // 8 * 8
    ox, oy = (sw - w) // 2, (sh - h) // 2
    ref = np.ascontiguousarray(src[oy:oy + h, ox:ox + w])
    rng = np.random.default_rng(seq.seed)
    targets = []
    for level in range(1, len(TARGETS) + 1):
        if seq.split == "illumination":
            H = np.eye(3)
            tgt = photometric(ref, rng, strength=0.2 * level)
        else:
            H = (rotation_scale_homography if seq.split == "rotation-scale" else random_viewpoint_homography)(
                rng, (w, h), level)
            # target pixel q shows source pixel offset + H⁻¹ q
            M = _translation(ox, oy) @ np.linalg.inv(H)
            tgt = cv2.warpPerspective(src, M, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                      borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            tgt = photometric(tgt, rng, strength=0.15)
        targets.append((tgt, H))
    return ref, targets


def iter_pairs(root: Path, seed: int = DEFAULT_SEED, max_sequences: Optional[int] = None
               ) -> Iterator[Dict]:
    """Pair samples (fmrt_sfm.datasets.base schema) of the synthetic set: per sequence the five
    pairs 1→2 … 1→6, with ``H_0to1`` and ``meta`` = {format, scene, split, source, seed, version}."""
    yield from HPatchesSynthDataset(root, seed, max_sequences)


def count_pairs(root: Path, seed: int = DEFAULT_SEED, max_sequences: Optional[int] = None) -> int:
    return len(plan(root, seed, max_sequences)) * len(TARGETS)


class HPatchesSynthDataset:
    """The synthetic set as a random-access reader (``len``, ``ds[i]``, ``iter``, ``names()``), the
    same interface as the fmrt_sfm.datasets readers. ``root`` is the shared-data root (the folder
    holding ``eval/``). The last rendered sequence is cached, so iterating in order renders each
    sequence once."""

    format = "hpatches-synth"

    def __init__(self, root, seed: int = DEFAULT_SEED, max_sequences: Optional[int] = None,
                 variant: str = "hpatches", sources: str = "eval"):
        self.root = Path(root)
        if not self.root.is_dir():
            raise UserError(f"{self.root}: hpatches-synth root is not a directory; pass the shared data "
                            "folder, the one that holds eval/ (e.g. $FMRT_SHARED_DATA)")
        self.seed = seed
        self.variant = variant
        self.sources = sources
        if variant == "rotation-scale":
            self.format = "hpatches-rs"
        self.sequences = plan(self.root, seed, max_sequences, variant, sources)
        self.items = [(s, k) for s in self.sequences for k in TARGETS]
        self._cache: Tuple[Optional[str], object] = (None, None)

    def __len__(self) -> int:
        return len(self.items)

    def names(self) -> List[Tuple[str, str]]:
        return [(f"{s.name}/1.png", f"{s.name}/{k}.png") for s, k in self.items]

    def __getitem__(self, i: int) -> Dict:
        if not -len(self.items) <= i < len(self.items):
            raise IndexError(i)
        seq, k = self.items[i]
        if self._cache[0] != seq.name:
            self._cache = (seq.name, render_sequence(self.root, seq))
        ref, targets = self._cache[1]
        tgt, H = targets[TARGETS.index(k)]
        return {"name0": f"{seq.name}/1.png", "name1": f"{seq.name}/{k}.png", "image0": ref, "image1": tgt,
                "H_0to1": H.copy(),
                "meta": {"format": self.format, "scene": seq.name, "split": seq.split, "source": seq.source,
                         "seed": self.seed, "version": GENERATOR_VERSION, "variant": self.variant,
                         "sources": self.sources}}

    def __iter__(self) -> Iterator[Dict]:
        for i in range(len(self)):
            yield self[i]


def write_hpatches_layout(root: Path, out: Path, seed: int = DEFAULT_SEED,
                          max_sequences: Optional[int] = None, overwrite: bool = False) -> Path:
    """Write the set in HPatches' folder layout (``<seq>/1.png … 6.png``, ``<seq>/H_1_K`` text) so
    that other tools can read it. Refuses to overwrite an existing non-empty folder."""
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise UserError(f"{out}: output folder exists and is not empty; pass --overwrite or choose another")
    for seq in plan(root, seed, max_sequences):
        ref, targets = render_sequence(root, seq)
        d = out / seq.name
        d.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(d / "1.png"), ref[:, :, ::-1])
        for k, (tgt, H) in zip(TARGETS, targets):
            cv2.imwrite(str(d / f"{k}.png"), tgt[:, :, ::-1])
            np.savetxt(d / f"H_1_{k}", H, fmt="%.10e")
    return out
