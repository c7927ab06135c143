"""The matching stage end to end: hloc-readable files, one backbone pass per image, resume after
kill -9 (real subprocess), overwrite policy, unquantized queries, detector-based matchers, and
one clear error (with nothing written) for each kind of bad input."""
from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from fmrt_sfm import FMRT, get_config, save_weights
from fmrt_sfm.cli import main as cli_main
from fmrt_sfm.errors import UserError
from fmrt_sfm.io import h5 as h5io
from fmrt_sfm.match import OutputExistsError, match_images_dir, run_match_stage
from fmrt_sfm.matchers.fmrt import FMRTMatcher
from fmrt_sfm.pairs import write_pairs_file

REPO = Path(__file__).resolve().parents[1]
LUND = REPO / "tests" / "data" / "lund_320"  # 8 real frames, 320×240


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    """A random tiny FMRT whose stored threshold is 0, so that it returns (mutual-NN) matches."""
    torch.manual_seed(0)
    return save_weights(FMRT(get_config("tiny", match_threshold=0.0)), tmp_path_factory.mktemp("w") / "tiny.pt")


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    """6 real frames, half of them in a sub-folder (nested names)."""
    root = tmp_path_factory.mktemp("imgs")
    for i in range(1, 7):
        dst = root / ("sub" if i > 3 else "") / f"{i:02d}.jpg"
        dst.parent.mkdir(exist_ok=True)
        shutil.copy(LUND / f"{i:02d}.jpg", dst)
    return root


def conf(weights, **pre):
    return {"model": {"name": "fmrt", "weights": str(weights)}, "preprocessing": {"resize_max": 320, **pre}}


def test_files_are_hloc_readable_and_match_the_raw_matches(images, tiny_weights, tmp_path):
    r = run_match_stage(images, "exhaustive", conf(tiny_weights), tmp_path / "out", keep_raw=True, progress=False)
    names = ["01.jpg", "02.jpg", "03.jpg", "sub/04.jpg", "sub/05.jpg", "sub/06.jpg"]
    assert r.num_pairs == 15 and r.num_images == 6
    assert h5io.format_version(r.features_path) == h5io.FORMAT_VERSION
    assert sorted(h5io.feature_images(r.features_path)) == names
    assert (tmp_path / "out" / "pairs.txt").read_text().count("\n") == 15
    with h5py.File(r.features_path, "r") as ff, h5py.File(r.matches_path, "r") as mf:  # as hloc reads them
        assert tuple(ff["sub"]["04.jpg"]["image_size"][()]) == (320, 240)
        total = 0
        for a, b in (line.split() for line in (tmp_path / "out" / "pairs.txt").read_text().splitlines()):
            m0 = mf[h5io.pair_key(a, b)]["matches0"][()]
            assert m0.dtype == np.int32 and len(m0) == len(ff[a]["keypoints"])
            assert m0.max() < len(ff[b]["keypoints"])
            total += (m0 >= 0).sum()
    assert total > 50
    # every written match stands for a raw match within max_error (2 px) on both sides
    from fmrt_sfm.match import _hash_name, _npz

    for a, b in [("01.jpg", "sub/04.jpg"), ("02.jpg", "03.jpg")]:
        raw = _npz(tmp_path / "out" / "raw" / "pairs" / f"{_hash_name(a, b)}.npz")
        matches, _ = h5io.read_matches(r.matches_path, a, b)
        ka, kb = h5io.read_keypoints(r.features_path, a), h5io.read_keypoints(r.features_path, b)
        for i, j in matches:
            d = np.linalg.norm(raw["keypoints0"] - ka[i], axis=1) + np.linalg.norm(raw["keypoints1"] - kb[j], axis=1)
            assert d.min() <= 4.0 + 1e-4


