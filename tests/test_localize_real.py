"""Localization on real photographs with reference poses (../shared/data):

* Sceaux (11 views, openMVG reference poses): a model built without two views localizes them;
  compared with their reference poses after aligning the model to the reference frame.
* 7-Scenes stairs (metric RGB-D, 12 frames): the query sequences (TestSplit) against the mapping
  sequences (TrainSplit) as an RGB-D database, and the metric threshold table. Twelve frames are
  far too few for accuracy claims; a mapping frame held out of the database is the control whose
  ground-truth pose must come back.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from fmrt_sfm.localize import (LocalizeOptions, apply_similarity, evaluate_files, format_accuracy_table,
                               localize_inloc, localize_sfm_model, pose_errors, write_poses, write_rgbd_database)
from fmrt_sfm.localize.run import OK, STATUSES

LEFT_OUT = ("100_7103.JPG", "100_7107.JPG")


@pytest.mark.slow
@pytest.mark.shared
def test_sceaux_views_left_out_of_the_model_localize_at_their_reference_poses(shared_data, tmp_path):
    from fmrt_sfm.datasets.multiview import MultiViewDataset
    from fmrt_sfm.sfm.reconstruct import ReconstructOptions, reconstruct
    from pipelines.localize_sceaux import align_to_reference

    src = shared_data / "eval" / "multiview" / "sceaux"
    db, qd = tmp_path / "db", tmp_path / "queries"
    db.mkdir()
    qd.mkdir()
    for f in sorted(src.glob("100_71*.JPG")):
        im = cv2.imread(str(f))
        s = 640 / max(im.shape[:2])
        cv2.imwrite(str((qd if f.name in LEFT_OUT else db) / f.name),
                    cv2.resize(im, None, fx=s, fy=s, interpolation=cv2.INTER_AREA), [cv2.IMWRITE_JPEG_QUALITY, 92])
    s = reconstruct(db, tmp_path / "rec", ReconstructOptions(matcher="sift", pairs="exhaustive", camera_mode="single"),
                    progress=False)
    assert s["images_registered"] == 9
    rec = pycolmap.Reconstruction(str(tmp_path / "rec" / "model"))
    cam = next(iter(rec.cameras.values()))  # the same camera took every view
    camera = f"{cam.model.name} {cam.width} {cam.height} " + " ".join(repr(float(p)) for p in cam.params)
    res = localize_sfm_model(qd, tmp_path / "rec", db, tmp_path / "loc", LocalizeOptions(matcher="sift", camera=camera),
                             progress=False)
    assert res.summary["ok"] == 2 and set(res.poses) == set(LEFT_OUT)
    for q in LEFT_OUT:
        e = res.log["queries"][q]
        assert sorted(e["retrieved"]) == sorted(im.name for im in rec.images.values())  # k = 10 > 9 images
        assert e["camera"]["source"] == "--camera" and e["inliers"] > 200

    # reference poses (openMVG frame, arbitrary scale): align the model by its 9 camera centres
    ref = MultiViewDataset(src).cameras()
    aligned = align_to_reference(rec, ref, exclude=LEFT_OUT)
    assert aligned is not None
    # the mapped views themselves differ from the reference by ~1° in rotation (the reference was
    # computed on undistorted images with another principal point): that is the floor for queries
    M, extent, db_rot = aligned
    for q in LEFT_OUT:
        dp, dr = pose_errors(apply_similarity(res.poses[q], M), ref[q]["cam_from_world"])
        print(f"{q}: position {dp:.4f} ({100 * dp / extent:.2f} % of the camera extent), rotation {dr:.2f}° "
              f"(mapped views: median {np.median(db_rot):.2f}°)")
        assert dp < 0.01 * extent
        assert dr < np.median(db_rot) + 0.5 and dr < 2.5

    # covisibility clustering: same matches (reused), one cluster here, same poses
    res2 = localize_sfm_model(qd, tmp_path / "rec", db, tmp_path / "loc",
                              LocalizeOptions(matcher="sift", camera=camera, covisibility_clustering=True),
                              overwrite=True, progress=False)
    for q in LEFT_OUT:
        assert res2.log["queries"][q]["clusters"] and res2.log["queries"][q]["best_cluster"] == 0
        dp, dr = pose_errors(res2.poses[q], res.poses[q])
        assert dp < 0.002 * extent / np.cbrt(np.linalg.det(M[:, :3])) and dr < 0.1
    # the same run from the command line resumes it (nothing re-matched)
    r = subprocess.run([sys.executable, "-m", "fmrt_sfm", "localize", "--queries", str(qd), "--reference",
                        str(tmp_path / "rec"), "--images", str(db), "--matcher", "sift", "--camera", camera,
                        "--covisibility-clustering", "--out", str(tmp_path / "loc"), "--no-progress"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "nothing to do" in r.stderr and "localized 2 / 2 queries" in r.stdout


@pytest.mark.shared
def test_exif_camera_of_a_real_photo(shared_data):
    from fmrt_sfm.localize.pnp import camera_from_exif

    cam = camera_from_exif(shared_data / "eval" / "multiview" / "sceaux" / "100_7100.JPG")
    assert (cam.width, cam.height) == (2832, 2128)
    assert abs(cam.params[0] - 2905.88) / 2905.88 < 0.03  # K.txt's focal length, from EXIF alone


@pytest.mark.slow
@pytest.mark.shared
def test_7scenes_query_sequences_against_the_rgbd_mapping_sequences(shared_data, tmp_path):
    from fmrt_sfm.datasets import rgbd7scenes as S

    root = shared_data / "eval" / "rgbd" / "7scenes_stairs"
    control = "seq-02/frame-000001.color.jpg"  # a mapping frame held out of the database
    mapping = [f for f in S.list_frames(root, "train") if f.name != control]
    queries = S.list_frames(root, "test") + [f for f in S.list_frames(root, "train") if f.name == control]
    frames = []
    for f in mapping:
        d = S.load_frame(root, f)
        frames.append((f.name, f.color, d["depth"], d["K"], d["world_from_cam"]))
    write_rgbd_database(tmp_path / "rgbd", frames, floor="stairs")
    (tmp_path / "queries.txt").write_text("".join(f"{f.name}\n" for f in queries))
    gt = {f.name: S.load_frame(root, f, depth="none")["cam_from_world"] for f in queries}
    write_poses(tmp_path / "gt.txt", gt, labels={n: "control" if n == control else n.split("/")[0] for n in gt})
    K = S.COLOR_K
    camera = f"PINHOLE 640 480 {K[0, 0]} {K[1, 1]} {K[0, 2] + 0.5} {K[1, 2] + 0.5}"
    res = localize_inloc(tmp_path / "rgbd", tmp_path / "loc", LocalizeOptions(matcher="sift", camera=camera),
                         queries=tmp_path / "queries.txt", query_images=root, progress=False)
    rep = evaluate_files(res.poses_path, tmp_path / "gt.txt")
    print(format_accuracy_table(rep, title="7-Scenes stairs, SIFT (% of queries; 7 frames: no accuracy claim)"))
    assert list(rep.splits) == ["control", "seq-01", "seq-04", "all"]
    assert [rep.splits[s]["queries"] for s in rep.splits] == [1, 3, 3, 7]
    assert all(e["status"] in STATUSES for e in res.log["queries"].values())
    # metric conventions (depth → XYZcut, pose files, camera) hold on real data: the control comes back
    assert res.log["queries"][control]["status"] == OK
    dp, dr = rep.per_query[control]["position_error"], rep.per_query[control]["rotation_error"]
    assert dp < 0.05 and dr < 2.0, (dp, dr)
    assert rep.splits["control"]["accuracy"] == [100.0, 100.0, 100.0]
    assert Path(res.poses_path).read_text().startswith("seq-")  # names kept: basenames are not unique
