"""Fine Matches Block (paper §III-E).

For each coarse match, crop w×w windows of the 1/2-resolution fine maps centred on the two cells,
(optionally) merge the coarse descriptor into every window token (LoFTR), run the RecFormer stack
L2 times inside the windows, correlate A's centre token with B's w² tokens, softmax, and take the
expectation over the window grid as the offset σ: P_B^f = P_B^c + σ, P_A^f = P_A^c.

Geometry (network resolution, hloc's pixel-centre convention: pixel (0,0) has centre 0):
coarse cell (y, x) ↦ keypoint 8·(x, y) + 4.5, the centre of fine pixel 4·(x, y) + 2; window
offsets are 2·(-w//2 … w//2) px, so |σ| ≤ 2·(w//2) px (±4 px for w = 5).
"""
from __future__ import annotations

from typing import Dict, Tuple

import torch
from torch import nn

from ..config import FMRTConfig
from .recformer import RecFormerStack

COARSE_STRIDE = 8
FINE_STRIDE = 2
CELL_OFFSET = 4.5  # coarse keypoint = 8·index + 4.5 (centre of fine pixel 4·index + 2)


def coarse_grid(h: int, w: int, device=None) -> torch.Tensor:
    """(h·w)×2 keypoints (x, y) of the coarse cells, network pixels, row-major."""
    ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    return torch.stack([xs, ys], -1).reshape(-1, 2).float() * COARSE_STRIDE + CELL_OFFSET


def crop_windows(feat_f: torch.Tensor, b_ids: torch.Tensor, cell_ids: torch.Tensor, w_c: int, win: int
                 ) -> torch.Tensor:
    """Gather K windows (K×win²×C) from feat_f (B×C×H2×W2) centred at fine pixel 4·cell + 2."""
    r = win // 2
    h2, w2 = feat_f.shape[-2:]
    cy = torch.div(cell_ids, w_c, rounding_mode="floor") * 4 + 2
    cx = (cell_ids % w_c) * 4 + 2
    d = torch.arange(-r, r + 1, device=feat_f.device)
    yy = (cy[:, None, None] + d[None, :, None]).expand(-1, win, win)
    xx = (cx[:, None, None] + d[None, None, :]).expand(-1, win, win)
    # zeros outside the map (as zero padding), without padding the whole map for every call:
    # gather at clamped indices, then zero the taps that fell outside
    inside = (yy >= 0) & (yy < h2) & (xx >= 0) & (xx < w2)
    out = feat_f[b_ids[:, None, None], :, yy.clamp(0, h2 - 1), xx.clamp(0, w2 - 1)]  # K×win×win×C
    if not bool(inside.all()):
        out = torch.where(inside[..., None], out, out.new_zeros(()))
    return out.reshape(out.shape[0], win * win, -1)


