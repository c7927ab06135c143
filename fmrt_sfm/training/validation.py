"""Validation on real photos: relative pose of held-out scenes of an SfM label set.

Checkpoints, schedules and designs are chosen on this, never on the shared data's eval/ (the test
sets). For each validation pair (a fixed, seeded choice among the pairs of the ``val`` scenes of
docs/training.md with overlap in [0.1, 0.7], ≥ 50 shared points and — where the scene has
ground-truth cameras — an SfM pose within 5° of it, balanced across scenes) a matcher returns keypoints
in stored-image pixels; they are normalised with the labelled cameras (distortion included,
pycolmap), the essential matrix is estimated as in LoFTR's protocol (RANSAC, 0.5 px over the mean
focal length) and compared with the SfM relative pose. Reported: pose AUC@5/10/20 (%), the share
of matches within 1 and 3 px of their true epipolar lines (``epi@1px``, ``epi@3px``), matches
per pair, and seconds per pair.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

from ..datasets.sfm_labels import (GT_AGREEMENT_DEG, VALIDATION_SCENES, PhotoRoot, SceneLabels, read_index,
                                   split_scenes, unproject)
from ..eval.metrics import pose_auc, relative_pose_error

MatchFn = Callable[[np.ndarray, np.ndarray], Tuple[np.ndarray, np.ndarray]]


class RealPair:
    def __init__(self, labels: SceneLabels, m: int, images_root: Path, photos: Optional[PhotoRoot] = None):
        self.labels, self.m = labels, m
        a, b = (int(x) for x in labels.pairs[m])
        self.a, self.b = a, b
        root = Path(images_root) / labels.images_root
        self.paths = (root / labels.images[a].name, root / labels.images[b].name)
        self.rel = tuple(f"{labels.images_root}/{labels.images[k].name}" for k in (a, b))
        self.photos = photos if photos is not None else PhotoRoot(Path(images_root))
        self.cams = (labels.images[a].camera, labels.images[b].camera)
        self.T_0to1 = labels.relative_pose(m)
        self.name = f"{labels.scene}:{labels.images[a].name}-{labels.images[b].name}"
        self.scales: Tuple[Optional[np.ndarray], Optional[np.ndarray]] = (None, None)

    def images(self, grayscale: bool = False) -> Tuple[np.ndarray, np.ndarray]:
        """The pair's photos as stored (RGB, or gray); a downscaled copy's (``PhotoRoot``) scales
        are kept for :meth:`to_label_pixels`."""
        out, scales = [], []
        for p, rel, cam in zip(self.paths, self.rel, self.cams):
            if not p.is_file():
                raise FileNotFoundError(f"{p}: validation photo not found")
            im, S = self.photos.read(rel, cam, grayscale)
            out.append(im if grayscale else im[:, :, ::-1].copy())
            scales.append(S)
        self.scales = (scales[0], scales[1])
        return out[0], out[1]

    def to_label_pixels(self, k0: np.ndarray, k1: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Keypoints in the stored photos' pixels (as read by :meth:`images`) → the labels' pixels."""
        out = []
        for k, S in zip((k0, k1), self.scales):
            k = np.asarray(k, np.float64).reshape(-1, 2)
            out.append(k if S is None else (k - S[:, 2]) / np.diag(S[:, :2]))
        return out[0], out[1]


def validation_pairs(labels: Path, images: Path, num_pairs: int = 48, seed: int = 0, split: str = "val",
                     min_overlap: float = 0.1, max_overlap: float = 0.7, min_shared: int = 50,
                     scenes: Optional[Sequence[str]] = None) -> List[RealPair]:
    """A fixed choice of pairs of the ``split`` scenes, as balanced across scenes as they allow."""
    index = read_index(labels)
    names = split_scenes(index, split, scenes)
    photos = PhotoRoot(Path(images))
    per_scene = []
    for s in names:
        lab = SceneLabels(Path(labels) / f"{s}.h5")
        ok = np.nonzero((lab.overlap >= min_overlap) & (lab.overlap <= max_overlap) & (lab.shared >= min_shared)
                        & ~(lab.gt_rel_err > GT_AGREEMENT_DEG))[0]
        rng = np.random.default_rng([seed, len(per_scene)])
        per_scene.append([RealPair(lab, int(m), images, photos) for m in rng.permutation(ok)])
    out: List[RealPair] = []
    while len(out) < num_pairs and any(per_scene):
        for lst in per_scene:
            if lst and len(out) < num_pairs:
                out.append(lst.pop(0))
    return out


