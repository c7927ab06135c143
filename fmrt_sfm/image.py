"""Image loading and the resize / pad-to-8 preprocessing every matcher shares."""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence, Tuple, Union

import cv2
import numpy as np
import torch

from .errors import UserError

ImageLike = Union[str, Path, np.ndarray, torch.Tensor]

# The one set of image file extensions every reader lists (OpenCV decodes them all; COLMAP's
# reader does not take WebP, which `reconstruct` says in one line).
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".ppm", ".pgm", ".pbm", ".bmp", ".tif", ".tiff", ".webp")


class ImageReadError(UserError, ValueError):
    """An image file is missing, unreadable or corrupt."""


# Smallest image side any matcher here handles (DISK's U-Net halves the image four times).
MIN_IMAGE_SIDE = 32


def check_image_size(path: Union[str, Path], width: int, height: int) -> None:
    """One clear error for an image too small to match."""
    if min(width, height) < MIN_IMAGE_SIDE:
        raise ImageReadError(f"{path}: image is {width}×{height} px; matching needs at least {MIN_IMAGE_SIDE} px "
                             f"on each side — remove it or drop it from the pairs")


def available_memory() -> Optional[int]:
    """Bytes of memory available to a new allocation (Linux MemAvailable; None where unknown)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(need: int, what: str, hint: str) -> None:
    """Refuse work that would need more memory than is available (one line with both figures)."""
    have = available_memory()
    if have is not None and need > 0.8 * have:
        raise UserError(f"{what} needs ≈ {_size(need)} of memory, {_size(have)} are available; {hint}")


def _size(n: float) -> str:
    return f"{n / 2 ** 30:.1f} GiB" if n >= 2 ** 30 else f"{n / 2 ** 20:.0f} MiB"


def decoded_size(path: Union[str, Path]) -> Tuple[int, int]:
    """(W, H) of an image file, decoding it at 1/8 size where the codec allows (a full decode for
    tiny images, which the reduced decoders reject); one clear error if it cannot be decoded."""
    path = Path(path)
    try:
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError as e:
        raise ImageReadError(f"{path}: cannot read image file ({e.strerror}); check its permissions") from e
    img = None
    if data.size:
        try:
            img = cv2.imdecode(data, cv2.IMREAD_REDUCED_GRAYSCALE_8 | cv2.IMREAD_IGNORE_ORIENTATION)
        except cv2.error:
            img = None
        if img is not None and min(img.shape[:2]) * 8 <= 2 * MIN_IMAGE_SIDE:
            img = None  # small: decode fully for the exact size
        if img is not None:
            h, w = img.shape[:2]
            return w * 8, h * 8  # approximate (ceil), only used to see that the image is large enough
        try:
            img = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION)
        except cv2.error:
            img = None
    if img is None:
        raise ImageReadError(f"{path}: cannot decode image (corrupt or unsupported format); remove or replace it, "
                             f"or drop it from the pairs")
    return int(img.shape[1]), int(img.shape[0])


def is_image_file(name: Union[str, Path]) -> bool:
    """An image by the listing rule: a known extension and not a hidden (dot) file."""
    n = Path(name).name
    return not n.startswith(".") and os.path.splitext(n)[1].lower() in IMAGE_EXTENSIONS


def natural_key(s: str):
    """Sort key that orders 2.jpg before 10.jpg."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s)]


def resolves_inside(path: Union[str, Path], roots: Sequence[Union[str, Path]]) -> bool:
    """Whether ``path``, with every symbolic link resolved, lies in one of ``roots`` (resolved too)."""
    real = Path(os.path.realpath(path))
    for r in roots:
        rr = Path(os.path.realpath(r))
        if real == rr or rr in real.parents:
            return True
    return False


def walk_images(root: Union[str, Path], recursive: bool = True, follow_links: bool = False
                ) -> Tuple[List[str], List[Tuple[str, str]]]:
    """(image names relative to ``root`` in natural order, [(name, why)] of the links skipped).

    Hidden files and folders are skipped. A symbolic link (to a file or a folder) is followed only
    where its target lies inside ``root`` (why ``"outside"`` otherwise), unless ``follow_links``.
    Folders are walked once: a link into a folder already being walked (a loop such as
    ``loop -> .``) or already listed through another path is skipped (why ``"loop"``), so every
    image is listed once and a tree with loops ends.
    """
    root = Path(root)
    real_root = Path(os.path.realpath(root))
    names: List[str] = []
    skipped: List[Tuple[str, str]] = []
    seen = set()

    def key(p: Path):
        st = p.stat()
        return st.st_dev, st.st_ino

    stack = [(root, "")]
    while stack:
        d, rel = stack.pop()
        try:
            k = key(d)
        except OSError:
            continue
        if k in seen:
            skipped.append((rel.rstrip("/"), "loop"))
            continue
        seen.add(k)
        try:
            entries = sorted(os.scandir(d), key=lambda e: e.name)
        except OSError:
            continue
        subdirs = []
        for e in entries:
            if e.name.startswith("."):
                continue
            r = f"{rel}{e.name}"
            try:
                if e.is_symlink() and not follow_links and not resolves_inside(e.path, [real_root]):
                    if e.is_dir() or (e.is_file() and is_image_file(e.name)):
                        skipped.append((r, "outside"))
                    continue
                if e.is_dir():  # follows symlinks (inside the root, or all with follow_links)
                    if recursive:
                        subdirs.append((Path(e.path), r + "/"))
                elif e.is_file() and is_image_file(e.name):
                    names.append(r)
            except OSError:  # a dangling or unreadable link
                continue
        stack.extend(reversed(subdirs))
    return sorted(names, key=natural_key), skipped