class FMB(nn.Module):
    def __init__(self, cfg: FMRTConfig):
        super().__init__()
        self.win = cfg.window
        self.concat_coarse = cfg.fine_concat_coarse
        d = cfg.d_fine
        if self.concat_coarse:
            self.down_proj = nn.Linear(cfg.d_coarse, d, bias=True)
            self.merge_feat = nn.Linear(2 * d, d, bias=True)
        self.recformer = RecFormerStack(d, cfg.fine, cfg.l2)
        r = self.win // 2
        g = torch.linspace(-1.0, 1.0, self.win) if self.win > 1 else torch.zeros(1)
        gy, gx = torch.meshgrid(g, g, indexing="ij")
        self.register_buffer("grid", torch.stack([gx, gy], -1).reshape(-1, 2), persistent=False)  # win²×2
        self.radius_px = float(r * FINE_STRIDE)  # expectation in [-1, 1] ↦ ±radius_px

    def forward(self, fine: Tuple[torch.Tensor, torch.Tensor], coarse: Tuple[torch.Tensor, torch.Tensor],
                matches: Dict[str, torch.Tensor], coarse_widths: Tuple[int, int], *, return_heatmap: bool = False,
                chunk: int = 512) -> Dict[str, torch.Tensor]:
        """Refine K coarse matches inside w×w windows of the 1/2 maps (§III-E).

        Args:
            fine: (``feat_f0``, ``feat_f1``), B×C̃×H/2×W/2 fine maps of images A and B.
            coarse: (``feat_c0``, ``feat_c1``), B×N×C̄ coarse sequences after the RecFormer stack.
            matches: ``b_ids``, ``i_ids``, ``j_ids`` (K each): pair index and coarse cell of A / B.
            coarse_widths: (w_c0, w_c1), the coarse maps' widths (cell id → row, column).
            return_heatmap: also return ``heatmap``.
            chunk: without gradients the windows are processed this many at a time (the
                8C̄-channel LPFFN intermediates of thousands of windows would otherwise take GBs);
                results are identical.

        Returns:
            ``expec_f`` (K×2 in [-1, 1], eq. 12's expectation), ``offset`` (K×2, network px),
            ``std`` (K), and with ``return_heatmap`` ``heatmap`` (K×w², row-major over B's window).
        """
        (feat_f0, feat_f1), (feat_c0, feat_c1) = fine, coarse
        b_ids, i_ids, j_ids = matches["b_ids"], matches["i_ids"], matches["j_ids"]
        w_c0, w_c1 = coarse_widths
        k = b_ids.numel()
        if k > chunk and not torch.is_grad_enabled():
            parts = [self._windows(feat_f0, feat_f1, feat_c0, feat_c1, b_ids[i:i + chunk], i_ids[i:i + chunk],
                                   j_ids[i:i + chunk], w_c0, w_c1, return_heatmap) for i in range(0, k, chunk)]
            return {key: torch.cat([p[key] for p in parts]) for key in parts[0]}
        return self._windows(feat_f0, feat_f1, feat_c0, feat_c1, b_ids, i_ids, j_ids, w_c0, w_c1, return_heatmap)

    def _windows(self, feat_f0, feat_f1, feat_c0, feat_c1, b_ids, i_ids, j_ids, w_c0: int, w_c1: int,
                 return_heatmap: bool = False):
        k = b_ids.numel()
        c = feat_f0.shape[1]
        ww = self.win * self.win
        if k == 0:
            z = feat_f0.new_zeros(0, 2)
            res = {"expec_f": z, "offset": z, "std": feat_f0.new_zeros(0)}
            if return_heatmap:
                res["heatmap"] = feat_f0.new_zeros(0, ww)
            return res
        wa = crop_windows(feat_f0, b_ids, i_ids, w_c0, self.win)
        wb = crop_windows(feat_f1, b_ids, j_ids, w_c1, self.win)
        if self.concat_coarse:
            ca = self.down_proj(feat_c0[b_ids, i_ids])[:, None].expand(-1, ww, -1)
            cb = self.down_proj(feat_c1[b_ids, j_ids])[:, None].expand(-1, ww, -1)
            wa = self.merge_feat(torch.cat([wa, ca], -1))
            wb = self.merge_feat(torch.cat([wb, cb], -1))
        hw = (self.win, self.win)
        wa, wb = self.recformer(wa, wb, hw, hw)  # RecFormer × L2 inside the windows
        centre = wa[:, ww // 2]  # K×C
        with torch.autocast(device_type=wb.device.type, enabled=False):  # the read-out in float32 always
            sim = torch.einsum("kc,knc->kn", centre.float(), wb.float()) / c ** 0.5
            heat = torch.softmax(sim, 1)  # probability over B's window
            expec = heat @ self.grid  # K×2, expectation over the window grid
            var = heat @ self.grid ** 2 - expec ** 2
            std = var.clamp(min=1e-10).sqrt().sum(-1)
        res = {"expec_f": expec, "offset": expec * self.radius_px, "std": std}
        if return_heatmap:
            res["heatmap"] = heat
        return res
