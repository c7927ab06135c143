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
from .memory import available_memory, check_memory  # noqa: F401 (re-exported)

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


def header_size(path: Union[str, Path]) -> Optional[Tuple[int, int]]:
    """(W, H) from an image file's header alone (JPEG, PNG, BMP, PNM, TIFF, WebP), reading a few
    KiB; None when the format is not one of these or the header cannot be parsed. The decoders
    allocate by these numbers, so they are what a memory check must look at before decoding."""
    import struct

    try:
        with open(path, "rb") as f:
            head = f.read(32)
            if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
                return struct.unpack(">II", head[16:24])
            if head[:2] == b"BM" and len(head) >= 26:
                w, h = struct.unpack("<ii", head[18:26])
                return abs(w), abs(h)
            if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
                f.seek(12)
                chunk = f.read(30)
                kind = chunk[:4]
                if kind == b"VP8X":
                    return (1 + int.from_bytes(chunk[12:15], "little"), 1 + int.from_bytes(chunk[15:18], "little"))
                if kind == b"VP8L":
                    b = int.from_bytes(chunk[9:13], "little")
                    return (b & 0x3FFF) + 1, ((b >> 14) & 0x3FFF) + 1
                if kind == b"VP8 ":
                    w, h = struct.unpack("<HH", chunk[14:18])
                    return w & 0x3FFF, h & 0x3FFF
                return None
            if head[:2] in (b"II", b"MM") and head[2:4] in (b"*\x00", b"\x00*"):
                return _tiff_size(f, "<" if head[:2] == b"II" else ">")
            if head[:1] == b"P" and head[1:2] in b"123456" and len(head) > 2:
                f.seek(2)
                return _pnm_size(f.read(4096))
            if head[:2] == b"\xff\xd8":
                return _jpeg_size(f)
    except (OSError, struct.error, ValueError):
        return None
    return None


def _jpeg_size(f) -> Optional[Tuple[int, int]]:
    import struct

    f.seek(2)
    for _ in range(10000):  # segments before the frame header (APPn, DQT, ...)
        b = f.read(1)
        while b == b"\xff":
            b = f.read(1)
        if not b:
            return None
        marker = b[0]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            continue
        seg = f.read(2)
        if len(seg) < 2:
            return None
        length = struct.unpack(">H", seg)[0]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            sof = f.read(5)
            h, w = struct.unpack(">HH", sof[1:5])
            return w, h
        if length < 2:
            return None
        f.seek(length - 2, 1)
    return None


def _tiff_size(f, e: str) -> Optional[Tuple[int, int]]:
    import struct

    f.seek(4)
    (ifd,) = struct.unpack(e + "I", f.read(4))
    f.seek(ifd)
    (n,) = struct.unpack(e + "H", f.read(2))
    w = h = None
    for _ in range(min(n, 4096)):
        tag, typ, _count, value = struct.unpack(e + "HHI4s", f.read(12))
        v = struct.unpack(e + ("H" if typ == 3 else "I"), value[:2] if typ == 3 else value)[0]
        if tag == 256:
            w = v
        elif tag == 257:
            h = v
    return (w, h) if w is not None and h is not None else None


def _pnm_size(data: bytes) -> Optional[Tuple[int, int]]:
    tokens = []
    for line in data.split(b"\n"):
        line = line.split(b"#", 1)[0]
        tokens += line.split()
        if len(tokens) >= 2:
            return int(tokens[0]), int(tokens[1])
    return None


# Bytes per pixel while read_image decodes: the BGR decode plus the RGB copy (colour) or the gray
# conversion; a 20000×20000 PNG is ≈ 2.8 GB in colour.
DECODE_BYTES_PER_PIXEL = {False: 7, True: 4}


def check_decode_memory(path: Union[str, Path], grayscale: bool = False) -> Optional[Tuple[int, int]]:
    """Refuse (one line with the estimate) an image whose header says that decoding it needs more
    memory than is available; returns the header's (W, H), or None when the format has no
    header :func:`header_size` reads."""
    size = header_size(path)
    if size is None:
        return None
    w, h = size
    check_memory(int(w) * int(h) * DECODE_BYTES_PER_PIXEL[bool(grayscale)], f"{path}: decoding this {w}×{h} image",
                 "downscale the image (e.g. `mogrify -resize 8000x8000\\> FILE`) or use a machine with more memory")
    return size


def decoded_size(path: Union[str, Path]) -> Tuple[int, int]:
    """(W, H) of an image file, decoding it at 1/8 size where the codec allows (a full decode for
    tiny images, which the reduced decoders reject); one clear error if it cannot be decoded."""
    path = Path(path)
    check_decode_memory(path, grayscale=True)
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
    check_decode_memory(path, grayscale)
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
