"""``fmrt-sfm benchmark reconstruct``: whole reconstruct runs side by side, resumable, with an
earlier benchmark's runs as the before rows."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from fmrt_sfm.errors import UserError
from fmrt_sfm.sfm.benchmark import _read_run, format_tables, run_benchmark


def _row(scene, matcher, wall, photos=10, registered=10, pairs=45, auc=None):
    r = {"scene": scene, "matcher": matcher, "status": "ok", "wall_s": wall, "photos": photos,
         "registered": registered, "points3D": 1000, "track_length": 3.1, "pairs": pairs, "pair_spec": "exhaustive",
         "structure_less_fallbacks": 0, "sees_triangulated_median": 0.4, "matching_s": wall / 2,
         "verification_s": 1.0, "mapping_s": wall / 3, "peak_gb": 1.0}
    if auc:
        r["camera_auc"] = auc
    return r


def test_table_gives_ratio_to_the_first_matcher_and_growth_per_photo():
    rows = [_row("a", "fmrt", 30.0), _row("a", "sift", 10.0, auc=[90.0, 95.0, 97.5]),
            _row("b", "fmrt", 200.0, photos=100, pairs=600), _row("b", "sift", 50.0, photos=100, pairs=4950)]
    text = format_tables(rows, {"a": "scene A", "b": "scene B"})
    assert "### scene A" in text and "### scene B" in text
    sift_a = next(ln for ln in text.splitlines() if ln.startswith("| sift") and "45 (" in ln)
    assert "0.3×" in sift_a and "90.0 / 95.0 / 97.5" in sift_a
    growth = text.split("### growth with the photo count")[1]
    assert "2.0 s, 6.0 pairs per photo" in growth and "0.5 s, 49.5 pairs per photo" in growth


def test_baseline_rows_follow_their_matcher(tmp_path):
    (tmp_path / "now" / "runs").mkdir(parents=True)
    (tmp_path / "old" / "runs").mkdir(parents=True)
    (tmp_path / "now" / "runs" / "demo-sift.json").write_text(json.dumps(_row("demo", "sift", 9.0)))
    (tmp_path / "old" / "runs" / "demo-sift.json").write_text(json.dumps(_row("demo", "sift", 12.0, registered=9)))
    rows = run_benchmark(tmp_path / "now", ["demo"], ["sift"], None, baseline=tmp_path / "old",
                         baseline_label="v0.1")
    assert [r["matcher"] for r in rows] == ["sift", "sift (v0.1)"] and rows[1]["baseline"]
    md = (tmp_path / "now" / "benchmark.md").read_text()
    assert "| sift (v0.1) | 45 (exhaustive) | 9/10 |" in md


def test_a_damaged_run_file_is_refused_with_its_name(tmp_path):
    bad = tmp_path / "demo-sift.json"
    bad.write_text("{not json")
    with pytest.raises(UserError, match="demo-sift.json: not a benchmark run file"):
        _read_run(bad)
    bad.write_text(json.dumps([1, 2]))
    with pytest.raises(UserError, match="no scene / matcher"):
        _read_run(bad)


@pytest.mark.slow
def test_benchmark_runs_reconstruct_on_the_demo_and_resumes(tmp_path):
    out = tmp_path / "bench"
    cmd = [sys.executable, "-m", "fmrt_sfm", "benchmark", "reconstruct", "--out", str(out), "--scenes", "demo",
           "--matchers", "sift"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-2000:]
    row = json.loads((out / "runs" / "demo-sift.json").read_text())
    assert row["status"] == "ok" and row["photos"] == 12 and row["registered"] >= 10
    assert row["pairs"] == 66 and row["pair_spec"] == "exhaustive"  # sift: every pair up to 40 photos
    assert row["peak_gb"] > 0 and row["wall_s"] > 0 and row["structure_less_fallbacks"] is not None
    assert "| sift | 66 (exhaustive) |" in p.stdout
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "kept from" in again.stderr
    assert json.loads((out / "runs" / "demo-sift.json").read_text()) == row


def test_camera_scores_are_perfect_for_the_reference_model_itself(tmp_path):
    """Known answer: a model scored against its own cameras, moved by a similarity, has AUC 100
    and no centre error; one camera displaced shows in the max error."""
    import numpy as np
    import pycolmap

    from fmrt_sfm.datasets.sfm_labels import model_poses
    from fmrt_sfm.sfm.benchmark import camera_auc, centre_error_pct
    from fmrt_sfm.synthetic.generate import generate_colmap

    generate_colmap(tmp_path / "walk", seed=1, scene="street", trajectory="walk", n_views=8, size=(160, 120))
    model = tmp_path / "walk" / "sparse" / "0"
    Q = pycolmap.Rotation3d(np.array([0.1, -0.2, 0.3])).matrix()  # the reference world: turned,
    scale, shift = 2.5, np.array([4.0, -1.0, 2.0])                   # scaled 2.5× and moved

    def pose(R, centre):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, -R @ centre
        return T
    gt = {n: pose(T[:3, :3] @ Q.T, scale * Q @ (-T[:3, :3].T @ T[:3, 3]) + shift)
          for n, T in model_poses(model).items()}
    assert camera_auc(model, gt) == [100.0, 100.0, 100.0]
    assert centre_error_pct(model, gt) == [0.0, 0.0]
    first = sorted(gt)[0]
    moved = {n: T.copy() for n, T in gt.items()}
    R = moved[first][:3, :3]
    moved[first] = pose(R, -R.T @ moved[first][:3, 3] + [0.0, 0.0, 50.0])  # its centre 50 units off
    med, worst = centre_error_pct(model, moved)
    assert med < 1.0 and worst > 5.0


def test_a_scene_without_reference_cameras_scores_each_model_against_the_other_matchers(tmp_path):
    """Lund has no reference cameras: each matcher's model is scored against the next matcher's
    (its FMRT model registered 29/29 with cameras far from SIFT's, which 'registered' hid)."""
    import shutil

    import numpy as np
    import pycolmap

    from fmrt_sfm.synthetic.generate import generate_colmap

    generate_colmap(tmp_path / "walk", seed=1, scene="street", trajectory="walk", n_views=8, size=(160, 120))
    out = tmp_path / "bench"
    (out / "runs").mkdir(parents=True)
    for m in ("fmrt", "sift"):
        (out / "runs" / f"demo-{m}.json").write_text(json.dumps(_row("demo", m, 9.0, photos=8, registered=8)))
        shutil.copytree(tmp_path / "walk" / "sparse" / "0", out / "work" / f"demo-{m}" / "model")
    rows = run_benchmark(out, ["demo"], ["fmrt", "sift"], None)
    assert [r["auc_vs"] for r in rows] == [["sift", [100.0, 100.0, 100.0]], ["fmrt", [100.0, 100.0, 100.0]]]
    assert "| 100.0 / 100.0 / 100.0 vs sift |" in (out / "benchmark.md").read_text()
    # one camera of sift's model turned by 30°: the pairs with it fail, the others still agree
    rec = pycolmap.Reconstruction(str(out / "work" / "demo-sift" / "model"))
    im = rec.images[min(rec.images)]
    frame = rec.frames[im.frame_id]
    turn = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([0.0, np.deg2rad(30.0), 0.0])), np.zeros(3))
    frame.rig_from_world = turn * frame.rig_from_world
    rec.write(str(out / "work" / "demo-sift" / "model"))
    rows = run_benchmark(out, ["demo"], ["fmrt", "sift"], None)
    assert rows[0]["auc_vs"][0] == "sift" and 60.0 < rows[0]["auc_vs"][1][2] < 100.0
    # a run without a model (failed, or its folder removed) gets no score, and gives none
    shutil.rmtree(out / "work" / "demo-sift")
    rows = run_benchmark(out, ["demo"], ["fmrt", "sift"], None)
    assert all("auc_vs" not in r for r in rows)
