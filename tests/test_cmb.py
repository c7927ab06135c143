"""Coarse Matches Block (fmrt_sfm.model.cmb): dual softmax, mutual nearest neighbours, the chunked
inference path, padding and border handling, and the memory of the chunked matcher at 1600 px.

References here are brute force (python loops / float64), independent of the code under test.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest
import torch

from fmrt_sfm.model.cmb import (border_mask, chunked_coarse_matches, dual_softmax, epipolar_outside,
                                log_dual_softmax, mutual_nn_matches, score_matrix)


def _planted(b, l, s, c, n_true, scale=3.0, seed=0):
    """Random features where ``n_true`` cells of A have a noisy copy in B (confident matches)."""
    g = torch.Generator().manual_seed(seed)
    fa = torch.randn(b, l, c, generator=g)
    fb = torch.randn(b, s, c, generator=g)
    truth = []
    for k in range(b):
        ia = torch.randperm(l, generator=g)[:n_true]
        jb = torch.randperm(s, generator=g)[:n_true]
        fb[k, jb] = fa[k, ia] + 0.1 * torch.randn(n_true, c, generator=g)
        truth.append((ia, jb))
    return fa * scale, fb * scale, truth


def _rect_mask(b, h, w, valid_hw):
    m = torch.zeros(b, h, w, dtype=torch.bool)
    for k, (vh, vw) in enumerate(valid_hw):
        m[k, :vh, :vw] = True
    return m


def _ref_dual_softmax(sim, ma, mb):
    """float64 loops: softmax over the valid entries of each row and each column, G = 0 elsewhere."""
    sim = sim.double()
    b, l, s = sim.shape
    g = torch.zeros_like(sim)
    for k in range(b):
        rows = [i for i in range(l) if ma[k, i]]
        cols = [j for j in range(s) if mb[k, j]]
        if not rows or not cols:
            continue
        sub = sim[k][rows][:, cols]
        row_sm = torch.exp(sub) / torch.exp(sub).sum(1, keepdim=True)
        col_sm = torch.exp(sub) / torch.exp(sub).sum(0, keepdim=True)
        for a, i in enumerate(rows):
            for c, j in enumerate(cols):
                g[k, i, j] = row_sm[a, c] * col_sm[a, c]
    return g


def _ref_mnn(g, thr, sel_a, sel_b):
    """Set of (b, i, j): G(i,j) > ρ, the maximum of its row and of its column among selectable cells."""
    out = set()
    b, l, s = g.shape
    for k in range(b):
        gk = g[k].clone()
        gk[~sel_a[k]] = 0
        gk[:, ~sel_b[k]] = 0
        for i in range(l):
            j = int(torch.argmax(gk[i]))
            v = gk[i, j]
            if v > thr and v == gk[:, j].max() and int(torch.argmax(gk[:, j])) == i and sel_a[k, i] and sel_b[k, j]:
                out.add((k, i, j))
    return out


def _as_set(m):
    return set(zip(m["b_ids"].tolist(), m["i_ids"].tolist(), m["j_ids"].tolist()))


# ---------------------------------------------------------------------------------------------
def test_score_matrix_is_loftr_scaled_inner_product():
    fa, fb, _ = _planted(2, 7, 5, 16, 3)
    s = score_matrix(fa, fb, 0.1)
    ref = torch.stack([(fa[k] / 4.0) @ (fb[k] / 4.0).T / 0.1 for k in range(2)])  # both sides by 1/√C, /τ
    torch.testing.assert_close(s, ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("masked", [False, True])
def test_dual_softmax_equals_bruteforce(masked):
    g = torch.Generator().manual_seed(3)
    b, h0, w0, h1, w1 = 2, 4, 5, 3, 6
    sim = torch.randn(b, h0 * w0, h1 * w1, generator=g) * 3
    if masked:
        ma = _rect_mask(b, h0, w0, [(3, 4), (4, 2)]).flatten(1)
        mb = _rect_mask(b, h1, w1, [(3, 5), (2, 6)]).flatten(1)
    else:
        ma = torch.ones(b, h0 * w0, dtype=torch.bool)
        mb = torch.ones(b, h1 * w1, dtype=torch.bool)
    got = dual_softmax(sim, ma, mb) if masked else dual_softmax(sim)
    ref = _ref_dual_softmax(sim, ma, mb)
    torch.testing.assert_close(got.double(), ref, rtol=1e-5, atol=1e-7)
    # the log version is what the loss uses: same values where valid, very negative elsewhere
    log_g = log_dual_softmax(sim, ma, mb)
    valid = ma[:, :, None] & mb[:, None, :]
    torch.testing.assert_close(log_g[valid].exp().double(), ref[valid], rtol=1e-5, atol=1e-7)
    assert (log_g[~valid] < -1e3).all()
    # rows / columns of G sum to at most 1 (product of two distributions)
    assert (got.sum(2) <= 1 + 1e-5).all() and (got.sum(1) <= 1 + 1e-5).all()


@pytest.mark.parametrize("thr", [0.0, 0.2, 0.6])
def test_mutual_nn_equals_bruteforce(thr):
    fa, fb, _ = _planted(2, 30, 24, 16, 10, scale=1.5, seed=1)
    ma = _rect_mask(2, 5, 6, [(5, 6), (4, 5)]).flatten(1)
    mb = _rect_mask(2, 4, 6, [(4, 6), (3, 6)]).flatten(1)
    g = dual_softmax(score_matrix(fa, fb, 0.1), ma, mb)
    sel_a = border_mask(_rect_mask(2, 5, 6, [(5, 6), (4, 5)]), 1)
    sel_b = border_mask(_rect_mask(2, 4, 6, [(4, 6), (3, 6)]), 0)
    got = mutual_nn_matches(g, thr, sel_a, sel_b)
    ref = _ref_mnn(g, thr, sel_a, sel_b)
    assert _as_set(got) == ref
    if thr == 0.0:
        assert len(ref) > 5  # the comparison is not vacuous
    # confidences are the G entries themselves
    torch.testing.assert_close(got["mconf"], g[got["b_ids"], got["i_ids"], got["j_ids"]])


def test_border_mask_known_answer():
    mask = _rect_mask(2, 8, 9, [(6, 7), (8, 9)])
    for b in (0, 1, 2):
        got = border_mask(mask, b).reshape(2, 8, 9)
        for k, (vh, vw) in enumerate([(6, 7), (8, 9)]):
            exp = torch.zeros(8, 9, dtype=torch.bool)
            exp[b:vh - b, b:vw - b] = True
            assert torch.equal(got[k], exp), (b, k)


@pytest.mark.parametrize("chunk", [1, 7, 16, 53, 4096])
@pytest.mark.parametrize("border", [0, 1, 2])
def test_chunked_equals_dense_with_masks_and_border(chunk, border):
    # non-square, different sizes per image, different padding per batch element, rows (130) > chunk
    b, (h0, w0), (h1, w1) = 2, (10, 13), (9, 12)
    fa, fb, _ = _planted(b, h0 * w0, h1 * w1, 32, 60, seed=chunk + 10 * border)
    m0 = _rect_mask(b, h0, w0, [(10, 11), (8, 13)])
    m1 = _rect_mask(b, h1, w1, [(9, 12), (9, 9)])
    sel0, sel1 = border_mask(m0, border), border_mask(m1, border)
    ma, mb = m0.flatten(1), m1.flatten(1)
    for thr in (0.0, 0.2):
        dense = mutual_nn_matches(dual_softmax(score_matrix(fa, fb, 0.1), ma, mb), thr, sel0, sel1)
        chunked = chunked_coarse_matches(fa, fb, ma, mb, sel0, sel1, 0.1, thr, chunk)
        assert _as_set(chunked) == _as_set(dense)
        assert len(_as_set(dense)) >= 10
        # same order (sorted by batch, then i) and same confidences
        for k in ("b_ids", "i_ids", "j_ids"):
            assert torch.equal(chunked[k], dense[k])
        torch.testing.assert_close(chunked["mconf"], dense["mconf"], rtol=1e-4, atol=1e-6)
        # nothing selected outside the allowed cells
        assert sel0[chunked["b_ids"], chunked["i_ids"]].all() and sel1[chunked["b_ids"], chunked["j_ids"]].all()


def _grid(h, w):
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    return torch.stack([xs, ys], -1).reshape(-1, 2).double() * 8 + 3.5


def test_epipolar_outside_known_answer():
    """F of a pure x-translation: epipolar lines are the rows y = const, so a point is inside the
    band exactly when its y is within delta of the other point's (brute force over the grid)."""
    F = torch.tensor([[0.0, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=torch.float64)  # [t]x, t = (1, 0, 0)
    pa, pb = _grid(4, 5), _grid(3, 6)
    out = epipolar_outside(F, pa, pb, 8.5)
    ref = (pa[:, None, 1] - pb[None, :, 1]).abs() > 8.5
    assert torch.equal(out, ref) and (~out).any() and out.any()
    # scaling F changes nothing (lines are normalised)
    assert torch.equal(epipolar_outside(7.3 * F, pa, pb, 8.5), ref)


def test_epipolar_outside_follows_the_line_convention_of_two_real_cameras():
    """F of two cameras (rotation and translation, different intrinsics): true correspondences lie
    on the lines F·x0 (inside a 0.01 px band); the transpose, the other convention, puts them off."""
    g = torch.Generator().manual_seed(3)
    X = torch.rand(50, 3, generator=g, dtype=torch.float64) * 2 - 1 + torch.tensor([0, 0, 6.0], dtype=torch.float64)
    K0 = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]], dtype=torch.float64)
    K1 = torch.tensor([[620.0, 0, 300], [0, 610, 250], [0, 0, 1]], dtype=torch.float64)
    a = 0.2
    R = torch.tensor([[1, 0, 0], [0, torch.cos(torch.tensor(a)), -torch.sin(torch.tensor(a))],
                      [0, torch.sin(torch.tensor(a)), torch.cos(torch.tensor(a))]], dtype=torch.float64)
    t = torch.tensor([0.8, -0.3, 0.2], dtype=torch.float64)
    proj = lambda K, Y: (Y @ K.T)[:, :2] / (Y @ K.T)[:, 2:]  # noqa: E731
    x0, x1 = proj(K0, X), proj(K1, X @ R.T + t)
    tx = torch.tensor([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]], dtype=torch.float64)
    F = torch.linalg.inv(K1).T @ tx @ R @ torch.linalg.inv(K0)
    assert not epipolar_outside(F, x0, x1, 0.01).diagonal().any()
    assert epipolar_outside(F.T, x0, x1, 0.01).diagonal().float().mean() > 0.9


