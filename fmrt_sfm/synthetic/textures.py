"""Textures for rendered scenes: crops of real photos plus procedural (tileable) patterns.

Every texture is a :class:`Texture` holding a uint8 RGB image (sides ideally multiples of
2**MIP_LEVELS), plus its mip-map pyramid (2×2 box filter per level) that the renderer
uses to avoid aliasing on distant or slanted surfaces. Procedural textures are periodic, so they
can be tiled (``tileable``); photo crops are not and are mapped once onto a surface.

Photos come from a pool folder (the project's ``$FMRT_SHARED_DATA/photos``). Folders that hold
evaluation images (any path component named ``eval``) are refused: evaluation photos must never
leak into generated training or test data.
"""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Sequence

import cv2
import numpy as np

from ..errors import UserError
from ..image import IMAGE_EXTENSIONS as IMAGE_EXTS
from ..pairs import list_images

MIP_LEVELS = 6


@dataclass
class Texture:
    """A uint8 H×W×3 RGB image and its mip pyramid (``mips[0]`` is the image). Float input is
    taken as [0, 1] and quantised."""

    image: np.ndarray
    tileable: bool
    name: str = ""
    mips: List[np.ndarray] = field(default_factory=list)

    def __post_init__(self):
        img = np.asarray(self.image)
        if img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"texture {self.name!r}: expected H×W×3, got {img.shape}")
        if img.dtype != np.uint8:
            img = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
        self.image = np.ascontiguousarray(img)
        if not self.mips:
            self.mips = build_mips(self.image)

    @property
    def size(self):
        """(width, height) in texels at level 0."""
        return self.image.shape[1], self.image.shape[0]


def build_mips(img: np.ndarray, levels: int = MIP_LEVELS) -> List[np.ndarray]:
    """Level k+1 = 2×2 box average of level k (computed in float, stored uint8)."""
    mips = [img]
    m = img.astype(np.float32)
    for _ in range(levels):
        h, w = m.shape[:2]
        if h < 8 or w < 8 or h % 2 or w % 2:
            break
        m = 0.25 * (m[0::2, 0::2] + m[1::2, 0::2] + m[0::2, 1::2] + m[1::2, 1::2])
        mips.append((m + 0.5).astype(np.uint8))
    return mips


# ---------------------------------------------------------------------------------------------
# photos
def check_photo_root(root: Path) -> Path:
    root = Path(root)
    if not root.is_dir():
        raise UserError(f"{root}: texture photo folder not found; pass --photos DIR with real photos "
                        f"(e.g. $FMRT_SHARED_DATA/photos) or --photos none for procedural textures only")
    parts = {p.lower() for p in root.resolve().parts}
    if "eval" in parts:
        raise UserError(f"{root}: this is an evaluation folder; evaluation images must never be used as "
                        f"textures. Use the training photo pool (photos/ of the shared data)")
    return root


def list_photos(root: Path) -> List[Path]:
    root = check_photo_root(root)
    paths = sorted(root / n for n in list_images(root, allow_empty=True))
    if not paths:
        raise UserError(f"{root}: no images ({', '.join(sorted(IMAGE_EXTS))}) found to cut textures from")
    return paths