def test_kept_raw_pairs_survive_a_repeated_up_to_date_run(images, tiny_weights, tmp_path, caplog):
    out = tmp_path / "out"
    run_match_stage(images, "exhaustive", conf(tiny_weights), out, keep_raw=True, progress=False)
    kept = sorted(p.name for p in (out / "raw" / "pairs").iterdir())
    assert len(kept) == 15
    r = run_match_stage(images, "exhaustive", conf(tiny_weights), out, keep_raw=True, progress=False)
    assert r.stats.get("up_to_date") and sorted(p.name for p in (out / "raw" / "pairs").iterdir()) == kept
    r = run_match_stage(images, "exhaustive", conf(tiny_weights), out, progress=False)  # not kept: cleaned up
    assert r.stats.get("up_to_date") and not (out / "raw").exists()
    with caplog.at_level(logging.WARNING, logger="fmrt_sfm"):  # nothing left to keep: said, not silent
        run_match_stage(images, "exhaustive", conf(tiny_weights), out, keep_raw=True, progress=False)
    assert "raw pairs were not kept" in caplog.text


@pytest.mark.slow
def test_backbone_runs_once_per_image(images, tiny_weights, tmp_path):
    from fmrt_sfm.weights import load_model

    model = load_model(tiny_weights)
    calls = []
    model.backbone.register_forward_hook(lambda *a: calls.append(1))
    matcher = FMRTMatcher.from_model(model, {"preprocessing": {"resize_max": 320}})
    runs = {}
    for label, cache_mb in (("memory", 512), ("spill", 0.05), ("off", 0)):
        calls.clear()
        r = run_match_stage(images, "exhaustive", None, tmp_path / label, matcher=matcher, cache_mb=cache_mb,
                            progress=False)
        runs[label] = (len(calls), r.stats, r)
    assert runs["memory"][0] == 6  # 6 images, 15 pairs: one backbone pass per image
    assert runs["spill"][0] == 6 and runs["spill"][1]["images_disk_hits"] > 0  # evicted → disk, not recomputed
    assert runs["off"][0] == 30  # no cache: 2 passes per pair
    for label in ("spill", "off"):  # caching changes nothing in the results
        for name in ("features.h5", "matches.h5"):
            assert (tmp_path / label / name).read_bytes() == (tmp_path / "memory" / name).read_bytes()
    assert not (tmp_path / "spill" / "raw").exists()


def test_rerun_is_a_no_op_and_different_inputs_need_overwrite(images, tiny_weights, tmp_path):
    out = tmp_path / "out"
    pairs = [("01.jpg", "02.jpg"), ("02.jpg", "03.jpg")]
    f, m = match_images_dir(images, pairs, conf(tiny_weights), out, progress=False)
    before = (f.read_bytes(), m.read_bytes(), f.stat().st_mtime_ns)
    r = run_match_stage(images, pairs, conf(tiny_weights), out, progress=False)
    assert r.stats.get("up_to_date") and f.stat().st_mtime_ns == before[2]
    # --overwrite with the same inputs starts over (e.g. to re-measure after an upgrade) and
    # writes the same files again
    r = run_match_stage(images, pairs, conf(tiny_weights), out, overwrite=True, progress=False)
    assert not r.stats.get("up_to_date") and r.stats["pairs_matched"] == len(pairs) and r.stats["pairs_done_before"] == 0
    assert f.stat().st_mtime_ns != before[2] and (f.read_bytes(), m.read_bytes()) == before[:2]
    before = (f.read_bytes(), m.read_bytes(), f.stat().st_mtime_ns)
    with pytest.raises(OutputExistsError, match="differs in quantization.*--overwrite"):
        match_images_dir(images, pairs, conf(tiny_weights), out, cell_size=8, progress=False)
    with pytest.raises(OutputExistsError, match="pairs_sha256"):
        match_images_dir(images, pairs + [("01.jpg", "03.jpg")], conf(tiny_weights), out, progress=False)
    assert (f.read_bytes(), m.read_bytes()) == before[:2]  # refused runs touch nothing
    match_images_dir(images, pairs, conf(tiny_weights), out, cell_size=8, overwrite=True, progress=False)
    state = json.loads((out / "match_state.json").read_text())
    assert state["status"] == "done" and state["fingerprint"]["quantization"]["cell_size"] == 8
    # a state of the release before the shims went (state format 1) is not resumed
    (out / "match_state.json").write_text(json.dumps({**state, "format": "fmrt-sfm-match/1"}))
    with pytest.raises(OutputExistsError, match=r"match_state.json: unreadable or foreign match state.*--overwrite"):
        match_images_dir(images, pairs, conf(tiny_weights), out, cell_size=8, progress=False)
    # hloc files that this stage did not write are never replaced silently
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "features.h5").write_bytes(b"someone else's")
    with pytest.raises(OutputExistsError, match="not written by"):
        match_images_dir(images, pairs, conf(tiny_weights), foreign, progress=False)
    assert (foreign / "features.h5").read_bytes() == b"someone else's"


