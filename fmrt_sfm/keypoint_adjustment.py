"""Track-level keypoint adjustment after the dense → sparse quantization (not in the paper).

The quantization (fmrt_sfm.quantize) gives every image one keypoint per 4 px cell and replaces each
match point by the nearest keypoint within 2 px. A detector-free matcher's refined points are
sub-pixel (fmrt_sfm.inference.subpixel), but after this snapping a track's observations are only
consistent to the cell: the refined point of pair (A, B) in B is replaced by B's grid point, up to
2 px away, which is the cell centre FMRT matched in pair (B, C). Bundle adjustment then sees
observations of one 3D point that disagree by up to 2 px. The same problem, and this fix, is what
Pixel-Perfect SfM's keypoint adjustment and Detector-Free SfM's track refinement address; this
one uses the photometric fit of the sub-pixel step instead of learnt feature maps:

1. the tracks: connected components of the keypoint match graph (all pairs), after
   :func:`consistent_tracks` has set aside each match that would put two keypoints of one image
   into one track (joined most confident first; the set-aside matches stay in ``matches0``, they
   only take no part in the adjustment). Without it the quantization's merges and wrong matches on
   repeated structure chain tracks into a few very large components, and a keypoint is refined
   against another point's observation;
2. per track one anchor, the keypoint with the most matches (ties: highest score, then the
   smallest index), which keeps its position; unquantized keypoints (queries) are never moved;
3. a breadth-first tree from the anchor over the matches (per keypoint the most confident match
   to the previous level), at most ``max_depth`` = 6 links deep (a bound on the cost, and on the
   error that every chained link adds);
4. level by level, each keypoint is refined against its parent's (already adjusted) position with
   :func:`fmrt_sfm.inference.subpixel.refine_photometric` on the original images, its patch pre-warped
   by the local affine map of that pair's match field; a keypoint whose fit fails any of that
   step's checks (or would move farther than ``max_move``) keeps its quantized position.

Keypoint ids do not change, so ``matches0`` stays as the quantization wrote it; only positions move.
"""
from __future__ import annotations

from collections import OrderedDict
from typing import Callable, Collection, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch

from .inference.subpixel import affine_at, gradient, refine_photometric

METHODS = (None, "photometric")  # values of the matcher confs' ``keypoint_adjustment`` key


def check_method(value) -> None:
    """One clear error for a ``keypoint_adjustment`` conf value that names no method."""
    if value not in METHODS:
        raise ValueError(f"keypoint_adjustment must be None or 'photometric', got {value!r}")