class PhotoPool:
    """Lazily decoded photos (RGB uint8, longer side capped at ``max_side``; ``cache`` most
    recently used ones kept in memory)."""

    def __init__(self, paths: Sequence[Path], max_side: int = 1024, cache: int = 24):
        self.paths = list(paths)
        self.max_side = max_side
        self.cache_size = cache
        self._cache: "OrderedDict[int, np.ndarray]" = OrderedDict()

    @classmethod
    def from_folder(cls, root: Path, **kw) -> "PhotoPool":
        return cls(list_photos(root), **kw)

    def __len__(self):
        return len(self.paths)

    def get(self, i: int) -> np.ndarray:
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        p = self.paths[i]
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise UserError(f"{p}: cannot decode this photo; remove it from the texture folder")
        s = self.max_side / max(img.shape[:2])
        if s < 1:
            img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        self._cache[i] = img
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return img

    def crop(self, rng: np.random.Generator, size=(256, 256), min_frac: float = 0.3) -> Texture:
        """A random crop of a random photo with the aspect of ``size`` (W, H), resized to it."""
        i = int(rng.integers(len(self.paths)))
        img = self.get(i)
        h, w = img.shape[:2]
        tw, th = size
        aspect = tw / th
        frac = rng.uniform(min_frac, 1.0)
        ch = min(h, w / aspect) * frac
        cw = ch * aspect
        x0 = rng.uniform(0, max(w - cw, 0))
        y0 = rng.uniform(0, max(h - ch, 0))
        crop = img[int(y0):int(y0 + ch), int(x0):int(x0 + cw)]
        if crop.shape[0] < 4 or crop.shape[1] < 4:
            crop = img
        interp = cv2.INTER_AREA if crop.shape[1] > tw else cv2.INTER_LINEAR
        out = cv2.resize(crop, (tw, th), interpolation=interp)
        lo, hi = np.percentile(out[::4, ::4], [1, 99])
        if hi - lo > 12:  # stretch dim or flat crops to a usable contrast (5 %…95 %)
            lut = np.clip((np.arange(256) - lo) / (hi - lo) * 0.9 + 0.05, 0, 1) * 255 + 0.5
            out = cv2.LUT(out, lut.astype(np.uint8))
        return Texture(out, tileable=False, name=f"photo:{self.paths[i].name}")


# ---------------------------------------------------------------------------------------------
# procedural (all periodic over the texture size, so they tile seamlessly)
def _periodic_noise(rng, h, w, beta: float = 2.0) -> np.ndarray:
    """Periodic fractal noise (power spectrum ∝ 1/f**beta) normalised to [0, 1]."""
    fy = np.fft.fftfreq(h)[:, None] * h
    fx = np.fft.rfftfreq(w)[None, :] * w
    f = np.sqrt(fx ** 2 + fy ** 2)
    f[0, 0] = 1.0
    amp = f ** (-beta / 2)
    spec = amp * (rng.normal(size=amp.shape) + 1j * rng.normal(size=amp.shape))
    spec[0, 0] = 0
    n = np.fft.irfft2(spec, s=(h, w)).astype(np.float32)
    n -= n.min()
    return n / max(float(n.max()), 1e-8)


def _palette(rng, k: int) -> np.ndarray:
    hsv = np.stack([rng.uniform(0, 180, k), rng.uniform(20, 200, k), rng.uniform(60, 240, k)], 1)
    rgb = cv2.cvtColor(hsv.astype(np.uint8)[None], cv2.COLOR_HSV2RGB)[0]
    return rgb.astype(np.float32) / 255.0


def _colorize(gray: np.ndarray, c0, c1) -> np.ndarray:
    return gray[..., None] * (np.asarray(c1) - np.asarray(c0)) + np.asarray(c0)


def noise_texture(rng, size=(256, 256)) -> np.ndarray:
    w, h = size
    c = _palette(rng, 2)
    n = _periodic_noise(rng, h, w, beta=rng.uniform(1.2, 2.6))
    n = np.clip((n - 0.5) * rng.uniform(1.5, 3.0) + 0.5, 0, 1)
    return _colorize(n, c[0], c[1])


