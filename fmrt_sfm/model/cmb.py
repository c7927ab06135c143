"""Coarse Matches Block (paper §III-D, eqs. 10–11).

S(i, j) = ⟨F_A(i), F_B(j)⟩ / (C · τ) (LoFTR's scaling: both sides by 1/√C, τ = 0.1); G = softmax_row(S) ⊙ softmax_col(S);
matches are the mutual nearest neighbours of G with G > ρ. Padding cells and cells within
``border_rm`` of the valid region's border never match.

At inference the N_A×N_B matrix is never materialised: two passes over row chunks compute the
column log-sum-exp, then G chunk by chunk with running row/column maxima, so memory stays
O(chunk·N) (a 1600 px image pair has N ≈ 30 000 cells: a full fp32 matrix would need 3.6 GB).

An optional epipolar ``band`` (not in the paper; the matcher's ``guided_matching``, docs/design.md
"Epipolar-guided second pass") restricts S to the cell pairs whose image-1 centre lies within
``delta`` pixels of the epipolar line of the image-0 centre: both softmaxes then normalise over
those candidates only, as if every other entry were −∞.
"""
from __future__ import annotations

import math
from typing import Dict, Optional

import torch
from torch import nn

from ..config import FMRTConfig

NEG = -1e4  # finite "minus infinity" for logits: safe in fp16, still exp() → 0
BIG = -1e9  # additive penalty for excluded rows/columns in the fp32 chunked matcher


def score_matrix(fa: torch.Tensor, fb: torch.Tensor, temperature: float) -> torch.Tensor:
    """fa: B×L×C, fb: B×S×C → S: B×L×S (eq. 10)."""
    c = fa.shape[-1]
    return torch.einsum("blc,bsc->bls", fa, fb) / (c * temperature)


def log_dual_softmax(sim: torch.Tensor, mask_a: Optional[torch.Tensor] = None,
                     mask_b: Optional[torch.Tensor] = None) -> torch.Tensor:
    """log G = log_softmax(S, rows) + log_softmax(S, cols); masked entries get NEG. sim: B×L×S.

    The loss uses log G directly: exp() then log() would underflow to 0 for a randomly initialised
    network and give no gradient to the positives.
    """
    sim = sim.float()
    valid = None
    if mask_a is not None:
        valid = mask_a[:, :, None] & mask_b[:, None, :]
        sim = sim.masked_fill(~valid, NEG)
    log_g = torch.log_softmax(sim, 2) + torch.log_softmax(sim, 1)
    if valid is not None:
        log_g = log_g.masked_fill(~valid, 2 * NEG)
    return log_g


def dual_softmax(sim: torch.Tensor, mask_a: Optional[torch.Tensor] = None,
                 mask_b: Optional[torch.Tensor] = None) -> torch.Tensor:
    """G = softmax(S, rows) · softmax(S, cols) (eq. 10); masked cells get G = 0. sim: B×L×S."""
    return log_dual_softmax(sim, mask_a, mask_b).exp()


def border_mask(mask_hw: torch.Tensor, b: int) -> torch.Tensor:
    """B×h×w validity → B×(h·w) validity with ``b`` cells removed at the valid region's border."""
    if b <= 0:
        return mask_hw.flatten(1)
    m = mask_hw.clone()
    h_valid = mask_hw[:, :, 0].sum(1)  # padding is bottom/right, so the valid region is a rectangle
    w_valid = mask_hw[:, 0, :].sum(1)
    _, h, w = m.shape
    ys = torch.arange(h, device=m.device)[None, :, None]
    xs = torch.arange(w, device=m.device)[None, None, :]
    inside = (ys >= b) & (xs >= b) & (ys < (h_valid[:, None, None] - b)) & (xs < (w_valid[:, None, None] - b))
    return (m & inside).flatten(1)


