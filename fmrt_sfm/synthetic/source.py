"""The ``rendered`` training source: pairs rendered on the fly with exact depth and poses.

``TrainConfig.sources["rendered"] = {"weight": 1.0, "photos": "DATA/photos", ...}``
yields, at the network size ``TrainConfig.size``, the same keys as the ``megadepth`` source:
image0/1 (1×H×W float gray [0, 1]), mask0/1 (H/8×W/8 bool), valid0/1 (H×W bool, all True: every
pixel is real content; pixels without a surface, e.g. sky, have depth 0), depth0/1 (H×W metres,
0 = none), K0/1 (3×3, pixel-centre convention), T_0to1 (4×4) and ``source: "rendered"``. So it
can be mixed with ``megadepth`` in one batch (not with ``homographic``, whose samples carry
H_0to1 instead of depth/pose).

Scenes: each epoch uses ``scenes_per_epoch`` fresh scenes (the ``scenes`` kinds alternating:
rooms and streets by default; ``object`` scenes turn the camera around a few boxes, by up to
``object_angle`` = 80°),
built once per data-loader worker and cached; scene content is a function of (seed, scene id),
and the pair drawn for index i a function of (seed, epoch, i) — deterministic like the
homographic source. Textures are cut from the *training* part of the photo pool (the same
hash split as the homographic source, so its validation photos stay unseen) plus procedural ones.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Tuple

import cv2
import numpy as np
import torch

from ..log import logger
from .render import covisible_share, photometric_rgb, render
from .scene import SCENES, Camera, Scene, build_scene, intrinsics
from .textures import PhotoPool, TextureFactory, check_photo_root


class RenderedPairs(torch.utils.data.Dataset):
    """Map-style dataset of ``length`` rendered pairs at ``size`` = (W, H)."""

    def __init__(self, size: Tuple[int, int] = (320, 240), length: int = 100000, seed: int = 0,
                 photos: Optional[Sequence[Path]] = None, scenes: Sequence[str] = ("room", "street"),
                 scenes_per_epoch: int = 8, max_angle: float = 45.0, min_overlap: float = 0.25,
                 photometric: float = 1.0, hfov: Tuple[float, float] = (45.0, 75.0), texture_size: int = 128,
                 supersample: int = 1, object_angle: float = 80.0):
        for k in scenes:
            if k not in SCENES:
                raise ValueError(f"rendered source: unknown scene kind {k!r}; use any of {', '.join(SCENES)}")
        if supersample < 1:
            raise ValueError("rendered source: supersample must be ≥ 1")
        self.size = (int(size[0]), int(size[1]))
        self.length = length
        self.seed = seed
        self.epoch = 0
        self.photo_paths = list(photos) if photos else []
        self.kinds = list(scenes)
        self.scenes_per_epoch = max(1, int(scenes_per_epoch))
        self.max_angle = float(max_angle)
        self.object_angle = float(object_angle)
        self.min_overlap = float(min_overlap)
        self.photometric = float(photometric)
        self.hfov = tuple(hfov)
        self.texture_size = int(texture_size)
        self.supersample = int(supersample)
        self._textures: Optional[TextureFactory] = None
        self._scenes: Dict[int, Scene] = {}

    def __len__(self):
        return self.length

    def set_epoch(self, epoch: int):
        self.epoch = epoch

    # -- scenes --------------------------------------------------------------------------------
    def _factory(self) -> TextureFactory:
        if self._textures is None:
            pool = PhotoPool(self.photo_paths, max_side=512, cache=16) if self.photo_paths else None
            self._textures = TextureFactory(pool, size=self.texture_size)
        return self._textures

    def scene(self, scene_id: int) -> Scene:
        if scene_id not in self._scenes:
            rng = np.random.default_rng([self.seed, scene_id, 3])
            kind = self.kinds[scene_id % len(self.kinds)]
            self._scenes[scene_id] = build_scene(kind, rng, self._factory())
            # keep this epoch's scenes only
            lo = (scene_id // self.scenes_per_epoch) * self.scenes_per_epoch
            for k in [k for k in self._scenes if not lo <= k < lo + self.scenes_per_epoch]:
                del self._scenes[k]
        return self._scenes[scene_id]

    # -- pairs ---------------------------------------------------------------------------------
    def sample_pair(self, idx: int) -> Tuple[Scene, Camera, Camera, float]:
        """Scene and two cameras for index ``idx`` (overlap ≥ min_overlap when it can be found)."""
        rng = np.random.default_rng([self.seed, self.epoch, idx, 11])
        W, H = self.size
        sid = self.epoch * self.scenes_per_epoch + int(rng.integers(self.scenes_per_epoch))
        sc = self.scene(sid)
        best = None
        for _ in range(12):
            fo = sc.focus[int(rng.integers(len(sc.focus)))]
            K0 = intrinsics(W, H, rng.uniform(*self.hfov))
            K1 = intrinsics(W, H, rng.uniform(*self.hfov))
            cam0 = sc.sample_view(rng, K0, W, H, focus=fo, tries=10)
            if cam0 is None:
                continue
            d0 = cam0.center - fo.point
            cam1 = sc.sample_view(rng, K1, W, H, focus=fo, around=d0 / np.linalg.norm(d0),
                                  angle_range=(0.0, self.object_angle if sc.kind == "object" else self.max_angle),
                                  tries=10)
            if cam1 is None:
                continue
            # overlap on quarter-resolution geometry renders (cheap)
            s0, s1 = cam0.resized(W // 4, H // 4), cam1.resized(W // 4, H // 4)
            g0, g1 = render(sc, s0, with_rgb=False), render(sc, s1, with_rgb=False)
            ov = min(covisible_share(g0, g1, 1), covisible_share(g1, g0, 1))
            if best is None or ov > best[3]:
                best = (sc, cam0, cam1, ov)
            if ov >= self.min_overlap:
                break
        if best is None:
            raise RuntimeError(f"rendered source: cannot place cameras in scene {sid}")
        return best

    def _render(self, sc: Scene, cam: Camera):
        if self.supersample == 1:
            v = render(sc, cam)
            return v.rgb, v.depth
        s = self.supersample
        big = render(sc, cam.resized(cam.width * s, cam.height * s)).rgb
        rgb = cv2.resize(big, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
        return rgb, render(sc, cam, with_rgb=False).depth

    def __getitem__(self, idx: int) -> Dict[str, Any]:
        sc, cam0, cam1, ov = self.sample_pair(idx)
        rng = np.random.default_rng([self.seed, self.epoch, idx, 12])
        W, H = self.size
        out: Dict[str, Any] = {}
        # tensors are made with numpy + torch.from_numpy (no torch kernels: cheap in busy workers)
        for i, (cam, strength) in enumerate(((cam0, 0.5 * self.photometric), (cam1, self.photometric))):
            rgb, depth = self._render(sc, cam)
            gray = cv2.cvtColor(photometric_rgb(rgb, rng, strength), cv2.COLOR_RGB2GRAY)
            out[f"image{i}"] = torch.from_numpy((gray.astype(np.float32) * np.float32(1 / 255.0))[None])
            out[f"mask{i}"] = torch.from_numpy(np.ones((H // 8, W // 8), bool))
            out[f"valid{i}"] = torch.from_numpy(np.ones((H, W), bool))
            out[f"depth{i}"] = torch.from_numpy(depth)
            out[f"K{i}"] = torch.from_numpy(cam.K.astype(np.float32))
        out["T_0to1"] = torch.from_numpy((cam1.T @ np.linalg.inv(cam0.T)).astype(np.float32))
        out["source"] = "rendered"
        return out


TRAIN_KEYS = {"weight", "photos", "root", "scenes", "scenes_per_epoch", "max_angle", "object_angle", "min_overlap",
              "photometric", "hfov", "texture_size", "supersample"}


def training_source(spec: Dict[str, Any], cfg, seed: int) -> RenderedPairs:
    """Factory for ``TrainConfig.sources["rendered"]``. Keys: photos (or root; texture photo
    folder, "none" for procedural only; default: the homographic source's root), scenes
    (["room", "street"]; also "object": boxes seen from around; the kinds take turns by scene id, so
    a kind named twice gets twice the share, e.g. ["object", "object", "room", "street"] for half
    objects), scenes_per_epoch (8), max_angle
    (45°, largest viewing-direction change of room and street pairs), object_angle (80°, the same
    for object pairs),
    min_overlap (0.25), photometric (1.0), hfov ([45, 75]°), texture_size (128), supersample (1)."""
    from ..errors import UserError
    from ..datasets.folder import split_photos

    unknown = set(spec) - TRAIN_KEYS
    if unknown:
        raise UserError(f"training source rendered: unknown keys {sorted(unknown)}; known: {sorted(TRAIN_KEYS)}")
    root = spec.get("photos", spec.get("root"))
    if root is None:
        root = cfg.sources.get("homographic", {}).get("root")
    photos = []
    if root is not None and str(root).lower() != "none":
        check_photo_root(Path(root))
        photos, _ = split_photos(Path(root))
    else:
        logger.warning("training source rendered: no photo folder; procedural textures only")
    kw = {k: spec[k] for k in ("scenes", "scenes_per_epoch", "max_angle", "object_angle", "min_overlap",
                               "photometric", "texture_size", "supersample") if k in spec}
    if "hfov" in spec:
        kw["hfov"] = tuple(spec["hfov"])
    try:
        return RenderedPairs(size=tuple(cfg.size), length=cfg.epoch_steps * cfg.batch_size, seed=seed,
                             photos=photos, **kw)
    except ValueError as e:
        raise UserError(str(e)) from e
