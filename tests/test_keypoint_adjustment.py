"""Track-level keypoint adjustment (fmrt_sfm/keypoint_adjustment.py): the track trees, sub-pixel
consistency of adjusted tracks on views of a real photo under known homographies, what never
moves, and its wiring into the match stage and the confs."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from fmrt_sfm.errors import UserError
from fmrt_sfm.io import h5 as h5io
from fmrt_sfm.keypoint_adjustment import adjust_keypoints, check_method, track_trees
from fmrt_sfm.match import run_match_stage
from fmrt_sfm.matchers.registry import conf_for, get_conf

REPO = Path(__file__).resolve().parents[1]
LUND = REPO / "tests" / "data" / "lund_320"


def test_track_trees_one_anchor_per_track_most_matches_first_fixed_preferred():
    # track A: 0-1, 0-2, 0-3, 3-4 (node 0 has the most matches); track B: 5-6 (6 fixed); 7 alone
    a = np.array([0, 0, 0, 3, 5])
    b = np.array([1, 2, 3, 4, 6])
    score = np.ones(5)
    fixed = np.zeros(8, bool)
    fixed[6] = True
    node_score = np.array([0, 0, 0, 0, 0, 9.0, 0, 0])  # 5 scores higher, but 6 is fixed
    depth, parent, via = track_trees(8, a, b, score, fixed, node_score)
    assert depth.tolist() == [0, 1, 1, 1, 2, 1, 0, -1]
    assert parent.tolist() == [-1, 0, 0, 0, 3, 6, -1, -1]
    assert via[4] == 3 and via[5] == 4 and via[0] == -1


def test_track_trees_child_takes_its_most_confident_link():
    # 0 (anchor: three matches) – 1, 0 – 2, 0 – 3, and 1 – 3 / 2 – 3 never used (3 is at depth 1)
    # 4 hangs off 1 and 2: the more confident link (2 – 4) wins
    a = np.array([0, 0, 0, 1, 2, 1])
    b = np.array([1, 2, 3, 4, 4, 3])
    score = np.array([1, 1, 1, 0.2, 0.9, 1])
    depth, parent, via = track_trees(5, a, b, score, np.zeros(5, bool), np.zeros(5))
    assert depth.tolist() == [0, 1, 1, 1, 2]
    assert parent[4] == 2 and via[4] == 4


def _about_centre(shape, deg, scale, shift=(0.0, 0.0)):
    h, w = shape
    t = np.deg2rad(deg)
    c = np.array([[1, 0, (w - 1) / 2], [0, 1, (h - 1) / 2], [0, 0, 1.0]])
    r = np.array([[scale * np.cos(t), -scale * np.sin(t), shift[0]], [scale * np.sin(t), scale * np.cos(t), shift[1]],
                  [0, 0, 1.0]])
    return c @ r @ np.linalg.inv(c)


def _project(h, p):
    return cv2.perspectiveTransform(p[None].astype(np.float64), h)[0]


@pytest.fixture(scope="module")
def three_views():
    """A real photo and two views of it under known homographies; the true track positions; the
    quantized keypoints (view 0 exact, the others off by up to 1.5 px, as the 4 px cells leave them)."""
    img = cv2.imread(str(REPO / "tests" / "data" / "photos" / "berlin__01.jpg"), cv2.IMREAD_GRAYSCALE)
    h, w = img.shape
    hs = {"v0": np.eye(3), "v1": _about_centre((h, w), 12, 0.85, (4.3, -2.6)),
          "v2": _about_centre((h, w), -9, 1.15, (-3.1, 1.7))}
    views = {k: cv2.warpPerspective(img, m, (w, h), flags=cv2.INTER_LINEAR) for k, m in hs.items()}
    ys, xs = np.mgrid[40:h - 40:12, 40:w - 40:12]
    p0 = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float64)
    true = {k: _project(m, p0) for k, m in hs.items()}
    inside = np.all([(t[:, 0] > 30) & (t[:, 0] < w - 31) & (t[:, 1] > 30) & (t[:, 1] < h - 31)
                     for t in true.values()], axis=0)
    true = {k: t[inside] for k, t in true.items()}
    rng = np.random.default_rng(0)
    quant = {k: (t if k == "v0" else t + rng.uniform(-1.5, 1.5, t.shape)) for k, t in true.items()}
    return views, true, quant


def _graph(true, quant, noise=0.3, seed=1):
    """Features, the three pairs with track i ↔ track i, and raw matches (truth + noise) per pair."""
    n = len(true["v0"])
    feats = {k: {"keypoints": q.astype(np.float32), "scores": np.full(n, 2.0 if k == "v0" else 1.0, np.float32)}
             for k, q in quant.items()}
    pairs = [("v0", "v1"), ("v0", "v2"), ("v1", "v2")]
    m0 = [(np.arange(n, dtype=np.int32), np.ones(n, np.float32)) for _ in pairs]
    rng = np.random.default_rng(seed)
    raw = [{"keypoints0": true[a] + rng.normal(0, noise, true[a].shape),
            "keypoints1": true[b] + rng.normal(0, noise, true[b].shape)} for a, b in pairs]
    return feats, pairs, m0, raw


def test_adjusted_tracks_are_sub_pixel_consistent(three_views):
    views, true, quant = three_views
    feats, pairs, m0, raw = _graph(true, quant)
    adj, stats = adjust_keypoints(feats, pairs, m0, lambda n: views[n], load_pair=lambda i: raw[i])
    # view 0 holds every track's anchor (same number of matches, higher score): it does not move
    assert np.array_equal(adj["v0"], feats["v0"]["keypoints"])
    assert stats["keypoints"] == 3 * len(true["v0"]) and stats["in_tracks"] == stats["keypoints"]
    for k in ("v1", "v2"):
        before = np.linalg.norm(quant[k] - true[k], axis=1)
        after = np.linalg.norm(adj[k] - true[k], axis=1)
        assert np.median(before) > 0.7
        assert np.median(after) < 0.15, (k, np.median(after))
        assert np.linalg.norm(adj[k] - quant[k], axis=1).max() <= 2.0 + 1e-5  # max_move
    assert stats["moved"] > 0.8 * 2 * len(true["v0"])
    # the same from the quantized matches alone (no raw matches for the local affine maps)
    adj_q, _ = adjust_keypoints(feats, pairs, m0, lambda n: views[n])
    assert np.median(np.linalg.norm(adj_q["v1"] - true["v1"], axis=1)) < 0.15


def test_a_chain_of_two_links_and_the_backward_direction(three_views):
    """v0 fixed, pairs v0–v1 and v1–v2 only: v2 is two links from its anchor. Then v2 fixed in the
    three-pair graph: v0 and v1 are image 0 of their links (children refined backward)."""
    views, true, quant = three_views
    feats, pairs, m0, raw = _graph(true, quant)
    chain = [0, 2]  # (v0, v1), (v1, v2)
    adj, _ = adjust_keypoints(feats, [pairs[i] for i in chain], [m0[i] for i in chain], lambda n: views[n],
                              load_pair=lambda i: raw[chain[i]], fixed=["v0"])
    for k in ("v1", "v2"):
        err = np.linalg.norm(adj[k] - true[k], axis=1)
        assert np.median(err) < 0.15, (k, np.median(err))
        assert (err < 0.5).mean() > 0.8
    adj, _ = adjust_keypoints(feats, pairs, m0, lambda n: views[n], load_pair=lambda i: raw[i], fixed=["v2"])
    assert np.array_equal(adj["v2"], feats["v2"]["keypoints"])
    # the anchor (v2) is itself off by up to 1.5 px: the others must agree with *it*, not with the truth
    off = {k: quant["v2"] - true["v2"] for k in ("v0", "v1")}
    for k in ("v0", "v1"):
        # where v2's snapped keypoint really lies in view k (the maps are near-similarities: offsets
        # carry over through the local Jacobian, approximated here by pulling back through the truth)
        target = _pull_back(true[k], true["v2"], quant["v2"])
        err = np.linalg.norm(adj[k] - target, axis=1)
        assert np.median(err) < 0.15, (k, np.median(err), float(np.median(np.linalg.norm(off[k], axis=1))))


def _pull_back(tk, t2, q2):
    """Per track, view-k position of view-2 point q2, from the local affine of the true map t2 → tk."""
    out = np.empty_like(tk)
    for i in range(len(tk)):
        d = np.linalg.norm(t2 - t2[i], axis=1)
        nb = np.argsort(d)[:9]
        a2 = np.c_[t2[nb] - t2[i], np.ones(len(nb))]
        coef, *_ = np.linalg.lstsq(a2, tk[nb] - tk[i], rcond=None)
        out[i] = tk[i] + (q2[i] - t2[i]) @ coef[:2]
    return out


def test_affine_at_keeps_its_fit_despite_an_outlying_neighbour():
    from fmrt_sfm.inference.subpixel import affine_at
    import torch

    ys, xs = np.mgrid[0:100:10, 0:100:10]
    ref0 = torch.tensor(np.stack([xs.ravel(), ys.ravel()], -1), dtype=torch.float32)
    a = torch.tensor([[0.9, -0.2], [0.3, 1.05]])
    ref1 = ref0 @ a.T + torch.tensor([3.0, -4.0])
    q = torch.tensor([[44.5, 47.0]])
    bad = ref1.clone()
    bad[torch.cdist(q, ref0).argmin()] += torch.tensor([25.0, -30.0])  # the nearest match is wrong
    for r1 in (ref1, bad):
        est, ok, p1 = affine_at(q, ref0, r1)
        assert bool(ok[0]) and float((est[0] - a).abs().max()) < 0.01
        assert float((p1[0] - (q[0] @ a.T + torch.tensor([3.0, -4.0]))).norm()) < 0.05


def test_fixed_images_flat_images_and_single_observations_do_not_move(three_views):
    views, true, quant = three_views
    feats, pairs, m0, raw = _graph(true, quant)
    adj, _ = adjust_keypoints(feats, pairs, m0, lambda n: views[n], load_pair=lambda i: raw[i], fixed=["v1"])
    assert np.array_equal(adj["v1"], feats["v1"]["keypoints"])  # a query: never moved, the tracks' anchor
    flat = {**views, "v2": np.full_like(views["v2"], 128)}
    adj, _ = adjust_keypoints(feats, pairs, m0, lambda n: flat[n], load_pair=lambda i: raw[i])
    assert np.array_equal(adj["v2"], feats["v2"]["keypoints"])  # nothing to fit against: stays put
    # a keypoint in no match, and an image in no pair with matches, keep their positions
    lone = {**feats, "v3": {"keypoints": np.array([[10.5, 20.25]], np.float32), "scores": np.ones(1, np.float32)}}
    empty = [(np.full(len(true["v0"]), -1, np.int32), np.zeros(len(true["v0"]), np.float32))] * 3
    adj, stats = adjust_keypoints(lone, pairs, empty, lambda n: views[n])
    assert stats["in_tracks"] == 0 and stats["moved"] == 0
    assert all(np.array_equal(adj[k], lone[k]["keypoints"]) for k in lone)


def test_conf_values_and_the_cli_option():
    assert get_conf("fmrt")["keypoint_adjustment"] == "photometric"
    assert get_conf("fmrt-fast")["keypoint_adjustment"] == "photometric"
    assert get_conf("sift")["keypoint_adjustment"] is None
    assert get_conf("trunk-mnn")["keypoint_adjustment"] is None
    assert conf_for("fmrt", keypoint_adjustment="none")["keypoint_adjustment"] is None
    with pytest.raises(UserError, match="--keypoint-adjustment"):
        conf_for("fmrt", keypoint_adjustment="bundle")
    # a detector-based matcher's keypoints never move: asking for it is an error, not a silent no-op
    with pytest.raises(UserError, match="detector-free.*'sift'"):
        conf_for("sift", keypoint_adjustment="photometric")
    assert conf_for("sift", keypoint_adjustment="none")["keypoint_adjustment"] is None
    assert conf_for("trunk-mnn", keypoint_adjustment="photometric")["keypoint_adjustment"] == "photometric"
    with pytest.raises(ValueError, match="keypoint_adjustment"):
        check_method("yes")
    from fmrt_sfm.localize.run import LocalizeOptions, matcher_conf

    assert matcher_conf(LocalizeOptions(matcher="fmrt"))["keypoint_adjustment"] is None  # positions are lifted


@pytest.fixture(scope="module")
def lund4(tmp_path_factory):
    root = tmp_path_factory.mktemp("lund4")
    for i in range(1, 5):
        shutil.copy(LUND / f"{i:02d}.jpg", root / f"{i:02d}.jpg")
    return root


@pytest.mark.slow
def test_match_stage_moves_keypoints_within_max_error_and_keeps_the_matches(lund4, tmp_path):
    """The shipped fmrt conf with and without the adjustment on 4 real frames: same keypoint ids and
    matches, keypoints within max_error of the cells', the state names the step (photometric or None)."""
    runs = {}
    for ka in ("photometric", "none"):
        conf = conf_for("fmrt", keypoint_adjustment=ka)
        runs[ka] = run_match_stage(lund4, "exhaustive", conf, tmp_path / ka, progress=False)
    on, off = runs["photometric"], runs["none"]
    assert on.stats["keypoints_moved"] > 0 and "keypoints_moved" not in off.stats
    moved = 0
    for n in h5io.feature_images(off.features_path):
        k_on, k_off = h5io.read_keypoints(on.features_path, n), h5io.read_keypoints(off.features_path, n)
        assert k_on.shape == k_off.shape
        d = np.linalg.norm(k_on - k_off, axis=1)
        assert d.max() <= 2.0 + 1e-4
        moved += int((d > 0).sum())
    assert moved == on.stats["keypoints_moved"]
    for a, b in h5io.list_pairs(off.matches_path):
        assert np.array_equal(h5io.read_matches(on.matches_path, a, b)[0], h5io.read_matches(off.matches_path, a, b)[0])
    state = {k: json.loads((tmp_path / k / "match_state.json").read_text()) for k in runs}
    assert [state[k]["fingerprint"]["quantization"]["keypoint_adjustment"] for k in runs] == ["photometric", None]


