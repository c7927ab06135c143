"""Dense → sparse: turn per-pair matches of a detector-free matcher into per-image keypoints with
ids that are the same across all pairs of an image (what makes multi-view tracks), following
hloc's ``match_dense`` aggregation.

For every image, all its match points from all its pairs (either side) are pooled:

1. each point falls into a square cell of ``cell_size`` pixels (``floor(p / cell_size)``);
2. inside a cell the points are binned by exact position and their match scores accumulated;
   the position with the highest accumulated score is the cell's candidate keypoint (ties: the
   smallest (y, x)). FMRT's unrefined side lies on a grid that repeats exactly across pairs, so
   those positions accumulate and usually win;
3. a candidate within ``max_error`` of a stronger candidate in a neighbouring cell is merged into
   it (hloc's scheme stops here, so two observations of one point 0.3 px apart but on either side
   of a cell border become two keypoints and the track breaks; this step keeps them together);
   at most one keypoint per cell remains;
4. every match point is replaced by the nearest keypoint within ``max_error`` pixels; a point with
   none is dropped (its match is removed);
5. keypoint ids follow the cells in row-major (y, x) order, so they depend only on the set of
   points, not on the order of the pairs.

Images listed as *unquantized* (e.g. queries being localized) keep their exact positions: only
identical positions are merged.

After the mapping a pair may hold several matches on one keypoint; the most confident one is kept
(first per image-0 keypoint, then per image-1 keypoint), so ``matches0`` stays one-to-one.
"""
from __future__ import annotations

from collections import defaultdict
from typing import Callable, Collection, Dict, List, Sequence, Tuple

import numpy as np


def _float_key(p: np.ndarray) -> np.ndarray:
    """Exact (x, y) float32 position → one sortable int64 per row."""
    p = np.ascontiguousarray(p, np.float32)
    bits = p.view(np.uint32).astype(np.int64)
    return (bits[:, 1] << 32) | bits[:, 0]


_OFF = 1 << 20  # cell coordinates are offset into [0, 2^21) to pack (x, y) into one int64
_SPAN = 1 << 21


def _cell_key(cells: np.ndarray) -> np.ndarray:
    return (cells[:, 1] + _OFF) * _SPAN + (cells[:, 0] + _OFF)