def test_band_never_matches_padding(monkeypatch):
    """A valid row whose only in-band columns are padding, and a padded row against a valid column:
    neither may match (their log-sum-exps are near -BIG, which must not cancel the penalty)."""
    import fmrt_sfm.model.cmb as cmb

    l, s, c = 6, 8, 16
    allowed = torch.ones(l, s, dtype=torch.bool)
    allowed[0] = False
    allowed[0, 5:] = True  # row 0: only padded columns are in its band
    allowed[:, 0] = False
    allowed[5, 0] = True  # column 0: only the padded row 5 is in its band
    # the hand-built band through the matcher's line and point factors: (lines · points)_ij is
    # 0 inside and 2 outside, against delta = 1
    monkeypatch.setattr(cmb, "_unit_lines", lambda F, pa: 2.0 * (~allowed[pa[:, 0].long()]).float())
    monkeypatch.setattr(cmb, "_homogeneous", lambda pb: torch.eye(s)[pb[:, 0].long()])
    fa, fb, _ = _planted(1, l, s, c, 4, seed=1)
    fb[0, 5] = fa[0, 0]  # a perfect partner for row 0, on a padded column
    fb[0, 0] = fa[0, 5]
    ma = torch.ones(1, l, dtype=torch.bool)
    ma[0, 5] = False
    mb = torch.ones(1, s, dtype=torch.bool)
    mb[0, 5:] = False
    pa = torch.stack([torch.arange(l), torch.zeros(l)], 1).double()
    pb = torch.stack([torch.arange(s), torch.zeros(s)], 1).double()
    got = chunked_coarse_matches(fa, fb, ma, mb, ma, mb, 0.1, 0.0, 4, band=(torch.eye(3)[None], pa, pb, 1.0))
    assert ma[0, got["i_ids"]].all() and mb[0, got["j_ids"]].all()
    assert 0 not in got["i_ids"].tolist() and 0 not in got["j_ids"].tolist()
    assert len(got["i_ids"]) >= 2  # the other rows still match


