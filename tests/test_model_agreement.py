"""Scoring a reconstruction against reference cameras (fmrt_sfm.eval.model_agreement): known
answers on a synthetic scene, with real pycolmap models, a real database and real verification."""

import cv2
import numpy as np
import pycolmap
import pytest

from fmrt_sfm.eval.model_agreement import camera_agreement, model_poses, verified_pair_errors
from fmrt_sfm.sfm import colmap as C

W, H, F = 640, 480, 500.0
K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])


def _rot(axis, deg):
    return cv2.Rodrigues(np.asarray(axis, float) * np.radians(deg) / np.linalg.norm(axis))[0]


def _pose(R, c):
    """cam_from_world of a camera with rotation R (world→cam) centred at c."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ np.asarray(c, float)
    return T


# four cameras on an arc, all looking at the origin from about 6 units
POSES = {f"im{i}.png": _pose(_rot([0, 1, 0], a), _rot([0, 1, 0], a).T @ np.array([0, 0, -6.0]))
         for i, a in enumerate((-20, -7, 6, 18), start=1)}


def _reconstruction(poses):
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_PINHOLE", width=W, height=H,
                                                    params=[F, W / 2, H / 2], camera_id=1))
    for i, (name, T) in enumerate(sorted(poses.items()), start=1):
        img = pycolmap.Image(name=name, points2D=pycolmap.Point2DList(), camera_id=1, image_id=i)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(T[:3]))
    return rec


def _similar(poses, s=2.5):
    """The same cameras in another world frame: rotated, shifted and scaled by s."""
    G = np.eye(4)
    G[:3, :3], G[:3, 3] = _rot([1, 2, 3], 40), [3.0, -1.0, 7.0]
    out = {}
    for n, T in poses.items():
        Ts = T.copy()
        Ts[:3, 3] *= s
        out[n] = Ts @ np.linalg.inv(G)
    return out


def test_a_model_in_another_world_frame_agrees_fully(tmp_path):
    ref = _reconstruction(POSES)
    ref.write(str(tmp_path))  # a model folder, as the CLI passes it
    res = camera_agreement(_similar(POSES), tmp_path)
    assert res["registered"] == res["images"] == 4
    assert res["auc@5"] > 99.0 and res["auc@20"] > 99.9
    assert max(res["per_image"].values()) < 0.05
    assert set(model_poses(ref)) == set(POSES)


def test_a_misplaced_camera_is_named_and_a_missing_one_counts_as_failure():
    model = _similar(POSES)
    T = model["im3.png"]
    T[:3, :3] = _rot([1, 0, 0], 30) @ T[:3, :3]  # turned by 30° about its own x axis
    res = camera_agreement(model, POSES)
    worst = max(res["per_image"], key=res["per_image"].get)
    assert worst == "im3.png" and res["per_image"]["im3.png"] > 25
    assert 40 < res["auc@20"] < 60  # 3 of 6 pairs hold im3
    del model["im3.png"]
    res = camera_agreement(model, POSES)
    assert res["registered"] == 3 and res["per_image"]["im3.png"] == float("inf")
    assert 40 < res["auc@20"] < 60
    with pytest.raises(ValueError, match="at least 2"):
        camera_agreement(model, {"im1.png": POSES["im1.png"]})


def _project(T, X):
    x = (K @ (T[:3, :3] @ X.T + T[:3, 3:4])).T
    return x[:, :2] / x[:, 2:]


def _synthetic_database(tmp_path, cams, pairs, seed, n_points):
    """A COLMAP database of black W×H images whose keypoints are the projections (0.3 px noise) of
    random points by ``cams`` (name → cam_from_world), matched one-to-one on ``pairs``.
    Returns (database, image folder, number of matches per pair)."""
    rng = np.random.default_rng(seed)
    X = rng.uniform([-2, -1.5, -1.5], [2, 1.5, 1.5], (n_points, 3))
    kp = {n: _project(T, X) for n, T in cams.items()}
    keep = np.all([(k[:, 0] > 0) & (k[:, 0] < W) & (k[:, 1] > 0) & (k[:, 1] < H) for k in kp.values()], axis=0)
    kp = {n: k[keep] + rng.normal(0, 0.3, k[keep].shape) for n, k in kp.items()}
    images = tmp_path / "images"
    images.mkdir()
    for n in kp:
        cv2.imwrite(str(images / n), np.zeros((H, W, 3), np.uint8))
    db = tmp_path / "database.db"
    ids = C.create_database(db, images, sorted(kp), camera_mode="single")
    C.import_features(db, ids, lambda n: kp[n] - 0.5)  # hloc convention in, COLMAP's out
    idx = np.arange(int(keep.sum()))
    C.import_matches(db, ids, pairs, lambda a, b: np.stack([idx, idx], 1))
    return db, images, len(idx)


def test_verified_pairs_with_a_wrong_geometry_are_found(tmp_path):
    """Pair im1–im2 is matched right; im1–im3's matches follow a camera 25° off the true im3: they
    are geometrically consistent, so verification keeps them, and only the reference exposes them."""
    wrong3 = _pose(_rot([0, 1, 0], 31) @ POSES["im3.png"][:3, :3],
                   np.linalg.inv(POSES["im3.png"])[:3, 3] + [1.5, 0, 0])
    pairs = [("im1.png", "im2.png"), ("im1.png", "im3.png")]
    db, _, n = _synthetic_database(tmp_path, {"im1.png": POSES["im1.png"], "im2.png": POSES["im2.png"],
                                              "im3.png": wrong3}, pairs, seed=0, n_points=300)
    assert C.verify(db, pairs) == 2
    res = {r["pair"]: r for r in verified_pair_errors(db, _reconstruction(POSES))}
    assert set(res) == set(pairs)
    assert res[pairs[0]]["error"] < 2.0 and res[pairs[0]]["inliers"] > 0.9 * n
    assert res[pairs[1]]["error"] > 10.0


def test_a_reference_of_other_image_sizes_is_refused(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    for n in ("im1.png", "im2.png"):
        cv2.imwrite(str(images / n), np.zeros((H // 2, W // 2, 3), np.uint8))
    db = tmp_path / "database.db"
    ids = C.create_database(db, images, ["im1.png", "im2.png"], camera_mode="single")
    rng = np.random.default_rng(1)
    X = rng.uniform([-2, -1.5, -1.5], [2, 1.5, 1.5], (200, 3))
    kp = {n: _project(POSES[n], X) / 2 for n in ("im1.png", "im2.png")}
    C.import_features(db, ids, lambda n: kp[n])
    C.import_matches(db, ids, [("im1.png", "im2.png")], lambda a, b: np.stack([np.arange(200)] * 2, 1))
    assert C.verify(db, [("im1.png", "im2.png")]) == 1
    with pytest.raises(ValueError, match="im1.png is 320×240 in the database but 640×480 in the reference"):
        verified_pair_errors(db, _reconstruction(POSES))


def test_cli_prints_the_agreement_and_the_wrong_pairs(tmp_path, capsys):
    from pipelines.model_agreement import main

    (tmp_path / "ref").mkdir()
    (tmp_path / "model").mkdir()
    _reconstruction(POSES).write(str(tmp_path / "ref"))
    _reconstruction(_similar(POSES)).write(str(tmp_path / "model"))
    assert main(["--model", str(tmp_path / "model"), "--reference", str(tmp_path / "ref"),
                 "--json", str(tmp_path / "a.json")]) == 0
    out = capsys.readouterr().out
    assert "4/4 reference images registered" in out and "AUC@5/10/20 10" in out
    assert (tmp_path / "a.json").is_file()
    assert main(["--model", str(tmp_path / "nope"), "--reference", str(tmp_path / "ref")]) == 2
    assert "is not a COLMAP model folder" in capsys.readouterr().err


def test_mapping_variants_rebuild_a_synthetic_scene_and_refuse_bad_input(tmp_path, capsys):
    """pipelines/mapping_variants.py on a 4-view synthetic database: re-verified and mapped, the
    cameras come back (AUC@10 near 100 against the true ones); bad arguments get one error line."""
    from pipelines.mapping_variants import main

    names = sorted(POSES)
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    db, images, _ = _synthetic_database(tmp_path, POSES, pairs, seed=2, n_points=400)
    with pycolmap.Database.open(db) as d:  # the true focal length as the prior, as EXIF would give
        for cam in d.read_all_cameras():
            cam.params = [F, W / 2, H / 2, 0.0]
            d.update_camera(cam)
    ref = tmp_path / "ref"
    ref.mkdir()
    _reconstruction(POSES).write(str(ref))
    assert main(["--database", str(db), "--images", str(images), "--reference", str(ref),
                 "--variants", "incremental", "--seeds", "0"]) == 0
    line = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("incremental")][0]
    reg, aucs = line.split()[1], line.split()[2].split("/")
    assert reg == "4/4" and float(aucs[1]) > 95
    with pytest.raises(SystemExit):
        main(["--database", str(tmp_path / "nope.db"), "--images", str(images), "--reference", str(ref)])
    assert "nope.db: database not found" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--database", str(db), "--images", str(images), "--reference", str(ref), "--variants", "magic"])
    assert "unknown variant 'magic'" in capsys.readouterr().err