def quantize_image(kpts: np.ndarray, scores: np.ndarray, cell_size: float, max_error: float,
                   quantize: bool = True) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keypoints of one image from all its match points.

    Args:
        kpts: K×2 match points (pixel-centre convention); scores: K match scores.
    Returns:
        ``keypoints`` (N×2 float32, row-major cell order), ``keypoint_scores`` (N, accumulated
        score of each keypoint's position) and ``ids`` (K int64: keypoint of each input point,
        −1 where no keypoint lies within ``max_error``).
    """
    kpts = np.asarray(kpts, np.float32).reshape(-1, 2)
    scores = np.asarray(scores, np.float64).reshape(-1)
    if len(kpts) == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64)
    # exact positions, with accumulated scores
    _, first, inv = np.unique(_float_key(kpts), return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    pos = kpts[first]
    acc = np.bincount(inv, weights=scores, minlength=len(pos))
    if not quantize:
        order = np.lexsort((pos[:, 0], pos[:, 1]))  # row-major
        rank = np.empty(len(pos), np.int64)
        rank[order] = np.arange(len(pos))
        return pos[order], acc[order].astype(np.float32), rank[inv]
    cells = np.floor(pos.astype(np.float64) / cell_size).astype(np.int64)
    # 1. one candidate per cell: the position with the highest accumulated score (ties: smallest y, x)
    order = np.lexsort((pos[:, 0], pos[:, 1], -acc, cells[:, 0], cells[:, 1]))
    c_sorted = cells[order]
    new_cell = np.ones(len(order), bool)
    new_cell[1:] = np.any(c_sorted[1:] != c_sorted[:-1], axis=1)
    rep = order[new_cell]  # row-major cell order → ascending cell keys
    rep_pos = pos[rep].astype(np.float64)
    rep_acc = acc[rep]
    rep_cell = cells[rep]
    rep_key = _cell_key(rep_cell)
    ring = int(np.ceil(max_error / cell_size)) if max_error > 0 else 0
    offsets = [(dx, dy) for dy in range(-ring, ring + 1) for dx in range(-ring, ring + 1)]

    def neighbour(cells_q: np.ndarray, dx: int, dy: int) -> np.ndarray:
        """Index of the candidate in cell (c + (dx, dy)), or -1."""
        q = _cell_key(cells_q + np.array([dx, dy]))
        idx = np.searchsorted(rep_key, q).clip(max=len(rep_key) - 1)
        return np.where(rep_key[idx] == q, idx, -1)

    # 2. candidates closer than max_error to a stronger candidate of a neighbouring cell are merged
    #    into it (a point near a cell border must not split one track into two keypoints)
    alive = np.ones(len(rep), bool)
    n_rep = np.arange(len(rep))
    for dx, dy in offsets:
        if dx == 0 and dy == 0:
            continue
        j = neighbour(rep_cell, dx, dy)
        ok = j >= 0
        jj = np.where(ok, j, 0)
        d = np.linalg.norm(rep_pos - rep_pos[jj], axis=1)
        stronger = (rep_acc[jj] > rep_acc) | ((rep_acc[jj] == rep_acc) & (jj < n_rep))
        alive &= ~(ok & (d <= max_error) & stronger)
    # 3. every point goes to the nearest surviving candidate within max_error
    new_id = np.cumsum(alive) - 1
    pt_cell = np.floor(kpts.astype(np.float64) / cell_size).astype(np.int64)
    best_d = np.full(len(kpts), np.inf)
    best = np.full(len(kpts), -1, np.int64)
    for dx, dy in offsets:
        j = neighbour(pt_cell, dx, dy)
        ok = j >= 0
        jj = np.where(ok, j, 0)
        ok &= alive[jj]
        d = np.linalg.norm(kpts.astype(np.float64) - rep_pos[jj], axis=1)
        better = ok & (d < best_d)
        best_d = np.where(better, d, best_d)
        best = np.where(better, new_id[jj], best)
    ids = np.where(best_d <= max_error, best, -1)
    return rep_pos[alive].astype(np.float32), rep_acc[alive].astype(np.float32), ids


def one_to_one(ids0: np.ndarray, ids1: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """Indices of the matches to keep: valid on both sides, most confident first per keypoint."""
    valid = np.nonzero((ids0 >= 0) & (ids1 >= 0))[0]
    if len(valid) == 0:
        return valid
    order = valid[np.argsort(-scores[valid], kind="stable")]
    _, first0 = np.unique(ids0[order], return_index=True)
    order = order[np.sort(first0)]
    _, first1 = np.unique(ids1[order], return_index=True)
    return np.sort(order[np.sort(first1)])


def aggregate_pairs(pairs: Sequence[Tuple[str, str]], load_pair: Callable[[int], Dict[str, np.ndarray]],
                    cell_size: float, max_error: float, unquantized: Collection[str] = (),
                    progress: Callable = lambda it, **kw: it
                    ) -> Tuple[Dict[str, Dict[str, np.ndarray]], List[Tuple[np.ndarray, np.ndarray]]]:
    """Quantize the raw matches of all ``pairs`` into per-image keypoints and ``matches0``.

    Args:
        pairs: (name0, name1) per pair, in a fixed order (results do not depend on it).
        load_pair: pair index → dict with ``keypoints0``, ``keypoints1`` (M×2), ``scores`` (M).
        cell_size, max_error: see the module docstring (pixels).
        unquantized: names whose keypoints keep their exact positions.
    Returns:
        ``features`` {name: {"keypoints": N×2, "scores": N}} for every image in ``pairs``, and per
        pair ``(matches0 int32 (N0), matching_scores0 float32 (N0))``.
    """
    if cell_size <= 0:
        raise ValueError(f"cell_size must be > 0, got {cell_size}")
    unquantized = set(unquantized)
    obs: Dict[str, List[Tuple[int, int, np.ndarray, np.ndarray]]] = defaultdict(list)
    match_scores: List[np.ndarray] = []
    for i, (n0, n1) in enumerate(progress(pairs, desc="pooling matches")):
        r = load_pair(i)
        s = np.asarray(r["scores"], np.float32).reshape(-1)
        obs[n0].append((i, 0, np.asarray(r["keypoints0"], np.float32).reshape(-1, 2), s))
        obs[n1].append((i, 1, np.asarray(r["keypoints1"], np.float32).reshape(-1, 2), s))
        match_scores.append(s)
    features: Dict[str, Dict[str, np.ndarray]] = {}
    pair_ids: List[List[np.ndarray]] = [[None, None] for _ in pairs]  # type: ignore[list-item]
    for name in progress(sorted(obs), desc="quantizing keypoints"):
        items = obs[name]
        k = np.concatenate([it[2] for it in items]) if items else np.zeros((0, 2), np.float32)
        s = np.concatenate([it[3] for it in items]) if items else np.zeros(0, np.float32)
        kp, kps, ids = quantize_image(k, s, cell_size, max_error, quantize=name not in unquantized)
        features[name] = {"keypoints": kp, "scores": kps}
        start = 0
        for i, side, pk, _ in items:
            pair_ids[i][side] = ids[start:start + len(pk)]
            start += len(pk)
    out: List[Tuple[np.ndarray, np.ndarray]] = []
    for i, (n0, _) in enumerate(pairs):
        ids0, ids1 = pair_ids[i]
        keep = one_to_one(ids0, ids1, match_scores[i])
        m0 = np.full(len(features[n0]["keypoints"]), -1, np.int32)
        s0 = np.zeros(len(m0), np.float32)
        m0[ids0[keep]] = ids1[keep]
        s0[ids0[keep]] = match_scores[i][keep]
        out.append((m0, s0))
    return features, out
