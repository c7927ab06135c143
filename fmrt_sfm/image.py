"""Image loading and the resize / pad-to-8 preprocessing every matcher shares."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Tuple, Union

import cv2
import numpy as np
import torch

ImageLike = Union[str, Path, np.ndarray, torch.Tensor]


from .errors import UserError


class ImageReadError(UserError, ValueError):
    """An image file is missing, unreadable or corrupt."""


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