def test_wrong_links_between_tracks_do_not_steer_the_adjustment(three_views):
    """Weak wrong matches in (v1, v2) swap neighbouring tracks' v2 keypoints (repeated structure
    one grid step over): without the consistency step each swapped pair of tracks is one component
    holding two v0 keypoints, and one of v0's exact keypoints is refined against another point. With it the wrong links take no part, and the tracks stay as sub-pixel as without them."""
    views, true, quant = three_views
    feats, pairs, m0, raw = _graph(true, quant)
    n = len(true["v0"])
    wrong_m0 = m0[2][0].copy()
    wrong_s0 = m0[2][1].copy()
    odd = np.arange(1, n - 1, 4)
    # v1's keypoints i and i + 1 matched to v2's i + 1 and i (swapped; still one-to-one)
    wrong_m0[odd], wrong_m0[odd + 1] = odd + 1, odd
    wrong_s0[odd], wrong_s0[odd + 1] = 0.1, 0.1
    bad = [m0[0], m0[1], (wrong_m0, wrong_s0)]
    adj, stats = adjust_keypoints(feats, pairs, bad, lambda n_: views[n_], load_pair=lambda i: raw[i])
    assert np.array_equal(adj["v0"], feats["v0"]["keypoints"])  # still every track's anchor
    for k in ("v1", "v2"):
        assert np.median(np.linalg.norm(adj[k] - true[k], axis=1)) < 0.15
    # the first release's trees on every link: the components chain, and v0's anchors move
    adj_all, _ = adjust_keypoints(feats, pairs, bad, lambda n_: views[n_], load_pair=lambda i: raw[i],
                                  consistent=False)
    assert not np.array_equal(adj_all["v0"], feats["v0"]["keypoints"])
