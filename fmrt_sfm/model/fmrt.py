"""FMRT: the whole network, as a numbered walk through the paper's Fig. 2.

1. CNN backbone → coarse (1/8) and fine (1/2) maps                         (§III-B)
2. RTB: AWPE added to the coarse maps, RecFormer ×L1 self/cross            (§III-C, eqs. 1–9)
3. CMB: dual-softmax confidence, mutual nearest neighbours, G > ρ          (§III-D, eqs. 10–11)
4. FMB: w×w windows, RecFormer ×L2, heatmap expectation refines P_B        (§III-E)

``extract`` runs everything that depends on one image only (steps 1 and AWPE), so a pipeline can
compute it once per image and reuse it across all pairs; ``match_extracted`` runs the rest, one
method per block: ``transform`` (2), ``cmb`` (3), ``refine`` (4), ``matches`` (the keypoints).

Only the paper's network lives here. What runs around it at inference (view search, the
epipolar-guided second pass, the sub-pixel step, finalisation to original pixels) is
:mod:`fmrt_sfm.inference`, the one path every front end calls.
"""
from __future__ import annotations

from typing import Any, Dict, Optional, Tuple

import torch
from torch import nn

from ..config import FMRTConfig
from .awpe import build_pos_encoding
from .backbone import build_backbone
from .cmb import CMB, border_mask, log_dual_softmax, mutual_nn_matches, score_matrix
from .fmb import FMB, coarse_grid
from .recformer import RecFormerStack, i2s


