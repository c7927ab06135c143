"""`fmrt-sfm localize` on a rendered InLoc-style dataset (two buildings DUC1/DUC2, exact GT poses,
deliberately unmatchable queries), plus the pieces it is built from: XYZcut interpolation,
covisibility clustering, the output-folder policy and the error messages."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from fmrt_sfm.errors import UserError
from fmrt_sfm.localize import (LocalizeOptions, evaluate_files, format_accuracy_table, interpolate_xyz, localize_inloc,
                               localize_sfm_model, pose_errors, read_poses,
                               reference_model_from_poses)
from fmrt_sfm.localize.inloc import MissingScanError
from fmrt_sfm.localize.run import ERROR, LOG_FORMAT, OK, STATE_FILE, STATUSES
from fmrt_sfm.localize.sfm_model import ReferenceError, covisibility_clusters
from fmrt_sfm.weights import DEFAULT_WEIGHTS

PHOTOS = Path(__file__).parent / "data" / "photos"
PAIRS = "pairs-query-covis20.txt"
# stated shares of the matchable queries (8 of the 10) that land within (0.25 m, 10°)
SIFT_MIN_SHARE = 5 / 8  # measured 6 / 8 (one query retrieves cutouts with < 20 matches only; one is
#                         fooled by a texture repeated on two walls: the pool has 3 photos)
FMRT_MIN_SHARE = 3 / 8  # the shipped weights' stated floor on this rendered set (README: localization)


@pytest.fixture(scope="module")
def inloc(tmp_path_factory):
    """Rendered InLoc layout: 2 floors × 2 scans × 6 cutouts (640×480), 4 + 1 unmatchable queries per floor."""
    from fmrt_sfm.synthetic.generate import generate_inloc

    root = tmp_path_factory.mktemp("inloc") / "inloc"
    generate_inloc(root, seed=0, photos=str(PHOTOS), pitches=(0,), xyz_dtype="single")
    return root


@pytest.fixture(scope="module")
def sift_run(inloc, tmp_path_factory):
    out = tmp_path_factory.mktemp("loc") / "sift"
    res = localize_inloc(inloc, out, LocalizeOptions(matcher="sift", pairs=str(inloc / PAIRS)), progress=False)
    return res


def _matchable(root):
    unm = set((root / "query" / "unmatchable.txt").read_text().split())
    gt = read_poses(root / "query" / "gt_poses.txt")
    return [n for n in gt if n not in unm], sorted(unm)


def _check_run(res, root, min_share):
    matchable, unmatchable = _matchable(root)
    rep = evaluate_files(res.poses_path, root / "query" / "gt_poses.txt")
    table = format_accuracy_table(rep)
    print(table)
    assert list(rep.splits) == ["DUC1", "DUC2", "all"]
    assert rep.splits["DUC1"]["queries"] == rep.splits["DUC2"]["queries"] == 5
    pq = rep.per_query
    good = [n for n in matchable if pq[n]["position_error"] <= 0.25 and pq[n]["rotation_error"] <= 10]
    assert len(good) >= min_share * len(matchable), table
    for n in good:  # queries inside the bound are really localized, not just inside it
        # (0.15 m: FMRT with the scale search put one rendered query at 0.101 m, inside 0.25 m by far)
        assert rep.per_query[n]["position_error"] < 0.15 and rep.per_query[n]["rotation_error"] < 2
    # deliberately unmatchable queries are reported failed, without a pose line
    for n in unmatchable:
        e = res.log["queries"][f"{n}"]
        assert e["status"] != OK and e["status"] in STATUSES and e["message"]
        assert n not in res.poses
    assert rep.splits["all"]["accuracy"][0] == pytest.approx(100 * len(good) / 10)
    return rep


@pytest.mark.slow
def test_sift_localizes_the_rendered_duc1_duc2_queries(sift_run, inloc):
    res = sift_run
    rep = _check_run(res, inloc, SIFT_MIN_SHARE)
    log = json.loads(res.log_path.read_text())
    assert log["mode"] == "inloc" and log["summary"]["queries"] == 10
    assert sum(log["summary"][s] for s in STATUSES) == 10
    for name, e in log["queries"].items():
        assert e["retrieved"] and all(r.startswith("database/cutouts/DUC") for r in e["retrieved"])
        assert e["ransac_thresh_px"] == pytest.approx(48 * 640 / 4032)  # 48 px at a 4032 px longer side
        assert e["camera"]["model"] == "SIMPLE_PINHOLE" and e["camera"]["params"][0] == pytest.approx(640 * 28 / 36)
        for c, pc in e["per_cutout"].items():
            assert pc["skipped"] == (pc["matches"] < 20)
            assert pc["points3D"] <= pc["matches"] and (pc["points3D"] == 0 or not pc["skipped"])
        if e["status"] == OK:
            assert e["inliers"] >= 12 and e["inliers"] <= e["num_2d3d"]
            if rep.per_query[name]["position_error"] <= 0.25:  # a pose within the first threshold ...
                assert e["floor"] == rep.per_query[name]["split"]  # ... was found on the query's own floor
    # poses file: only localized queries, under their basenames, in the 8-column benchmark format
    lines = res.poses_path.read_text().splitlines()
    assert len(lines) == log["summary"]["ok"] and all(len(ln.split()) == 8 for ln in lines)
    assert {ln.split()[0] for ln in lines} == {n for n, e in log["queries"].items() if e["status"] == OK}
    assert all(not ln.startswith("query/") for ln in lines)


@pytest.mark.slow
@pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason=f"shipped FMRT weights not present ({DEFAULT_WEIGHTS})")
def test_fmrt_localizes_the_rendered_duc1_duc2_queries(inloc, tmp_path):
    # CPU budget: FMRT at 480 px on each query's 3 best-ranked cutouts (the file is ranked)
    top: dict = {}
    for line in (inloc / PAIRS).read_text().splitlines():
        q, c = line.split()
        top.setdefault(q, [])
        if len(top[q]) < 3:
            top[q].append(c)
    (tmp_path / "top3.txt").write_text("".join(f"{q} {c}\n" for q, cs in top.items() for c in cs))
    # Dense matches of an unrelated image still reach 12 chance PnP inliers at InLoc's wide
    # threshold (weights shipped before the v5 continuation: 14 of 124 on the unmatchable query; wrong poses had 7-11 %,
    # right ones ≥ 22 %), so this run asks for an inlier share as well (--min-inlier-ratio).
    res = localize_inloc(inloc, tmp_path / "fmrt", LocalizeOptions(matcher="fmrt", resize=480, min_inlier_ratio=0.15,
                                                                   pairs=str(tmp_path / "top3.txt")), progress=False)
    _check_run(res, inloc, FMRT_MIN_SHARE)


def test_pnp_inlier_ratio_rejects_chance_consensus():
    """An exact pose from 30 true 2D-3D matches among 270 random ones: accepted by the inlier
    count, rejected by a 15 % inlier share, accepted again when the share is met."""
    import pycolmap

    from fmrt_sfm.localize.pnp import absolute_pose

    rng = np.random.default_rng(0)
    cam = pycolmap.Camera(model="SIMPLE_PINHOLE", width=640, height=480, params=[500.0, 320.0, 240.0])
    X = rng.uniform([-2, -1.5, 4], [2, 1.5, 8], (300, 3))
    x = X[:, :2] / X[:, 2:] * 500 + [320, 240] - 0.5  # hloc convention (pixel centres at integers)
    x[30:] = rng.uniform([0, 0], [640, 480], (270, 2))
    ok = absolute_pose(x, X, cam, 4.0, min_inliers=12)
    assert ok.success and ok.num_inliers >= 30
    assert np.allclose(ok.cam_from_world[:3, 3], 0, atol=1e-3)
    r = absolute_pose(x, X, cam, 4.0, min_inliers=12, min_inlier_ratio=0.15)
    assert not r.success and "inliers of 300" in r.reason
    assert absolute_pose(x[:150], X[:150], cam, 4.0, min_inliers=12, min_inlier_ratio=0.15).success


@pytest.mark.slow
def test_cli_resumes_the_same_run_and_prints_the_duc_table(sift_run, inloc):
    r = subprocess.run([sys.executable, "-m", "fmrt_sfm", "localize", "--inloc", str(inloc), "--matcher", "sift",
                        "--pairs", str(inloc / PAIRS), "--out", str(sift_run.out), "--no-progress",
                        "--gt", str(inloc / "query" / "gt_poses.txt")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "resuming a localize run with the same inputs" in r.stderr and "nothing to do" in r.stderr
    assert f"localized {sift_run.summary['ok']} / 10 queries" in r.stdout
    rows = {ln.split()[0]: ln.split() for ln in r.stdout.splitlines()
            if ln.split()[:1] in (["DUC1"], ["DUC2"], ["all"])}
    assert set(rows) == {"DUC1", "DUC2", "all"} and rows["all"][1] == "10"
    assert "(0.25m, 10°)" in r.stdout and "(0.5m, 10°)" in r.stdout and "(1m, 10°)" in r.stdout
    acc = json.loads((sift_run.out / "accuracy.json").read_text())
    assert acc["splits"]["all"]["queries"] == 10
    # same poses as the API run (deterministic RANSAC seed)
    again = read_poses(sift_run.out / "poses.txt")
    assert again.keys() == sift_run.poses.keys()
    for k in again:
        np.testing.assert_allclose(again[k].matrix, sift_run.poses[k].matrix, atol=1e-6)


@pytest.mark.slow
def test_a_state_of_an_earlier_release_is_refused(sift_run, inloc, tmp_path):
    """A localize state of the release before the shims went (state format 2, or the log-format
    state before fmrt_sfm.io.stage) is not resumed: one line, --overwrite to start again."""
    out = tmp_path / "copy"
    shutil.copytree(sift_run.out, out, symlinks=True)
    state = json.loads((out / STATE_FILE).read_text())
    for old in ({**state, "format": "fmrt-sfm-localize-state/2"},
                {k: v for k, v in state.items() if k != "fingerprint_sha256"} | {"format": LOG_FORMAT}):
        (out / STATE_FILE).write_text(json.dumps(old))
        with pytest.raises(UserError, match=rf"{STATE_FILE}: unreadable or foreign localize state.*--overwrite"):
            localize_inloc(inloc, out, LocalizeOptions(matcher="sift", pairs=str(inloc / PAIRS)), progress=False)
    assert (out / "poses.txt").read_bytes() == sift_run.poses_path.read_bytes()


@pytest.mark.slow  # its fixture builds a model (10-20 s)
def test_other_options_on_the_same_output_need_overwrite(sift_run, inloc, tmp_path):
    before = sift_run.poses_path.read_bytes()
    with pytest.raises(UserError, match=r"other inputs or options \(differs in options\).*--overwrite"):
        localize_inloc(inloc, sift_run.out, LocalizeOptions(matcher="sift", pairs=str(inloc / PAIRS), min_inliers=30),
                       progress=False)
    assert sift_run.poses_path.read_bytes() == before
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("user data")
    (busy / "poses.txt").write_text("someone else's poses\n")  # an output name this run did not write
    with pytest.raises(UserError, match="already holds poses.txt not written by a fmrt-sfm localize run"):
        localize_inloc(inloc, busy, LocalizeOptions(matcher="sift", pairs=str(inloc / PAIRS)), progress=False)
    assert sorted(p.name for p in busy.iterdir()) == ["notes.txt", "poses.txt"]
    assert (busy / "poses.txt").read_text() == "someone else's poses\n"


@pytest.mark.slow  # its fixture builds a model (10-20 s)
def test_a_corrupt_query_and_a_broken_scan_do_not_stop_the_batch(sift_run, inloc, tmp_path):
    from fmrt_sfm.synthetic.writers import write_mat

    root = tmp_path / "inloc"
    shutil.copytree(inloc, root)
    log = sift_run.log["queries"]
    ok = sorted(n for n, e in log.items() if e["status"] == OK)
    # one cutout used by `victim` but not retrieved for `other` gets an XYZcut of the wrong size
    victim, other, broken = next((v, o, c) for v in ok for o in ok if o != v
                                 for c, pc in log[v]["per_cutout"].items()
                                 if not pc["skipped"] and c not in log[o]["retrieved"])
    write_mat(root / (broken + ".mat"), {"XYZcut": np.zeros((10, 10, 3), np.float32)})
    qdir = tmp_path / "queries"
    qdir.mkdir()
    for n in (victim, other):
        shutil.copy(inloc / "query" / "iphone7" / n, qdir / n)
    (qdir / "IMG_0000.JPG").write_bytes(b"\xff\xd8 this is not a JPEG")
    res = localize_inloc(root, tmp_path / "out", LocalizeOptions(matcher="sift", pairs=str(root / PAIRS)),
                         queries=qdir, progress=False)
    q = res.log["queries"]
    assert q["IMG_0000.JPG"]["status"] == ERROR and "cannot decode image" in q["IMG_0000.JPG"]["message"]
    assert q[victim]["status"] == ERROR and "XYZcut is 10x10 but the cutout image is 640x480" in q[victim]["message"]
    assert q[other]["status"] == OK
    assert set(res.poses) == {other} and res.summary == {"queries": 3, "ok": 1, "too few matches": 0,
                                                          "PnP failed": 0, "error": 2}
    assert (tmp_path / "out" / "images" / "query").is_symlink()  # queries outside ROOT: one linked image root
    dp, dr = pose_errors(res.poses[other], sift_run.poses[other])
    assert dp < 0.01 and dr < 0.1


@pytest.mark.slow
def test_missing_scans_and_mismatched_names_are_clear_errors(inloc, tmp_path):
    root = tmp_path / "inloc"
    shutil.copytree(inloc, root)
    pairs = (root / PAIRS).read_text().splitlines()
    cut = pairs[0].split()[1]
    (root / (cut + ".mat")).unlink()
    with pytest.raises(MissingScanError, match=r"\.jpg\.mat: XYZcut file missing \(1 of \d+ retrieved cutouts"):
        localize_inloc(root, tmp_path / "o1", LocalizeOptions(matcher="sift", pairs=str(root / PAIRS)), progress=False)
    assert not (tmp_path / "o1").exists()  # checked before anything is written
    shutil.copy(inloc / (cut + ".mat"), root / (cut + ".mat"))
    scan = cut.split("/")[3]
    align = root / "database" / "alignments" / cut.split("/")[2] / "transformations" / f"DUC_trans_{scan}.txt"
    align.unlink()
    with pytest.raises(MissingScanError, match=f"DUC_trans_{scan}.txt: alignment of scan {scan}"):
        localize_inloc(root, tmp_path / "o2", LocalizeOptions(matcher="sift", pairs=str(root / PAIRS)), progress=False)
    shutil.copy(inloc / align.relative_to(root), align)
    (tmp_path / "p.txt").write_text(pairs[0].split()[0] + " database/cutouts/DUC1/999/DUC_cutout_999_0_0.jpg\n")
    with pytest.raises(UserError, match=r"1 database name\(s\) are not in the reference, e.g. 'database/cutouts/"):
        localize_inloc(root, tmp_path / "o3", LocalizeOptions(matcher="sift", pairs=str(tmp_path / "p.txt")),
                       progress=False)
    (tmp_path / "p.txt").write_text("query/iphone7/IMG_9999.JPG " + cut + "\n")
    with pytest.raises(UserError, match=r"none of its query names .*IMG_9999.JPG.* is among the 10 queries"):
        localize_inloc(root, tmp_path / "o4", LocalizeOptions(matcher="sift", pairs=str(tmp_path / "p.txt")),
                       progress=False)
    with pytest.raises(UserError, match="InLoc dataset folder not found"):
        localize_inloc(tmp_path / "nope", tmp_path / "o5", LocalizeOptions(matcher="sift"), progress=False)
    r = subprocess.run([sys.executable, "-m", "fmrt_sfm", "localize", "--inloc", str(root), "--reference", str(root),
                        "--out", str(tmp_path / "o6")], capture_output=True, text=True)
    assert r.returncode == 2 and "give exactly one reference" in r.stderr and "Traceback" not in r.stderr


def test_interpolate_xyz_bilinear_with_nearest_fallback_and_nan_safety():
    xyz = np.zeros((3, 4, 3))
    xyz[..., 0] = np.arange(4)[None, :]  # x coordinate of the pixel
    xyz[..., 1] = np.arange(3)[:, None] * 10  # 10 × y
    xyz[..., 2] = 1.0
    xyz[2, 3] = np.nan  # unknown pixel at x=3, y=2
    kps = np.array([[0.5, 0.5],   # bilinear: (0.5, 5, 1)
                    [1.25, 1.0],  # on a row: (1.25, 10, 1)
                    [3.0, 1.0],   # on a pixel centre next to the NaN pixel (zero weight): exact (3, 10, 1)
                    [2.6, 1.6],   # the NaN pixel has weight 0.36; the nearest pixel is the NaN one: invalid
                    [2.4, 1.4],   # the NaN pixel has weight 0.16 → nearest pixel (x=2, y=1) → (2, 10, 1)
                    [3.0, 2.0],   # on the NaN pixel: invalid
                    [-0.4, 0.0],  # inside the image area (left half of pixel 0): clipped → (0, 0, 1)
                    [-0.7, 0.0],  # outside: invalid
                    [3.4, 0.0]])  # right border half-pixel: (3, 0, 1)
    X, valid = interpolate_xyz(xyz, kps)
    np.testing.assert_array_equal(valid, [True, True, True, False, True, False, True, False, True])
    np.testing.assert_allclose(X[0], [0.5, 5, 1])
    np.testing.assert_allclose(X[1], [1.25, 10, 1])
    np.testing.assert_allclose(X[2], [3, 10, 1])
    np.testing.assert_allclose(X[4], [2, 10, 1])
    np.testing.assert_allclose(X[6], [0, 0, 1])
    np.testing.assert_allclose(X[8], [3, 0, 1])
    X, valid = interpolate_xyz(np.full((2, 2, 3), np.nan), np.array([[0.5, 0.5]]))
    assert not valid.any()
    assert interpolate_xyz(xyz, np.zeros((0, 2)))[1].shape == (0,)


def _toy_model(tmp_path):
    """4 images; 1–2 share a point, 2–4 share a point, 3 shares nothing."""
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_PINHOLE", width=64, height=48,
                                                    params=[50, 32, 24], camera_id=1))
    for i in range(1, 5):
        pts = pycolmap.Point2DList([pycolmap.Point2D(np.array([10.0 + k, 10.0])) for k in range(2)])
        img = pycolmap.Image(name=f"im{i}.png", points2D=pts, camera_id=1, image_id=i)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(np.hstack([np.eye(3), [[i], [0], [0]]])))
    for track in (((1, 0), (2, 0)), ((2, 1), (4, 0))):  # (image id, point2D index)
        rec.add_point3D(np.array([0.0, 0, 5]), pycolmap.Track([pycolmap.TrackElement(i, k) for i, k in track]),
                        np.zeros(3, np.uint8))
    return rec


def test_covisibility_clusters_group_images_sharing_points(tmp_path):
    rec = _toy_model(tmp_path)
    assert covisibility_clusters(rec, [1, 2, 3, 4]) == [[1, 2, 4], [3]]
    assert covisibility_clusters(rec, [3, 4, 1]) == [[3], [4], [1]]  # 2 is not retrieved: 1 and 4 split
    assert covisibility_clusters(rec, [4, 2]) == [[4, 2]]


def test_sfm_reference_errors(tmp_path):
    imgs = tmp_path / "db"
    imgs.mkdir()
    shutil.copy(PHOTOS / "berlin__01.jpg", imgs / "a.jpg")
    shutil.copy(PHOTOS / "kitti__000100.jpg", imgs / "b.jpg")
    opts = LocalizeOptions(matcher="sift")
    with pytest.raises(ReferenceError, match="reference model folder not found"):
        localize_sfm_model(imgs, tmp_path / "nope", imgs, tmp_path / "o", opts, progress=False)
    with pytest.raises(ReferenceError, match="no COLMAP model"):
        localize_sfm_model(imgs, imgs, imgs, tmp_path / "o", opts, progress=False)
    cam = pycolmap.Camera(model="SIMPLE_PINHOLE", width=100, height=100, params=[100, 50, 50])
    reference_model_from_poses(tmp_path / "empty", {"a.jpg": (cam, np.eye(4))})
    with pytest.raises(ReferenceError, match="has no 3D points; a model of known poses must be triangulated first"):
        localize_sfm_model(imgs, tmp_path / "empty", imgs, tmp_path / "o", opts, progress=False)
    rec = _toy_model(tmp_path)
    (tmp_path / "toy").mkdir()
    rec.write_binary(str(tmp_path / "toy"))
    with pytest.raises(ReferenceError, match=r"4 of its 4 image names are not in .*db, e.g. 'im1.png'; --images must"):
        localize_sfm_model(imgs, tmp_path / "toy", imgs, tmp_path / "o", opts, progress=False)
    (tmp_path / "list.txt").write_text("a.jpg\nmissing.jpg\n")
    with pytest.raises(UserError, match=r"list.txt:2: query image .*missing.jpg not found"):
        from fmrt_sfm.localize.run import read_queries

        read_queries(tmp_path / "list.txt", imgs)
    assert not (tmp_path / "o").exists()


def test_reference_model_from_poses_keeps_the_given_cameras(tmp_path):
    cam = pycolmap.Camera(model="PINHOLE", width=640, height=480, params=[525, 525, 320.5, 240.5])
    T = np.eye(4)
    T[:3, 3] = [0.1, -0.2, 0.3]
    rec = reference_model_from_poses(tmp_path / "m", {"s/b.jpg": (cam, T), "s/a.jpg": (cam, np.eye(4))})
    back = pycolmap.Reconstruction(str(tmp_path / "m"))
    assert back.num_cameras() == 1 and back.num_reg_images() == 2 and rec.num_points3D() == 0
    by = {im.name: im for im in back.images.values()}
    np.testing.assert_allclose(by["s/b.jpg"].cam_from_world().matrix(), T[:3], atol=1e-12)


def test_query_cameras_come_from_the_list_then_the_intrinsics_file_then_the_command_line(tmp_path):
    from fmrt_sfm.localize.pnp import camera_from_dict
    from fmrt_sfm.localize.run import query_cameras, read_queries

    for n in ("a.jpg", "b.jpg", "c.jpg", "d.jpg"):
        shutil.copy(PHOTOS / "berlin__01.jpg", tmp_path / n)  # 320×240
    (tmp_path / "list.txt").write_text("# hloc query list\na.jpg SIMPLE_PINHOLE 320 240 300 160 120\n"
                                       "b.jpg\nc.jpg\nd.jpg\n")
    (tmp_path / "intr.txt").write_text("b.jpg PINHOLE 320 240 310 311 160 120\n")
    qs = read_queries(tmp_path / "list.txt", tmp_path)
    assert qs.names == ["a.jpg", "b.jpg", "c.jpg", "d.jpg"] and set(qs.cameras) == {"a.jpg"}
    sizes = {n: (320, 240) for n in qs.names if n != "d.jpg"}  # d.jpg: unreadable, gets no camera
    opts = LocalizeOptions(intrinsics=str(tmp_path / "intr.txt"), camera="SIMPLE_RADIAL 320 240 400 160 120 0.01")
    cams = query_cameras(qs, sizes, opts, lambda q, s: camera_from_dict({"model": "SIMPLE_PINHOLE", "width": s[0],
                                                                          "height": s[1], "params": [1, 2, 3]}))
    assert set(cams) == {"a.jpg", "b.jpg", "c.jpg"}
    assert cams["a.jpg"][0].params[0] == 300 and cams["a.jpg"][1].startswith("query list")
    assert list(cams["b.jpg"][0].params) == [310, 311, 160, 120] and cams["b.jpg"][1].startswith("intrinsics file")
    assert cams["c.jpg"][0].model.name == "SIMPLE_RADIAL" and cams["c.jpg"][1] == "--camera"
    opts = LocalizeOptions()
    assert query_cameras(qs, {"c.jpg": (320, 240)}, opts, lambda q, s: camera_from_dict(
        {"model": "SIMPLE_PINHOLE", "width": 320, "height": 240, "params": [9, 160, 120]}))["c.jpg"][1] == "default"
    with pytest.raises(UserError, match=r"--camera: camera of c.jpg is 640x480 but the image is 320x240"):
        query_cameras(qs, {"c.jpg": (320, 240)}, LocalizeOptions(camera="SIMPLE_PINHOLE 640 480 500 320 240"),
                      lambda q, s: None)
    (tmp_path / "bad.txt").write_text("a.jpg SIMPLE_PINHOLE 320 240 300\n")
    with pytest.raises(UserError, match=r"bad.txt:1: 'SIMPLE_PINHOLE 320 240 300': wrong number of parameters"):
        read_queries(tmp_path / "bad.txt", tmp_path)


def test_camera_string_round_trips_exactly():
    """A model's camera written as a --camera / intrinsics-file line reads back bit-identical."""
    from fmrt_sfm.localize.pnp import camera_from_string, camera_to_string

    cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=1024, height=683, params=[812.3456789012345, 511.75, 341.5, -0.0123])
    s = camera_to_string(cam)
    assert s.startswith("SIMPLE_RADIAL 1024 683 ")
    back = camera_from_string(s)
    assert (back.model.name, back.width, back.height) == ("SIMPLE_RADIAL", 1024, 683)
    assert list(back.params) == list(cam.params)
