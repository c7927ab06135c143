"""High-level use of FMRT on two images of any size and format."""
from __future__ import annotations

from typing import Any, Dict, Mapping, Optional, Union

import numpy as np
import torch

from .image import ImageLike
from .model import FMRT


@torch.inference_mode()
def match_images(model: Union[FMRT, str, Mapping[str, Any], Any], image0: ImageLike, image1: ImageLike,
                 resize: Optional[int] = 840, device: Optional[torch.device] = None, *,
                 conf: Union[str, Mapping[str, Any]] = "fmrt") -> Dict[str, np.ndarray]:
    """Match two images (paths, arrays or tensors; gray/RGB; any size).

    ``model``: an FMRT network, or any matcher — a registered name (``fmrt``, ``sift``,
    ``disk+lightglue``, ``trunk-mnn``, a plugin's), a conf dict, or a built
    :class:`~fmrt_sfm.matchers.base.BaseMatcher`. An FMRT network runs as the matcher of ``conf``
    (an ``fmrt`` conf name or dict, default ``fmrt``: scale search and sub-pixel step) with this
    network's weights: exactly what the ``fmrt`` matcher gives for that conf (the one inference
    path, :class:`fmrt_sfm.inference.FMRTInference`); the network's training mode is restored
    after. Each image's longer side is resized down to ``resize`` (None or 0: keep; never
    up). ``device``: where a named matcher runs (an FMRT network runs where it is). Returns numpy
    arrays: ``keypoints0``/``keypoints1`` (M×2, original pixels, pixel-centre convention) and
    ``confidence`` (M).
    """
    if not isinstance(model, FMRT):
        return _match_with_matcher(model, image0, image1, resize, device)
    from .inference import FMRTInference, InferenceOptions
    from .matchers.registry import conf_for

    c = conf_for(conf, resize=resize or 0)
    mconf = c["model"]
    if mconf.get("name") != "fmrt":
        raise ValueError(f"match_images: an FMRT network runs with an fmrt conf, not {mconf.get('name')!r}")
    if mconf.get("weights") or mconf.get("match_threshold") is not None:
        raise ValueError("match_images: the network passed in brings its own weights and threshold; "
                         "leave 'weights' and 'match_threshold' out of its conf")
    at = next(model.parameters()).device
    if device is not None and torch.device(device).type != at.type:
        raise ValueError(f"match_images: the FMRT network is on {at}, not {device}; move it with "
                         "model.to(device) or leave device out")
    inference = FMRTInference(model, InferenceOptions.from_conf(mconf))  # bf16: on a copy
    was_training = model.training
    inference.model.eval()
    try:
        resize_max = c["preprocessing"]["resize_max"]
        f0 = inference.extract_prepared(inference.prepare(image0, resize_max))
        f1 = inference.extract_prepared(inference.prepare(image1, resize_max))
        r = inference.match(f0, f1)
    finally:
        model.train(was_training)
    if r is None:
        z = np.zeros((0, 2), np.float32)
        return {"keypoints0": z, "keypoints1": z.copy(), "confidence": np.zeros(0, np.float32)}
    return {"keypoints0": r["keypoints0"].cpu().numpy(), "keypoints1": r["keypoints1"].cpu().numpy(),
            "confidence": r["scores"].cpu().numpy()}


def _match_with_matcher(matcher, image0: ImageLike, image1: ImageLike, resize: Optional[int], device
                        ) -> Dict[str, np.ndarray]:
    from .matchers.base import BaseMatcher
    from .matchers.registry import conf_for, load_matcher

    if not isinstance(matcher, BaseMatcher):
        matcher = load_matcher(conf_for(matcher, resize=resize or 0), device=device)
    f0 = matcher.extract(matcher.prepare(image0))
    f1 = matcher.extract(matcher.prepare(image1))
    r = matcher.match(f0, f1)
    return {"keypoints0": r["keypoints0"], "keypoints1": r["keypoints1"], "confidence": r["scores"]}
