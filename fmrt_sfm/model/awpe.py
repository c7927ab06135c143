"""Axis-Wise Position Encoder (paper §III-C, eq. 1) and the encodings it is compared with (Table VII).

AWPE maps the column indices X = [0..W/8-1] and row indices Y = [0..H/8-1] through two
independent Conv1d stacks to F^X (C̄×W/8) and F^Y (C̄×H/8), broadcast-adds them to a C̄×H/8×W/8
map and adds it to the coarse features. Coordinates are normalised to [-1, 1] by the map size
before the Conv1d stacks, so any image size works and train/test resolutions may differ
(docs/design.md). There is no size cap.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn


def _axis_coords(n: int, device, dtype) -> torch.Tensor:
    """Indices 0..n-1 normalised to [-1, 1] (a single cell maps to 0)."""
    idx = torch.arange(n, device=device, dtype=dtype)
    return idx * (2.0 / (n - 1)) - 1.0 if n > 1 else idx


def _conv1d_stack(cin: int, hidden: Sequence[int], cout: int) -> nn.Sequential:
    layers = []
    c = cin
    for h in hidden:
        layers += [nn.Conv1d(c, h, 1), nn.ReLU(inplace=True)]
        c = h
    last = nn.Conv1d(c, cout, 1)
    nn.init.zeros_(last.weight)  # the encoding starts at 0 and is learnt (docs/design.md)
    nn.init.zeros_(last.bias)
    layers.append(last)
    return nn.Sequential(*layers)


class AWPE(nn.Module):
    """F^pos = F^X (C̄×1×W) + F^Y (C̄×H×1); returns feat + F^pos (eq. 1)."""

    def __init__(self, d_model: int, hidden: Sequence[int] = (32, 64, 128)):
        super().__init__()
        self.enc_x = _conv1d_stack(1, hidden, d_model)
        self.enc_y = _conv1d_stack(1, hidden, d_model)

    def encoding(self, h: int, w: int, device=None, dtype=torch.float32) -> torch.Tensor:
        """The C̄×h×w positional map."""
        fx = self.enc_x(_axis_coords(w, device, dtype)[None, None])[0]  # C×w
        fy = self.enc_y(_axis_coords(h, device, dtype)[None, None])[0]  # C×h
        return fx[:, None, :] + fy[:, :, None]

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return feat + self.encoding(feat.shape[-2], feat.shape[-1], feat.device, feat.dtype)[None]


class SinusoidalPE(nn.Module):
    """LoFTR's 2-D sinusoidal encoding (its bug-fixed variant), computed for any size (no 256-cell cap)."""

    def __init__(self, d_model: int):
        super().__init__()
        if d_model % 4:
            raise ValueError("sinusoidal encoding needs d_model divisible by 4")
        self.d_model = d_model

    def encoding(self, h: int, w: int, device=None, dtype=torch.float32) -> torch.Tensor:
        d = self.d_model
        y = torch.arange(h, device=device, dtype=torch.float32)[:, None].expand(h, w)
        x = torch.arange(w, device=device, dtype=torch.float32)[None, :].expand(h, w)
        div = torch.exp(torch.arange(0, d // 2, 2, device=device, dtype=torch.float32) * (-math.log(10000.0) / (d // 2)))
        div = div[:, None, None]
        pe = torch.zeros(d, h, w, device=device, dtype=torch.float32)
        pe[0::4] = torch.sin(x[None] * div)
        pe[1::4] = torch.cos(x[None] * div)
        pe[2::4] = torch.sin(y[None] * div)
        pe[3::4] = torch.cos(y[None] * div)
        return pe.to(dtype)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return feat + self.encoding(feat.shape[-2], feat.shape[-1], feat.device, feat.dtype)[None]


class MLPPE(nn.Module):
    """SuperGlue-style keypoint encoder: one Conv1d stack on the joint (x, y) of every cell."""

    def __init__(self, d_model: int, hidden: Sequence[int] = (32, 64, 128)):
        super().__init__()
        self.enc = _conv1d_stack(2, hidden, d_model)

    def encoding(self, h: int, w: int, device=None, dtype=torch.float32) -> torch.Tensor:
        ys = _axis_coords(h, device, dtype)[:, None].expand(h, w)
        xs = _axis_coords(w, device, dtype)[None, :].expand(h, w)
        xy = torch.stack([xs, ys], 0).reshape(1, 2, h * w)
        return self.enc(xy)[0].reshape(-1, h, w)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return feat + self.encoding(feat.shape[-2], feat.shape[-1], feat.device, feat.dtype)[None]


def build_pos_encoding(kind: str, d_model: int, hidden: Sequence[int]) -> nn.Module:
    if kind == "awpe":
        return AWPE(d_model, hidden)
    if kind == "sinusoidal":
        return SinusoidalPE(d_model)
    if kind == "mlp":
        return MLPPE(d_model, hidden)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"unknown positional encoding {kind!r}")