def epipolar_outside(F: torch.Tensor, pts_a: torch.Tensor, pts_b: torch.Tensor, delta: float) -> torch.Tensor:
    """True where the image-1 point ``pts_b[j]`` lies farther than ``delta`` from the epipolar
    line F·x_a of ``pts_a[i]`` (F: 3×3, image 0 → image 1, both in the same pixels as the points;
    pts_a: L×2, pts_b: S×2) → L×S bool."""
    return (_unit_lines(F, pts_a) @ _homogeneous(pts_b).T).abs() > delta


def _unit_lines(F: torch.Tensor, pts_a: torch.Tensor) -> torch.Tensor:
    """Epipolar lines F·x_a of pts_a (L×2) in image 1, scaled to unit normals, float32 L×3."""
    lines = torch.cat([pts_a.double(), pts_a.new_ones(len(pts_a), 1).double()], 1) @ F.to(torch.float64).T
    return (lines / lines[:, :2].norm(dim=1, keepdim=True).clamp_min(1e-12)).float()


def _homogeneous(pts: torch.Tensor) -> torch.Tensor:
    return torch.cat([pts.float(), pts.new_ones(len(pts), 1).float()], 1)


def mutual_nn_matches(g: torch.Tensor, threshold: float, sel_a: torch.Tensor, sel_b: torch.Tensor
                      ) -> Dict[str, torch.Tensor]:
    """Matches from a dense confidence matrix (B×L×S): MNN, G > ρ, both cells selectable (eq. 11)."""
    g = g * (sel_a[:, :, None] & sel_b[:, None, :])
    row_max, row_arg = g.max(2)
    col_max, col_arg = g.max(1)
    return _mutual(row_max, row_arg, col_arg, threshold)


def _mutual(row_max, row_arg, col_arg, threshold):
    b, l = row_max.shape
    i = torch.arange(l, device=row_max.device)[None].expand(b, l)
    mutual = col_arg.gather(1, row_arg) == i
    keep = mutual & (row_max > threshold)
    b_ids, i_ids = keep.nonzero(as_tuple=True)
    return {"b_ids": b_ids, "i_ids": i_ids, "j_ids": row_arg[b_ids, i_ids], "mconf": row_max[b_ids, i_ids]}


@torch.no_grad()
def chunked_coarse_matches(fa: torch.Tensor, fb: torch.Tensor, mask_a: torch.Tensor, mask_b: torch.Tensor,
                           sel_a: torch.Tensor, sel_b: torch.Tensor, temperature: float, threshold: float,
                           chunk: int = 1024, band: Optional[tuple] = None) -> Dict[str, torch.Tensor]:
    """Same result as ``mutual_nn_matches(dual_softmax(score_matrix(...)))`` in O(chunk·S) memory.

    fa: B×L×C, fb: B×S×C; mask_*: validity (padding) B×L / B×S; sel_*: cells allowed to match;
    ``band``: (F: B×3×3, cell centres of image 0: L×2, of image 1: S×2, delta), the epipolar band
    outside which S counts as −∞ (:func:`epipolar_outside`; the dense equivalent masks S with it
    before the dual softmax).

    Pass 1 computes the row and column log-sum-exp of S. Pass 2 needs only the arg-maxima of
    log G = 2S − lse_row − lse_col (monotone in G), so the per-row/column terms and the
    masks are folded into the matrix product as two extra columns and exp() is taken of the
    maxima only.
    """
    # float32 even inside a bfloat16 autocast region (the matcher's ``precision: bf16``): the
    # penalties (±BIG) and log-sum-exps are folded into the products, which bf16 would round
    with torch.autocast(device_type=fa.device.type, enabled=False):
        return _chunked_coarse_matches(fa, fb, mask_a, mask_b, sel_a, sel_b, temperature, threshold, chunk, band)


