"""Dense → sparse aggregation: consistent keypoint ids across pairs (tracks), order independence,
unquantized images, max_error, one-to-one matches, tracks with one keypoint per image."""
from __future__ import annotations

import numpy as np

from hypothesis import given, settings
from hypothesis import strategies as st

from fmrt_sfm.keypoint_adjustment import consistent_tracks
from fmrt_sfm.quantize import aggregate_pairs, one_to_one, quantize_image


def _scene(seed=0, n=400, noise=0.3):
    """n points seen in images A, B, C (B, C = affine maps of A); each pair observes them with its
    own sub-pixel noise, as a detector-free matcher refining different windows would."""
    rng = np.random.default_rng(seed)
    pa = rng.random((n, 2)) * [600, 400] + 20
    maps = {"A": lambda p: p, "B": lambda p: p @ [[0.9, 0.1], [-0.1, 0.95]] + [30, 10],
            "C": lambda p: p @ [[1.05, -0.05], [0.05, 1.0]] - [10, 5]}
    gt = {k: f(pa) for k, f in maps.items()}
    pairs = [("A", "B"), ("B", "C"), ("A", "C")]
    raw = []
    for a, b in pairs:
        raw.append({"keypoints0": (gt[a] + rng.normal(0, noise, gt[a].shape)).astype(np.float32),
                    "keypoints1": (gt[b] + rng.normal(0, noise, gt[b].shape)).astype(np.float32),
                    "scores": rng.uniform(0.3, 1, n).astype(np.float32)})
    return pairs, raw


def _tracks(pairs, matches):
    """Union-find over (image, keypoint id) nodes."""
    parent = {}

    def find(x):
        parent.setdefault(x, x)
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for (a, b), (m0, _) in zip(pairs, matches):
        for i in np.nonzero(m0 >= 0)[0]:
            parent[find((a, int(i)))] = find((b, int(m0[i])))
    groups = {}
    for node in list(parent):
        groups.setdefault(find(node), []).append(node)
    return list(groups.values())


def test_tracks_form_across_pairs():
    pairs, raw = _scene()
    feats, matches = aggregate_pairs(pairs, lambda i: raw[i], cell_size=4, max_error=2)
    # the same physical point gets the same keypoint id of B in pair (A, B) and in pair (B, C)
    ka = feats["A"]["keypoints"]
    full = [t for t in _tracks(pairs, matches) if sorted({img for img, _ in t}) == ["A", "B", "C"] and len(t) == 3]
    # (hloc's cell-only scheme gets ~65 % here: noisy twins straddling a cell border split)
    assert len(full) > 0.9 * 400, len(full)
    # and tracks are geometrically right: the A keypoint maps to the B and C keypoints of its track
    mb = lambda p: p @ [[0.9, 0.1], [-0.1, 0.95]] + [30, 10]  # noqa: E731
    errs = []
    for t in full:
        d = dict(t)
        errs.append(np.linalg.norm(mb(ka[d["A"]].astype(np.float64)) - feats["B"]["keypoints"][d["B"]]))
    assert np.median(errs) < 2.0 and np.max(errs) < 6.0


def test_result_does_not_depend_on_pair_order():
    pairs, raw = _scene(seed=3)
    f1, m1 = aggregate_pairs(pairs, lambda i: raw[i], 4, 2)
    perm = [2, 0, 1]
    f2, m2 = aggregate_pairs([pairs[i] for i in perm], lambda i: raw[perm[i]], 4, 2)
    for n in f1:
        np.testing.assert_array_equal(f1[n]["keypoints"], f2[n]["keypoints"])
    for j, i in enumerate(perm):
        np.testing.assert_array_equal(m1[i][0], m2[j][0])


def test_one_keypoint_per_cell_and_max_error():
    kp = np.array([[0.2, 0.2], [1.0, 1.0], [3.9, 3.9], [5.0, 0.5], [5.0, 0.5]], np.float32)
    sc = np.array([0.5, 0.9, 0.4, 0.1, 0.3])
    keypoints, scores, ids = quantize_image(kp, sc, cell_size=4, max_error=2)
    # cell (0,0) holds three points; (1,1) has the highest score; (3.9,3.9) is > 2 px away → dropped
    np.testing.assert_array_equal(keypoints, [[1.0, 1.0], [5.0, 0.5]])
    np.testing.assert_allclose(scores, [0.9, 0.4])  # the two identical points accumulate
    np.testing.assert_array_equal(ids, [0, 0, -1, 1, 1])


def test_unquantized_images_keep_exact_positions():
    pairs, raw = _scene(seed=5)
    feats, matches = aggregate_pairs(pairs, lambda i: raw[i], 8, 4, unquantized={"B"})
    pts_b = np.concatenate([raw[0]["keypoints1"], raw[1]["keypoints0"]])
    assert len(feats["B"]["keypoints"]) == len(np.unique(pts_b, axis=0))
    kb = {tuple(p) for p in feats["B"]["keypoints"]}
    assert all(tuple(p) in kb for p in pts_b)
    # each match of pair (A, B) points at B's exact raw position
    m0 = matches[0][0]
    ka = feats["A"]["keypoints"]
    for i in np.nonzero(m0 >= 0)[0][:50]:
        j = np.argmin(np.linalg.norm(raw[0]["keypoints0"] - ka[i], axis=1))
        assert np.allclose(feats["B"]["keypoints"][m0[i]], raw[0]["keypoints1"][j])
    assert len(feats["A"]["keypoints"]) < len(np.unique(np.concatenate([raw[0]["keypoints0"], raw[2]["keypoints0"]]),
                                                       axis=0))


