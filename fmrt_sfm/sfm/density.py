"""Density control for a quick model: at most N keypoints per image go into the COLMAP database.

A detector-free matcher gives every image the union of its pairs' matches (after quantization),
so an image matched in many pairs holds many keypoints, most of them seen in one pair only: they
make 3D points of two views that mapping then carries through every bundle adjustment. The cap
keeps, per image, the keypoints matched in the most pairs (the longest tracks to be), ties broken
by the best match score, and drops the matches that lose a keypoint. The match files are not
changed: the cap applies when the database is built (``reconstruct --max-keypoints N``).
"""
from __future__ import annotations

from typing import Callable, Dict, Sequence, Tuple

import numpy as np

Pair = Tuple[str, str]


def select_keypoints(counts: Dict[str, int], matches: Dict[Pair, Tuple[np.ndarray, np.ndarray]],
                     max_keypoints: int) -> Dict[str, np.ndarray]:
    """{image: the indices of its kept keypoints, ascending} for ``matches`` {(a, b): (M×2
    indices, M scores)}; every keypoint is kept in an image that has at most ``max_keypoints``."""
    uses = {n: np.zeros(c, np.int64) for n, c in counts.items()}
    best = {n: np.zeros(c, np.float64) for n, c in counts.items()}
    for (a, b), (m, s) in matches.items():
        for side, name in ((0, a), (1, b)):
            idx = m[:, side]
            np.add.at(uses[name], idx, 1)
            np.maximum.at(best[name], idx, s.astype(np.float64))
    kept = {}
    for n, c in counts.items():
        if c <= max_keypoints:
            kept[n] = np.arange(c)
            continue
        order = np.lexsort((np.arange(c), -best[n], -uses[n]))  # most pairs first, then best score, then index
        kept[n] = np.sort(order[:max_keypoints])
    return kept


def capped_readers(counts: Dict[str, int], matches: Dict[Pair, Tuple[np.ndarray, np.ndarray]],
                   get_keypoints: Callable[[str], np.ndarray], max_keypoints: int
                   ) -> Tuple[Callable[[str], np.ndarray], Callable[[str, str], np.ndarray], Dict[str, int]]:
    """(get_keypoints, get_matches, kept counts) that give the capped keypoints and the matches
    between kept keypoints, re-indexed into them."""
    kept = select_keypoints(counts, matches, max_keypoints)
    new_index = {}
    for n, k in kept.items():
        r = np.full(counts[n], -1, np.int64)
        r[k] = np.arange(len(k))
        new_index[n] = r

    def keypoints(name: str) -> np.ndarray:
        return np.asarray(get_keypoints(name))[kept[name]]

    def pair_matches(a: str, b: str) -> np.ndarray:
        m = matches[(a, b)][0] if (a, b) in matches else matches[(b, a)][0][:, ::-1]
        m0, m1 = new_index[a][m[:, 0]], new_index[b][m[:, 1]]
        ok = (m0 >= 0) & (m1 >= 0)
        return np.stack([m0[ok], m1[ok]], 1)

    return keypoints, pair_matches, {n: len(k) for n, k in kept.items()}


def read_all_matches(pairs: Sequence[Pair], read: Callable[[str, str], Tuple[np.ndarray, np.ndarray]]
                     ) -> Dict[Pair, Tuple[np.ndarray, np.ndarray]]:
    """{(a, b): (indices, scores)} of each pair once."""
    out: Dict[Pair, Tuple[np.ndarray, np.ndarray]] = {}
    for a, b in pairs:
        if (a, b) in out or (b, a) in out or a == b:
            continue
        m, s = read(a, b)
        out[(a, b)] = (np.asarray(m, np.int64).reshape(-1, 2), np.asarray(s, np.float32).reshape(-1))
    return out
