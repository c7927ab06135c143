"""L = L_c + β·L_f (paper eq. 12)."""
from __future__ import annotations

from typing import Dict, Optional

import torch

from ..config import FMRTConfig
from .supervision import epipolar_negatives, fine_targets


def coarse_loss(log_conf: torch.Tensor, spv: Dict[str, torch.Tensor], mask0, mask1, cfg: FMRTConfig
                ) -> torch.Tensor:
    """Eq. 9 (BCE over GT positives and all other valid entries), or LoFTR's focal variant.

    Takes log G (B×N0×N1) so that log G at the positives keeps its gradient however small G is.
    """
    eps = 1e-6
    conf = log_conf.exp().clamp(max=1 - eps)
    pos = torch.zeros_like(conf, dtype=torch.bool)
    pos[spv["spv_b_ids"], spv["spv_i_ids"], spv["spv_j_ids"]] = True
    valid = mask0.flatten(1)[:, :, None] & mask1.flatten(1)[:, None, :]
    neg = valid & ~pos
    if "spv_known0" in spv:  # sparse labels: an unlabelled cell is not known to be unmatched
        neg &= spv["spv_known0"][:, :, None] | spv["spv_known1"][:, None, :]
    if cfg.coarse_loss == "focal":
        a, g = cfg.focal_alpha, cfg.focal_gamma
        lp = -a * (1 - conf[pos]) ** g * log_conf[pos]
        ln = -(1 - a) * conf[neg] ** g * torch.log1p(-conf[neg])
    else:
        lp = -log_conf[pos]
        ln = -torch.log1p(-conf[neg])
    loss_pos = lp.mean() if lp.numel() else conf.sum() * 0
    loss_neg = ln.mean() if ln.numel() else conf.sum() * 0
    return loss_pos + loss_neg


def epipolar_loss(log_conf: torch.Tensor, spv: Dict[str, torch.Tensor], mask0, mask1, cfg: FMRTConfig
                  ) -> Optional[torch.Tensor]:
    """BCE (or focal) on the cell pairs beyond ``cfg.coarse_epipolar_px`` from each other's epipolar
    lines (``epipolar_negatives``), summed and divided by the number of GT positives: a confident
    false match costs what a missed positive does, in a labelled row or not (a mean over the ~10⁶
    pairs, nearly all at G ≈ 0, would dilute it to nothing; docs/design.md). None when the batch
    carries no epipolar geometry; 0 when it has no positives (and is then logged as 0)."""
    epi = epipolar_negatives(spv, cfg.coarse_epipolar_px)
    if epi is None:
        return None
    valid = mask0.flatten(1)[:, :, None] & mask1.flatten(1)[:, None, :]
    pos = torch.zeros_like(epi)
    pos[spv["spv_b_ids"], spv["spv_i_ids"], spv["spv_j_ids"]] = True
    c = log_conf[epi & valid & ~pos].exp().clamp(max=1 - 1e-6)
    if cfg.coarse_loss == "focal":
        le = -(1 - cfg.focal_alpha) * c ** cfg.focal_gamma * torch.log1p(-c)
    else:
        le = -torch.log1p(-c)
    npos = pos.sum()
    return le.sum() / npos.clamp(min=1) * (npos > 0)


def fine_loss(out: Dict[str, torch.Tensor], spv: Dict[str, torch.Tensor], w1: int, radius_px: float,
              cfg: FMRTConfig) -> Dict[str, torch.Tensor]:
    """Eq. 13: mean L2 distance between predicted and GT offsets (window units) over samples whose
    GT offset is within γ px; targets beyond the window are clamped to its border."""
    gt, off_px = fine_targets(spv["spv_w_pt0"], out["batch_indexes"], out["i_ids"], out["j_ids"], w1, radius_px)
    ok = torch.isfinite(gt).all(-1) & (off_px.abs().amax(-1) <= cfg.gamma)
    if not ok.any():
        z = out["expec_f"].sum() * 0
        return {"loss_f": z, "num_fine": ok.sum(), "fine_ok": ok}
    err = torch.linalg.norm(out["expec_f"][ok] - gt[ok].clamp(-1, 1), dim=-1)
    return {"loss_f": err.mean(), "num_fine": ok.sum(), "fine_ok": ok}