def test_one_to_one_keeps_the_most_confident():
    ids0 = np.array([0, 0, 1, 2, -1, 3])
    ids1 = np.array([5, 6, 5, 7, 8, 7])
    sc = np.array([0.5, 0.9, 0.8, 0.3, 1.0, 0.4])
    keep = one_to_one(ids0, ids1, sc)
    # id0 0 → keeps 0.9 (→6); id1 5 ← 0.8 from id0 1; id1 7 ← 0.4 from id0 3; the invalid one dropped
    np.testing.assert_array_equal(keep, [1, 2, 5])


def test_matches0_index_the_written_keypoints():
    pairs, raw = _scene(seed=7, n=50)
    feats, matches = aggregate_pairs(pairs, lambda i: raw[i], 4, 2)
    for (a, b), (m0, s0) in zip(pairs, matches):
        assert m0.dtype == np.int32 and len(m0) == len(feats[a]["keypoints"])
        valid = m0 >= 0
        assert m0[valid].max() < len(feats[b]["keypoints"])
        assert len(np.unique(m0[valid])) == valid.sum()  # one-to-one
        assert np.all(s0[valid] > 0) and np.all(s0[~valid] == 0)


def test_consistent_tracks_drop_the_weaker_match_of_a_conflict():
    pairs, raw = _scene(seed=5)
    feats, matches = aggregate_pairs(pairs, lambda i: raw[i], 4, 2)
    # a wrong, weak match in (A, C): A's keypoint of track t to C's keypoint of another full track
    full = [dict(t) for t in _tracks(pairs, matches) if len(t) == 3 and len({img for img, _ in t}) == 3]
    t0, t1 = full[0], full[1]
    m0, s0 = (x.copy() for x in matches[2])
    m0[t0["A"]], s0[t0["A"]] = t1["C"], 0.01
    bad = [matches[0], matches[1], (m0, s0)]
    assert any(len({img for img, _ in t}) < len(t) for t in _tracks(pairs, bad))  # two C keypoints in one track
    out, st_ = consistent_tracks(feats, pairs, bad)
    assert st_["dropped"] >= 1 and out[2][0][t0["A"]] == -1 and out[2][1][t0["A"]] == 0
    for t in _tracks(pairs, out):
        assert len({img for img, _ in t}) == len(t)
    # the wrong match is the only one dropped: the correct matches all stay
    assert st_["dropped"] == 1
    for i in (0, 1):
        np.testing.assert_array_equal(out[i][0], bad[i][0])
    keep = np.arange(len(m0)) != t0["A"]
    np.testing.assert_array_equal(out[2][0][keep], m0[keep])


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2 ** 31 - 1), st.integers(2, 5), st.integers(1, 12))
def test_consistent_tracks_hold_one_keypoint_per_image_and_only_drop(seed, n_images, n_kp):
    rng = np.random.default_rng(seed)
    names = [f"im{k}" for k in range(n_images)]
    feats = {n: {"keypoints": np.zeros((n_kp, 2), np.float32)} for n in names}
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    matches = []
    for _ in pairs:  # random one-to-one matches with random scores (ties included)
        m0 = np.full(n_kp, -1, np.int32)
        q = rng.permutation(n_kp)[:rng.integers(0, n_kp + 1)]
        m0[q] = rng.permutation(n_kp)[:len(q)]
        matches.append((m0, np.where(m0 >= 0, rng.integers(1, 4, n_kp) / 4, 0).astype(np.float32)))
    out, st_ = consistent_tracks(feats, pairs, matches)
    for t in _tracks(pairs, out):
        assert len({img for img, _ in t}) == len(t)
    for (m0, s0), (o0, os0) in zip(matches, out):
        kept = o0 >= 0
        np.testing.assert_array_equal(o0[kept], m0[kept])
        np.testing.assert_array_equal(os0[kept], s0[kept])
    assert st_["dropped"] == sum(int((m[0] >= 0).sum() - (o[0] >= 0).sum()) for m, o in zip(matches, out))
    # and only what had to go: each dropped match joins two kept tracks that share an image
    track_of = {node: k for k, t in enumerate(_tracks(pairs, out)) for node in t}
    members = {}
    for node, k in track_of.items():
        members.setdefault(k, set()).add(node[0])
    for (a, b), (m0, _), (o0, _) in zip(pairs, matches, out):
        for i in np.nonzero((m0 >= 0) & (o0 < 0))[0]:
            na, nb = (a, int(i)), (b, int(m0[i]))
            ia = members[track_of[na]] if na in track_of else {a}
            ib = members[track_of[nb]] if nb in track_of else {b}
            assert track_of.get(na, na) != track_of.get(nb, nb) and ia & ib
    # the same drops whatever the order of the pairs
    perm = rng.permutation(len(pairs))
    out2, _ = consistent_tracks(feats, [pairs[i] for i in perm], [matches[i] for i in perm])
    for j, i in enumerate(perm):
        np.testing.assert_array_equal(out2[j][0], out[i][0])