class FMRT(nn.Module):
    """Detector-free matcher. See :meth:`forward` for the input/output schema."""

    def __init__(self, config: FMRTConfig):
        super().__init__()
        self.config = config
        self.backbone = build_backbone(config)
        self.pos_encoding = build_pos_encoding(config.pos_encoding, config.d_coarse, config.awpe_hidden)
        self.coarse_transformer = RecFormerStack(config.d_coarse, config.coarse, config.l1)
        self.cmb = CMB(config)
        self.fmb = FMB(config) if config.use_fmb else None

    # -- per-image stage ------------------------------------------------------------------
    def extract(self, image: torch.Tensor, mask: Optional[torch.Tensor] = None,
                search_map: bool = False) -> Dict[str, torch.Tensor]:
        """image: B×1×H×W, H and W multiples of 8; mask: B×H/8×W/8 bool (True = real pixels).

        Returns ``feat_c`` (B×C̄×H/8×W/8, positional encoding added), ``seq_c`` (B×N×C̄: ``feat_c``
        after the RTB's first self-attention step, which depends on this image only and so is
        computed here once per image instead of once per pair), ``feat_f`` (B×C̃×H/2×W/2),
        ``mask_c`` (B×H/8×W/8 bool); with ``search_map`` also ``search_c``, the 1/8 map the
        rotation / scale search compares (fmrt_sfm/inference/search.py), from the same backbone pass.
        """
        b, _, h, w = image.shape
        if h % 8 or w % 8:
            raise ValueError(f"image size {w}×{h} is not a multiple of 8; pad it (fmrt_sfm.image.preprocess)")
        outs = self.backbone(image, with_search_map=True) if search_map else self.backbone(image)
        feat_c, feat_f = outs[:2]
        if mask is None:
            mask = torch.ones(b, h // 8, w // 8, dtype=torch.bool, device=image.device)
        feat_c = self.pos_encoding(feat_c, mask.bool())  # eq. 1: F^p = F + F^pos
        x = {"feat_c": feat_c, "seq_c": self._first_self(feat_c, mask.bool()), "feat_f": feat_f,
             "mask_c": mask.bool()}
        if search_map:
            x["search_c"] = outs[2]
        return x

    def _first_self(self, feat_c: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return self.coarse_transformer.first_self(i2s(feat_c), tuple(feat_c.shape[-2:]), mask.flatten(1))

    def _extract_pair(self, data):
        img0, img1 = data["image0"], data["image1"]
        m0, m1 = data.get("mask0"), data.get("mask1")
        if img0.shape == img1.shape:  # one backbone pass for both (as LoFTR)
            if (m0 is None) != (m1 is None):  # one mask given: the other image is all valid
                full = torch.ones_like(m0 if m0 is not None else m1, dtype=torch.bool)
                m0 = full if m0 is None else m0
                m1 = full if m1 is None else m1
            mask = None if m0 is None else torch.cat([m0, m1])
            x = self.extract(torch.cat([img0, img1]), mask)
            b = img0.shape[0]
            return ({k: v[:b] for k, v in x.items()}, {k: v[b:] for k, v in x.items()})
        return self.extract(img0, m0), self.extract(img1, m1)

    # -- pair stage: RTB → CMB → FMB ------------------------------------------------------
    def transform(self, x0: Dict[str, torch.Tensor], x1: Dict[str, torch.Tensor]) -> Tuple[torch.Tensor, torch.Tensor]:
        """2. RTB on two outputs of :meth:`extract`: RecFormer × L1 (eq. 9's four steps per
        repetition) → the coarse sequences (B×N0×C̄, B×N1×C̄) that CMB and FMB read."""
        h0, w0 = x0["feat_c"].shape[-2:]
        h1, w1 = x1["feat_c"].shape[-2:]
        # per-image part of the RTB (its first self-attention step): from extract, or computed here
        # for feature dicts that lack it
        fa = x0["seq_c"] if "seq_c" in x0 else self._first_self(x0["feat_c"], x0["mask_c"])
        fb = x1["seq_c"] if "seq_c" in x1 else self._first_self(x1["feat_c"], x1["mask_c"])
        ma, mb = x0["mask_c"].flatten(1), x1["mask_c"].flatten(1)
        return self.coarse_transformer(fa, fb, (h0, w0), (h1, w1), ma, mb, first_self_done=True)

    def refine(self, x0: Dict[str, torch.Tensor], x1: Dict[str, torch.Tensor], coarse: Tuple[torch.Tensor, torch.Tensor],
               m: Dict[str, torch.Tensor], *, return_heatmaps: bool = False) -> Optional[Dict[str, torch.Tensor]]:
        """4. FMB on coarse matches ``m`` (``b_ids``, ``i_ids``, ``j_ids``): the image-1 ``offset``
        (network px), ``expec_f``, ``std`` (and ``heatmap``) of each; None for a network without
        FMB."""
        if self.fmb is None:
            return None
        w0, w1 = x0["feat_c"].shape[-1], x1["feat_c"].shape[-1]
        return self.fmb((x0["feat_f"], x1["feat_f"]), coarse, {"b_ids": m["b_ids"], "i_ids": m["i_ids"],
                                                               "j_ids": m["j_ids"]}, (w0, w1),
                        return_heatmap=return_heatmaps)

    @staticmethod
    def matches(x0: Dict[str, torch.Tensor], x1: Dict[str, torch.Tensor], m: Dict[str, torch.Tensor],
                fine: Optional[Dict[str, torch.Tensor]]) -> Dict[str, torch.Tensor]:
        """Coarse matches ``m`` and :meth:`refine`'s ``fine`` → the pair's matches in network pixels:
        ``keypoints0`` (image-0 cell centres), ``keypoints1`` (image-1 cell centres moved by the
        fine offset; only image-1 points move), ``keypoints1_coarse``, ``confidence``,
        ``batch_indexes``, ``i_ids``, ``j_ids`` and (with an FMB) ``expec_f``, ``std``."""
        dev = x0["feat_c"].device
        b_ids, i_ids, j_ids = m["b_ids"], m["i_ids"], m["j_ids"]
        kpts0 = coarse_grid(*x0["feat_c"].shape[-2:], dev)[i_ids]
        kpts1_c = coarse_grid(*x1["feat_c"].shape[-2:], dev)[j_ids]
        out: Dict[str, Any] = {}
        if fine is not None:
            kpts1 = kpts1_c + fine["offset"]
            out.update(expec_f=fine["expec_f"], std=fine["std"])
            if "heatmap" in fine:
                out["heatmap"] = fine["heatmap"]
        else:
            kpts1 = kpts1_c
        out.update(keypoints0=kpts0, keypoints1=kpts1, keypoints1_coarse=kpts1_c, confidence=m["mconf"],
                   batch_indexes=b_ids, i_ids=i_ids, j_ids=j_ids)
        return out

    def match_extracted(self, x0: Dict[str, torch.Tensor], x1: Dict[str, torch.Tensor],
                        supervision: Optional[Dict[str, torch.Tensor]] = None, *,
                        return_heatmaps: bool = False) -> Dict[str, Any]:
        """RTB + CMB + FMB on two outputs of :meth:`extract`. Keypoints are in network pixels
        (:meth:`matches`). ``supervision`` (training: GT coarse matches ``spv_*``): the dense
        confidence matrix for the loss, and the FMB on LoFTR's sample of predicted and GT matches.
        ``return_heatmaps``: also return FMB's window distributions (``heatmap``, M×w²)."""
        fa, fb = self.transform(x0, x1)
        out: Dict[str, Any] = {}
        if supervision is not None:
            cfg = self.config
            ma, mb = x0["mask_c"].flatten(1), x1["mask_c"].flatten(1)
            log_g = log_dual_softmax(score_matrix(fa, fb, cfg.temperature), ma, mb)  # eq. 10
            g = log_g.exp()
            out["conf_matrix"] = g
            out["log_conf_matrix"] = log_g
            with torch.no_grad():
                m = mutual_nn_matches(g.detach(), cfg.match_threshold, border_mask(x0["mask_c"], cfg.border_rm),
                                      border_mask(x1["mask_c"], cfg.border_rm))  # eq. 11
            out["num_pred_coarse"] = torch.tensor(m["b_ids"].numel())
            m = self._training_fine_samples(m, supervision, ma, mb)
        else:
            m = self.cmb(fa, fb, x0["mask_c"], x1["mask_c"])  # 3. CMB
        out.update(self.matches(x0, x1, m, self.refine(x0, x1, (fa, fb), m, return_heatmaps=return_heatmaps)))
        return out

    def _training_fine_samples(self, m, spv, ma, mb):
        """LoFTR's recipe: a random subset of predicted coarse matches, padded with GT matches."""
        cfg = self.config
        dev = ma.device
        n_max = int(min(ma.sum(1).max().item(), mb.sum(1).max().item()))
        n_train = max(int(n_max * cfg.train_coarse_percent), cfg.train_pad_num_gt_min + 1)
        n_pred = m["b_ids"].numel()
        n_gt = spv["spv_b_ids"].numel()
        if n_pred <= n_train - cfg.train_pad_num_gt_min:
            pred_idx = torch.arange(n_pred, device=dev)
        else:
            pred_idx = torch.randint(n_pred, (n_train - cfg.train_pad_num_gt_min,), device=dev)
        n_pad = max(n_train - n_pred, cfg.train_pad_num_gt_min) if n_gt else 0
        gt_idx = torch.randint(max(n_gt, 1), (n_pad,), device=dev)
        cat = lambda a, b: torch.cat([a[pred_idx], b[gt_idx]])  # noqa: E731
        return {
            "b_ids": cat(m["b_ids"], spv["spv_b_ids"]),
            "i_ids": cat(m["i_ids"], spv["spv_i_ids"]),
            "j_ids": cat(m["j_ids"], spv["spv_j_ids"]),
            "mconf": cat(m["mconf"], torch.zeros(n_gt, device=dev)),
        }

    def forward(self, data: Dict[str, torch.Tensor], *, return_heatmaps: bool = False) -> Dict[str, torch.Tensor]:
        """Match a batch of image pairs (``return_heatmaps``: see :meth:`match_extracted`).

        Args:
            data: ``image0``, ``image1``: B×1×H×W grayscale in [0, 1], sides multiples of 8
                (pairs in one batch share a size; image0 and image1 may differ);
                optional ``mask0``/``mask1``: B×H/8×W/8 bool validity of coarse cells (padding = False);
                optional ``scale0``/``scale1``: B×2 (sx, sy) original/network size, to return
                keypoints in original pixels; in training, supervision keys ``spv_b_ids``,
                ``spv_i_ids``, ``spv_j_ids`` (GT coarse matches; see fmrt_sfm.training.supervision).

        Returns:
            A new dict (``data`` is not modified): ``keypoints0``, ``keypoints1``: M×2 (x, y) in
            hloc's pixel-centre convention (original pixels when scales are given, else network
            pixels); ``confidence``: M; ``batch_indexes``: M (pair index of each match). Matches of
            all pairs are concatenated; select one pair with ``batch_indexes == b``. In training
            also ``conf_matrix`` (B×N0×N1), ``expec_f`` (M×2 in [-1, 1]), ``std`` (M), the cell ids
            ``i_ids``/``j_ids`` and ``keypoints1_coarse``.
        """
        x0, x1 = self._extract_pair(data)
        spv = None
        if self.training and "spv_b_ids" in data:
            spv = {k: data[k] for k in ("spv_b_ids", "spv_i_ids", "spv_j_ids")}
        out = self.match_extracted(x0, x1, spv, return_heatmaps=return_heatmaps)
        for i in (0, 1):
            s = data.get(f"scale{i}")
            if s is not None:
                k = f"keypoints{i}"
                out[f"{k}_network"] = out[k]
                out[k] = to_original(out[k], s[out["batch_indexes"]])
        return out


def to_original(kpts: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Network pixels → original pixels, pixel-centre convention: (p + 0.5)·s − 0.5."""
    return (kpts + 0.5) * scale - 0.5