def bricks_texture(rng, size=(256, 256)) -> np.ndarray:
    w, h = size
    rows = int(rng.choice([4, 8, 16]))
    cols = int(rng.choice([2, 4, 8]))
    bh, bw = h // rows, w // cols
    mortar = max(1, int(bh * rng.uniform(0.06, 0.15)))
    pal = _palette(rng, 4)
    base = pal[int(rng.integers(3))]
    img = np.empty((h, w, 3), np.float32)
    img[:] = pal[3] * 0.8 + 0.2
    yy, xx = np.mgrid[0:h, 0:w]
    row = yy // bh
    off = (row % 2) * (bw // 2)
    col = ((xx + off) % w) // bw
    brick_id = row * cols + col
    tint = rng.uniform(0.7, 1.2, rows * cols).astype(np.float32)
    inside = ((yy % bh) >= mortar) & (((xx + off) % bw) >= mortar)
    n = _periodic_noise(rng, h, w, beta=1.0)
    bricks = base[None, None] * tint[brick_id][..., None] * (0.8 + 0.4 * n[..., None])
    img[inside] = bricks[inside]
    return np.clip(img, 0, 1)


def tiles_texture(rng, size=(256, 256)) -> np.ndarray:
    w, h = size
    k = int(rng.choice([4, 8]))
    th, tw = h // k, w // k
    pal = _palette(rng, 3)
    yy, xx = np.mgrid[0:h, 0:w]
    checker = ((yy // th + xx // tw) % 2).astype(np.float32)
    img = _colorize(checker, pal[0], pal[1])
    tid = (yy // th) * k + xx // tw
    img *= rng.uniform(0.8, 1.15, k * k).astype(np.float32)[tid][..., None]
    grout = ((yy % th) < 2) | ((xx % tw) < 2)
    img[grout] = pal[2] * 0.6
    n = _periodic_noise(rng, h, w, beta=1.5)
    return np.clip(img * (0.85 + 0.3 * n[..., None]), 0, 1)


def wood_texture(rng, size=(256, 256)) -> np.ndarray:
    w, h = size
    n = _periodic_noise(rng, h, w, beta=2.5)
    yy = np.mgrid[0:h, 0:w][0].astype(np.float32)
    freq = int(rng.integers(6, 20))
    g = 0.5 + 0.5 * np.sin(2 * np.pi * freq * yy / h + 8 * n)
    planks = int(rng.choice([2, 4, 8]))
    xx = np.mgrid[0:h, 0:w][1]
    seams = (xx % (w // planks)) < 2
    c0 = np.array([0.35, 0.2, 0.1]) * rng.uniform(0.7, 1.3)
    c1 = np.array([0.75, 0.55, 0.35]) * rng.uniform(0.8, 1.2)
    img = _colorize(g.astype(np.float32), c0, c1)
    img[seams] *= 0.4
    return np.clip(img, 0, 1).astype(np.float32)


def blobs_texture(rng, size=(256, 256)) -> np.ndarray:
    """Random discs, rectangles and lines (drawn with wrap-around so the texture tiles)."""
    w, h = size
    pal = _palette(rng, 6)
    img = np.empty((h * 3, w * 3, 3), np.float32)
    img[:] = pal[0]
    shapes = []
    for _ in range(int(rng.integers(20, 60))):
        kind = int(rng.integers(3))
        x, y = rng.uniform(0, w), rng.uniform(0, h)
        col = tuple(float(c) for c in pal[int(rng.integers(1, 6))])
        shapes.append((kind, x, y, col, rng.uniform(4, w / 6), rng.uniform(4, h / 6), rng.uniform(0, 180)))
    for kind, x, y, col, a, b, ang in shapes:
        for dx in (0, w, 2 * w):
            for dy in (0, h, 2 * h):
                c = (int(x + dx), int(y + dy))
                if kind == 0:
                    cv2.ellipse(img, c, (int(a), int(b)), ang, 0, 360, col, -1, cv2.LINE_AA)
                elif kind == 1:
                    box = cv2.boxPoints(((c[0], c[1]), (a * 2, b), ang)).astype(np.int32)
                    cv2.fillConvexPoly(img, box, col, cv2.LINE_AA)
                else:
                    e = (int(c[0] + a * 2 * math.cos(math.radians(ang))), int(c[1] + a * 2 * math.sin(math.radians(ang))))
                    cv2.line(img, c, e, col, max(1, int(b / 6)), cv2.LINE_AA)
    return np.ascontiguousarray(img[h:2 * h, w:2 * w])


def windows_texture(rng, size=(256, 256)) -> np.ndarray:
    """A façade: wall colour with a periodic grid of framed windows."""
    w, h = size
    pal = _palette(rng, 3)
    rows, cols = int(rng.choice([2, 4])), int(rng.choice([2, 4]))
    ch, cw = h // rows, w // cols
    n = _periodic_noise(rng, h, w, beta=1.8)
    img = _colorize(n * 0.3 + 0.7, pal[0] * 0.6, pal[0]).astype(np.float32)
    mx, my = rng.uniform(0.2, 0.35) * cw, rng.uniform(0.15, 0.3) * ch
    glass = np.array([0.15, 0.2, 0.3]) * rng.uniform(0.5, 1.5)
    for r in range(rows):
        for c in range(cols):
            x0, y0 = int(c * cw + mx), int(r * ch + my)
            x1, y1 = int((c + 1) * cw - mx), int((r + 1) * ch - my * 0.6)
            cv2.rectangle(img, (x0 - 3, y0 - 3), (x1 + 3, y1 + 3), tuple(float(v) for v in pal[1]), -1)
            g = glass * rng.uniform(0.6, 1.6)
            cv2.rectangle(img, (x0, y0), (x1, y1), tuple(float(v) for v in np.clip(g, 0, 1)), -1)
            xm = (x0 + x1) // 2
            cv2.line(img, (xm, y0), (xm, y1), tuple(float(v) for v in pal[1]), 2)
            if rng.random() < 0.3:  # a lit window
                cv2.rectangle(img, (x0, y0), (xm - 1, y1), (0.9, 0.8, 0.5), -1)
    return np.clip(img, 0, 1)


def asphalt_texture(rng, size=(256, 256)) -> np.ndarray:
    w, h = size
    n1 = _periodic_noise(rng, h, w, beta=0.6)
    n2 = _periodic_noise(rng, h, w, beta=2.2)
    g = 0.25 + 0.25 * n1 * n2 + 0.15 * n2
    tint = rng.uniform(0.9, 1.1, 3)
    img = np.repeat(g[..., None], 3, 2) * tint
    for _ in range(int(rng.integers(2, 8))):  # cracks / stains
        p = rng.uniform(0, [w, h])
        pts = [p]
        for _ in range(6):
            p = p + rng.normal(0, 10, 2)
            pts.append(p)
        pts = (np.array(pts) % [w, h]).astype(np.int32)
        cv2.polylines(img, [pts], False, (0.08, 0.08, 0.08), 1, cv2.LINE_AA)
    return np.clip(img, 0, 1).astype(np.float32)


PROCEDURAL = {
    "noise": noise_texture,
    "bricks": bricks_texture,
    "tiles": tiles_texture,
    "wood": wood_texture,
    "blobs": blobs_texture,
    "windows": windows_texture,
    "asphalt": asphalt_texture,
}


def procedural(kind: str, rng: np.random.Generator, size=(256, 256)) -> Texture:
    if kind not in PROCEDURAL:
        raise KeyError(f"unknown procedural texture {kind!r}; available: {sorted(PROCEDURAL)}")
    return Texture(PROCEDURAL[kind](rng, size).astype(np.float32), tileable=True, name=kind)


def flat_texture(color, size=(16, 16)) -> Texture:
    """A textureless surface of one colour (for deliberately unmatchable views)."""
    w, h = size
    img = np.empty((h, w, 3), np.float32)
    img[:] = np.asarray(color, np.float32)
    return Texture(img, tileable=True, name="flat")


class TextureFactory:
    """Draws textures for scene parts: photo crops (when a pool is given) or procedural ones."""

    def __init__(self, photos: Optional[PhotoPool] = None, photo_share: float = 0.5, size: int = 256):
        self.photos = photos if photos is not None and len(photos) else None
        self.photo_share = photo_share if self.photos else 0.0
        self.size = size

    def draw(self, rng, kinds: Sequence[str] = ("noise", "bricks", "tiles", "wood", "blobs"),
             photo: Optional[bool] = None, aspect: float = 1.0, px: Optional[int] = None,
             min_frac: float = 0.3) -> Texture:
        """``aspect`` = width/height of the surface (photo crops follow it, up to 4:1); ``px`` =
        longer side of a photo crop in texels (default 2·size); ``min_frac`` = smallest crop
        as a share of the photo."""
        use_photo = (rng.random() < self.photo_share) if photo is None else (photo and self.photos is not None)
        if use_photo:
            a = float(np.clip(aspect, 0.25, 4.0))
            s = _mult(px) if px else self.size * 2
            if a >= 1:
                size = (s, _mult(s / a))
            else:
                size = (_mult(s * a), s)
            return self.photos.crop(rng, size, min_frac=min_frac)
        return procedural(str(rng.choice(list(kinds))), rng, (self.size, self.size))


def _mult(x: float, m: int = 2 ** MIP_LEVELS) -> int:
    return max(m, int(round(x / m)) * m)