@pytest.mark.parametrize("chunk", [1, 7, 53, 4096])
def test_chunked_band_equals_the_dense_dual_softmax_of_the_banded_scores(chunk):
    """With an epipolar band, the chunked matcher gives what the dense matcher gives on S with every
    entry outside the band set to −∞ before the dual softmax (both softmaxes over the band only),
    with padding, a border and a different F per pair; the band changes the result."""
    b, (h0, w0), (h1, w1) = 2, (10, 13), (9, 12)
    fa, fb, _ = _planted(b, h0 * w0, h1 * w1, 32, 60, seed=chunk)
    m0 = _rect_mask(b, h0, w0, [(10, 11), (8, 13)])
    m1 = _rect_mask(b, h1, w1, [(9, 12), (9, 9)])
    sel0, sel1 = border_mask(m0, 1), border_mask(m1, 1)
    ma, mb = m0.flatten(1), m1.flatten(1)
    g = torch.Generator().manual_seed(chunk)
    F = torch.randn(b, 3, 3, generator=g, dtype=torch.float64)
    pa, pb = _grid(h0, w0), _grid(h1, w1)
    out = torch.stack([epipolar_outside(F[k], pa, pb, 20.0) for k in range(b)])
    assert 0.05 < (~out).float().mean() < 0.6
    for thr in (0.0, 0.2):
        sim = score_matrix(fa, fb, 0.1).masked_fill(out, float("-inf"))
        g_dense = torch.nan_to_num(dual_softmax(sim, ma, mb), nan=0.0)
        dense = mutual_nn_matches(g_dense, thr, sel0, sel1)
        chunked = chunked_coarse_matches(fa, fb, ma, mb, sel0, sel1, 0.1, thr, chunk, band=(F, pa, pb, 20.0))
        assert _as_set(chunked) == _as_set(dense) and len(_as_set(dense)) >= 10
        torch.testing.assert_close(chunked["mconf"], dense["mconf"], rtol=1e-4, atol=1e-6)
        assert not out[chunked["b_ids"], chunked["i_ids"], chunked["j_ids"]].any()
        unbanded = chunked_coarse_matches(fa, fb, ma, mb, sel0, sel1, 0.1, thr, chunk)
        assert _as_set(unbanded) != _as_set(chunked)