def _chunked_coarse_matches(fa, fb, mask_a, mask_b, sel_a, sel_b, temperature: float, threshold: float,
                            chunk: int, band: Optional[tuple] = None) -> Dict[str, torch.Tensor]:
    bsz, l, c = fa.shape
    s = fb.shape[1]
    dev = fa.device

    if band is not None:  # each pair's unit lines and image-1 points, once for all the chunks below
        lines = [_unit_lines(band[0][b], band[1]).to(dev) for b in range(bsz)]
        xb = _homogeneous(band[2]).to(dev)

    def outside(b, rows, cols=None):
        """None without a band, else the rows × cols (all columns) entries of pair b outside it
        (:func:`epipolar_outside`)."""
        if band is None:
            return None
        return (lines[b][rows] @ (xb if cols is None else xb[cols]).T).abs() > band[3]

    def banded(x, b, rows, cols=None):  # x: rows×cols slice of pair b, set to BIG outside the band
        out = outside(b, rows, cols)
        return x if out is None else x.masked_fill(out, BIG)

    fa = fa.float() * (1.0 / (c * temperature))
    fb = fb.float()
    ones_a = torch.ones(bsz, l, 1, device=dev)
    ones_b = torch.ones(bsz, s, 1, device=dev)
    pen_a = torch.where(mask_a, 0.0, BIG)[..., None].float()
    pen_b = torch.where(mask_b, 0.0, BIG)[..., None].float()
    a1 = torch.cat([fa, pen_a, ones_a], -1)
    b1 = torch.cat([fb, ones_b, pen_b], -1).transpose(1, 2)
    row_lse = torch.empty(bsz, l, device=dev)
    col_lse = torch.full((bsz, s), float("-inf"), device=dev)
    top = torch.full((bsz, 1), float("-inf"), device=dev)
    # columns with at least one entry inside the band (all columns without one): the others can
    # never match, so their log-sum-exp is not refined below
    in_band = torch.zeros(bsz, s, dtype=torch.bool, device=dev) if band is not None else torch.ones(
        bsz, s, dtype=torch.bool, device=dev)
    # pass 1: S with padded rows/columns pushed to -BIG; one exp() per entry serves both sums:
    # E = exp(S − row max) gives the chunk's row lse, and Σ_i E_ij·exp(row max_i − chunk max)
    # (a matrix-vector product) its column sums, accumulated over chunks in log space
    for a0 in range(0, l, chunk):
        sim = torch.bmm(a1[:, a0:a0 + chunk], b1)
        if band is not None:
            rows = slice(a0, min(a0 + chunk, l))
            outs = [outside(b, rows) for b in range(bsz)]
            sim = torch.stack([sim[b].masked_fill(o, BIG) for b, o in enumerate(outs)])
            in_band |= torch.stack([~o.all(0) for o in outs])
        r_max = sim.amax(2, keepdim=True)
        e = sim.sub_(r_max).exp_()
        row_lse[:, a0:a0 + chunk] = r_max[..., 0] + e.sum(2).log()
        c_max = r_max.amax(1, keepdim=True)
        c_sum = torch.bmm((r_max - c_max).transpose(1, 2).exp(), e)[:, 0]
        col_lse = torch.logaddexp(col_lse, c_max[:, 0] + c_sum.log())
        top = torch.maximum(top, c_max[:, 0])
    # exp() loses the terms more than 87.3 below their chunk's maximum (float32's smallest normal
    # number), at most l of them per column: a column whose sum lies within
    # 87.3 − ln(l) − ln(10⁴) of the largest entry is exact to 10⁻⁴ relative; the others get the
    # two-sided log-sum-exp, chunk by chunk
    margin = 87.3 - math.log(max(l, 1)) - math.log(1e4)
    for b in range(bsz):
        cols = (mask_b[b] & in_band[b] & ~(col_lse[b] >= top[b] - margin)).nonzero()[:, 0]
        if len(cols):
            acc = torch.full((len(cols),), float("-inf"), device=dev)
            for a0 in range(0, l, chunk):
                part = banded(a1[b, a0:a0 + chunk] @ b1[b][:, cols], b, slice(a0, min(a0 + chunk, l)), cols)
                acc = torch.logaddexp(acc, part.logsumexp(0))
            col_lse[b, cols] = acc
    # pass 2: log G with non-selectable rows/columns (padding, border) at -BIG, running arg-maxima
    # a row or column whose every entry was pushed to -BIG (padding, or nothing in the band) gets
    # an lse near -BIG (or -inf), whose negation would cancel the penalty in the folded product
    t_a = torch.where(sel_a & mask_a & (row_lse > BIG / 2), -row_lse, BIG)[..., None]
    t_b = torch.where(sel_b & mask_b & (col_lse > BIG / 2), -col_lse, BIG)[..., None]
    a2 = torch.cat([2 * fa, t_a, ones_a], -1)
    b2 = torch.cat([fb, ones_b, t_b], -1).transpose(1, 2)
    # only rows whose best G can pass ρ need their arg-maximum (a few hundred of thousands), and only
    # their columns a column arg-maximum: maxima without indices are 6× cheaper on CPU than with
    log_cut = math.log(threshold) - 1e-3 if threshold > 0 else float("-inf")  # exp() rounding margin
    row_max = torch.empty(bsz, l, device=dev)
    row_arg = torch.zeros(bsz, l, dtype=torch.long, device=dev)
    for a0 in range(0, l, chunk):
        log_g = torch.bmm(a2[:, a0:a0 + chunk], b2)
        if band is not None:
            rows = slice(a0, min(a0 + chunk, l))
            log_g = torch.stack([banded(log_g[b], b, rows) for b in range(bsz)])
        rm = log_g.amax(2)
        row_max[:, a0:a0 + chunk] = rm
        bi, ri = (rm > log_cut).nonzero(as_tuple=True)
        if len(bi):
            row_arg[bi, a0 + ri] = log_g[bi, ri].argmax(1)
    # the candidates' columns, recomputed whole from the factors: first maximum, as torch.max
    col_arg = torch.full((bsz, s), -1, dtype=torch.long, device=dev)  # -1: no row
    per = max(1, chunk * s // max(l, 1))
    for b in range(bsz):
        cols = torch.unique(row_arg[b][row_max[b] > log_cut])
        for c0 in range(0, len(cols), per):
            js = cols[c0:c0 + per]
            col_arg[b, js] = banded(a2[b] @ b2[b][:, js], b, slice(0, l), js).argmax(0)
    return _mutual(row_max.exp(), row_arg, col_arg, threshold)


class CMB(nn.Module):
    """The Coarse Matches Block at inference (eqs. 10–11; no parameters): dual-softmax confidence of
    the RTB's outputs, mutual nearest neighbours with G > ρ, cells within ``border_rm`` of the valid
    region's border and padding cells excluded, computed in chunks (:func:`chunked_coarse_matches`).
    A module, so that the network's blocks are its children (a benchmark can hook this one)."""

    def __init__(self, config: FMRTConfig):
        super().__init__()
        self.config = config

    def forward(self, fa: torch.Tensor, fb: torch.Tensor, mask0_c: torch.Tensor, mask1_c: torch.Tensor,
                band: Optional[tuple] = None) -> Dict[str, torch.Tensor]:
        """fa: B×N0×C̄, fb: B×N1×C̄ (the RTB's outputs); mask*_c: B×h×w validity of the coarse cells;
        ``band``: as :func:`chunked_coarse_matches`'. Returns ``b_ids``, ``i_ids``, ``j_ids``, ``mconf``."""
        cfg = self.config
        sel_a, sel_b = border_mask(mask0_c, cfg.border_rm), border_mask(mask1_c, cfg.border_rm)
        return chunked_coarse_matches(fa, fb, mask0_c.flatten(1), mask1_c.flatten(1), sel_a, sel_b, cfg.temperature,
                                      cfg.match_threshold, cfg.chunk_size, band=band)
