"""evaluate-poses against hand-computed errors: rotation and camera-centre conventions, misses,
splits, thresholds, file format errors and the CLI."""
from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pycolmap
import pytest

from fmrt_sfm.errors import UserError
from fmrt_sfm.localize.poses import (Pose, apply_similarity, evaluate_files, evaluate_poses, format_accuracy_table,
                                     parse_thresholds, pose_errors, qvec_to_rotmat, read_poses, rotmat_to_qvec,
                                     write_poses)


def Rz(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def Rx(deg):
    a = math.radians(deg)
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def pose_from_centre(R, c):
    """cam_from_world with rotation R and camera centre c: t = −R·c."""
    return Pose(np.asarray(R, float), -np.asarray(R, float) @ np.asarray(c, float))


# a.jpg: same rotation, centre 0.3 m away           -> (0.3 m, 0°)
# b.jpg: 5° more about z, centre 0.2 m away         -> (0.2 m, 5°)
# c.jpg: same t but rotated 180° about x            -> c = −Rᵀt differs: |(0, 4, 6)| = √52 m, 180°
# d.jpg: no prediction                              -> miss (∞)
# f.jpg: same centre, 12° about z                    -> (0 m, 12°): outside 10°
GT = {
    "a.jpg": (Pose(np.eye(3), np.zeros(3)), "DUC1"),
    "b.jpg": (Pose(Rz(90), np.array([1.0, 0, 0])), "DUC1"),  # centre −Rᵀt = (0, 1, 0)
    "c.jpg": (Pose(np.eye(3), np.array([1.0, 2, 3])), "DUC2"),  # centre (−1, −2, −3)
    "d.jpg": (Pose(np.eye(3), np.zeros(3)), "DUC2"),
    "f.jpg": (Pose(np.eye(3), np.zeros(3)), "DUC2"),
}
PRED = {
    "a.jpg": Pose(np.eye(3), np.array([0, 0, -0.3])),  # centre (0, 0, 0.3)
    "b.jpg": pose_from_centre(Rz(95), [0, 1, 0.2]),
    "c.jpg": Pose(Rx(180), np.array([1.0, 2, 3])),  # centre −Rx(180)ᵀ(1,2,3) = (−1, 2, 3)
    "f.jpg": pose_from_centre(Rz(12), [0, 0, 0]),
    "e.jpg": Pose(np.eye(3), np.zeros(3)),  # not in the ground truth
}
EXPECTED = {"a.jpg": (0.3, 0.0), "b.jpg": (0.2, 5.0), "c.jpg": (math.sqrt(52), 180.0), "f.jpg": (0.0, 12.0)}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_pose_errors_are_centre_distance_and_relative_rotation_angle(name):
    dp, dr = pose_errors(PRED[name], GT[name][0])
    assert dp == pytest.approx(EXPECTED[name][0], abs=1e-9)
    assert dr == pytest.approx(EXPECTED[name][1], abs=1e-5)


def test_centre_is_minus_R_transpose_t():
    p = Pose(Rz(90), np.array([1.0, 0, 0]))
    np.testing.assert_allclose(p.centre, [0, 1, 0], atol=1e-12)
    # and it is what pycolmap calls the projection centre
    rig = pycolmap.Rigid3d(np.hstack([p.R, p.t[:, None]]))
    np.testing.assert_allclose(rig.inverse().translation, p.centre, atol=1e-12)


def test_quaternions_round_trip_and_agree_with_pycolmap():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q *= np.sign(q[0])
        R = qvec_to_rotmat(q)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(rotmat_to_qvec(R), q, atol=1e-9)
        xyzw = np.asarray(pycolmap.Rotation3d(R).quat)  # pycolmap stores x, y, z, w
        np.testing.assert_allclose(np.abs(np.r_[xyzw[3], xyzw[:3]] @ q), 1.0, atol=1e-9)
    # 90° about z, written by hand as w, x, y, z
    np.testing.assert_allclose(qvec_to_rotmat([math.sqrt(0.5), 0, 0, math.sqrt(0.5)]), Rz(90), atol=1e-12)


def test_accuracy_table_by_split_with_misses_as_infinite_errors():
    gt = {k: v[0] for k, v in GT.items()}
    labels = {k: v[1] for k, v in GT.items()}
    rep = evaluate_poses(PRED, gt, labels=labels)
    assert list(rep.splits) == ["DUC1", "DUC2", "all"]
    d1, d2, al = rep.splits["DUC1"], rep.splits["DUC2"], rep.splits["all"]
    assert (d1["queries"], d1["localized"]) == (2, 2) and (d2["queries"], d2["localized"]) == (3, 2)
    assert d1["accuracy"] == pytest.approx([50.0, 100.0, 100.0])
    assert d2["accuracy"] == pytest.approx([0.0, 0.0, 0.0])
    assert al["accuracy"] == pytest.approx([20.0, 40.0, 40.0])
    assert d1["median_position_error"] == pytest.approx(0.25) and d1["median_rotation_error"] == pytest.approx(2.5)
    # DUC2 positions: √52, ∞ (miss), 0 → median √52; rotations 180, ∞, 12 → 180
    assert d2["median_position_error"] == pytest.approx(math.sqrt(52))
    assert d2["median_rotation_error"] == pytest.approx(180)
    assert al["median_position_error"] == pytest.approx(0.3) and al["median_rotation_error"] == pytest.approx(12.0)
    assert rep.per_query["d.jpg"]["localized"] is False and math.isinf(rep.per_query["d.jpg"]["position_error"])
    assert rep.unmatched_predictions == ["e.jpg"]
    # the 12° query passes a 15° threshold only
    rep15 = evaluate_poses(PRED, gt, thresholds=[(0.25, 15)], labels=labels)
    assert rep15.splits["DUC2"]["accuracy"] == pytest.approx([100 / 3])
    table = format_accuracy_table(rep)
    lines = table.splitlines()
    assert "(0.25m, 10°)" in lines[0] and "(1m, 10°)" in lines[0]
    duc1 = lines[2].split()
    assert duc1[:6] == ["DUC1", "2", "2", "50.0", "100.0", "100.0"]
    assert lines[3].split() == ["DUC2", "3", "2", "0.0", "0.0", "0.0", "7.211", "m", "180.00°"]
    assert lines[4].split() == ["all", "5", "4", "20.0", "40.0", "40.0", "0.300", "m", "12.00°"]
    assert "1 predicted name(s) not in the ground truth" in lines[-1]


def test_files_round_trip_and_evaluate_by_basename(tmp_path):
    gt_path = write_poses(tmp_path / "gt.txt", {f"query/iphone7/{k}": v[0] for k, v in GT.items()},
                          labels={f"query/iphone7/{k}": v[1] for k, v in GT.items()})
    pred_path = write_poses(tmp_path / "pred.txt", PRED)
    poses, labels = read_poses(gt_path, with_labels=True)
    assert labels["query/iphone7/c.jpg"] == "DUC2"
    for k, v in GT.items():
        np.testing.assert_allclose(poses[f"query/iphone7/{k}"].matrix, v[0].matrix, atol=1e-12)
    line = (tmp_path / "pred.txt").read_text().splitlines()[0].split()
    assert line[0] == "a.jpg" and len(line) == 8 and [float(x) for x in line[1:5]] == [1.0, 0.0, 0.0, 0.0]
    rep = evaluate_files(pred_path, gt_path)  # pred names are basenames of the GT names
    assert rep.splits["DUC1"]["accuracy"] == pytest.approx([50.0, 100.0, 100.0])
    assert rep.per_query["query/iphone7/b.jpg"]["prediction"] == "b.jpg"
    rep = evaluate_files(pred_path, gt_path, split="none")
    assert list(rep.splits) == ["all"]


def test_split_by_folder_and_by_file(tmp_path):
    gt = {"seq-01/f0.jpg": Pose(np.eye(3), np.zeros(3)), "seq-04/f0.jpg": Pose(np.eye(3), np.zeros(3))}
    pred = {"seq-01/f0.jpg": Pose(np.eye(3), np.array([0, 0, 0.1]))}
    write_poses(tmp_path / "gt.txt", gt)
    write_poses(tmp_path / "pred.txt", pred)
    rep = evaluate_files(tmp_path / "pred.txt", tmp_path / "gt.txt", split="dir")
    assert rep.splits["seq-01"]["accuracy"] == [100.0] * 3 and rep.splits["seq-04"]["accuracy"] == [0.0] * 3
    (tmp_path / "splits.txt").write_text("seq-01/f0.jpg A\nseq-04/f0.jpg B\n")
    rep = evaluate_files(tmp_path / "pred.txt", tmp_path / "gt.txt", split=str(tmp_path / "splits.txt"))
    assert list(rep.splits) == ["A", "B", "all"] and rep.splits["all"]["accuracy"] == [50.0] * 3


def test_bad_files_and_arguments_are_one_clear_error(tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text("a.jpg 1 0 0 0 0 0\n")
    with pytest.raises(UserError, match=r"bad.txt:1: expected 'name qw qx qy qz tx ty tz"):
        read_poses(bad)
    bad.write_text("a.jpg 2 0 0 0 0 0 0\n")
    with pytest.raises(UserError, match=r"bad.txt:1: the quaternion must be finite and of unit norm"):
        read_poses(bad)
    bad.write_text("a.jpg 1 0 0 0 0 0 0\na.jpg 1 0 0 0 0 0 0\n")
    with pytest.raises(UserError, match=r"bad.txt:2: second pose"):
        read_poses(bad)
    with pytest.raises(UserError, match="not found"):
        read_poses(tmp_path / "nope.txt")
    write_poses(tmp_path / "gt.txt", {"x.jpg": Pose(np.eye(3), np.zeros(3))})
    write_poses(tmp_path / "pred.txt", {"y.jpg": Pose(np.eye(3), np.zeros(3))})
    with pytest.raises(UserError, match=r"none of its 1 query names .* is in"):
        evaluate_files(tmp_path / "pred.txt", tmp_path / "gt.txt")
    with pytest.raises(UserError, match="METRES,DEGREES"):
        parse_thresholds(["0.25"])
    assert parse_thresholds(["0.1,1", "2,5"]) == ((0.1, 1.0), (2.0, 5.0))
    assert parse_thresholds(None) == ((0.25, 10.0), (0.5, 10.0), (1.0, 10.0))


@pytest.mark.slow
def test_cli_prints_the_table_and_reports_errors_in_one_line(tmp_path):
    gt = {k: v[0] for k, v in GT.items()}
    write_poses(tmp_path / "gt.txt", gt, labels={k: v[1] for k, v in GT.items()})
    write_poses(tmp_path / "pred.txt", PRED)
    r = subprocess.run([sys.executable, "-m", "fmrt_sfm", "evaluate-poses", "--pred", str(tmp_path / "pred.txt"),
                        "--gt", str(tmp_path / "gt.txt"), "--thresholds", "0.25,10", "1,10",
                        "--json", str(tmp_path / "acc.json")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rows = {ln.split()[0]: ln.split() for ln in r.stdout.splitlines() if ln.split() and ln.split()[0] in
            ("DUC1", "DUC2", "all")}
    assert rows["DUC1"][3:5] == ["50.0", "100.0"] and rows["all"][3:5] == ["20.0", "40.0"]
    import json

    acc = json.loads((tmp_path / "acc.json").read_text())
    assert acc["per_query"]["d.jpg"]["position_error"] is None and acc["thresholds"] == [[0.25, 10.0], [1.0, 10.0]]
    (tmp_path / "bad.txt").write_text("a.jpg one 0 0 0 0 0 0\n")
    r = subprocess.run([sys.executable, "-m", "fmrt_sfm", "evaluate-poses", "--pred", str(tmp_path / "bad.txt"),
                        "--gt", str(tmp_path / "gt.txt")], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("fmrt-sfm evaluate-poses: error: ")
    assert "bad.txt:1: non-numeric pose field" in r.stderr


def test_similarity_alignment_maps_centres_and_keeps_relative_rotation():
    R_s, s, t_s = Rz(30), 2.0, np.array([1.0, -1, 0.5])
    M = np.hstack([s * R_s, t_s[:, None]])
    p = pose_from_centre(Rx(20), [0.5, 0.2, -1])
    q = apply_similarity(p, M)
    np.testing.assert_allclose(q.centre, s * R_s @ p.centre + t_s, atol=1e-12)
    np.testing.assert_allclose(q.R, Rx(20) @ R_s.T, atol=1e-12)
    # a world point seen by p is seen by q at the same bearing, at s times the depth
    X = np.array([0.3, 0.1, 2.0])
    np.testing.assert_allclose(q.R @ (s * R_s @ X + t_s) + q.t, s * (p.R @ X + p.t), atol=1e-12)
