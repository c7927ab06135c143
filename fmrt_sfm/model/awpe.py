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


def _axis_coords(n: int, device, dtype, n_valid=None) -> torch.Tensor:
    """Indices 0..n-1 normalised so that 0 ↦ -1 and n_valid-1 ↦ 1 (default n_valid = n).

    ``n_valid`` may be a tensor of B valid lengths: the result is then B×n."""
    idx = torch.arange(n, device=device, dtype=dtype)
    if n_valid is None:
        return idx * (2.0 / (n - 1)) - 1.0 if n > 1 else idx
    nv = torch.as_tensor(n_valid, device=device, dtype=dtype).reshape(-1, 1)
    return idx[None] * (2.0 / (nv - 1).clamp(min=1.0)) - 1.0 * (nv > 1)


def valid_extent(mask):
    """(h_valid B, w_valid B) of B×h×w validity masks whose padding is bottom/right."""
    return mask[:, :, 0].sum(1), mask[:, 0, :].sum(1)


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

    def encoding(self, h: int, w: int, device=None, dtype=torch.float32, mask=None) -> torch.Tensor:
        """The positional map: C̄×h×w, or B×C̄×h×w when a B×h×w validity mask is given."""
        if mask is None:
            fx = self.enc_x(_axis_coords(w, device, dtype)[None, None])[0]  # C×w
            fy = self.enc_y(_axis_coords(h, device, dtype)[None, None])[0]  # C×h
            return fx[:, None, :] + fy[:, :, None]
        hv, wv = valid_extent(mask)
        fx = self.enc_x(_axis_coords(w, device, dtype, wv)[:, None])  # B×C×w
        fy = self.enc_y(_axis_coords(h, device, dtype, hv)[:, None])  # B×C×h
        return fx[:, :, None, :] + fy[:, :, :, None]

    def forward(self, feat: torch.Tensor, mask=None) -> torch.Tensor:
        pe = self.encoding(feat.shape[-2], feat.shape[-1], feat.device, feat.dtype, mask)
        return feat + (pe if mask is not None else pe[None])  # eq. 1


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

    def forward(self, feat: torch.Tensor, mask=None) -> torch.Tensor:
        # absolute cell indices: padding at the bottom/right does not change real cells' encoding
        return feat + self.encoding(feat.shape[-2], feat.shape[-1], feat.device, feat.dtype)[None]


class MLPPE(nn.Module):
    """SuperGlue-style keypoint encoder: one Conv1d stack on the joint (x, y) of every cell."""

    def __init__(self, d_model: int, hidden: Sequence[int] = (32, 64, 128)):
        super().__init__()
        self.enc = _conv1d_stack(2, hidden, d_model)

    def encoding(self, h: int, w: int, device=None, dtype=torch.float32, mask=None) -> torch.Tensor:
        """C̄×h×w, or B×C̄×h×w with a B×h×w validity mask (coordinates over the valid extent)."""
        if mask is None:
            ys = _axis_coords(h, device, dtype)[None, :, None].expand(1, h, w)
            xs = _axis_coords(w, device, dtype)[None, None, :].expand(1, h, w)
        else:
            hv, wv = valid_extent(mask)
            ys = _axis_coords(h, device, dtype, hv)[:, :, None].expand(-1, h, w)
            xs = _axis_coords(w, device, dtype, wv)[:, None, :].expand(-1, h, w)
        xy = torch.stack([xs, ys], 1).reshape(xs.shape[0], 2, h * w)
        pe = self.enc(xy).reshape(xs.shape[0], -1, h, w)
        return pe if mask is not None else pe[0]

    def forward(self, feat: torch.Tensor, mask=None) -> torch.Tensor:
        pe = self.encoding(feat.shape[-2], feat.shape[-1], feat.device, feat.dtype, mask)
        return feat + (pe if mask is not None else pe[None])


class NoPE(nn.Module):
    """Ablation 'w/o AWPE': no positional encoding."""

    def forward(self, feat: torch.Tensor, mask=None) -> torch.Tensor:
        return feat


def build_pos_encoding(kind: str, d_model: int, hidden: Sequence[int]) -> nn.Module:
    if kind == "awpe":
        return AWPE(d_model, hidden)
    if kind == "sinusoidal":
        return SinusoidalPE(d_model)
    if kind == "mlp":
        return MLPPE(d_model, hidden)
    if kind == "none":
        return NoPE()
    raise ValueError(f"unknown positional encoding {kind!r}")
