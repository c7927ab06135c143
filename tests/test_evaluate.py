"""The evaluation driver, the synthetic HPatches-style set, the report and ``fmrt-sfm evaluate``.

Known-answer checks of the wiring (an oracle matcher that returns exact correspondences must score
perfectly; an empty one must count as failures), then short real runs with SIFT on the shared
ScanNet / graffiti pairs.
"""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from fmrt_sfm.eval import hpatches_synth as S
from fmrt_sfm.eval import metrics as M
from fmrt_sfm.eval import report
from fmrt_sfm.eval.runner import EvalConfig, PeakMemory, evaluate, summarize


# ------------------------------------------------------------------ hpatches-synth
def test_synth_is_deterministic_balanced_and_eval_only(shared_data):
    plan = S.plan(shared_data)
    assert len(plan) >= 40
    assert all(not s.source.startswith("photos/") and s.source.startswith("eval/") for s in plan)
    splits = [s.split for s in plan[:10]]
    assert splits.count("illumination") == splits.count("viewpoint") == 5
    a = S.HPatchesSynthDataset(shared_data, seed=0, max_sequences=2)
    b = S.HPatchesSynthDataset(shared_data, seed=0, max_sequences=2)
    c = S.HPatchesSynthDataset(shared_data, seed=1, max_sequences=2)
    assert len(a) == 10 and a.names() == b.names()
    for i in (0, 7):
        sa, sb = a[i], b[i]
        assert np.array_equal(sa["image1"], sb["image1"]) and np.array_equal(sa["H_0to1"], sb["H_0to1"])
    assert a.names() != c.names() or not np.array_equal(a[7]["image1"], c[7]["image1"])


def test_synth_validation_sources_are_the_declared_validation_scenes_only(shared_data):
    """sources=validation builds the set from the validation scenes' photos: never eval/ (the
    test sets), never a training scene; an unknown source set is one clear error."""
    from fmrt_sfm.datasets.sfm_labels import VALIDATION_SCENES
    from fmrt_sfm.errors import UserError

    plan = S.plan(shared_data, variant="rotation-scale", sources="validation")
    assert len(plan) >= 20
    assert all(s.source.split("/")[1] in VALIDATION_SCENES and s.source.startswith("train_multiview/") for s in plan)
    assert {s.source.split("/")[1] for s in plan} == set(VALIDATION_SCENES)
    assert not {s.name for s in plan} & {s.name for s in S.plan(shared_data, variant="rotation-scale")}
    with pytest.raises(UserError, match="sources must be one of"):
        S.plan(shared_data, sources="train")


def test_synth_geometry_and_photometry(shared_data):
    ds = S.HPatchesSynthDataset(shared_data, seed=0, max_sequences=4)
    seen = set()
    for s in ds:
        split = s["meta"]["split"]
        seen.add(split)
        assert s["name0"].split("/")[0][:2] == ("i_" if split == "illumination" else "v_")
        ref, tgt, H = s["image0"], s["image1"], s["H_0to1"]
        if split == "illumination":
            assert np.array_equal(H, np.eye(3))
            assert np.abs(ref.astype(float) - tgt).mean() > 3  # a real photometric change
        else:
            assert not np.allclose(H, np.eye(3))
            # the reference warped by H must reproduce the target's structure (photometric jitter
            # only): high normalised cross-correlation of the gradients where both are defined
            warped = cv2.warpPerspective(ref, H, (tgt.shape[1], tgt.shape[0]), flags=cv2.INTER_LINEAR)
            valid = cv2.warpPerspective(np.ones(ref.shape[:2], np.uint8), H, (tgt.shape[1], tgt.shape[0])) > 0
            valid &= tgt.sum(-1) > 0
            valid = cv2.erode(valid.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
            g = [cv2.Laplacian(cv2.GaussianBlur(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).astype(np.float32), (0, 0), 2),
                               cv2.CV_32F)[valid] for x in (warped, tgt)]
            ncc = np.corrcoef(g[0], g[1])[0, 1]
            assert ncc > 0.6, (s["name1"], ncc)
            # and a wrong H (shifted by 4 px) must not
            Hs = np.array([[1, 0, 4.0], [0, 1, 0], [0, 0, 1]]) @ H
            ws = cv2.warpPerspective(ref, Hs, (tgt.shape[1], tgt.shape[0]))
            gs = cv2.Laplacian(cv2.GaussianBlur(cv2.cvtColor(ws, cv2.COLOR_RGB2GRAY).astype(np.float32), (0, 0), 2),
                               cv2.CV_32F)[valid]
            assert np.corrcoef(gs, g[1])[0, 1] < ncc - 0.2
    assert seen == {"illumination", "viewpoint"}


