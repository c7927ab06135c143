"""The ``sfm_labels`` training source: pairs of real photos of one scene, labelled by SfM.

``TrainConfig.sources["sfm_labels"] = {"labels": DIR, "images": ROOT, "split": "train", ...}``
reads a label set written by ``fmrt-sfm datasets label`` (fmrt_sfm.datasets.sfm_labels) and the
photos it was made from. Each sample is a co-visible pair (overlap in
[``min_overlap``, ``max_overlap``]) seen through two random similarity warps to the network size
(view 0 mild; view 1 rotated by up to ±``max_angle`` — any angle 10 % of the time — and rescaled
within ``scale_range``) plus independent photometric changes (the homographic source's). Scenes
are drawn with probability ∝ √(usable pairs), then a pair uniformly within the scene.

Supervision (paper §III-F, from sparse labels instead of dense depth): a coarse cell of one
image that holds an observation of a 3D point *also observed in the other image* gets that
point's depth; its centre is back-projected at that depth (the camera model with its distortion,
pycolmap), moved by the relative pose and projected into the other image. The sample carries
these warped centres as ``w_pt0`` (N0×2) and ``w_pt1`` (N1×2), NaN for cells without a label;
:func:`~fmrt_sfm.training.supervision.coarse_supervision` turns them into mutual-nearest coarse
ground truth and fine targets exactly as it does for depth warps, and the coarse loss counts
negatives only in the rows and columns of labelled cells (an unlabelled cell may well match).

Every sample also carries the epipolar geometry of the pair at network resolution: ``epi_ray0`` /
``epi_ray1`` (N×2, the normalised camera coordinates of each cell centre, distortion removed;
NaN outside the photo), ``E_0to1`` (the essential matrix, ray1ᵀ·E·ray0 = 0; zero where the
baseline is too short to define it), ``epi_f0`` / ``epi_f1`` (network pixels per normalised
unit) and ``epi_jac1`` (N1×2×2: the rays' derivative by network pixels in view 1, for the fine
stage's epipolar term). :func:`~fmrt_sfm.training.supervision.epipolar_negatives` turns them into known negatives
for *every* row: a cell pair far from each other's epipolar lines cannot match, labelled or not.
"""
from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np
import torch

from ..datasets.sfm_labels import (GT_AGREEMENT_DEG, VALIDATION_SCENES, PhotoRoot, SceneLabels,  # noqa: F401
                                   project, read_index, split_scenes, unproject)
from ..errors import UserError
from ..eval.metrics import essential_from_pose
from ..model.fmb import CELL_OFFSET, COARSE_STRIDE
from .homographic import photometric

def similarity(src_centre: np.ndarray, dst_centre: np.ndarray, scale: float, angle: float) -> np.ndarray:
    """2×3 affine x ↦ s·R(angle)·(x − src_centre) + dst_centre."""
    c, s = math.cos(angle) * scale, math.sin(angle) * scale
    A = np.array([[c, -s, 0.0], [s, c, 0.0]])
    A[:, 2] = dst_centre - A[:, :2] @ src_centre
    return A


