"""High-level use of FMRT on two images of any size and format."""
from __future__ import annotations

from typing import Dict, Optional

import numpy as np
import torch

from .image import ImageLike, preprocess
from .model import FMRT
from .model.fmrt import finalize_matches


@torch.inference_mode()
def match_images(model: FMRT, image0: ImageLike, image1: ImageLike, resize: Optional[int] = 840,
                 device: Optional[torch.device] = None) -> Dict[str, np.ndarray]:
    """Match two images (paths, arrays or tensors; gray/RGB; any size).

    Each image's longer side is resized to ``resize`` (None: keep), floored to a multiple of 8 and
    zero-padded with a validity mask. Returns numpy arrays: ``keypoints0``/``keypoints1`` (M×2,
    original pixels, pixel-centre convention) and ``confidence`` (M).
    """
    device = device or next(model.parameters()).device
    p0, p1 = preprocess(image0, resize), preprocess(image1, resize)
    data = {
        "image0": p0.image.to(device), "image1": p1.image.to(device),
        "mask0": p0.mask.to(device), "mask1": p1.mask.to(device),
        "scale0": p0.scale.to(device), "scale1": p1.scale.to(device),
    }
    was_training = model.training
    model.eval()
    try:
        out = model(data)
    finally:
        model.train(was_training)
    k0, k1, conf = finalize_matches(out["keypoints0"].float(), out["keypoints1"].float(), out["confidence"].float(),
                                    p1.original_size)
    return {"keypoints0": k0.cpu().numpy(), "keypoints1": k1.cpu().numpy(), "confidence": conf.cpu().numpy()}