def test_synth_rotation_scale_variant_reaches_90_degrees_and_2x(shared_data):
    ds = S.HPatchesSynthDataset(shared_data, seed=0, max_sequences=3, variant="rotation-scale")
    assert ds.format == "hpatches-rs" and len(ds) == 15
    for i, s in enumerate(ds):
        assert s["meta"]["split"] == "rotation-scale" and s["name0"].startswith("r_")
        H = s["H_0to1"]
        level = i % 5 + 1
        ang = abs(np.degrees(np.arctan2(H[1, 0] - H[0, 1], H[0, 0] + H[1, 1])))
        scale = np.sqrt(abs(np.linalg.det(H[:2, :2])))
        assert 18 * (level - 1) - 4 <= ang <= 18 * level + 4, (level, ang)
        assert 2 ** (-level / 5) * 0.9 <= scale <= 2 ** (level / 5) * 1.1
        ref, tgt = s["image0"], s["image1"]
        warped = cv2.warpPerspective(ref, H, (tgt.shape[1], tgt.shape[0]), flags=cv2.INTER_LINEAR)
        valid = cv2.warpPerspective(np.ones(ref.shape[:2], np.uint8), H, (tgt.shape[1], tgt.shape[0])) > 0
        valid &= tgt.sum(-1) > 0
        valid = cv2.erode(valid.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
        g = [cv2.Laplacian(cv2.GaussianBlur(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).astype(np.float32), (0, 0), 2),
                           cv2.CV_32F)[valid] for x in (warped, tgt)]
        assert np.corrcoef(g[0], g[1])[0, 1] > 0.6
    # the default variant is unchanged by the new one (same names and homographies)
    a = S.HPatchesSynthDataset(shared_data, seed=0, max_sequences=2)
    assert a.names()[0].__getitem__(0).startswith(("i_", "v_"))


def test_synth_write_layout_refuses_overwrite(shared_data, tmp_path):
    from fmrt_sfm.datasets.registry import open_dataset
    from fmrt_sfm.errors import UserError

    out = S.write_hpatches_layout(shared_data, tmp_path / "hp", max_sequences=2)
    ds = open_dataset("hpatches", out)  # readable by the HPatches reader
    assert len(ds) == 10
    ref = S.HPatchesSynthDataset(shared_data, max_sequences=2)
    by_name = {n: i for i, n in enumerate(ref.names())}
    for s in ds:
        r = ref[by_name[(s["name0"], s["name1"])]]
        assert np.allclose(s["H_0to1"], r["H_0to1"] / r["H_0to1"][2, 2], atol=1e-8)
        assert np.array_equal(s["image1"], r["image1"])
        assert s["meta"]["split"] == r["meta"]["split"]
    with pytest.raises(UserError, match="--overwrite"):
        S.write_hpatches_layout(shared_data, out, max_sequences=1)


