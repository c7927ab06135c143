"""The one pair structure every reader yields (training and evaluation read the same thing).

A *pair sample* is a plain dict:

=============  =================================================================================
key            value
=============  =================================================================================
name0, name1   str — image names (relative to the dataset root where that makes sense)
image0/1       np.ndarray uint8, H×W×3 RGB (or H×W gray) at the stored resolution
K0, K1         np.ndarray float64 3×3 intrinsics for the stored resolution, or absent
T_0to1         np.ndarray float64 4×4, maps camera-0 points to camera-1 (metres), or absent
H_0to1         np.ndarray float64 3×3, maps image-0 pixels to image-1 pixels, or absent
depth0/1       np.ndarray float32 H×W metres, 0 where unknown, or absent
valid0/1       np.ndarray bool H×W, True on pixels of real image content (the masks), or absent = all
scale0/1       np.ndarray float64 (2,) original / stored size per axis (x, y) when a reader resized
xyz0/1         np.ndarray float32 H×W×3 per-pixel 3D points (world frame), NaN where unknown, or absent
meta           dict — source format, scene, split labels (e.g. {"split": "viewpoint"}), overlap
=============  =================================================================================

Pixel coordinates follow hloc's pixel-centre convention (the top-left pixel's centre is (0, 0)),
so K and H apply directly to integer pixel indices. :func:`to_network_sample` turns a sample
into the tensors fmrt_sfm.training expects at network resolution.
"""
from __future__ import annotations

from typing import Any, Dict, Optional, Tuple

import cv2
import numpy as np
import torch

PairSample = Dict[str, Any]


def _scale_matrix(sx: float, sy: float) -> np.ndarray:
    """Pixel-centre convention scaling: p' = (p + 0.5)·s − 0.5."""
    return np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]], np.float64)


def to_network_sample(sample: PairSample, size: Tuple[int, int]) -> Dict[str, torch.Tensor]:
    """Resize both images to ``size`` = (W, H) (aspect not kept) and adapt K, H and depth.

    Returns tensors: image0/1 (1×H×W float [0,1] gray), mask0/1 (H/8×W/8 bool), and whichever of
    K0/K1/T_0to1/depth0/depth1/H_0to1/valid0/valid1 the sample has.
    """
    w, h = size
    out: Dict[str, torch.Tensor] = {}
    S = []
    for i in (0, 1):
        img = sample[f"image{i}"]
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        ih, iw = img.shape[:2]
        sx, sy = w / iw, h / ih
        S.append(_scale_matrix(sx, sy))
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if sx < 1 else cv2.INTER_LINEAR)
        out[f"image{i}"] = torch.from_numpy(img).float()[None] / 255.0
        out[f"mask{i}"] = torch.ones(h // 8, w // 8, dtype=torch.bool)
        if f"K{i}" in sample and sample[f"K{i}"] is not None:
            out[f"K{i}"] = torch.from_numpy(S[i] @ sample[f"K{i}"]).float()
        if f"depth{i}" in sample and sample[f"depth{i}"] is not None:
            d = cv2.resize(sample[f"depth{i}"].astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST)
            out[f"depth{i}"] = torch.from_numpy(d)
        if sample.get(f"valid{i}") is not None:
            v = cv2.resize(sample[f"valid{i}"].astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
            out[f"valid{i}"] = torch.from_numpy(v > 0)
    if sample.get("T_0to1") is not None:
        out["T_0to1"] = torch.from_numpy(np.asarray(sample["T_0to1"], np.float64)).float()
    if sample.get("H_0to1") is not None:
        Hn = S[1] @ sample["H_0to1"] @ np.linalg.inv(S[0])
        out["H_0to1"] = torch.from_numpy(Hn / Hn[2, 2]).float()
    return out


def require(sample: PairSample, *keys: str, where: Optional[str] = None) -> None:
    missing = [k for k in keys if sample.get(k) is None]
    if missing:
        raise KeyError(f"{where or sample.get('name0', '?')}: pair sample lacks {missing}")
