"""``trunk-mnn``: the frozen backbone trunk's own matches — what FMRT starts from, before any of
its trained layers (neck, positional encoding, RecFormer, coarse matching, fine refinement).

For the ``cpu`` preset the trunk is XFeat's CNN (weights inside the FMRT checkpoint): its fused
64-d descriptors at 1/8 resolution are L2-normalised and matched by mutual nearest neighbour over
the whole 1/8 grid; keypoints are the cell centres (no sub-pixel refinement). Results tables carry
it as a row so that they say what the trained layers add (issue #14).
"""
from __future__ import annotations

from typing import Any, Dict

import numpy as np
import torch

from ..errors import UserError
from ..model.fmb import coarse_grid
from ..model.fmrt import to_original
from .base import empty_pair
from .fmrt import FMRTMatcher


class TrunkMNNMatcher(FMRTMatcher):
    """Mutual nearest neighbours of the trunk's 1/8 descriptors. Conf as ``fmrt`` (``weights``:
    the FMRT file whose trunk is used; ``min_similarity``: cosine similarity a match needs)."""

    default_conf = {**FMRTMatcher.default_conf, "name": "trunk-mnn", "min_similarity": 0.0}

    def _init(self, conf):
        super()._init(conf)
        if not hasattr(self.model.backbone, "trunk"):
            raise UserError(f"trunk-mnn: the weights' preset {self.model.config.name!r} has no frozen trunk "
                            f"(only XFeat-trunk presets such as 'cpu' do)")

    @torch.inference_mode()
    def extract(self, image_data) -> Dict[str, Any]:
        x = image_data.image.to(self.device)
        _, _, x8 = self.model.backbone.trunk(x)
        d = torch.nn.functional.normalize(x8[0].flatten(1), dim=0)  # C×N
        return {"desc": d, "mask_c": image_data.mask[0].flatten().to(self.device), "hw": tuple(x8.shape[-2:]),
                "scale": image_data.scale.to(self.device), "image_size": image_data.original_size}

    @torch.inference_mode()
    def match(self, feats0: Dict[str, Any], feats1: Dict[str, Any]) -> Dict[str, np.ndarray]:
        sim = feats0["desc"].T @ feats1["desc"]
        sim[~feats0["mask_c"]] = -2
        sim[:, ~feats1["mask_c"]] = -2
        j = sim.argmax(1)
        i_back = sim.argmax(0)
        i = torch.arange(sim.shape[0], device=sim.device)
        ok = (i_back[j] == i) & (sim[i, j] > float(self.conf["min_similarity"])) & feats0["mask_c"]
        if not ok.any():
            return empty_pair()
        i, j = i[ok], j[ok]
        g0 = coarse_grid(*feats0["hw"], sim.device)
        g1 = coarse_grid(*feats1["hw"], sim.device)
        k0 = to_original(g0[i], feats0["scale"]).float().cpu().numpy()
        k1 = to_original(g1[j], feats1["scale"]).float().cpu().numpy()
        return {"keypoints0": k0.astype(np.float32), "keypoints1": k1.astype(np.float32),
                "scores": sim[i, j].float().cpu().numpy().astype(np.float32)}