def apply(A: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ A[:, :2].T + A[:, 2]


def invert(A: np.ndarray) -> np.ndarray:
    return cv2.invertAffineTransform(A)


def compose(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """2×3 affine x ↦ A(B(x))."""
    return np.concatenate([A[:, :2] @ B[:, :2], (A[:, :2] @ B[:, 2] + A[:, 2])[:, None]], 1)


def warp_view(img: np.ndarray, A: np.ndarray, size: Tuple[int, int],
              S: Optional[np.ndarray] = None) -> Tuple[np.ndarray, np.ndarray]:
    """(float image in [0, 1], valid mask) of ``img`` seen through ``A`` at ``size`` = (W, H). A
    strong downscale is pre-filtered (resize with INTER_AREA) so the warp does not alias. ``S``:
    ``A`` maps label pixels and ``img`` is stored downscaled, S mapping label pixels to its pixels
    (:class:`~fmrt_sfm.datasets.sfm_labels.PhotoRoot`); None: ``img`` is at the labelled size."""
    if S is not None:
        A = compose(A, invert(S))
    scale = math.sqrt(abs(np.linalg.det(A[:, :2])))
    src, B = img, A
    if scale < 0.7:
        f = min(1.0, scale * 1.25)
        src = cv2.resize(img, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
        S = np.array([[src.shape[1] / img.shape[1], 0, 0], [0, src.shape[0] / img.shape[0], 0]])
        B = A @ np.vstack([invert(S), [0, 0, 1]])
    out = cv2.warpAffine(src.astype(np.float32) / 255.0, B, size, flags=cv2.INTER_LINEAR, borderValue=0)
    valid = cv2.warpAffine(np.ones(src.shape[:2], np.uint8), B, size, flags=cv2.INTER_NEAREST, borderValue=0)
    return out, valid > 0


def labelled_cell_warps(labels: SceneLabels, a: int, b: int, obs_a: np.ndarray, A_a: np.ndarray,
                        A_b: np.ndarray, size: Tuple[int, int]) -> np.ndarray:
    """Warped centres (network px of view b) of the cells of view a that hold one of the
    observations ``obs_a`` of image ``a`` (points also seen in ``b``); NaN elsewhere. (N_a×2)"""
    W, H = size
    w, h = W // COARSE_STRIDE, H // COARSE_STRIDE
    out = np.full((h * w, 2), np.nan)
    if len(obs_a) == 0:
        return out
    ia, ib = labels.images[a], labels.images[b]
    p_net = apply(A_a, ia.xy[obs_a].astype(np.float64))
    cx = np.floor(p_net[:, 0] / COARSE_STRIDE).astype(int)
    cy = np.floor(p_net[:, 1] / COARSE_STRIDE).astype(int)
    inside = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
    if not inside.any():
        return out
    cell = cy * w + cx
    centre = np.stack([cx, cy], 1) * COARSE_STRIDE + CELL_OFFSET
    dist = np.linalg.norm(p_net - centre, axis=1)
    X = labels.points(a, obs_a)  # world points
    Xa = X @ ia.cam_from_world[:3, :3].T + ia.cam_from_world[:3, 3]
    z = Xa[:, 2]
    keep = inside & (z > 1e-6)
    # one label per cell: the one nearest to the cell centre
    order = np.lexsort((dist, cell))
    order = order[keep[order]]
    first = np.ones(len(order), bool)
    first[1:] = cell[order][1:] != cell[order][:-1]
    sel = order[first]
    c_src = apply(invert(A_a), centre[sel])  # cell centres in image a's pixels
    ray = unproject(ia.camera, c_src)
    Xc = np.concatenate([ray, np.ones((len(sel), 1))], 1) * z[sel, None]
    T_ab = ib.cam_from_world @ np.linalg.inv(ia.cam_from_world)
    Xb = Xc @ T_ab[:3, :3].T + T_ab[:3, 3]
    front = Xb[:, 2] > 1e-6
    pb = np.full((len(sel), 2), np.nan)
    if front.any():
        pb[front] = project(ib.camera, Xb[front])
    out[cell[sel]] = apply(A_b, pb)
    return out


# below this baseline / median depth of the shared points, the epipolar lines are too poorly known
MIN_BASELINE_RATIO = 0.02


def cell_rays(camera, A: np.ndarray, valid: np.ndarray, size: Tuple[int, int], jacobian: bool = False):
    """Normalised camera coordinates (N×2) of the cell centres of a view ``A`` of a photo taken with
    ``camera``; NaN where the centre is not photo content (``valid``, H×W). With ``jacobian``
    also their derivative by network pixels (N×2×2, d ray / d (x, y); central differences of
    ±0.5 photo px through the camera model), so a ray near a centre is ray + J·(p − centre)."""
    W, H = size
    w, h = W // COARSE_STRIDE, H // COARSE_STRIDE
    ys, xs = np.mgrid[0:h, 0:w]
    centre = np.stack([xs.ravel(), ys.ravel()], 1) * COARSE_STRIDE + CELL_OFFSET
    px = np.clip(np.round(centre).astype(int), 0, [W - 1, H - 1])
    inside = valid[px[:, 1], px[:, 0]]
    out = np.full((h * w, 2), np.nan)
    jac = np.full((h * w, 2, 2), np.nan)
    if inside.any():
        Ai = invert(A)
        src = apply(Ai, centre[inside])
        out[inside] = unproject(camera, src)
        if jacobian:
            # n×2×2: d ray / d photo px, central differences over 1 px
            J_photo = np.stack([unproject(camera, src + e) - unproject(camera, src - e) for e in np.eye(2) * 0.5], -1)
            jac[inside] = J_photo @ Ai[:, :2]
    return (out, jac) if jacobian else out


def essential(T_ab: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """E = [t]×R of the relative pose ``T_ab`` (x_bᵀ E x_a = 0), t normalised; zeros when the
    baseline is under MIN_BASELINE_RATIO of the median ``depth`` (a near-pure rotation)."""
    n = np.linalg.norm(T_ab[:3, 3])
    if len(depth) == 0 or n < MIN_BASELINE_RATIO * float(np.median(depth)):
        return np.zeros((3, 3))
    T = np.array(T_ab, np.float64)
    T[:3, 3] /= n
    return essential_from_pose(T)


class SfMLabelPairs(torch.utils.data.Dataset):
    """Map-style dataset of ``length`` augmented real pairs from a label set (see the module doc)."""

    def __init__(self, labels: Path, images: Path, size: Tuple[int, int] = (320, 240), length: int = 100000,
                 seed: int = 0, split: str = "train", scenes: Optional[Sequence[str]] = None,
                 min_overlap: float = 0.1, max_overlap: float = 1.0, max_angle: float = 30.0,
                 scale_range: Tuple[float, float] = (0.7, 1.4), zoom_range: Tuple[float, float] = (1.0, 2.4),
                 photometric_strength: float = 1.0, min_shared: int = 50):
        self.labels_dir, self.images_root = Path(labels), Path(images)
        self.photos = PhotoRoot(self.images_root)  # the labelled photos, or a downscaled copy (train-pack)
        index = read_index(self.labels_dir)
        self.scene_names = split_scenes(index, split, scenes)
        self.scenes: List[SceneLabels] = []
        self.pairs: List[np.ndarray] = []  # per scene: usable pair indices
        self.unused: List[str] = []  # scenes of the split with no usable pair (they train nothing)
        for s in self.scene_names:
            lab = SceneLabels(self.labels_dir / f"{s}.h5")
            ok = np.nonzero((lab.overlap >= min_overlap) & (lab.overlap <= max_overlap) &
                            (lab.shared >= min_shared) & ~(lab.gt_rel_err > GT_AGREEMENT_DEG))[0]
            if len(ok):
                self.scenes.append(lab)
                self.pairs.append(ok)
            else:
                self.unused.append(s)
        if self.unused:
            logging.getLogger("fmrt_sfm").info(
                "%s: %d of %d %s scenes have no pair with overlap in [%g, %g] and >= %d shared points, "
                "so they train nothing: %s", self.labels_dir, len(self.unused), len(self.scene_names), split,
                min_overlap, max_overlap, min_shared, ", ".join(self.unused))
        if not self.scenes:
            raise UserError(f"{self.labels_dir}: no {split} pairs with overlap in [{min_overlap}, {max_overlap}]")
        self.size = (int(size[0]), int(size[1]))
        self.length, self.seed, self.epoch = length, seed, 0
        self.max_angle, self.scale_range, self.zoom_range = max_angle, tuple(scale_range), tuple(zoom_range)
        self.strength = photometric_strength
        self._cache: Dict[Tuple[int, int], Tuple[np.ndarray, Optional[np.ndarray]]] = {}
        # scenes are drawn ∝ sqrt(usable pairs): big scenes count more, tiny ones are not repeated ad nauseam
        w = np.sqrt([len(p) for p in self.pairs])
        self.scene_p = w / w.sum()

    def __len__(self):
        return self.length

    def set_epoch(self, epoch: int):
        self.epoch = epoch

    @property
    def num_pairs(self) -> int:
        return int(sum(len(p) for p in self.pairs))

    def image(self, s: int, k: int) -> Tuple[np.ndarray, Optional[np.ndarray]]:
        """(gray photo, S): S maps label pixels to a downscaled photo's pixels (None: labelled size)."""
        if (s, k) not in self._cache:
            lab = self.scenes[s]
            self._cache[(s, k)] = self.photos.read(f"{lab.images_root}/{lab.images[k].name}", lab.images[k].camera)
        return self._cache[(s, k)]

    def _views(self, rng, hw_a, hw_b, pa, pb):
        """Similarity warps of both images (labelled sizes ``hw``) to the network size, centred on one
        shared point."""
        W, H = self.size
        dst = np.array([W / 2, H / 2]) + rng.uniform(-0.2, 0.2, 2) * [W, H]
        mats = []
        zoom = math.exp(rng.uniform(*np.log(self.zoom_range)))  # one zoom for both views
        for v, (hw, p) in enumerate(((hw_a, pa), (hw_b, pb))):
            h, w = hw
            base = max(W / w, H / h)
            if v == 0:
                angle, rel = math.radians(rng.uniform(-10, 10)), 1.0
            else:
                angle = math.radians(rng.uniform(-180, 180) if rng.random() < 0.1
                                     else rng.uniform(-self.max_angle, self.max_angle))
                rel = math.exp(rng.uniform(*np.log(self.scale_range)))
            mats.append(similarity(p, dst, base * zoom * rel, angle))
        return mats

    def __getitem__(self, idx: int) -> Dict[str, Any]:
        rng = np.random.default_rng([self.seed, self.epoch, idx, 5])
        s = int(rng.choice(len(self.scenes), p=self.scene_p))
        lab = self.scenes[s]
        m = int(self.pairs[s][rng.integers(len(self.pairs[s]))])
        a, b = (int(x) for x in lab.pairs[m])
        idx_a, idx_b = lab.correspondences(m)
        if rng.random() < 0.5:
            a, b, idx_a, idx_b = b, a, idx_b, idx_a
        k = int(rng.integers(len(idx_a)))
        (img_a, S_a), (img_b, S_b) = self.image(s, a), self.image(s, b)
        ca, cb = lab.images[a].camera, lab.images[b].camera
        A_a, A_b = self._views(rng, (ca.height, ca.width), (cb.height, cb.width),
                               lab.images[a].xy[idx_a[k]].astype(np.float64),
                               lab.images[b].xy[idx_b[k]].astype(np.float64))
        v0, ok0 = warp_view(img_a, A_a, self.size, S_a)
        v1, ok1 = warp_view(img_b, A_b, self.size, S_b)
        w_pt0 = labelled_cell_warps(lab, a, b, idx_a, A_a, A_b, self.size)
        w_pt1 = labelled_cell_warps(lab, b, a, idx_b, A_b, A_a, self.size)
        ia, ib = lab.images[a], lab.images[b]
        T_ab = ib.cam_from_world @ np.linalg.inv(ia.cam_from_world)
        X = lab.points(a, idx_a)
        depth = X @ ia.cam_from_world[2, :3] + ia.cam_from_world[2, 3]
        E = essential(T_ab, depth[depth > 0])
        f0 = ia.camera.mean_focal_length() * math.sqrt(abs(np.linalg.det(A_a[:, :2])))
        f1 = ib.camera.mean_focal_length() * math.sqrt(abs(np.linalg.det(A_b[:, :2])))
        ray1, jac1 = cell_rays(ib.camera, A_b, ok1, self.size, jacobian=True)
        i0 = photometric(v0, rng, 0.5 * self.strength) * ok0
        i1 = photometric(v1, rng, self.strength) * ok1
        W, H = self.size
        return {
            "image0": torch.from_numpy(i0.astype(np.float32))[None],
            "image1": torch.from_numpy(i1.astype(np.float32))[None],
            "valid0": torch.from_numpy(ok0), "valid1": torch.from_numpy(ok1),
            "mask0": torch.ones(H // 8, W // 8, dtype=torch.bool),
            "mask1": torch.ones(H // 8, W // 8, dtype=torch.bool),
            "w_pt0": torch.from_numpy(w_pt0.astype(np.float32)),
            "w_pt1": torch.from_numpy(w_pt1.astype(np.float32)),
            "epi_ray0": torch.from_numpy(cell_rays(ia.camera, A_a, ok0, self.size).astype(np.float32)),
            "epi_ray1": torch.from_numpy(ray1.astype(np.float32)), "epi_jac1": torch.from_numpy(jac1.astype(np.float32)),
            "E_0to1": torch.from_numpy(E.astype(np.float32)),
            "epi_f0": torch.tensor(f0, dtype=torch.float32), "epi_f1": torch.tensor(f1, dtype=torch.float32),
            "source": "sfm_labels",
        }
