"""Reconciliatory Transformer (RecFormer, paper §III-C, eqs. 2–8).

RecF(U, R) = LPFFN(U, PWL(GPAL(U, R))), with
  * GPAL — FPL: parallel depth-wise k1×k1 / k2×k2 convs on S2I(U), each squeezed by a 1×1 conv to
    C/2 (Ŭ3, Ŭ5); Q3,Q5 = MLP(Ŭ3,5); K3,K5,V3,V5 = MLP(R); M3,M5 = linear attention (eqs. 2–3);
  * PWL — (α̂1, α̂2) = softmax(MLP(M3), MLP(M5)); M̆ = LN(MLP([α̂1 M3 ‖ α̂2 M5])) (eqs. 4–5);
  * LPFFN — S2I([U ‖ M̆]) (2C) → [DW3 ‖ DW5] (4C) → [DW3 ‖ DW5] (8C) → MLP → C; M_F = U + … (eqs. 6–8).

Sequences are B×N×C with their map size (h, w) passed alongside (S2I / I2S are reshapes);
``mask`` (B×N, True = valid) marks padding cells, which are zeroed before every convolution and
never act as keys. Shape names follow LoFTR: ``l``/``s`` = query/key lengths, ``h`` heads.
"""
from __future__ import annotations

from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from ..config import TransformerConfig


def s2i(x: torch.Tensor, hw: Tuple[int, int]) -> torch.Tensor:
    """B×N×C sequence → B×C×h×w map (a channels-last view: no copy, and faster DW convs on CPU)."""
    b, n, c = x.shape
    return x.reshape(b, hw[0], hw[1], c).permute(0, 3, 1, 2)


def i2s(x: torch.Tensor) -> torch.Tensor:
    """B×C×h×w map → B×N×C sequence."""
    b, c = x.shape[:2]
    return x.permute(0, 2, 3, 1).reshape(b, -1, c)


def _masked(x: torch.Tensor, mask: Optional[torch.Tensor]) -> torch.Tensor:
    return x if mask is None else x * mask[..., None].to(x.dtype)


def _needed(mask: Optional[torch.Tensor]) -> Optional[torch.Tensor]:
    """None for a mask without padding: multiplying by it would change nothing, and costs a pass
    over every map it touches (most pairs have none)."""
    return None if mask is None or bool(mask.all()) else mask


def elu_feature_map(x: torch.Tensor) -> torch.Tensor:
    """φ(x) = elu(x) + 1, written as exp(min(x, 0)) + relu(x): the same values to 1 ulp and the
    same gradient (relu's is 0 at x = 0, so exactly one half passes it there), and 2.5× faster on
    CPU than PyTorch's elu kernel followed by the addition."""
    e = torch.exp(x.clamp(max=0))
    if torch.is_grad_enabled() and x.requires_grad:  # exp's backward reads its output
        return e + torch.relu(x)
    return e.add_(torch.relu(x))


class LinearAttention(nn.Module):
    """M = φ(Q)(φ(K)ᵀV) / (φ(Q)·Σφ(K)), φ = elu + 1 (eq. 3; Katharopoulos et al.)."""

    def __init__(self, eps: float = 1e-6):
        super().__init__()
        self.eps = eps

    def forward(self, q, k, v, q_mask=None, kv_mask=None):
        """q: B×L×H×D, k, v: B×S×H×D; masks B×L / B×S (True = valid). Returns B×L×H×D."""
        dtype = q.dtype
        q, k, v = q.float(), k.float(), v.float()  # keep the sums in fp32 (fp16 overflows here)
        Q = elu_feature_map(q)
        K = elu_feature_map(k)
        if q_mask is not None:
            Q = Q * q_mask[:, :, None, None]
        if kv_mask is not None:
            K = K * kv_mask[:, :, None, None]
            v = v * kv_mask[:, :, None, None]
        s = v.shape[1]
        v = v / s  # LoFTR's trick against large sums
        kv = torch.einsum("bshd,bshv->bhdv", K, v)
        z = 1.0 / (torch.einsum("blhd,bhd->blh", Q, K.sum(dim=1)) + self.eps)
        out = torch.einsum("blhd,bhdv,blh->blhv", Q, kv, z) * s
        return out.to(dtype)