def read_image(path: Union[str, Path], grayscale: bool = False) -> np.ndarray:
    """Read an image file as uint8 RGB (H×W×3) or gray (H×W); one clear error if it cannot be read."""
    path = Path(path)
    if not path.is_file():
        raise ImageReadError(f"{path}: image file not found")
    data = np.fromfile(str(path), dtype=np.uint8)
    # Always decode colour: the decoders' own grayscale paths (libjpeg's Y channel, libpng's
    # rgb_to_gray) differ from cvtColor by up to 10 levels, and a file must give the same pixels
    # as the RGB array a user reads from it (or gets from read_image).
    img = cv2.imdecode(data, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION) if data.size else None
    if img is None:
        raise ImageReadError(f"{path}: cannot decode image (corrupt or unsupported format); remove or replace it")
    if grayscale:
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return img[:, :, ::-1].copy()


def to_gray_float(image: ImageLike) -> torch.Tensor:
    """Any image (path, H×W / H×W×3 / H×W×4 array, 1×H×W / 3×H×W / B×C×H×W tensor, uint8 or float)
    → 1×1×H×W float32 grayscale in [0, 1]."""
    if isinstance(image, (str, Path)):
        return torch.from_numpy(read_image(image, grayscale=True)).float()[None, None] / 255.0
    if isinstance(image, np.ndarray):
        arr = image
        if arr.dtype.kind == "f" and arr.dtype != np.float32:
            arr = arr.astype(np.float32)  # cvtColor takes 8U, 16U and 32F only (x / 255.0 is float64)
        if arr.ndim == 3 and arr.shape[2] == 4:
            arr = arr[:, :, :3]
        if arr.ndim == 3 and arr.shape[2] == 3:
            arr = cv2.cvtColor(np.ascontiguousarray(arr), cv2.COLOR_RGB2GRAY)
        elif arr.ndim == 3 and arr.shape[2] == 1:
            arr = arr[:, :, 0]
        if arr.ndim != 2:
            raise ValueError(f"unsupported image array shape {image.shape}")
        t = torch.from_numpy(np.ascontiguousarray(arr))
        if arr.dtype == np.uint8:
            t = t.float() / 255.0
        elif arr.dtype == np.uint16:  # 16-bit photos: full range is 65535, not 1
            t = t.float() / 65535.0
        else:
            t = t.float()
        return t[None, None]
    if isinstance(image, torch.Tensor):
        t = image.detach()
        if t.ndim == 2:
            t = t[None, None]
        elif t.ndim == 3:
            t = t[None]
        if t.ndim != 4 or t.shape[0] != 1:
            raise ValueError(f"expected one image (H×W, C×H×W or 1×C×H×W), got shape {tuple(image.shape)}")
        if t.dtype == torch.uint8:
            t = t.float() / 255.0
        t = t.float()
        if t.shape[1] == 4:
            t = t[:, :3]
        if t.shape[1] == 3:
            w = torch.tensor([0.299, 0.587, 0.114], dtype=t.dtype, device=t.device).view(1, 3, 1, 1)
            t = (t * w).sum(1, keepdim=True)
        if t.shape[1] != 1:
            raise ValueError(f"expected 1, 3 or 4 channels, got {t.shape[1]}")
        return t
    raise TypeError(f"unsupported image type {type(image).__name__}")


@dataclass
class Preprocessed:
    image: torch.Tensor  # 1×1×Hp×Wp, padded to multiples of 8
    mask: torch.Tensor  # 1×Hp/8×Wp/8 bool, True on cells that cover real pixels
    scale: torch.Tensor  # 1×2 (sx, sy) = original / resized
    original_size: Tuple[int, int]  # (W, H)
    resized_size: Tuple[int, int]  # (W, H) before padding


def resized_size(w: int, h: int, resize: Optional[int], divisible: int = 8) -> Tuple[int, int]:
    """Longer side to ``resize`` (None/0: keep), floored to a multiple of ``divisible``."""
    if resize:
        s = resize / max(w, h)
        w, h = int(round(w * s)), int(round(h * s))
    return max(divisible, w // divisible * divisible), max(divisible, h // divisible * divisible)


def preprocess(image: ImageLike, resize: Optional[int] = 840, divisible: int = 8,
               pad_to: Optional[Tuple[int, int]] = None) -> Preprocessed:
    """Gray, resize longer side, floor to /8, zero-pad bottom-right (to ``pad_to`` = (W, H) if given)."""
    t = to_gray_float(image)
    h, w = t.shape[-2:]
    nw, nh = resized_size(w, h, resize, divisible)
    if (nw, nh) != (w, h):
        t = torch.nn.functional.interpolate(t, size=(nh, nw), mode="area" if nw < w else "bilinear",
                                            align_corners=None if nw < w else False)
    pw, ph = pad_to if pad_to is not None else (nw, nh)
    if pw % divisible or ph % divisible or pw < nw or ph < nh:
        raise ValueError(f"pad_to {pad_to} must be multiples of {divisible} and ≥ the resized size {(nw, nh)}")
    padded = torch.zeros(1, 1, ph, pw, dtype=t.dtype)
    padded[..., :nh, :nw] = t
    mask = torch.zeros(1, ph // 8, pw // 8, dtype=torch.bool)
    mask[:, : -(-nh // 8), : -(-nw // 8)] = True
    scale = torch.tensor([[w / nw, h / nh]], dtype=torch.float32)
    return Preprocessed(padded, mask, scale, (int(w), int(h)), (nw, nh))