def test_chunked_equals_dense_medium_size():
    """A 320×400-image-sized pair (40×50 cells, C = 64) against the dense computation."""
    n = 40 * 50
    fa, fb, truth = _planted(1, n, n, 64, 600, seed=5)
    m = torch.ones(1, 40, 50, dtype=torch.bool)
    sel = border_mask(m, 2)
    dense = mutual_nn_matches(dual_softmax(score_matrix(fa, fb, 0.1)), 0.2, sel, sel)
    chunked = chunked_coarse_matches(fa, fb, m.flatten(1), m.flatten(1), sel, sel, 0.1, 0.2, 333)
    assert _as_set(chunked) == _as_set(dense)
    # planted pairs whose cells are selectable are found
    ia, jb = truth[0]
    keep = sel[0, ia] & sel[0, jb]
    planted = {(0, int(i), int(j)) for i, j in zip(ia[keep], jb[keep])}
    assert len(planted & _as_set(chunked)) >= 0.95 * len(planted)


@pytest.mark.parametrize("chunk", [7, 4096])
def test_chunked_finds_a_pair_scored_far_below_the_best(chunk):
    """Two cells that only resemble each other, scored 130 below the best pair: the one-exp first
    pass loses their column (exp underflows to 0) and the exact log-sum-exp must take over; G of
    that pair is still ≈ 1, so dense and chunked both match it."""
    g = torch.Generator().manual_seed(3)
    n, c = 60, 32
    fb = torch.nn.functional.normalize(torch.randn(1, n, c, generator=g), dim=-1) * 22
    fb[..., 0] = 0
    fa = fb.clone()  # diagonal pairs score 22²/(C·τ) ≈ 151
    fa[0, 0], fb[0, 0] = 0, 0
    fa[0, 0, 0] = fb[0, 0, 0] = 8.0  # pair (0, 0) scores 8²/3.2 = 20 and 0 against everything else
    s = score_matrix(fa, fb, 0.1)
    assert s.max() > 150 and s[0, 0, 0] == pytest.approx(20, abs=1e-3)
    allsel = torch.ones(1, n, dtype=torch.bool)
    dense = mutual_nn_matches(dual_softmax(s), 0.2, allsel, allsel)
    chunked = chunked_coarse_matches(fa, fb, allsel, allsel, allsel, allsel, 0.1, 0.2, chunk)
    assert (0, 0, 0) in _as_set(dense)
    assert _as_set(chunked) == _as_set(dense) == {(0, i, i) for i in range(n)}
    torch.testing.assert_close(chunked["mconf"], dense["mconf"], rtol=1e-4, atol=1e-6)