def _components(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Connected-component label (the smallest node index) of each of ``n`` nodes under edges a–b."""
    lab = np.arange(n)
    while True:
        m = np.minimum(lab[a], lab[b])
        new = lab.copy()
        np.minimum.at(new, a, m)
        np.minimum.at(new, b, m)
        while True:  # pointer jumping
            nxt = new[new]
            if np.array_equal(nxt, new):
                break
            new = nxt
        if np.array_equal(new, lab):
            return lab
        lab = new


def _consistent_edges(a: np.ndarray, b: np.ndarray, score: np.ndarray, image_of: Sequence[int]) -> np.ndarray:
    """Keep-mask of the edges (global keypoint ids ``a``–``b``) that :func:`consistent_tracks`
    joins: most confident first, ties by the two ids; an edge whose two tracks already hold a
    keypoint of a common image (``image_of``: node → image) is not kept."""
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    order = np.lexsort((hi, lo, -np.asarray(score, np.float64)))
    parent = list(range(len(image_of)))
    mask: Dict[int, int] = {}  # root → the images in its track, as a bit set (absent: its own image only)

    def root(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    keep = np.ones(len(a), bool)
    for r, x, y in zip(order.tolist(), lo[order].tolist(), hi[order].tolist()):
        ra, rb = root(x), root(y)
        if ra == rb:
            continue
        ma, mb = mask.pop(ra, 1 << image_of[ra]), mask.get(rb, 1 << image_of[rb])
        if ma & mb:
            keep[r] = False
            mask[ra] = ma
            continue
        parent[ra] = rb
        mask[rb] = ma | mb
    return keep


def consistent_tracks(features: Mapping[str, Mapping[str, np.ndarray]], pairs: Sequence[Tuple[str, str]],
                      pair_matches: Sequence[Tuple[np.ndarray, np.ndarray]]
                      ) -> Tuple[List[Tuple[np.ndarray, np.ndarray]], Dict[str, int]]:
    """Drop the matches that would put two keypoints of one image into one track.

    A track (a connected component of the keypoint match graph) holds at most one keypoint per
    image; the quantization's cell merges (fmrt_sfm.quantize) and wrong matches on repeated
    structure chain tracks into components with several. Matches are joined most confident first
    (union–find); a match whose two tracks already hold keypoints of a common image is dropped —
    the stronger matches decided that those are different points. Ties are broken by the
    keypoints, so the result does not depend on the order of ``pairs``. Unquantized images (queries)
    are treated like the others: where one holds two near-identical keypoints of one point, the
    weaker link through them is dropped. The inputs are not modified. Returns copies of the
    ``(matches0, matching_scores0)`` per pair with the dropped matches at −1 / 0, and counts
    (``matches``, ``dropped``).
    """
    names = sorted(features)
    sizes = [len(features[n]["keypoints"]) for n in names]
    start = dict(zip(names, np.cumsum([0] + sizes[:-1]).tolist()))
    image_of = np.repeat(np.arange(len(names)), sizes).tolist()
    out = [(np.array(m0).reshape(-1), np.array(s0).reshape(-1)) for m0, s0 in pair_matches]
    ep, eq, ea, eb, es = [], [], [], [], []
    for i, ((n0, n1), (m0, s0)) in enumerate(zip(pairs, out)):
        q = np.nonzero(m0 >= 0)[0]
        ep.append(np.full(len(q), i))
        eq.append(q)
        ea.append(start[n0] + q)
        eb.append(start[n1] + m0[q].astype(np.int64))
        es.append(s0[q].astype(np.float64))
    if not sum(len(q) for q in eq):
        return out, {"matches": 0, "dropped": 0}
    cat = np.concatenate
    keep = _consistent_edges(cat(ea), cat(eb), cat(es), image_of)
    for i, q in zip(cat(ep)[~keep].tolist(), cat(eq)[~keep].tolist()):
        out[i][0][q] = -1
        out[i][1][q] = 0
    return out, {"matches": int(len(keep)), "dropped": int((~keep).sum())}

def track_trees(n: int, a: np.ndarray, b: np.ndarray, score: np.ndarray, fixed: np.ndarray,
                node_score: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Breadth-first trees over the match graph, one per connected component.

    Args:
        n: number of keypoints (nodes); a, b: E edge end points; score: E edge confidences;
        fixed: n bool, nodes that must not move (preferred as anchors); node_score: n keypoint scores.
    Returns:
        ``depth`` (n; 0 = anchor, −1 = in no edge), ``parent`` (n node, −1 for anchors) and
        ``via`` (n edge index that links each node to its parent, −1 for anchors).
    """
    depth = np.full(n, -1, np.int64)
    parent = np.full(n, -1, np.int64)
    via = np.full(n, -1, np.int64)
    if len(a) == 0:
        return depth, parent, via
    lab = _components(n, a, b)
    deg = np.bincount(a, minlength=n) + np.bincount(b, minlength=n)
    used = deg > 0
    # anchor per component: fixed first, then degree, then score, then the smallest index
    order = np.lexsort((np.arange(n), -node_score, -deg, ~fixed, lab))
    order = order[used[order]]
    first = np.ones(len(order), bool)
    first[1:] = lab[order[1:]] != lab[order[:-1]]
    depth[order[first]] = 0
    src = np.concatenate([a, b])
    dst = np.concatenate([b, a])
    edge = np.concatenate([np.arange(len(a))] * 2)
    esc = np.concatenate([score, score])
    d = 0
    while True:
        cand = np.nonzero((depth[src] == d) & (depth[dst] < 0))[0]
        if len(cand) == 0:
            return depth, parent, via
        cand = cand[np.lexsort((edge[cand], -esc[cand], dst[cand]))]  # per child the most confident edge
        keep = np.ones(len(cand), bool)
        keep[1:] = dst[cand[1:]] != dst[cand[:-1]]
        cand = cand[keep]
        depth[dst[cand]] = d + 1
        parent[dst[cand]] = src[cand]
        via[dst[cand]] = edge[cand]
        d += 1


def adjust_keypoints(features: Mapping[str, Mapping[str, np.ndarray]], pairs: Sequence[Tuple[str, str]],
                     pair_matches: Sequence[Tuple[np.ndarray, np.ndarray]],
                     load_image: Callable[[str], np.ndarray], *, load_pair: Optional[Callable[[int], Mapping]] = None,
                     fixed: Collection[str] = (),
                     max_move: float = 2.0, max_depth: int = 6, consistent: bool = True,
                     image_cache_mb: float = 2048, progress: Callable = lambda it, **kw: it
                     ) -> Tuple[Dict[str, np.ndarray], Dict[str, int]]:
    """Adjusted keypoint positions of every image (see the module docstring).

    Args:
        features: {name: {"keypoints": N×2, "scores": N}} as fmrt_sfm.quantize.aggregate_pairs gives.
        pairs, pair_matches: the pairs and their ``(matches0, matching_scores0)``, same order.
        load_image: name → gray H×W image (any value range) in the keypoints' pixel frame.
        load_pair: pair index → its raw matches (``keypoints0``, ``keypoints1``: M×2) before the
            quantization; the local affine maps are fitted on them (default: on the quantized ones).
        fixed: names whose keypoints never move (e.g. unquantized queries).
        max_move: the farthest a keypoint may move (pixels).
        max_depth: keypoints farther than this many links from their anchor keep their positions
            (each link adds the fit's error; the quantization's merges chain a few tracks into
            components of 10⁵ keypoints and depth 80 on a 25-image exhaustive set).
        consistent: build the track trees on :func:`consistent_tracks`'s matches (the shipped
            behaviour); False uses every match, as the first release did.
        image_cache_mb: memory for decoded images and their gradients (least recently used go
            first; the work is ordered by image pair so that consecutive groups share images).
    Returns:
        ({name: N×2 float32 adjusted keypoints}, statistics: keypoints, in tracks, moved, and the
        matches the consistency step set aside).
    """
    names = sorted(features)
    start, off = {}, 0
    for nm in names:
        start[nm] = off
        off += len(features[nm]["keypoints"])
    n = off
    pos = np.zeros((n, 2), np.float64)
    node_score = np.zeros(n)
    fixed_node = np.zeros(n, bool)
    for nm in names:
        k = np.asarray(features[nm]["keypoints"], np.float64).reshape(-1, 2)
        pos[start[nm]:start[nm] + len(k)] = k
        node_score[start[nm]:start[nm] + len(k)] = np.asarray(features[nm]["scores"], np.float64).reshape(-1)
        if nm in fixed:
            fixed_node[start[nm]:start[nm] + len(k)] = True
    ea, eb, es, ep = [], [], [], []
    for i, ((n0, n1), (m0, s0)) in enumerate(zip(pairs, pair_matches)):
        m0 = np.asarray(m0).reshape(-1)
        q = np.nonzero(m0 >= 0)[0]
        ea.append(start[n0] + q)
        eb.append(start[n1] + m0[q].astype(np.int64))
        es.append(np.asarray(s0, np.float64).reshape(-1)[q])
        ep.append(np.full(len(q), i, np.int64))
    cat = (lambda xs, dt: np.concatenate(xs).astype(dt) if xs else np.zeros(0, dt))
    a, b, s, epair = cat(ea, np.int64), cat(eb, np.int64), cat(es, np.float64), cat(ep, np.int64)
    image_of = np.repeat(np.arange(len(names)), [len(features[nm]["keypoints"]) for nm in names])
    set_aside = 0
    if consistent and len(a):  # the trees on consistent tracks only (the matches stay as they are)
        keep = _consistent_edges(a, b, s, image_of.tolist())
        set_aside = int((~keep).sum())
        a, b, s, epair = a[keep], b[keep], s[keep], epair[keep]
    depth, parent, via = track_trees(n, a, b, s, fixed_node, node_score)
    out = pos.copy()
    stats = {"keypoints": int(n), "in_tracks": int((depth >= 0).sum()), "moved": 0, "links_set_aside": set_aside}
    if n == 0 or depth.max() < 1:
        return _split(out, names, start, features), stats
    idx_of = {nm: j for j, nm in enumerate(names)}
    image1_of = np.asarray([idx_of[p[1]] for p in pairs], np.int64)
    # the work: per tree level, per pair and direction, the children whose parent link is that pair
    groups = []
    for d in range(1, min(int(depth.max()), max_depth) + 1):
        kids = np.nonzero((depth == d) & ~fixed_node)[0]
        pair_of = epair[via[kids]]
        fwd = image_of[kids] == image1_of[pair_of]  # child in image 1 of its pair, parent in image 0
        order = np.lexsort((fwd, pair_of))  # by (pair, direction), kids ascending within (stable)
        key = pair_of[order] * 2 + fwd[order]
        cuts = np.flatnonzero(np.diff(key)) + 1
        for grp in np.split(order, cuts):
            if len(grp):
                groups.append((int(pair_of[grp[0]]), bool(fwd[grp[0]]), kids[grp]))
    images: "OrderedDict[str, Tuple[torch.Tensor, torch.Tensor]]" = OrderedDict()
    held = [0]

    def image(nm: str) -> Tuple[torch.Tensor, torch.Tensor]:
        """(image, gradient), least recently used dropped beyond ``image_cache_mb``."""
        if nm in images:
            images.move_to_end(nm)
        else:
            im = torch.from_numpy(np.ascontiguousarray(load_image(nm), np.float32))
            images[nm] = (im, gradient(im))
            held[0] += 12 * im.numel()
            while held[0] > image_cache_mb * 2 ** 20 and len(images) > 2:
                _, (old, _) = images.popitem(last=False)
                held[0] -= 12 * old.numel()
        return images[nm]

    raw: Dict[int, Tuple[torch.Tensor, torch.Tensor]] = {}

    def field(i: int, forward: bool) -> Tuple[torch.Tensor, torch.Tensor]:
        """Pair i's match field, image 0 → 1 (forward) or 1 → 0: its raw matches where given (the
        network's own positions), else the quantized ones."""
        if i not in raw:
            if load_pair is not None:
                r = load_pair(i)
                k0, k1 = (np.asarray(r[k], np.float32).reshape(-1, 2) for k in ("keypoints0", "keypoints1"))
            else:
                sel = epair == np.int64(i)
                k0, k1 = pos[a[sel]].astype(np.float32), pos[b[sel]].astype(np.float32)
            raw.clear()  # consecutive groups mostly share the pair: one pair's field at a time
            raw[i] = (torch.from_numpy(k0), torch.from_numpy(k1))
        k0, k1 = raw[i]
        return (k0, k1) if forward else (k1, k0)

    moved_total = 0
    for i, forward, ch in progress(groups, desc="adjusting keypoints"):
        par = parent[ch]
        n0, n1 = pairs[i]
        src, dst = (n0, n1) if forward else (n1, n0)
        p_par = torch.from_numpy(out[par]).float()
        aff, ok, field_pos = affine_at(p_par, *field(i, forward))
        # start: where the pair's raw match field puts the parent's adjusted position (independent
        # of how either end was snapped to its cell); the quantized position where the field fails
        init = np.where(ok.numpy()[:, None], field_pos.double().numpy(), pos[ch])
        (im0, _), (im1, g1) = image(src), image(dst)
        new, moved = refine_photometric(im0, im1, p_par, torch.from_numpy(init).float(), max_move=max_move,
                                        affine=(aff, ok), gradient1=g1)
        new = new.double().numpy()
        moved = moved.numpy() & (np.linalg.norm(new - pos[ch], axis=1) <= max_move)
        out[ch] = np.where(moved[:, None], new, pos[ch])
        moved_total += int(moved.sum())
    stats["moved"] = moved_total
    return _split(out, names, start, features), stats


def _split(out: np.ndarray, names: List[str], start: Dict[str, int], features) -> Dict[str, np.ndarray]:
    return {nm: out[start[nm]:start[nm] + len(features[nm]["keypoints"])].astype(np.float32) for nm in names}
