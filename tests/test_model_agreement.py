"""Scoring a reconstruction against reference cameras (fmrt_sfm.eval.model_agreement, ``fmrt-sfm
compare``): known answers on a synthetic scene, with real pycolmap models, a real database and real
verification; the command on a real SIFT reconstruction of a rendered room against its true cameras."""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from fmrt_sfm.cli import main
from fmrt_sfm.eval.model_agreement import camera_agreement, model_poses, verified_pair_errors
from fmrt_sfm.localize import reference_model_from_poses
from fmrt_sfm.sfm import colmap as C

PHOTOS = Path(__file__).resolve().parent / "data" / "photos"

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


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """A rendered room of 10 views with its ground-truth COLMAP model (sparse/0), and a real SIFT
    reconstruction of its images (one mapping thread)."""
    from fmrt_sfm.sfm.reconstruct import ReconstructOptions, reconstruct
    from fmrt_sfm.synthetic.generate import generate_colmap

    root = tmp_path_factory.mktemp("room")
    generate_colmap(root / "scene", seed=1, scene="room", n_views=10, size=(640, 480), photos=str(PHOTOS),
                    n_points=2000)
    s = reconstruct(root / "scene" / "images", root / "rec", ReconstructOptions(matcher="sift", mapping_threads=1),
                    progress=False)
    assert s["images_registered"] == 10
    return root / "scene" / "sparse" / "0", root / "rec", s


def _cameras(rec):
    """name → (camera, cam_from_world) of every posed image: what reference_model_from_poses writes."""
    poses = model_poses(rec)
    return {im.name: (rec.cameras[im.camera_id], poses[im.name]) for im in rec.images.values() if im.has_pose}


def _compare(capsys, *argv):
    rc = main(["compare", *map(str, argv)])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.slow
def test_compare_scores_a_sift_model_against_the_true_cameras(room, tmp_path, capsys):
    gt, rec, s = room
    # a reconstruct output folder stands for its model/; --json is strict JSON
    rc, text, _ = _compare(capsys, rec, "--reference", gt, "--database", rec / "database.db",
                           "--json", tmp_path / "a.json")
    assert rc == 0 and "10/10 reference images registered" in text
    res = json.loads((tmp_path / "a.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    assert (res["registered"], res["images"], res["unregistered"]) == (10, 10, [])
    assert res["auc@5"] > 60 and max(res["per_image"].values()) < 2.0  # SIFT on exact renders: near the truth
    # every verified pair is scored against its true relative pose: the well-supported ones are right
    pairs = res["verified_pairs"]
    assert 30 <= len(pairs) <= s["verified_pairs"] and all(p["error"] is not None for p in pairs)
    assert all(p["error"] < 2 for p in pairs if p["inliers"] >= 400) and sum(p["inliers"] >= 400 for p in pairs) >= 5
    wrong = [p for p in pairs if p["error"] > 10]
    assert res["wrong_pairs"] == len(wrong) and f"with a wrong geometry (> 10°): {len(wrong)}," in text
    for p in wrong:  # each listed, a planar one marked as such
        planar = p["config"] in ("PLANAR", "PANORAMIC", "PLANAR_OR_PANORAMIC")
        line = next(ln for ln in text.splitlines() if ln.startswith(f"  {p['pair'][0]} – {p['pair'][1]}: "))
        assert ("planar" in line) == planar
    rc, text, _ = _compare(capsys, rec / "model", "--reference", rec)
    assert rc == 0 and "pose AUC@5/10/20: 100.0 / 100.0 / 100.0" in text  # a model against itself


@pytest.mark.slow
def test_compare_names_the_turned_camera_and_the_missing_one(room, tmp_path, capsys):
    cams = _cameras(pycolmap.Reconstruction(str(room[0])))
    names = sorted(cams)
    turned, missing = names[2], names[-1]
    ref = {}
    for name, (cam, T) in cams.items():
        if name == turned:  # the reference's camera turned by 30° about its own x axis
            T = T.copy()
            T[:3, :4] = _rot([1, 0, 0], 30) @ T[:3, :4]
        ref[name] = (cam, T)
    reference_model_from_poses(tmp_path / "ref", ref)
    reference_model_from_poses(tmp_path / "model", {n: c for n, c in cams.items() if n != missing})
    rc, text, _ = _compare(capsys, tmp_path / "model", "--reference", tmp_path / "ref", "--json", tmp_path / "r.json")
    assert rc == 0 and "9/10 reference images registered" in text
    rows = {ln.split()[0]: ln.split()[1:] for ln in text.splitlines() if ln.split() and ln.split()[0] in cams}
    assert set(rows) == set(names)
    assert rows[missing][0] == "no" and rows[turned][0] == "yes" and float(rows[turned][1]) > 25
    assert all(float(r[1]) < 0.01 for n, r in rows.items() if n not in (turned, missing))
    res = json.loads((tmp_path / "r.json").read_text())
    assert res["unregistered"] == [missing] and res["per_image"][missing] is None
    assert abs(res["auc@20"] - 100 * 28 / 45) < 0.1  # 17 of the 45 pairs hold the turned or the missing camera


@pytest.mark.slow  # its fixture builds a model (10-20 s)
def test_compare_refuses_bad_input_in_one_line_before_writing(room, tmp_path, capfd):
    gt, rec, _ = room
    model = rec / "model"
    (tmp_path / "empty").mkdir()
    trunc = tmp_path / "truncated"
    shutil.copytree(model, trunc)
    data = (trunc / "images.bin").read_bytes()
    (trunc / "images.bin").write_bytes(data[:len(data) // 2])
    (tmp_path / "not.db").write_text("not a database\n")
    cams = _cameras(pycolmap.Reconstruction(str(gt)))
    reference_model_from_poses(tmp_path / "one", dict(list(cams.items())[:1]))
    renamed = tmp_path / "renamed"
    reference_model_from_poses(renamed, {f"other_{n}": c for n, c in cams.items()})
    cases = [([tmp_path / "nope", "--reference", model], f"{tmp_path / 'nope'}: model folder not found"),
             ([model, "--reference", tmp_path / "empty"], f"{tmp_path / 'empty'}: no COLMAP model"),
             ([trunc, "--reference", model], f"{trunc}/images.bin: damaged COLMAP model file"),
             ([model, "--reference", tmp_path / "one"], "the reference has 1 posed image(s); at least 2 are needed"),
             ([model, "--reference", renamed], f"is in {renamed}; compare models of the same photos"),
             ([model, "--reference", model, "--database", tmp_path / "no.db"],
              f"{tmp_path / 'no.db'}: database not found"),
             ([model, "--reference", model, "--database", tmp_path / "not.db"],
              f"{tmp_path / 'not.db'}: not an SQLite file"),
             ([model, "--reference", model, "--bad", "-1"], "--bad"),
             ([model, "--reference", model, "--json", tmp_path], f"{tmp_path}: is a folder")]
    for argv, says in cases:
        argv = [str(a) for a in argv]
        report = [] if "--json" in argv else ["--json", str(tmp_path / "x.json")]
        try:
            rc = main(["compare", *argv, *report])
        except SystemExit as e:  # argparse's usage errors
            rc = e.code
        out, err = capfd.readouterr()  # file-descriptor level: pycolmap's own log lines would show here
        assert rc == 2, (argv, out, err)
        assert says in err and len(err.strip().splitlines()) == 1, (argv, err)
        assert not (tmp_path / "x.json").exists()
    assert not (tmp_path / "no.db").exists()  # a missing database is not created
