"""Measurement script (not collected by pytest): recall of ``retrieval:K`` pairs against the truly
overlapping pairs of two real scenes in ../shared/data.

* eval/multiview/sceaux (11 views, openMVG reference poses): a pair truly overlaps when ≥ 50
  SIFT matches (OpenCV, 1024 px, mutual NN + ratio 0.8) agree with the epipolar geometry of the
  reference poses (Sampson distance < 4 px at 1024 px; original images, K from K.txt).
* scenes/lund (29 views, no poses): ≥ 50 SIFT matches consistent with one fundamental matrix
  (MAGSAC, 1.5 px).

Run: ``python -m pipelines.retrieval_recall`` (≈ 2 min on 2 cores). Prints JSON per scene: pair recall
(truly overlapping pairs found), per-query precision@K, the recall bound K·N allows, and the
same numbers for ``sequential:K`` for comparison.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import torch

from fmrt_sfm.io.paths import SHARED_DATA
from fmrt_sfm.matchers.sift import SIFTMatcher
from fmrt_sfm.pairs import list_images, pairs_exhaustive, pairs_from_retrieval, pairs_sequential, vlad_descriptors

DATA = SHARED_DATA
MIN_MATCHES = 50


def _sift(root, names):
    m = SIFTMatcher({"backend": "opencv", "max_num_features": 4000, "preprocessing": {"resize_max": 1024}})
    return m, {n: m.extract(m.load_image(root / n)) for n in names}


def sceaux_overlap(root: Path, names):
    K = np.loadtxt(root / "K.txt")
    Ki = np.linalg.inv(K)
    poses = {}
    for line in open(root / "poses_openmvg.txt"):
        if line.startswith("#") or not line.strip():
            continue
        t = line.split()
        R = np.array(t[1:10], float).reshape(3, 3)
        C = np.array(t[10:13], float)
        poses[f"100_71{int(Path(t[0]).stem):02d}.JPG"] = (R, -R @ C)
    m, feats = _sift(root, names)
    out = {}
    for a, b in pairs_exhaustive(names):
        r = m.match(feats[a], feats[b])
        (Ra, ta), (Rb, tb) = poses[a], poses[b]
        R, t = Rb @ Ra.T, tb - Rb @ Ra.T @ ta
        F = Ki.T @ np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R @ Ki
        x0 = np.c_[r["keypoints0"] + 0.5, np.ones(len(r["keypoints0"]))]  # K uses COLMAP's pixel centres
        x1 = np.c_[r["keypoints1"] + 0.5, np.ones(len(r["keypoints1"]))]
        fx0, ftx1 = x0 @ F.T, x1 @ F
        sampson = np.sum(x1 * fx0, 1) ** 2 / (fx0[:, 0] ** 2 + fx0[:, 1] ** 2 + ftx1[:, 0] ** 2 + ftx1[:, 1] ** 2)
        out[(a, b)] = int((np.sqrt(sampson) < 4.0 * 2832 / 1024).sum())
    return out


def lund_overlap(root: Path, names):
    m, feats = _sift(root, names)
    out = {}
    for a, b in pairs_exhaustive(names):
        r = m.match(feats[a], feats[b])
        inl = None
        if len(r["keypoints0"]) >= 8:
            _, inl = cv2.findFundamentalMat(r["keypoints0"], r["keypoints1"], cv2.USAC_MAGSAC, 1.5, 0.999, 10000)
        out[(a, b)] = int(inl.sum()) if inl is not None else 0
    return out


def score(pairs, true):
    got = {frozenset(p) for p in pairs}
    return {"pairs": len(got), "recall": round(len(got & true) / len(true), 3),
            "precision": round(len(got & true) / len(got), 3), "recall_bound": round(min(1, len(got) / len(true)), 3)}


def main():
    torch.set_num_threads(1)
    for scene, rel, fn in (("sceaux", "eval/multiview/sceaux", sceaux_overlap), ("lund", "scenes/lund", lund_overlap)):
        root = DATA / rel
        names = list_images(root)
        overlap = fn(root, names)
        true = {frozenset(p) for p, v in overlap.items() if v >= MIN_MATCHES}
        desc = vlad_descriptors(root, names)
        sim = desc @ desc.T
        np.fill_diagonal(sim, -np.inf)
        res = {"images": len(names), "true_pairs": len(true), "all_pairs": len(overlap),
               "chance_precision": round(len(true) / len(overlap), 3)}
        for k in (2, 3, 5, 10):
            r = score(pairs_from_retrieval(root, names, k, descriptors=desc), true)
            r["precision_at_k"] = round(float(np.mean([np.mean([frozenset((n, names[j])) in true
                                                                for j in np.argsort(-sim[i])[:k]])
                                                       for i, n in enumerate(names)])), 3)
            res[f"retrieval:{k}"] = r
        for k in (1, 2, 3):
            res[f"sequential:{k}"] = score(pairs_sequential(names, k), true)
        print(scene, json.dumps(res, indent=1), flush=True)


if __name__ == "__main__":
    main()
