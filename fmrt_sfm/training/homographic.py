"""Homographic training pairs from a pool of real photos, with strong photometric augmentation.

Each sample takes one photo, draws two views of it through random homographies (view 0 mild,
view 1 with rotation, scale, perspective and shift), applies independent photometric changes
(exposure, gamma, contrast, noise, blur, JPEG, night-like darkening) and returns the exact
``H_0to1`` between the two network images plus validity maps of real content. Deterministic
given (seed, epoch, index).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np
import torch


def load_pool(paths: Sequence[Path], max_side: int = 800) -> List[np.ndarray]:
    """Read photos as gray uint8, longer side capped at ``max_side``."""
    pool = []
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ValueError(f"{p}: cannot read training photo; remove it from the pool")
        s = max_side / max(img.shape)
        if s < 1:
            img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        pool.append(img)
    return pool


def photometric(img: np.ndarray, rng: np.random.Generator, strength: float = 1.0) -> np.ndarray:
    """Random exposure/gamma/contrast/noise/blur/JPEG/darkening on a float image in [0, 1]."""
    x = img.astype(np.float32)
    if rng.random() < 0.8 * strength:
        x = x ** math.exp(rng.uniform(-0.6, 0.6) * strength)  # gamma
    if rng.random() < 0.8 * strength:
        mean = x.mean()
        x = (x - mean) * math.exp(rng.uniform(-0.4, 0.4) * strength) + mean + rng.uniform(-0.2, 0.2) * strength
    if rng.random() < 0.15 * strength:  # night-like: dark, low contrast, then noisier
        x = x * rng.uniform(0.15, 0.45)
    if rng.random() < 0.3 * strength:
        sigma = rng.uniform(0.3, 1.6)
        x = cv2.GaussianBlur(x, (0, 0), sigma)
    elif rng.random() < 0.1 * strength:  # motion blur
        k = int(rng.integers(3, 8))
        kern = np.zeros((k, k), np.float32)
        kern[k // 2] = 1.0 / k
        rot = cv2.getRotationMatrix2D((k / 2 - 0.5, k / 2 - 0.5), rng.uniform(0, 180), 1.0)
        kern = cv2.warpAffine(kern, rot, (k, k))
        x = cv2.filter2D(x, -1, kern / max(kern.sum(), 1e-6))
    if rng.random() < 0.5 * strength:
        x = x + rng.normal(0, rng.uniform(0.005, 0.04), x.shape).astype(np.float32)
    x = np.clip(x, 0, 1)
    if rng.random() < 0.3 * strength:
        q = int(rng.integers(25, 90))
        ok, enc = cv2.imencode(".jpg", (x * 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, q])
        x = cv2.imdecode(enc, cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255.0
    return x


def _quad(cx, cy, half, aspect, angle, persp, rng) -> np.ndarray:
    """Corners (TL, TR, BR, BL) of a rotated aspect×1 rectangle (half-height ``half``), jittered."""
    base = np.array([[-aspect, -1], [aspect, -1], [aspect, 1], [-aspect, 1]], np.float64)
    base = base + rng.uniform(-persp, persp, base.shape) * [aspect, 1]
    c, s = math.cos(angle), math.sin(angle)
    R = np.array([[c, -s], [s, c]])
    return (base * half) @ R.T + np.array([cx, cy])


def sample_views(src_hw: Tuple[int, int], out_wh: Tuple[int, int], rng: np.random.Generator,
                 max_angle: float = 45.0, scale_range: Tuple[float, float] = (0.6, 1.7),
                 persp: float = 0.25) -> Tuple[np.ndarray, np.ndarray]:
    """Homographies source→view0 and source→view1 (3×3 each); view 1 is rotated (±max_angle, and
    any angle 10 % of the time), rescaled, shifted and perspective-distorted relative to view 0."""
    h, w = src_hw
    ow, oh = out_wh
    aspect = ow / oh
    half0 = min(h / 2, w / (2 * aspect)) * rng.uniform(0.5, 0.95)
    cx = rng.uniform(aspect * half0, w - aspect * half0) if w > 2 * aspect * half0 else w / 2
    cy = rng.uniform(half0, h - half0) if h > 2 * half0 else h / 2
    q0 = _quad(cx, cy, half0, aspect, math.radians(rng.uniform(-8, 8)), 0.05, rng)
    angle = math.radians(rng.uniform(-180, 180) if rng.random() < 0.1 else rng.uniform(-max_angle, max_angle))
    scale = math.exp(rng.uniform(math.log(scale_range[0]), math.log(scale_range[1])))
    cx1 = cx + rng.uniform(-0.25, 0.25) * half0 * aspect
    cy1 = cy + rng.uniform(-0.25, 0.25) * half0
    q1 = _quad(cx1, cy1, half0 / scale, aspect, angle, persp * rng.uniform(0.2, 1.0), rng)
    dst = np.array([[0, 0], [ow - 1, 0], [ow - 1, oh - 1], [0, oh - 1]], np.float32)
    H0 = cv2.getPerspectiveTransform(q0.astype(np.float32), dst)
    H1 = cv2.getPerspectiveTransform(q1.astype(np.float32), dst)
    return H0, H1


class HomographicPairs(torch.utils.data.Dataset):
    """Map-style dataset of ``length`` random homographic pairs drawn from ``photos``."""

    def __init__(self, photos: Sequence[Path], size: Tuple[int, int] = (320, 240), length: int = 100000,
                 seed: int = 0, max_side: int = 800, photometric_strength: float = 1.0, max_angle: float = 45.0,
                 min_overlap: float = 0.3):
        self.paths = list(photos)
        if not self.paths:
            raise ValueError("HomographicPairs: the photo pool is empty")
        self.pool = load_pool(self.paths, max_side)
        self.size = size
        self.length = length
        self.seed = seed
        self.epoch = 0
        self.strength = photometric_strength
        self.max_angle = max_angle
        self.min_overlap = min_overlap

    def __len__(self):
        return self.length

    def set_epoch(self, epoch: int):
        self.epoch = epoch

    def _overlap(self, H, src_hw):
        ow, oh = self.size
        xs, ys = np.meshgrid(np.linspace(0, ow - 1, 12), np.linspace(0, oh - 1, 9))
        p = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], 0)
        q = H @ p
        q = q[:2] / q[2:]
        return np.mean((q[0] >= 0) & (q[0] < ow) & (q[1] >= 0) & (q[1] < oh) & (H[2] @ p > 0))

    def __getitem__(self, idx: int) -> Dict[str, torch.Tensor]:
        rng = np.random.default_rng([self.seed, self.epoch, idx])
        ow, oh = self.size
        for _ in range(20):
            src = self.pool[int(rng.integers(len(self.pool)))]
            H0, H1 = sample_views(src.shape, self.size, rng, max_angle=self.max_angle)
            H01 = H1 @ np.linalg.inv(H0)
            if self._overlap(H01, src.shape) >= self.min_overlap:
                break
        srcf = src.astype(np.float32) / 255.0
        ones = np.ones_like(srcf)
        views, valids = [], []
        for H in (H0, H1):
            views.append(cv2.warpPerspective(srcf, H, (ow, oh), flags=cv2.INTER_LINEAR, borderValue=0))
            valids.append(cv2.warpPerspective(ones, H, (ow, oh), flags=cv2.INTER_NEAREST, borderValue=0))
        i0 = photometric(views[0], rng, 0.5 * self.strength)
        i1 = photometric(views[1], rng, self.strength)
        H01 = H01 / H01[2, 2]
        return {
            "image0": torch.from_numpy(i0)[None].float(),
            "image1": torch.from_numpy(i1)[None].float(),
            "valid0": torch.from_numpy(valids[0] > 0.5),
            "valid1": torch.from_numpy(valids[1] > 0.5),
            "mask0": torch.ones(oh // 8, ow // 8, dtype=torch.bool),
            "mask1": torch.ones(oh // 8, ow // 8, dtype=torch.bool),
            "H_0to1": torch.from_numpy(H01).float(),
            "source": "homographic",
        }