class FPL(nn.Module):
    """Feature Perception Layer: DW k×k on S2I(U), then 1×1 point-wise to C/2, back to a sequence."""

    def __init__(self, d: int, kernel: int):
        super().__init__()
        self.dw = nn.Conv2d(d, d, kernel, padding=kernel // 2, groups=d, bias=False)
        self.pw = nn.Conv2d(d, d // 2, 1, bias=False)  # C1(·)

    def forward(self, u, hw, mask=None):
        """u: B×N×C with map size hw = (h, w), N = h·w; mask: B×N (True = valid). → B×N×C/2 (Ŭ)."""
        # C1 as a linear layer on the sequence: the same 1×1 convolution without PyTorch's slow
        # channels-last 1×1 path
        return F.linear(i2s(self.dw(s2i(_masked(u, mask), hw))), self.pw.weight.flatten(1))


class GPAL(nn.Module):
    """Global Perception Attention Layer: two receptive-field branches, each with linear attention (eqs. 2–3)."""

    def __init__(self, d: int, nhead: int, kernels: Tuple[int, int]):
        super().__init__()
        half = d // 2
        self.nhead = nhead
        self.fpl = nn.ModuleList([FPL(d, k) for k in kernels])
        self.q = nn.ModuleList([nn.Linear(half, half, bias=False) for _ in kernels])
        self.k = nn.ModuleList([nn.Linear(d, half, bias=False) for _ in kernels])
        self.v = nn.ModuleList([nn.Linear(d, half, bias=False) for _ in kernels])
        self.attention = LinearAttention()

    def forward(self, u, r, hw_u, u_mask=None, r_mask=None):
        """u: B×N×C queries' sequence (map size hw_u), r: B×S×C keys/values' sequence; masks B×N /
        B×S (True = valid). Returns (M3, M5), each B×N×C/2 (eq. 3 per branch)."""
        b, n, _ = u.shape
        s = r.shape[1]
        out = []
        for fpl, q, k, v in zip(self.fpl, self.q, self.k, self.v):
            qi = q(fpl(u, hw_u, u_mask)).view(b, n, self.nhead, -1)  # eq. 2: Q = MLP(I2S(C1(DW(S2I(U)))))
            ki = k(r).view(b, s, self.nhead, -1)  # K = MLP(R)
            vi = v(r).view(b, s, self.nhead, -1)  # V = MLP(R)
            out.append(self.attention(qi, ki, vi, u_mask, r_mask).reshape(b, n, -1))  # eq. 3
        return out


class PlainLinearAttention(nn.Module):
    """Ablation 'Using Linear Attention': LoFTR's single-branch attention in place of GPAL+PWL."""

    def __init__(self, d: int, nhead: int):
        super().__init__()
        self.nhead = nhead
        self.q = nn.Linear(d, d, bias=False)
        self.k = nn.Linear(d, d, bias=False)
        self.v = nn.Linear(d, d, bias=False)
        self.merge = nn.Linear(d, d, bias=False)
        self.norm = nn.LayerNorm(d)
        self.attention = LinearAttention()

    def forward(self, u, r, hw_u, u_mask=None, r_mask=None):
        b, n, _ = u.shape
        s = r.shape[1]
        m = self.attention(self.q(u).view(b, n, self.nhead, -1), self.k(r).view(b, s, self.nhead, -1),
                           self.v(r).view(b, s, self.nhead, -1), u_mask, r_mask)
        return self.norm(self.merge(m.reshape(b, n, -1)))


class PWL(nn.Module):
    """Perception Weight Layer: softmax-reconciled branch messages, then MLP and LN (eqs. 4–5).

    ``mode="channel"``: one weight per token and channel; ``"token"``: one per token; ``"none"``:
    the ablation 'w/o PWL' (plain concatenation).
    """

    def __init__(self, d: int, mode: str = "channel"):
        super().__init__()
        half = d // 2
        self.mode = mode
        if mode != "none":
            out = half if mode == "channel" else 1
            self.score = nn.ModuleList([nn.Linear(half, out) for _ in range(2)])
        self.merge = nn.Linear(d, d, bias=False)
        self.norm = nn.LayerNorm(d)

    def forward(self, m3, m5):
        """m3, m5: B×N×C/2 branch messages → M̆: B×N×C (eqs. 4–5)."""
        if self.mode != "none":
            logits = torch.stack([self.score[0](m3), self.score[1](m5)], 0)  # α1, α2
            a = torch.softmax(logits, dim=0)  # eq. 4: (α̂1, α̂2) = Softmax(MLP(M3), MLP(M5))
            m3, m5 = a[0] * m3, a[1] * m5
        return self.norm(self.merge(torch.cat([m3, m5], -1)))  # eq. 5: M̆ = LN(MLP([α̂1M3 ‖ α̂2M5]))


class ParallelDW(nn.Module):
    """[DW_k1(x) ‖ DW_k2(x)]: doubles the channels."""

    def __init__(self, c: int, kernels: Tuple[int, int]):
        super().__init__()
        self.convs = nn.ModuleList([nn.Conv2d(c, c, k, padding=k // 2, groups=c, bias=False) for k in kernels])

    def forward(self, x):
        return torch.cat([conv(x) for conv in self.convs], 1)


class LPFFN(nn.Module):
    """Local Perception Feed-forward Network (eqs. 6–8); ``use_dw=False`` is the 'w/o DW' ablation."""

    def __init__(self, d: int, kernels: Tuple[int, int], use_dw: bool = True, hidden: int = 0):
        super().__init__()
        self.use_dw = use_dw
        hidden = hidden or d
        if use_dw:
            self.dw1 = ParallelDW(2 * d, kernels)  # 2C → 4C (eq. 7)
            self.dw2 = ParallelDW(4 * d, kernels)  # 4C → 8C (eq. 8)
            self.act = nn.GELU()
            cin = 8 * d
        else:
            hidden = 2 * d  # LoFTR's FFN shape
            cin = 2 * d
        self.mlp = nn.Sequential(nn.Linear(cin, hidden, bias=False), nn.GELU(), nn.Linear(hidden, d, bias=False))

    def forward(self, u, m, hw, mask=None, u_branch=None):
        """u: B×N×C input, m: B×N×C reconciled message (M̆), hw: map size, mask: B×N → M_F: B×N×C.
        ``u_branch``: u already in the branch's dtype (:meth:`RecFormer.forward`), else u itself."""
        x = torch.cat([u if u_branch is None else u_branch, m], -1)  # eq. 6: [U ‖ M̆]
        if not self.use_dw:
            return u + self.mlp(x)
        x = s2i(_masked(x, mask), hw)
        # eq. 7: [DW3 ‖ DW5] (2C → 4C); eq. 8: [DW3 ‖ DW5] again (4C → 8C), then the MLP. Written
        # without materialising either concatenation: both DW stages are per channel, so the 8C map
        # is four 2C blocks [DW3(a3), DW3(a5), DW5(a3), DW5(a5)] of a3 = DW3(x), a5 = DW5(x), and the
        # MLP's first linear layer is the sum of its four column blocks applied to them.
        # The activations run on the maps' channels-last memory as a plain B×h×w×C tensor: the same
        # values, but PyTorch's vectorised kernel (2× faster on CPU than on the permuted view).
        c2 = x.shape[1]
        a = [self.act(conv(x).permute(0, 2, 3, 1)).permute(0, 3, 1, 2) for conv in self.dw1.convs]
        w1 = self.mlp[0].weight  # hidden × 8C
        h = None
        for j, conv in enumerate(self.dw2.convs):
            for i, ai in enumerate(a):
                blk = self.act(i2s(F.conv2d(ai, conv.weight[i * c2:(i + 1) * c2], padding=conv.padding,
                                            groups=c2)))
                part = F.linear(blk, w1[:, (2 * j + i) * c2:(2 * j + i + 1) * c2])
                h = part if h is None else h.add_(part)
        return u + self.mlp[2](self.mlp[1](h))  # eq. 8: M_F = U + MLP(I2S([DW3 ‖ DW5]))


class RecFormer(nn.Module):
    """M_F = RecF(U, R)."""

    def __init__(self, d: int, cfg: TransformerConfig):
        super().__init__()
        self.attention_kind = cfg.attention
        if cfg.attention == "gpal":
            self.gpal = GPAL(d, cfg.nhead, tuple(cfg.dw_kernels))
            self.pwl = PWL(d, cfg.pwl)
        else:
            self.attn = PlainLinearAttention(d, cfg.nhead)
        self.lpffn = LPFFN(d, tuple(cfg.dw_kernels), cfg.lpffn_dw, cfg.lpffn_hidden)

    def forward(self, u, r, hw_u, u_mask=None, r_mask=None):
        """u: B×N×C (map size hw_u), r: B×S×C (r = u for self-attention); masks B×N / B×S.
        → M_F = RecF(U, R): B×N×C, in u's dtype.

        The branches (GPAL, PWL, LPFFN's convolutions and MLP) run in the dtype of this layer's
        weights, the residual sum M_F = U + … in u's: with bfloat16 weights and a float32 stream
        (the matcher's ``precision: bf16``) the stream keeps float32 and U and R are cast once per
        layer, where autocast would cast at every product. Weights as wide as the stream: no cast."""
        dt = self.lpffn.mlp[0].weight.dtype
        if torch.finfo(dt).bits < torch.finfo(u.dtype).bits:  # narrower weights: cast the inputs once
            ub = u.to(dt)
            rb = ub if r is u else r.to(dt)
        else:  # as before (autocast training casts a narrower stream at each product itself)
            ub, rb = u, r
        if self.attention_kind == "gpal":
            m = self.pwl(*self.gpal(ub, rb, hw_u, u_mask, r_mask))
        else:
            m = self.attn(ub, rb, hw_u, u_mask, r_mask)
        return self.lpffn(u, m, hw_u, u_mask, u_branch=ub)


class RecFormerStack(nn.Module):
    """L repetitions of the four-step update (eq. 4): self A, self B, cross A←B, cross B←A(updated).

    One self and one cross RecFormer per repetition, shared by both images (as LoFTR shares its
    layers); the cross step for B reads the already-updated A, as the paper's equation writes it.
    """

    def __init__(self, d: int, cfg: TransformerConfig, repeats: int):
        super().__init__()
        self.self_layers = nn.ModuleList([RecFormer(d, cfg) for _ in range(repeats)])
        self.cross_layers = nn.ModuleList([RecFormer(d, cfg) for _ in range(repeats)])
        self._reset_parameters()

    def _reset_parameters(self):
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)
        # zero-initialised residual branches: every RecFormer starts as the identity (M_F = U), so an
        # untrained stack passes its input features through unchanged (docs/design.md, "Initialisation")
        for layer in list(self.self_layers) + list(self.cross_layers):
            nn.init.zeros_(layer.lpffn.mlp[-1].weight)

    def first_self(self, f, hw, mask=None):
        """The first repetition's self-attention step, RecF(F, F): it depends on one image only, so
        :meth:`FMRT.extract` runs it once per image and :meth:`forward` starts after it."""
        mask = _needed(mask)
        return self.self_layers[0](f, f, hw, mask, mask)

    def forward(self, fa, fb, hw_a, hw_b, mask_a=None, mask_b=None, first_self_done: bool = False):
        """fa: B×Na×C, fb: B×Nb×C sequences of maps hw_a, hw_b; masks B×Na / B×Nb. → (fa, fb) updated.
        ``first_self_done``: fa and fb are already :meth:`first_self`'s outputs."""
        same = hw_a == hw_b and fa.shape == fb.shape
        mask_a, mask_b = _needed(mask_a), _needed(mask_b)
        if same and (mask_a is None) != (mask_b is None):
            full = torch.ones(fa.shape[:2], dtype=torch.bool, device=fa.device)
            mask_a, mask_b = (full if mask_a is None else mask_a), (full if mask_b is None else mask_b)
        for rep, (self_l, cross_l) in enumerate(zip(self.self_layers, self.cross_layers)):
            if rep == 0 and first_self_done:
                pass
            elif same:  # self-attention of A and B in one batched call (identical maths)
                x = torch.cat([fa, fb], 0)
                m = None if mask_a is None else torch.cat([mask_a, mask_b], 0)
                fa, fb = self_l(x, x, hw_a, m, m).chunk(2, 0)
            else:
                fa = self_l(fa, fa, hw_a, mask_a, mask_a)
                fb = self_l(fb, fb, hw_b, mask_b, mask_b)
            fa = cross_l(fa, fb, hw_a, mask_a, mask_b)
            fb = cross_l(fb, fa, hw_b, mask_b, mask_a)
        return fa, fb
