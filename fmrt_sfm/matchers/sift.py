"""``sift``: the classical baseline — SIFT (COLMAP's via pycolmap, or OpenCV's) with mutual
nearest-neighbour matching and Lowe's ratio test (hloc's ``NN-ratio`` matcher).

Keypoints are returned in hloc's pixel-centre convention: COLMAP puts the centre of the top-left
pixel at (0.5, 0.5), so pycolmap keypoints are shifted by −0.5; OpenCV's use (0, 0) once its
first-octave upscaling is pixel-centre aligned (``enable_precise_upscale``; without it, OpenCV
keypoints are 0.25 px off, which older versions get corrected for).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Tuple

import cv2
import numpy as np
import torch

from ..image import read_image
from .base import BaseMatcher


def resize_max_uint8(image: np.ndarray, resize_max) -> Tuple[np.ndarray, Tuple[float, float]]:
    """Downscale (never upscale) so that the longer side is ≤ resize_max; returns (image, (sx, sy))
    with s = original / resized per axis."""
    h, w = image.shape[:2]
    if resize_max and max(h, w) > resize_max:
        s = resize_max / max(h, w)
        nw, nh = max(1, int(round(w * s))), max(1, int(round(h * s)))
        image = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
        return image, (w / nw, h / nh)
    return image, (1.0, 1.0)


def to_uint8_gray(image) -> np.ndarray:
    if isinstance(image, (str, Path)):
        return read_image(image, grayscale=True)
    if isinstance(image, torch.Tensor):
        t = image.detach().cpu()
        while t.ndim > 3:
            t = t[0]
        arr = t.permute(1, 2, 0).numpy() if t.ndim == 3 else t.numpy()
        if arr.dtype != np.uint8:
            arr = (np.clip(arr, 0, 1) * 255).round().astype(np.uint8)
        image = arr
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 3:
        image = cv2.cvtColor(np.ascontiguousarray(image[:, :, :3]), cv2.COLOR_RGB2GRAY)
    if image.dtype != np.uint8:
        image = (np.clip(image, 0, 1) * 255).round().astype(np.uint8)
    return np.ascontiguousarray(image)


def rescale_keypoints(kpts: np.ndarray, scale: Tuple[float, float]) -> np.ndarray:
    """Resized-image pixels → original pixels, pixel-centre convention: (p + 0.5)·s − 0.5."""
    s = np.asarray(scale, np.float64)[None]
    return ((kpts.astype(np.float64) + 0.5) * s - 0.5).astype(np.float32)


@torch.inference_mode()
def nearest_neighbour_matches(desc0: torch.Tensor, desc1: torch.Tensor, ratio_threshold: float = 0.8,
                              mutual_check: bool = True, distance_threshold=None, chunk: int = 2048
                              ) -> Tuple[np.ndarray, np.ndarray]:
    """hloc's nearest-neighbour matcher on L2-normalised descriptors (N0×D, N1×D).

    Returns ``matches0`` (N0 int32, -1 = unmatched) and ``matching_scores0`` (N0, cosine similarity).
    Chunked over rows so memory stays O(chunk·N1).
    """
    n0, n1 = desc0.shape[0], desc1.shape[0]
    matches0 = np.full(n0, -1, np.int32)
    scores0 = np.zeros(n0, np.float32)
    if n0 == 0 or n1 == 0:
        return matches0, scores0
    desc0, desc1 = desc0.float(), desc1.float()
    best_j = torch.empty(n0, dtype=torch.long)
    best_s = torch.empty(n0)
    second_s = torch.full((n0,), -1.0)
    col_best = torch.full((n1,), -2.0)
    col_arg = torch.zeros(n1, dtype=torch.long)
    for a in range(0, n0, chunk):
        sim = desc0[a:a + chunk] @ desc1.T
        k = min(2, n1)
        top = sim.topk(k, dim=1)
        best_s[a:a + chunk], best_j[a:a + chunk] = top.values[:, 0], top.indices[:, 0]
        if k == 2:
            second_s[a:a + chunk] = top.values[:, 1]
        cmax = sim.max(dim=0)
        upd = cmax.values > col_best  # strict: the first row wins ties, as a full argmax would
        col_best[upd] = cmax.values[upd]
        col_arg[upd] = cmax.indices[upd] + a
    valid = torch.ones(n0, dtype=torch.bool)
    dist1 = (2 - 2 * best_s).clamp(min=0)
    if ratio_threshold is not None and n1 >= 2:
        dist2 = (2 - 2 * second_s).clamp(min=0)
        valid &= dist1 < (ratio_threshold ** 2) * dist2  # strict: exact duplicates (0 < 0) are ambiguous
    if distance_threshold is not None:
        valid &= dist1 <= distance_threshold ** 2
    if mutual_check:
        valid &= col_arg[best_j] == torch.arange(n0)
    idx = valid.nonzero()[:, 0].numpy()
    matches0[idx] = best_j[valid].numpy()
    scores0[idx] = best_s[valid].clamp(0, 1).numpy()
    return matches0, scores0


def pair_from_matches0(f0: Dict[str, Any], f1: Dict[str, Any], matches0: np.ndarray, scores0: np.ndarray
                       ) -> Dict[str, np.ndarray]:
    """Detector-based pair output: matches0/matching_scores0 plus the unified M×2 schema."""
    m = np.nonzero(matches0 >= 0)[0]
    return {"matches0": matches0.astype(np.int32), "matching_scores0": scores0.astype(np.float32),
            "keypoints0": f0["keypoints"][m].astype(np.float32),
            "keypoints1": f1["keypoints"][matches0[m]].astype(np.float32),
            "scores": scores0[m].astype(np.float32)}


class SIFTMatcher(BaseMatcher):
    """SIFT + mutual-NN + ratio test. Conf: ``backend`` ("pycolmap" | "opencv"),
    ``max_num_features``, ``ratio_threshold`` (Lowe), ``mutual_check``, ``distance_threshold``
    (max descriptor distance, None = off), ``preprocessing.resize_max`` (downscale only)."""

    default_conf = {
        "name": "sift",
        "backend": "pycolmap",
        "max_num_features": 8192,
        "ratio_threshold": 0.8,
        "mutual_check": True,
        "distance_threshold": None,
        "preprocessing": {"resize_max": 1600},
    }
    detector_free = False

    def _init(self, conf):
        if conf["backend"] not in ("pycolmap", "opencv"):
            raise ValueError(f"sift backend must be 'pycolmap' or 'opencv', got {conf['backend']!r}")
        self._extractor = None

    def load_image(self, path: Path) -> Dict[str, Any]:
        return self.prepare(read_image(path, grayscale=True))

    def prepare(self, image) -> Dict[str, Any]:
        gray = to_uint8_gray(image)
        h, w = gray.shape
        small, scale = resize_max_uint8(gray, self.conf["preprocessing"]["resize_max"])
        return {"image": small, "scale": scale, "original_size": (w, h)}

    def _pycolmap_extract(self, image: np.ndarray):
        import pycolmap

        if self._extractor is None:
            pycolmap.logging.minloglevel = max(pycolmap.logging.minloglevel, 1)
            opts = pycolmap.FeatureExtractionOptions()
            opts.sift.max_num_features = int(self.conf["max_num_features"])
            if hasattr(pycolmap, "FeatureExtractor"):  # pycolmap ≥ 3.13 / 4.x
                self._extractor = pycolmap.FeatureExtractor.create(opts, device=pycolmap.Device.cpu)
            else:
                self._extractor = pycolmap.Sift(opts, device=pycolmap.Device.cpu)
        if hasattr(self._extractor, "extract_from_uint8_array"):
            kps, descs = self._extractor.extract_from_uint8_array(image)
            kp = np.array([(k.x, k.y, k.compute_scale(), k.compute_orientation()) for k in kps],
                          np.float32).reshape(-1, 4)
            desc = np.asarray(descs.data).astype(np.float32)
        else:
            kp, desc = self._extractor.extract(image)
        kp = kp.copy()
        kp[:, :2] -= 0.5  # COLMAP (0.5, 0.5) pixel-centre convention → hloc's (0, 0)
        return kp[:, :2], desc, None, kp[:, 2], kp[:, 3]

    def _opencv_extract(self, image: np.ndarray):
        if self._extractor is None:
            n = int(self.conf["max_num_features"])
            try:  # OpenCV ≥ 4.8: upscale the first octave with pixel centres aligned
                self._extractor, self._cv_offset = cv2.SIFT_create(nfeatures=n, enable_precise_upscale=True), 0.0
            except TypeError:  # older OpenCV doubles the image without it: keypoints sit 0.25 px too far
                self._extractor, self._cv_offset = cv2.SIFT_create(nfeatures=n), 0.25
        kps, desc = self._extractor.detectAndCompute(image, None)
        if desc is None or not kps:
            z = np.zeros((0,), np.float32)
            return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), z, z, z
        xy = np.array([k.pt for k in kps], np.float32) - self._cv_offset
        resp = np.array([k.response for k in kps], np.float32)
        size = np.array([k.size for k in kps], np.float32)
        ori = np.deg2rad(np.array([k.angle for k in kps], np.float32))
        return xy, desc.astype(np.float32), resp, size, ori

    def extract(self, image_data: Dict[str, Any]) -> Dict[str, Any]:
        """→ ``keypoints`` N×2 (original px), ``descriptors`` N×128 (unit L2), ``scales``,
        ``orientations`` (radians), ``scores`` (OpenCV response; pycolmap gives none), ``image_size``."""
        img = image_data["image"]
        if self.conf["backend"] == "pycolmap":
            xy, desc, resp, scale, ori = self._pycolmap_extract(img)
        else:
            xy, desc, resp, scale, ori = self._opencv_extract(img)
        desc = desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-8)
        out = {"keypoints": rescale_keypoints(xy.reshape(-1, 2), image_data["scale"]),
               "descriptors": desc.astype(np.float32).reshape(-1, 128),
               "scales": (np.asarray(scale, np.float32) * float(np.mean(image_data["scale"]))),
               "orientations": np.asarray(ori, np.float32),
               "image_size": np.array(image_data["original_size"], np.int64)}
        if resp is not None:
            out["scores"] = np.asarray(resp, np.float32)
        return out

    def match(self, feats0: Dict[str, Any], feats1: Dict[str, Any]) -> Dict[str, np.ndarray]:
        m0, s0 = nearest_neighbour_matches(torch.from_numpy(np.asarray(feats0["descriptors"])),
                                           torch.from_numpy(np.asarray(feats1["descriptors"])),
                                           self.conf["ratio_threshold"], self.conf["mutual_check"],
                                           self.conf["distance_threshold"])
        return pair_from_matches0(feats0, feats1, m0, s0)