def fine_epipolar_loss(out: Dict[str, torch.Tensor], data: Dict[str, torch.Tensor], ok: torch.Tensor,
                       radius_px: float) -> Optional[torch.Tensor]:
    """Mean distance (window units) of the refined point P_B^f to the epipolar line of P_A^c, over
    the fine samples that L_f does not supervise (``ok`` False: no GT offset, or one beyond γ)
    whose window that line crosses. The line
    is taken in view B's network pixels around the window centre (the rays' Jacobian
    ``epi_jac1``: exact up to the lens distortion's curvature across ±4 px). None without
    epipolar geometry or without such samples."""
    if "E_0to1" not in data or "epi_jac1" not in data:
        return None
    b, i, j = out["batch_indexes"], out["i_ids"], out["j_ids"]
    r0 = data["epi_ray0"][b, i].float()
    r1 = data["epi_ray1"][b, j].float()
    J = data["epi_jac1"][b, j].float()  # K×2×2
    line = torch.einsum("kab,kb->ka", data["E_0to1"][b].float(), torch.cat([r0, torch.ones_like(r0[:, :1])], -1))
    # ray(P) ≈ r1 + J·u, u = P − centre (network px): line·[ray, 1] = nᵀu + c with n = Jᵀ·line[:2]
    n = torch.einsum("kab,ka->kb", J, line[:, :2])
    c = (line[:, :2] * r1).sum(-1) + line[:, 2]
    norm = torch.linalg.norm(n, dim=-1)
    d_centre = c.abs() / norm  # distance of the window centre, px
    use = ~ok & torch.isfinite(d_centre) & (norm > 0) & (d_centre < radius_px)
    if not use.any():
        return None
    u = out["expec_f"][use] * radius_px  # P_B^f − P_B^c
    d = ((n[use] * u).sum(-1) + c[use]).abs() / norm[use]
    return (d / radius_px).mean()


def fmrt_loss(out: Dict[str, torch.Tensor], data: Dict[str, torch.Tensor], cfg: FMRTConfig,
              radius_px: float) -> Dict[str, torch.Tensor]:
    b, _, h0, w0 = data["image0"].shape
    h1, w1 = data["image1"].shape[-2] // 8, data["image1"].shape[-1] // 8
    m0 = data.get("mask0", torch.ones(b, h0 // 8, w0 // 8, dtype=torch.bool, device=out["conf_matrix"].device))
    m1 = data.get("mask1", torch.ones(b, h1, w1, dtype=torch.bool, device=out["conf_matrix"].device))
    lc = coarse_loss(out["log_conf_matrix"], data, m0, m1, cfg)
    res = {"loss_c": lc}
    if cfg.coarse_epipolar_weight > 0:
        le = epipolar_loss(out["log_conf_matrix"], data, m0, m1, cfg)
        if le is not None:  # logged apart; L_c + w·L_epi is the coarse loss that is optimised
            res["loss_epi"] = le
            lc = lc + cfg.coarse_epipolar_weight * le
    if "expec_f" in out:
        res.update(fine_loss(out, data, w1, radius_px, cfg))
        ok = res.pop("fine_ok")
        lf = res["loss_f"]
        if cfg.fine_epipolar_weight > 0:
            lfe = fine_epipolar_loss(out, data, ok, radius_px)
            if lfe is not None:  # logged apart as loss_f_epi
                res["loss_f_epi"] = lfe
                lf = lf + cfg.fine_epipolar_weight * lfe
        res["loss"] = lc + cfg.beta * lf
    else:
        res["loss"] = lc
    return res