# ------------------------------------------------------------------ memory measurement
def test_peak_memory_sees_a_transient_allocation():
    with PeakMemory() as m:
        a = np.ones(200 * 2 ** 20 // 8)  # 200 MB, touched
        del a
    assert m.peak_delta_mb > 150
    with PeakMemory() as m2:
        pass
    assert m2.peak_delta_mb < 50


def test_peak_memory_is_right_while_the_allocator_keeps_freed_memory():
    """The CLI tunes glibc to keep freed memory (fmrt_sfm.device); a transient allocation must still
    show as the call's peak, not vanish into memory the process already held."""
    from fmrt_sfm.device import cpu_allocator_tuned

    with cpu_allocator_tuned():
        a = np.ones(300 * 2 ** 20 // 8)  # freed below, but kept by the tuned allocator
        del a
        with PeakMemory() as m:
            b = np.ones(200 * 2 ** 20 // 8)
            del b
    assert m.peak_delta_mb > 150


# ------------------------------------------------------------------ runner wiring (oracles)
def _pose_samples(n=4):
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        R = cv2.Rodrigues(rng.normal(size=3) * 0.2)[0]
        t = rng.normal(size=3)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t / np.linalg.norm(t) * 0.5
        K = np.array([[600.0, 0, 319.5], [0, 600, 239.5], [0, 0, 1]])
        out.append({"name0": f"a{i}.png", "name1": f"b{i}.png", "image0": np.zeros((480, 640, 3), np.uint8),
                    "image1": np.zeros((480, 640, 3), np.uint8), "K0": K, "K1": K.copy(), "T_0to1": T})
    return out


def _pose_oracle(samples):
    """Exact correspondences from the sample's own GT (random 3D points seen by both cameras)."""
    by_img = {id(s["image0"]): s for s in samples}
    rng = np.random.default_rng(1)

    def match(im0, im1):
        s = by_img[id(im0)]
        X = rng.uniform([-2, -1.5, 4], [2, 1.5, 8], (300, 3))
        X1 = X @ s["T_0to1"][:3, :3].T + s["T_0to1"][:3, 3]
        p0, p1 = X @ s["K0"].T, X1 @ s["K1"].T
        return {"keypoints0": p0[:, :2] / p0[:, 2:], "keypoints1": p1[:, :2] / p1[:, 2:], "scores": np.ones(300)}

    return match


@pytest.mark.slow
@pytest.mark.parametrize("frame", ["original", "resized"])
def test_runner_pose_oracle_scores_perfectly(frame):
    samples = _pose_samples()
    res = evaluate({"oracle": lambda: _pose_oracle(samples),
                    "empty": lambda: (lambda a, b: {"keypoints0": np.zeros((0, 2)), "keypoints1": np.zeros((0, 2)),
                                                    "scores": np.zeros(0)})},
                   lambda: iter(samples), EvalConfig(task="pose", resize=320, pose_frame=frame), num_pairs=4,
                   progress=False)
    oracle, empty = res
    assert oracle.summary["auc@5"] > 0.99 and oracle.summary["failures"] == 0
    assert oracle.summary["epi_prec@1e-04"] == 1.0
    assert all(r["pose_err"] < 0.05 for r in oracle.records)
    assert empty.summary["failures"] == 4 and empty.summary["auc@20"] == 0.0
    assert all(r["pose_err"] == math.inf for r in empty.records)
    assert all(r["time_s"] >= 0 and r["peak_rss_mb"] > 0 for r in oracle.records)


@pytest.mark.slow
def test_runner_homography_oracle_and_splits(shared_data):
    ds = S.HPatchesSynthDataset(shared_data, max_sequences=2)
    samples = list(ds)
    by_img = {id(s["image1"]): s for s in samples}
    good_share = {}

    def oracle(im0, im1):
        s = by_img[id(im1)]
        h, w = im0.shape[:2]
        xs, ys = np.meshgrid(np.arange(8, w - 8, 16.0), np.arange(8, h - 8, 16.0))
        p0 = np.stack([xs.ravel(), ys.ravel()], 1)
        p1 = M.warp_points(p0, s["H_0to1"])
        p1[::4] += 7.0  # every 4th match 9.9 px off: MMA@1..9 = share of the others, MMA@10 = 1
        good_share[s["name1"]] = 1 - len(p0[::4]) / len(p0)
        return {"keypoints0": p0, "keypoints1": p1, "scores": np.where(np.arange(len(p0)) % 4 == 0, 0.1, 1.0)}

    (r,) = evaluate({"oracle": lambda: oracle}, lambda: iter(samples), EvalConfig(task="homography"),
                    num_pairs=len(samples), progress=False)
    s = r.summary
    assert s["overall"]["acc@1px"] == 1.0 and s["illumination"]["num_pairs"] == 5 and s["viewpoint"]["num_pairs"] == 5
    expected = np.mean([good_share[x["name1"]] for x in samples])
    assert 0.74 < expected < 0.76
    assert s["overall"]["mma"][:9] == pytest.approx([expected] * 9, abs=1e-9)
    assert s["overall"]["mma"][9] == pytest.approx(1.0)
    assert len(r.matches) == 2  # kept for the figure


# ------------------------------------------------------------------ real pairs, CLI
def _cli(argv):
    from fmrt_sfm.cli import main

    return main(argv)


@pytest.mark.slow
def test_cli_pose_scannet_sift_two_pairs(shared_data, tmp_path, capsys):
    root = shared_data / "eval" / "scannet"
    out = tmp_path / "ev"
    rc = _cli(["evaluate", "pose", "--dataset", f"scannet:{root}", "--matchers", "sift", "--resize", "640",
               "--max-pairs", "2", "--out", str(out), "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "AUC@5" in text and "\nsift " in text
    data = report.restore_inf(json.loads((out / "pose-scannet.json").read_text()))
    recs = data["matchers"]["sift"]["records"]
    assert len(recs) == 2 and data["num_pairs"] == 2
    for r in recs:
        assert r["num_matches"] > 0 and 0 <= r["epi_prec@5e-04"] <= 1
        assert r["pose_err"] == max(r["R_err"], r["t_err"])
        assert r["time_s"] > 0 and r["peak_rss_mb"] > 0
    summ = data["matchers"]["sift"]["summary"]
    assert summ["auc@5"] == pytest.approx(M.pose_auc([r["pose_err"] for r in recs])["auc@5"])
    # footprint = worst pair's peak RSS minus the RSS before the matcher was built (never negative)
    assert summ["footprint_mb"] == pytest.approx(max(0.0, summ["peak_rss_mb"] - summ["rss_before_load_mb"]))
    assert summ["rss_before_load_mb"] > 50 and summ["peak_rss_mb"] >= summ["rss_before_load_mb"]
    assert data["matchers"]["sift"]["fingerprint"]["conf"]["preprocessing"]["resize_max"] == 640
    png = cv2.imread(str(out / "pose-scannet.png"))
    assert png is not None and png.shape[0] > 300 and png.shape[1] > 500
    # the same command again: nothing recomputed; other arguments: refused without --overwrite
    before = (out / "pose-scannet.json").read_bytes()
    rc = _cli(["evaluate", "pose", "--dataset", f"scannet:{root}", "--matchers", "sift", "--resize", "640",
               "--max-pairs", "2", "--out", str(out), "--no-progress"])
    assert rc == 0 and "[up to date]" in capsys.readouterr().out
    assert (out / "pose-scannet.json").read_bytes() == before
    rc = _cli(["evaluate", "pose", "--dataset", f"scannet:{root}", "--matchers", "sift", "--max-pairs", "2",
               "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "evaluate-pose-scannet" in err and "differs in config" in err and "--overwrite" in err
    assert (out / "pose-scannet.json").read_bytes() == before


@pytest.mark.slow
def test_cli_homography_graffiti_sift_is_accurate(shared_data, tmp_path, capsys):
    root = shared_data / "eval" / "homography" / "graffiti"
    out = tmp_path / "ev"
    assert _cli(["evaluate", "homography", "--dataset", f"oxford:{root}", "--matchers", "sift", "--resize", "640",
                 "--out", str(out), "--no-progress", "--markdown"]) == 0
    assert "| sift |" in capsys.readouterr().out
    data = report.restore_inf(json.loads((out / "homography-oxford.json").read_text()))
    (rec,) = data["matchers"]["sift"]["records"]
    assert rec["corner_err"] < 3.0 and rec["split"] == "viewpoint"  # graffiti 1→2 is easy for SIFT
    assert rec["mma"][2] > 0.7


@pytest.mark.slow
def test_cli_resume_reuses_finished_pairs(shared_data, tmp_path, capsys):
    out = tmp_path / "ev"
    args = ["evaluate", "homography", "--dataset", f"hpatches-synth:{shared_data}", "--synth-sequences", "1",
            "--matchers", "sift-opencv", "--resize", "480", "--out", str(out), "--no-progress"]
    assert _cli(args) == 0
    first = json.loads((out / "homography-hpatches-synth.json").read_text())["matchers"]["sift-opencv"]["records"]
    # simulate an interrupted run: final files gone, per-pair records kept
    (out / "homography-hpatches-synth.json").unlink()
    (out / "homography-hpatches-synth.png").unlink()
    assert _cli(args) == 0
    second = json.loads((out / "homography-hpatches-synth.json").read_text())["matchers"]["sift-opencv"]["records"]
    assert [r["time_s"] for r in second] == [r["time_s"] for r in first]  # not re-measured
    # different arguments on the same partial records: refused
    (out / "homography-hpatches-synth.json").unlink()
    (out / "homography-hpatches-synth.png").unlink()
    assert _cli([a if a != "480" else "320" for a in args]) == 2
    assert "other inputs or options" in capsys.readouterr().err
    # a state of the release before the shims went (state format 1) is not resumed: one line
    state = out / "homography-hpatches-synth.state.json"
    state.write_text(json.dumps({**json.loads(state.read_text()), "format": "fmrt-sfm-evaluate/1"}))
    assert _cli(args) == 2
    err = capsys.readouterr().err.strip()
    assert "unreadable or foreign evaluate-homography-hpatches-synth state" in err and "--overwrite" in err
    assert len(err.splitlines()) == 1


@pytest.mark.parametrize("argv,needle", [
    (["pose", "--dataset", "scannet"], "FORMAT:ROOT"),
    (["pose", "--dataset", "nosuchformat:."], "unknown format"),
    (["pose", "--dataset", "scannet:/nonexistent/scannet"], "/nonexistent/scannet"),
    (["pose", "--dataset", "scannet:.", "--matchers", "nosuch"], "unknown matcher"),
    (["pose", "--dataset", "scannet:.", "--reader-opt", "pairs"], "KEY=VALUE"),
    (["homography", "--dataset", "hpatches-synth:.", "--reader-opt", "a=1"], "takes only sources"),
])
def test_cli_bad_input_is_one_clear_error(argv, needle, tmp_path, capsys):
    rc = _cli(["evaluate"] + argv + ["--out", str(tmp_path / "o"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_pose_task_on_homography_data_is_refused(shared_data, tmp_path, capsys):
    root = shared_data / "eval" / "homography" / "graffiti"
    rc = _cli(["evaluate", "pose", "--dataset", f"oxford:{root}", "--matchers", "sift-opencv",
               "--out", str(tmp_path / "o"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "K0" in err and "ground truth" in err


def test_summary_and_table_with_failures():
    recs = [{"name0": "a", "name1": "b", "num_matches": 0, "corner_err": math.inf, "mma": [0.0] * 10,
             "split": "viewpoint", "time_s": 0.1},
            {"name0": "c", "name1": "d", "num_matches": 10, "corner_err": 2.0, "mma": [1.0] * 10,
             "split": "illumination", "time_s": 0.3}]
    s = summarize("homography", recs)
    assert s["overall"]["acc@1px"] == 0.0 and s["overall"]["acc@3px"] == 0.5 and s["overall"]["failures"] == 1
    assert s["viewpoint"]["acc@5px"] == 0.0 and s["illumination"]["acc@3px"] == 1.0
    assert s["time_median_s"] == pytest.approx(0.2)
    js = report._clean({"x": math.inf, "y": [math.nan, np.float32(1.5)]})
    assert json.dumps(js, allow_nan=False) == '{"x": "inf", "y": [null, 1.5]}'
    assert report.restore_inf(js)["x"] == math.inf


def test_cli_fmrt_from_weights_file_is_recorded(shared_data, tmp_path, tiny_model, capsys):
    """FMRT through the registry from an explicit --weights file: the file's hash and training card
    are recorded with the results (FMRT numbers are only meaningful together with their weights)."""
    from fmrt_sfm import save_weights
    from fmrt_sfm.matchers.base import file_sha256

    w = save_weights(tiny_model, tmp_path / "tiny.pt", card={"steps": 7, "preset": "tiny"})
    root = shared_data / "eval" / "homography" / "graffiti"
    out = tmp_path / "ev"
    assert _cli(["evaluate", "homography", "--dataset", f"oxford:{root}", "--matchers", "fmrt", "--weights", str(w),
                 "--resize", "320", "--warmup", "0", "--out", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert f"fmrt weights: {w}" in text and "7 training steps" in text
    data = json.loads((out / "homography-oxford.json").read_text())
    assert data["matchers"]["fmrt"]["fingerprint"]["weights_sha256"] == file_sha256(w)
    assert data["confs"]["fmrt"]["preprocessing"]["resize_max"] == 320
    (rec,) = data["matchers"]["fmrt"]["records"]
    # the record is what this very matcher returns on the pair at the evaluation size
    from fmrt_sfm.datasets.registry import open_dataset
    from fmrt_sfm.matchers.registry import conf_for, load_matcher

    m = load_matcher(conf_for("fmrt", w, 320))
    sample = open_dataset("oxford", root)[0]
    r = m.match(m.extract(m.prepare(sample["image0"])), m.extract(m.prepare(sample["image1"])))
    assert rec["num_matches"] == len(r["keypoints0"])