def test_padding_cells_never_match():
    """Padding cells holding perfect copies of each other still never match, in both code paths."""
    b, h, w = 1, 6, 8
    n = h * w
    fa, fb, _ = _planted(b, n, n, 32, 20, seed=7)
    m0 = _rect_mask(b, h, w, [(6, 5)])  # columns 5..7 are padding
    m1 = _rect_mask(b, h, w, [(4, 8)])  # rows 4..5 are padding
    pad0 = (~m0.flatten(1))[0].nonzero()[:, 0]
    pad1 = (~m1.flatten(1))[0].nonzero()[:, 0]
    k = min(len(pad0), len(pad1))
    fb[0, pad1[:k]] = fa[0, pad0[:k]]  # identical features in the two padded regions
    ma, mb = m0.flatten(1), m1.flatten(1)
    allsel = torch.ones(b, n, dtype=torch.bool)
    # without the masks these cells do match (so the test below can fail)
    unmasked = _as_set(chunked_coarse_matches(fa, fb, allsel, allsel, allsel, allsel, 0.1, 0.2, 5))
    assert {(0, int(i), int(j)) for i, j in zip(pad0[:k], pad1[:k])} & unmasked
    for res in (chunked_coarse_matches(fa, fb, ma, mb, allsel, allsel, 0.1, 0.0, 5),
                mutual_nn_matches(dual_softmax(score_matrix(fa, fb, 0.1), ma, mb), 0.0, allsel, allsel)):
        assert res["i_ids"].numel() > 0
        assert ma[res["b_ids"], res["i_ids"]].all()
        assert mb[res["b_ids"], res["j_ids"]].all()
    # G is exactly 0 on any padded row or column
    g = dual_softmax(score_matrix(fa, fb, 0.1), ma, mb)
    assert (g[0, pad0] == 0).all() and (g[0, :, pad1] == 0).all()


# -- memory at 1600 px ------------------------------------------------------------------------
_MEMORY_SCRIPT = textwrap.dedent(r"""
    import json, sys, torch
    torch.set_num_threads(1)
    from fmrt_sfm.model.cmb import border_mask, chunked_coarse_matches

    def hwm_mb():
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM"):
                return int(line.split()[1]) / 1024
        raise RuntimeError("no VmHWM")

    rows, chunk, c, seed = (int(a) for a in sys.argv[1:5])
    h, w = 150, 200                      # a 1600x1200 image at 1/8
    s = h * w
    g = torch.Generator().manual_seed(seed)
    fb = torch.randn(1, s, c, generator=g) * 3
    # image A: the first `rows` cells of a second 1600x1200 image; half of them have a copy in B
    fa = torch.randn(1, rows, c, generator=g) * 3
    ia = torch.randperm(rows, generator=g)[: rows // 2]
    jb = torch.randperm(s, generator=g)[: rows // 2]
    fa[0, ia] = fb[0, jb] + 0.3 * torch.randn(len(ia), c, generator=g)
    m_b = torch.ones(1, h, w, dtype=torch.bool)
    m_a = torch.ones(1, rows, dtype=torch.bool)
    sel_b = border_mask(m_b, 2)
    sel_a = m_a.clone()
    before = hwm_mb()
    out = chunked_coarse_matches(fa, fb, m_a, m_b.flatten(1), sel_a, sel_b, 0.1, 0.2, chunk)
    peak = hwm_mb()

    # independent float64 reference on a subsample of rows. The exact G needs the exact row and
    # column log-sum-exps; here both come from one pass over column blocks (the other direction).
    fa64, fb64 = fa[0].double(), fb[0].double()
    row_lse = torch.full((rows,), float("-inf"), dtype=torch.float64)
    col_lse = []
    for j0 in range(0, s, 2048):
        blk = fa64 @ fb64[j0:j0 + 2048].T / (c * 0.1)
        col_lse.append(torch.logsumexp(blk, 0))
        row_lse = torch.logaddexp(row_lse, torch.logsumexp(blk, 1))
    col_lse = torch.cat(col_lse)
    found = {int(i): (int(j), float(v)) for i, j, v in zip(out["i_ids"], out["j_ids"], out["mconf"])}
    pick = torch.randperm(rows, generator=g)[:24].tolist() + [int(i) for i in ia[:24]]
    checked = agree = 0
    for i in pick:
        gi = torch.exp(2 * (fb64 @ fa64[i]) / (c * 0.1) - row_lse[i] - col_lse) * sel_b[0].double()
        j = int(gi.argmax())
        col = torch.exp(2 * (fa64 @ fb64[j]) / (c * 0.1) - row_lse - col_lse[j])
        is_match = bool(gi[j] > 0.2 and int(col.argmax()) == i)
        checked += 1
        if is_match == (i in found) and (not is_match or (found[i][0] == j and abs(found[i][1] - float(gi[j])) < 1e-3)):
            agree += 1
    planted = sum(1 for i, j in zip(ia.tolist(), jb.tolist()) if found.get(i, (-1,))[0] == j and sel_b[0, j])
    print(json.dumps({"growth_mb": peak - before, "matches": len(found), "checked": checked,
                      "agree": agree, "planted_found": planted, "planted": len(ia)}))
""")