def test_a_new_matcher_revision_does_not_resume_into_the_old_ones_pairs(images, tiny_weights, tmp_path,
                                                                         monkeypatch):
    """Code whose outputs changed for the same conf (a bumped ``revision``) must not finish a run
    that the previous code started: half the pairs would come from each."""
    out = tmp_path / "out"
    pairs = [("01.jpg", "02.jpg"), ("02.jpg", "03.jpg")]
    f, m = match_images_dir(images, pairs, conf(tiny_weights), out, progress=False)
    before = (f.read_bytes(), m.read_bytes())
    state = json.loads((out / "match_state.json").read_text())
    assert state["fingerprint"]["matcher"]["revision"] == 0
    monkeypatch.setattr(FMRTMatcher, "revision", 1)
    with pytest.raises(OutputExistsError, match="differs in matcher.*--overwrite"):
        match_images_dir(images, pairs, conf(tiny_weights), out, progress=False)
    assert (f.read_bytes(), m.read_bytes()) == before
    match_images_dir(images, pairs, conf(tiny_weights), out, overwrite=True, progress=False)
    assert json.loads((out / "match_state.json").read_text())["fingerprint"]["matcher"]["revision"] == 1


def test_unquantized_queries_keep_exact_keypoints(images, tiny_weights, tmp_path):
    r = run_match_stage(images, "exhaustive", conf(tiny_weights), tmp_path / "out", unquantized=["sub/04.jpg"],
                        cell_size=8, max_error=4, keep_raw=True, progress=False)
    from fmrt_sfm.match import _hash_name, _npz

    raw_pts = {}
    for a, b in h5io.list_pairs(r.matches_path):
        raw = _npz(tmp_path / "out" / "raw" / "pairs" / f"{_hash_name(a, b)}.npz")
        raw_pts.setdefault(a, []).append(raw["keypoints0"])
        raw_pts.setdefault(b, []).append(raw["keypoints1"])
    for name, pts in raw_pts.items():
        exact = np.unique(np.concatenate(pts), axis=0)
        kp = h5io.read_keypoints(r.features_path, name)
        assert {tuple(p) for p in kp} <= {tuple(p) for p in exact}  # keypoints are observed positions
        if name == "sub/04.jpg":  # the query: every observed position is kept
            assert len(kp) == len(exact)
        else:  # quantized: at most one keypoint per 8 px cell
            cells = np.floor(kp / 8).astype(int)
            assert len(np.unique(cells, axis=0)) == len(kp)


def test_detector_based_matcher_writes_features_once(images, tmp_path):
    from fmrt_sfm.matchers import load_matcher

    c = {"model": {"name": "sift", "backend": "opencv", "max_num_features": 1000},
         "preprocessing": {"resize_max": 320}}
    pairs = [("01.jpg", "02.jpg"), ("02.jpg", "03.jpg"), ("01.jpg", "03.jpg")]
    f, m = match_images_dir(images, pairs, c, tmp_path / "out", progress=False)
    matcher = load_matcher(c)
    feats = {n: matcher.extract(matcher.load_image(images / n)) for n in ("01.jpg", "02.jpg", "03.jpg")}
    for n, ref in feats.items():
        got = h5io.read_features(f, n)
        np.testing.assert_array_equal(got["keypoints"], ref["keypoints"])
        np.testing.assert_array_equal(got["descriptors"], ref["descriptors"])
    with h5py.File(f, "r") as hf:
        assert hf["01.jpg"]["descriptors"].shape[0] == 128  # hloc's D×N
    for a, b in pairs:
        ref = matcher.match(feats[a], feats[b])
        with h5py.File(m, "r") as hf:
            np.testing.assert_array_equal(hf[h5io.pair_key(a, b)]["matches0"][()], ref["matches0"])
        assert (ref["matches0"] >= 0).sum() > 30