def _epipolar_px(n0: np.ndarray, n1: np.ndarray, T: np.ndarray, f0: float, f1: float) -> np.ndarray:
    """Mean of the two point-to-epipolar-line distances, in pixels (normalised coords × focal)."""
    t, R = T[:3, 3], T[:3, :3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E = tx @ R
    x0 = np.concatenate([n0, np.ones((len(n0), 1))], 1)
    x1 = np.concatenate([n1, np.ones((len(n1), 1))], 1)
    l1 = x0 @ E.T  # lines in image 1
    l0 = x1 @ E  # lines in image 0
    d1 = np.abs((x1 * l1).sum(1)) / np.maximum(np.linalg.norm(l1[:, :2], axis=1), 1e-12)
    d0 = np.abs((x0 * l0).sum(1)) / np.maximum(np.linalg.norm(l0[:, :2], axis=1), 1e-12)
    return 0.5 * (d0 * f0 + d1 * f1)


def _focal(cam) -> float:
    return float(np.mean(cam.focal_length_x if hasattr(cam, "focal_length_x") else cam.params[0]))


def _pose_error(n0: np.ndarray, n1: np.ndarray, T: np.ndarray, thresh: float) -> float:
    """LoFTR's protocol on normalised points: RANSAC essential matrix, the candidate with the most
    cheirality inliers, max(angle of t, angle of R) against T in degrees; ∞ on failure."""
    err = float("inf")
    try:
        E, mask = cv2.findEssentialMat(n0, n1, np.eye(3), threshold=thresh, prob=0.99999, method=cv2.RANSAC)
        if E is None or E.size == 0:
            return err
        best = 0
        for _E in np.split(E, len(E) // 3):
            n, R, t, _ = cv2.recoverPose(_E, n0, n1, np.eye(3), 1e9, mask=mask)
            if n > best:
                best = n
                t_err, R_err = relative_pose_error(T, R, t[:, 0])
                err = max(t_err, R_err)
    except cv2.error:
        pass
    return err


def evaluate_pair(k0: np.ndarray, k1: np.ndarray, pair: RealPair, thresh_px: float = 0.5,
                  ransac_runs: int = 1) -> Dict[str, Any]:
    """Pose error (deg, ∞ on failure) and epipolar distances (px) of one pair's matches.

    ``ransac_runs`` > 1 repeats the pose estimate on seeded permutations of the matches (OpenCV's
    RANSAC draws from a fixed seed, so the order decides its samples) and records every error in
    ``errs``: AUCs over them average out which samples one RANSAC run happened to draw, the
    largest part of the validation's run-to-run noise (docs/training.md). ``err`` is the first
    run's, on the matches as given (the single-run protocol)."""
    runs = max(1, ransac_runs)
    k0, k1 = np.asarray(k0, np.float64).reshape(-1, 2), np.asarray(k1, np.float64).reshape(-1, 2)
    rec: Dict[str, Any] = {"pair": pair.name, "matches": len(k0), "err": float("inf"), "epi": np.zeros(0),
                           "errs": [float("inf")] * runs}
    if len(k0) == 0:
        return rec
    n0, n1 = unproject(pair.cams[0], k0), unproject(pair.cams[1], k1)
    f0, f1 = _focal(pair.cams[0]), _focal(pair.cams[1])
    rec["epi"] = _epipolar_px(n0, n1, pair.T_0to1, f0, f1)
    if len(k0) < 5:
        return rec
    thresh = thresh_px / np.mean([f0, f1])
    errs = [_pose_error(n0, n1, pair.T_0to1, thresh)]
    rng = np.random.default_rng(0)
    for _ in range(1, runs):
        o = rng.permutation(len(n0))
        errs.append(_pose_error(n0[o], n1[o], pair.T_0to1, thresh))
    rec["err"], rec["errs"] = errs[0], errs
    return rec


def summarize(records: List[Dict[str, Any]], seconds: float) -> Dict[str, float]:
    """AUCs over every RANSAC run of every pair (one run per pair: the single-run protocol)."""
    auc = pose_auc([e for r in records for e in r.get("errs", [r["err"]])], (5, 10, 20))
    epi = np.concatenate([r["epi"] for r in records]) if records else np.zeros(0)
    n = max(1, len(records))
    return {"real_auc@5": 100 * auc["auc@5"], "real_auc@10": 100 * auc["auc@10"], "real_auc@20": 100 * auc["auc@20"],
            "real_epi@1px": float((epi < 1).mean()) if epi.size else 0.0,
            "real_epi@3px": float((epi < 3).mean()) if epi.size else 0.0,
            "real_matches_per_pair": float(epi.size / n), "real_pairs": len(records), "real_s_per_pair": seconds / n}


def validate_real(match: MatchFn, pairs: Sequence[RealPair], grayscale: bool = False,
                  progress: Optional[Callable] = None, ransac_runs: int = 1
                  ) -> Tuple[Dict[str, float], List[Dict[str, Any]]]:
    """Run ``match(image0, image1) → (kpts0, kpts1)`` (stored-image pixels, pixel-centre
    convention) on every pair; returns (summary, per-pair records). ``ransac_runs``: as
    :func:`evaluate_pair`."""
    records = []
    seconds = 0.0  # matching only (image reads and the pose estimates are not the matcher's time)
    it = progress(pairs) if progress else pairs
    for p in it:
        im0, im1 = p.images(grayscale)
        t0 = time.perf_counter()
        k0, k1 = match(im0, im1)
        seconds += time.perf_counter() - t0
        k0, k1 = p.to_label_pixels(k0, k1)
        records.append(evaluate_pair(k0, k1, p, ransac_runs=ransac_runs))
    summary = summarize(records, seconds)
    summary["real_ransac_runs"] = max(1, ransac_runs)
    return summary, records


def fmrt_match_fn(model, resize: int = 640, scale_search: bool = False, subpixel: Optional[str] = None,
                  guided_matching=None) -> MatchFn:
    """``match`` for an FMRT model through the shipped matcher plugin (its preprocessing);
    ``scale_search``, ``subpixel`` and ``guided_matching`` (the shipped ``fmrt`` conf: True,
    "photometric" and "epipolar"; the defaults here are the network alone) choose a checkpoint on
    what ships."""
    from ..matchers.fmrt import FMRTMatcher

    m = FMRTMatcher.from_model(model, {"preprocessing": {"resize_max": resize}, "scale_search": scale_search,
                                       "subpixel": subpixel, "guided_matching": guided_matching})

    def match(im0, im1):
        r = m.match(m.extract(m.prepare(im0)), m.extract(m.prepare(im1)))
        return r["keypoints0"], r["keypoints1"]

    return match


# -- scoring a returned checkpoint against the shipped weights (docs/training.md, "The GPU window") --
SCORE_PAIRS = 48  # the pairs every checkpoint since v8 was chosen on
FRESH_PAIRS = 96  # the validation pairs after them, which chose nothing
SCORE_RESIZE = 840
SCORE_RANSAC_RUNS = 16
WIN_MARGIN_AUC10 = 1.0  # about twice the 16-run spread of one estimate (±0.7, docs/training.md)


def score_weights(weights: Sequence[Path], labels: Path, images: Path, fresh: bool = True,
                  progress: Optional[Callable[[str], None]] = None) -> Dict[str, Dict[str, Dict[str, float]]]:
    """Score each weight file on the declared validation split with the 16-run protocol: the
    network at 840 px (no scale search, no sub-pixel step; as every continuation since v8 was
    scored), 16 RANSAC runs per pair, on the 48 pairs (``"pairs48"``) and, with ``fresh``, the
    96 after them (``"fresh96"``). Returns {file: {set: summary}}."""
    from ..weights import load_model

    pairs = validation_pairs(Path(labels), Path(images), num_pairs=SCORE_PAIRS + (FRESH_PAIRS if fresh else 0))
    if not pairs:
        from ..errors import UserError

        raise UserError(f"{labels}: no validation pairs (the declared validation scenes: {', '.join(VALIDATION_SCENES)})")
    sets = {"pairs48": pairs[:SCORE_PAIRS]}
    if fresh and len(pairs) > SCORE_PAIRS:  # a label set with fewer pairs has no fresh ones
        sets["fresh96"] = pairs[SCORE_PAIRS:]
    out: Dict[str, Dict[str, Dict[str, float]]] = {}
    for w in weights:
        model = load_model(w)
        fn = fmrt_match_fn(model, SCORE_RESIZE)
        out[str(w)] = {}
        for name, ps in sets.items():
            if progress:
                progress(f"{w}: {name} ({len(ps)} pairs, {SCORE_RANSAC_RUNS} RANSAC runs each)")
            out[str(w)][name] = validate_real(fn, ps, ransac_runs=SCORE_RANSAC_RUNS)[0]
    return out


def wins(candidate: Dict[str, Dict[str, float]], shipped: Dict[str, Dict[str, float]]) -> Tuple[bool, str]:
    """The ship rule: AUC@10 on the 48 pairs at least :data:`WIN_MARGIN_AUC10` above the shipped
    weights', and (where scored) not below theirs on the 96 fresh pairs. Returns (wins, why)."""
    d48 = candidate["pairs48"]["real_auc@10"] - shipped["pairs48"]["real_auc@10"]
    if d48 < WIN_MARGIN_AUC10:
        return False, f"AUC@10 on the 48 pairs {d48:+.1f} against the shipped weights (needs ≥ +{WIN_MARGIN_AUC10:g})"
    if "fresh96" in candidate and "fresh96" in shipped:
        df = candidate["fresh96"]["real_auc@10"] - shipped["fresh96"]["real_auc@10"]
        if df < 0:
            return False, f"AUC@10 {d48:+.1f} on the 48 pairs but {df:+.1f} on the 96 fresh ones"
        return True, f"AUC@10 {d48:+.1f} on the 48 pairs and {df:+.1f} on the 96 fresh ones"
    return True, f"AUC@10 {d48:+.1f} on the 48 pairs (fresh pairs not scored)"