def _run_memory_script(rows: int, chunk: int, c: int = 128, seed: int = 0, timeout: int = 900) -> dict:
    # A fixed mmap threshold makes glibc return every freed block to the OS at once, so the peak RSS
    # is the peak of live tensors (with its default dynamic threshold, freed blocks < 32 MB stay in
    # the heap and the number depends on fragmentation, not on the code under test).
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", MALLOC_MMAP_THRESHOLD_="65536")
    res = subprocess.run([sys.executable, "-c", _MEMORY_SCRIPT, str(rows), str(chunk), str(c), str(seed)],
                         capture_output=True, text=True, env=env, timeout=timeout)
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_chunked_matcher_memory_at_1600px():
    """B = all 200×150 cells of a 1600×1200 image (C = 128); A = 3072 cells of another one.

    Peak memory of the chunked matcher is O(chunk · S), independent of the number of rows, so
    A's size only sets the run time (the whole 30 000-row pair is in the slow test below, 1-2 min
    on one core). A dense score matrix of this A×B block alone would take 3072·30000·4 B = 352 MB,
    the dense dual-softmax pipeline several times that; the full 30 000 × 30 000 matrix 3.4 GiB.
    """
    rows, chunk, s = 3072, 128, 30000
    r = _run_memory_script(rows, chunk)
    one_dense_block_mb = rows * s * 4 / 2**20
    assert r["growth_mb"] < 0.4 * one_dense_block_mb, r
    assert r["growth_mb"] < 10 * chunk * s * 4 / 2**20, r  # a few chunk×S temporaries at most
    assert r["checked"] == 48 and r["agree"] == r["checked"], r
    assert r["planted_found"] >= 0.9 * r["planted"] * 0.96, r  # ~4 % of planted targets sit on B's border


def _slow_requested(config) -> bool:
    """Slow tests run only when asked for: ``-m slow`` or FMRT_SLOW=1 (a plain ``pytest`` skips them)."""
    expr = config.getoption("markexpr") or ""
    return os.environ.get("FMRT_SLOW") == "1" or ("slow" in expr and "not slow" not in expr)


@pytest.mark.slow
def test_chunked_matcher_full_1600px_pair_default_chunk(request):
    """The whole 30 000 × 30 000 problem of a 1600×1200 pair at the preset's chunk size (4096)."""
    if not _slow_requested(request.config):
        pytest.skip("slow (1-2 min): run with -m slow or FMRT_SLOW=1")
    from fmrt_sfm.config import get_config

    chunk = get_config("paper").chunk_size
    r = _run_memory_script(30000, chunk, timeout=1800)
    full_dense_mb = 30000 * 30000 * 4 / 2**20
    assert r["growth_mb"] < full_dense_mb, r
    assert r["agree"] == r["checked"], r