# -- kill -9 and resume --------------------------------------------------------------------------
def _cli(args):
    return [sys.executable, "-m", "fmrt_sfm", "match", *map(str, args)]


@pytest.mark.slow
def test_kill9_then_resume_gives_the_same_files(tiny_weights, tmp_path):
    imgs = tmp_path / "imgs"
    shutil.copytree(LUND, imgs)  # 8 images → 28 pairs
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    common = ["--images", imgs, "--pairs", "exhaustive", "--weights", tiny_weights, "--resize", "320",
              "--no-progress"]
    ref = subprocess.run(_cli([*common, "--out", tmp_path / "ref"]), env=env, capture_output=True, text=True,
                         timeout=300)
    assert ref.returncode == 0, ref.stderr
    out = tmp_path / "killed"
    proc = subprocess.Popen(_cli([*common, "--out", out]), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    raw = out / "raw" / "pairs"
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None:
        if raw.is_dir() and len(list(raw.glob("*.npz"))) >= 3:
            break
        time.sleep(0.005)
    assert proc.poll() is None, "the run finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = len(list(raw.glob("*.npz")))
    assert 3 <= done < 28, done
    assert not (out / "features.h5").exists()
    assert json.loads((out / "match_state.json").read_text())["status"] == "running"
    res = subprocess.run(_cli([*common, "--out", out]), env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    n_before = int(res.stdout.split(" done before")[0].rsplit("(", 1)[1])  # "matched 25 pairs (3 done before)"
    assert n_before == done
    for name in ("features.h5", "matches.h5", "pairs.txt"):
        assert (out / name).read_bytes() == (tmp_path / "ref" / name).read_bytes(), name
    assert not raw.exists()


# -- bad input: one clear error, nothing written --------------------------------------------------
def _err_line(capsys, argv):
    rc = cli_main(["match", *map(str, argv), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    return rc, [line for line in err if "fmrt-sfm match: error" in line]


def test_corrupt_image(images, tiny_weights, tmp_path, capsys):
    imgs = tmp_path / "imgs"
    shutil.copytree(images, imgs)
    (imgs / "sub" / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 this is not a jpeg")
    out = tmp_path / "out"
    rc, lines = _err_line(capsys, ["--images", imgs, "--pairs", "exhaustive", "--weights", tiny_weights, "--out", out])
    assert rc == 2 and len(lines) == 1 and "sub/broken.jpg" in lines[0] and "cannot decode" in lines[0]
    assert not out.exists()


def test_pairs_naming_a_missing_image(images, tiny_weights, tmp_path, capsys):
    pairs = write_pairs_file(tmp_path / "pairs.txt", [("01.jpg", "02.jpg"), ("01.jpg", "sub/missing.jpg")])
    out = tmp_path / "out"
    rc, lines = _err_line(capsys, ["--images", images, "--pairs", f"file:{pairs}", "--weights", tiny_weights,
                                   "--out", out])
    assert rc == 2 and len(lines) == 1 and "'sub/missing.jpg'" in lines[0] and str(images) in lines[0]
    assert not out.exists()


def test_names_with_spaces_in_a_pairs_file(images, tiny_weights, tmp_path, capsys):
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("01.jpg 02.jpg\nmy photo.jpg 02.jpg\n")
    out = tmp_path / "out"
    rc, lines = _err_line(capsys, ["--images", images, "--pairs", f"file:{pairs}", "--weights", tiny_weights,
                                   "--out", out])
    assert rc == 2 and len(lines) == 1 and f"{pairs}:2" in lines[0] and "spaces" in lines[0]
    assert not out.exists()


def test_image_root_without_images(tiny_weights, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("nothing here")
    out = tmp_path / "out"
    rc, lines = _err_line(capsys, ["--images", empty, "--pairs", "exhaustive", "--weights", tiny_weights, "--out", out])
    assert rc == 2 and len(lines) == 1 and f"{empty}: no images found" in lines[0]
    assert not out.exists()


def test_missing_weights_and_bad_spec(images, tmp_path, capsys):
    out = tmp_path / "out"
    rc, lines = _err_line(capsys, ["--images", images, "--pairs", "exhaustive", "--weights", tmp_path / "nope.pt",
                                   "--out", out])
    assert rc == 2 and len(lines) == 1 and "nope.pt" in lines[0]
    rc, lines = _err_line(capsys, ["--images", images, "--pairs", "sequential:x", "--out", out])
    assert rc == 2 and len(lines) == 1 and "sequential:x" in lines[0]
    with pytest.raises(UserError, match="no pairs"):
        match_images_dir(images, [], "sift", out, progress=False)
    assert not out.exists()


def test_precision_flag_reaches_the_stage_and_is_refused_for_sift(images, tiny_weights, tmp_path, capsys):
    """`--precision bf16` is stored in the stage's matcher fingerprint (a bf16 run is not a
    resumed fp32 run) and gives as many pairs; for sift it is one error line, nothing written."""
    out = tmp_path / "bf16"
    rc = cli_main(["match", "--images", str(images), "--pairs", "sequential:1", "--weights", str(tiny_weights),
                   "--precision", "bf16", "--out", str(out), "--no-progress"])
    assert rc == 0 and len(h5io.list_pairs(out / "matches.h5")) == 5
    assert '"precision": "bf16"' in (out / "match_state.json").read_text()
    rc, lines = _err_line(capsys, ["--images", images, "--pairs", "sequential:1", "--matcher", "sift",
                                   "--precision", "bf16", "--out", tmp_path / "sift"])
    assert rc == 2 and len(lines) == 1 and "--precision applies to the fmrt matchers" in lines[0]
    assert not (tmp_path / "sift").exists()


@pytest.mark.parametrize("name", ["sift", "sift-opencv"])
def test_the_documented_call_works_with_a_detector_based_conf_name(images, tmp_path, name):
    """README's `match_images_dir(DIR, "sequential:5", NAME, OUT)` for a detector-based matcher
    (its conf has no quantization keys: the defaults are filled in one place, get_conf)."""
    f, m = match_images_dir(images, "sequential:1", name, tmp_path / "out", progress=False)
    assert len(h5io.list_pairs(m)) == 5 and len(h5io.feature_images(f)) == 6


@pytest.mark.slow
def test_rotation_search_through_the_stage(tmp_path):
    """fmrt-rot in the stage: a frame turned upside down is matched (refined points land in the
    turned image's own pixels), and spilling the per-image features to disk changes nothing."""
    import cv2

    root = tmp_path / "imgs"
    root.mkdir()
    for i in (1, 2):
        shutil.copy(LUND / f"{i:02d}.jpg", root / f"{i:02d}.jpg")
    cv2.imwrite(str(root / "03_turned.jpg"), cv2.rotate(cv2.imread(str(LUND / "03.jpg")), cv2.ROTATE_180))
    c = {"model": {"name": "fmrt", "rotation_search": True}, "preprocessing": {"resize_max": 320}}
    for label, cache_mb in (("memory", 512), ("spill", 0.05)):
        run_match_stage(root, "exhaustive", c, tmp_path / label, cache_mb=cache_mb, progress=False)
    for name in ("features.h5", "matches.h5"):
        assert (tmp_path / "spill" / name).read_bytes() == (tmp_path / "memory" / name).read_bytes()
    with h5py.File(tmp_path / "memory" / "features.h5") as f, h5py.File(tmp_path / "memory" / "matches.h5") as m:
        for a, b in (("01.jpg", "03_turned.jpg"), ("02.jpg", "03_turned.jpg")):
            g = m[a][b] if a in m and b in m[a] else m[b][a]
            m0 = g["matches0"][()]
            ka, kb = (f[a]["keypoints"][()], f[b]["keypoints"][()]) if a in m and b in m[a] else \
                (f[b]["keypoints"][()], f[a]["keypoints"][()])
            i = np.flatnonzero(m0 >= 0)
            k0, k1 = ka[i], kb[m0[i]]
            assert len(i) >= 50, (a, b, len(i))
            _, inl = cv2.findFundamentalMat(k0.astype(np.float64), k1.astype(np.float64), cv2.USAC_MAGSAC, 2.0,
                                            0.999, 10000)
            assert inl.mean() > 0.5, (a, b, inl.mean())


@pytest.mark.slow
def test_scale_search_through_the_stage(tmp_path):
    """fmrt-rs in the stage: a 2× zoom of a frame is matched at the right scale (its points land
    in its own pixels), and spilling the per-image features (with the shrunk-view descriptors)
    to disk changes nothing."""
    import cv2

    root = tmp_path / "imgs"
    root.mkdir()
    for i in (2, 3):
        shutil.copy(LUND / f"{i:02d}.jpg", root / f"{i:02d}.jpg")
    img = cv2.imread(str(LUND / "03.jpg"))
    cv2.imwrite(str(root / "04_zoom.jpg"), cv2.resize(img[60:180, 80:240], (320, 240), interpolation=cv2.INTER_CUBIC))
    c = {"model": {"name": "fmrt", "rotation_search": True, "scale_search": True}, "preprocessing": {"resize_max": 320}}
    for label, cache_mb in (("memory", 512), ("spill", 0.05)):
        run_match_stage(root, "exhaustive", c, tmp_path / label, cache_mb=cache_mb, progress=False)
    for name in ("features.h5", "matches.h5"):
        assert (tmp_path / "spill" / name).read_bytes() == (tmp_path / "memory" / name).read_bytes()
    with h5py.File(tmp_path / "memory" / "features.h5") as f, h5py.File(tmp_path / "memory" / "matches.h5") as m:
        g = m["03.jpg"]["04_zoom.jpg"] if "03.jpg" in m and "04_zoom.jpg" in m["03.jpg"] else None
        a, b = ("03.jpg", "04_zoom.jpg") if g is not None else ("04_zoom.jpg", "03.jpg")
        g = m[a][b]
        m0 = g["matches0"][()]
        i = np.flatnonzero(m0 >= 0)
        k = {a: f[a]["keypoints"][()][i], b: f[b]["keypoints"][()][m0[i]]}
        want = 2 * (k["03.jpg"] + 0.5 - np.array([80, 60])) - 0.5  # the zoom's pixel-centre mapping
        err = np.linalg.norm(k["04_zoom.jpg"] - want, axis=1)
        assert len(i) >= 30 and np.mean(err < 4) > 0.6, (len(i), np.mean(err < 4))


def test_searches_run_on_a_preset_without_a_pretrained_trunk(tiny_weights):
    """The default `fmrt` conf searches scale; a weight file of a trunk-less preset (tiny, like
    paper: ResNet-FPN) searches with its backbone's coarse map and still gives the usual schema."""
    import cv2

    m = FMRTMatcher({"weights": str(tiny_weights), "rotation_search": True, "scale_search": True,
                     "preprocessing": {"resize_max": 160}})
    img = cv2.imread(str(LUND / "01.jpg"), cv2.IMREAD_GRAYSCALE)
    out = m({"image0": img, "image1": img[::-1, ::-1].copy()})
    assert set(out) == {"keypoints0", "keypoints1", "scores"} and out["keypoints0"].shape[1] == 2
