"""Epipolar-guided second pass (option ``guided_matching`` of the inference path; not in the
paper): docs/design.md "Epipolar-guided second pass".

The fundamental matrix of the first pass's matches (pycolmap LO-RANSAC) restricts a second coarse
matching (the CMB with an epipolar ``band``) to cells within ``band`` network pixels of each
other's epipolar lines. The RTB's outputs do not depend on the band, so they are reused, and
matches of cells the first pass already holds keep its refined points: the FMB runs on the new
ones only (a window's refinement depends only on its two cells and the features).
"""
from __future__ import annotations

from typing import Dict, Mapping, Optional, Tuple

import torch

from ..model.fmb import coarse_grid
from ..model.fmrt import FMRT

GUIDE_DEFAULTS = {"band": 12.0, "max_error": 1.0, "min_inliers": 15}


def guide_options(value) -> Optional[Dict[str, float]]:
    """The matcher conf's ``guided_matching`` → :func:`epipolar_guided_pass`' keywords: None (off),
    ``"epipolar"`` (:data:`GUIDE_DEFAULTS`) or a dict overriding some of them."""
    if value is None:
        return None
    if value == "epipolar":
        return dict(GUIDE_DEFAULTS)
    if isinstance(value, Mapping) and set(value) <= set(GUIDE_DEFAULTS):
        out = dict(GUIDE_DEFAULTS, **value)
        num = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)  # noqa: E731
        if (all(num(v) for v in out.values()) and out["band"] > 0 and out["max_error"] > 0
                and float(out["min_inliers"]).is_integer() and out["min_inliers"] >= 8):
            return {"band": float(out["band"]), "max_error": float(out["max_error"]),
                    "min_inliers": int(out["min_inliers"])}
    raise ValueError(f"fmrt conf guided_matching must be None, 'epipolar' or a dict of {sorted(GUIDE_DEFAULTS)} "
                     f"(numbers: band > 0, max_error > 0, an integer min_inliers ≥ 8), got {value!r}")


def epipolar_guided_pass(model: FMRT, xa: Dict[str, torch.Tensor], xb: Dict[str, torch.Tensor],
                         coarse: Tuple[torch.Tensor, torch.Tensor], first: Dict[str, torch.Tensor], band: float = 12.0,
                         max_error: float = 1.0, min_inliers: int = 15) -> Optional[Dict[str, torch.Tensor]]:
    """Coarse and fine matching again, only between cells within ``band`` network pixels of the
    epipolar lines of the fundamental matrix that ``first``'s matches give (pycolmap LO-RANSAC at
    ``max_error`` network pixels). ``coarse``: the RTB outputs of the first pass (:meth:`FMRT.transform`
    on ``xa``, ``xb``); matches the first pass already holds keep its refined points. None (keep
    ``first``) when the matches give no F with ``min_inliers`` inliers, or the second pass none.

    Note: ``first["keypoints1"]`` must still be in ``xb``'s own (possibly turned) pixels.
    """
    from ..geometry import fundamental_matrix  # pycolmap: imported only when the pass runs

    k0 = first["keypoints0"].detach().double().cpu().numpy()
    k1 = first["keypoints1"].detach().double().cpu().numpy()
    est = fundamental_matrix(k0, k1, max_error)
    if est is None or est[1] < min_inliers:
        return None
    dev = xa["feat_c"].device
    F = torch.as_tensor(est[0], dtype=torch.float64, device=dev)[None]
    grid0, grid1 = coarse_grid(*xa["feat_c"].shape[-2:], dev), coarse_grid(*xb["feat_c"].shape[-2:], dev)
    m = model.cmb(coarse[0], coarse[1], xa["mask_c"], xb["mask_c"], band=(F, grid0, grid1, float(band)))
    if model.fmb is not None and "std" in first:
        fine = fine_reusing(model, xa, xb, coarse, m, first)
    else:
        fine = model.refine(xa, xb, coarse, m)
    out = model.matches(xa, xb, m, fine)
    return out if out["keypoints0"].shape[0] else None


def fine_reusing(model: FMRT, x0: Dict[str, torch.Tensor], x1: Dict[str, torch.Tensor],
                 coarse: Tuple[torch.Tensor, torch.Tensor], m: Dict[str, torch.Tensor],
                 prev: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """:meth:`FMRT.refine`'s output (``offset``, ``expec_f``, ``std``) for coarse matches ``m`` of the
    pair (x0, x1): taken from ``prev`` (an earlier :meth:`FMRT.matches` output on the same pair and
    RTB outputs) where it holds the same cells, computed for the others only."""
    n0 = x0["feat_c"].shape[-2] * x0["feat_c"].shape[-1]
    n1 = x1["feat_c"].shape[-2] * x1["feat_c"].shape[-1]
    b_ids, i_ids, j_ids = m["b_ids"], m["i_ids"], m["j_ids"]
    key = lambda b, i, j: (b.long() * n0 + i.long()) * n1 + j.long()  # noqa: E731
    pk = key(prev["batch_indexes"], prev["i_ids"], prev["j_ids"])
    order = torch.argsort(pk)
    pk_sorted = pk[order]
    k = key(b_ids, i_ids, j_ids)
    if len(pk_sorted):
        pos = torch.searchsorted(pk_sorted, k).clamp(max=len(pk_sorted) - 1)
        known, src = pk_sorted[pos] == k, order[pos]
    else:  # nothing to reuse
        known, src = torch.zeros_like(k, dtype=torch.bool), torch.zeros_like(k)
    offset = torch.empty(len(k), 2, dtype=prev["keypoints1"].dtype, device=k.device)
    expec = torch.empty(len(k), 2, dtype=prev["expec_f"].dtype, device=k.device)
    std = torch.empty(len(k), dtype=prev["std"].dtype, device=k.device)
    offset[known] = (prev["keypoints1"] - prev["keypoints1_coarse"])[src[known]]
    expec[known], std[known] = prev["expec_f"][src[known]], prev["std"][src[known]]
    new = ~known
    if new.any():
        f = model.refine(x0, x1, coarse, {"b_ids": b_ids[new], "i_ids": i_ids[new], "j_ids": j_ids[new]})
        offset[new] = f["offset"].to(offset.dtype)
        expec[new], std[new] = f["expec_f"].to(expec.dtype), f["std"].to(std.dtype)
    return {"offset": offset, "expec_f": expec, "std": std}
