"""SfM labels for real photos (issue #14): the label command on a rendered scene with exact cameras
(known answer), the ground-truth readers, the real-pair training source and its supervision, the
real-photo validation, and the trunk-only matcher."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch

from fmrt_sfm.datasets.sfm_labels import SceneLabels, gt_cameras, read_index
from fmrt_sfm.sfm.labels import compare_with_gt, label_scenes
from fmrt_sfm.errors import UserError

PHOTOS = Path(__file__).parent / "data" / "photos"


@pytest.fixture(scope="module")
def mv_root(tmp_path_factory):
    """A multi-view root in the train_multiview layout: one rendered room (10 views, 640×480) with
    its true cameras written as Strecha ``.camera`` files in gt/, and a folder without images."""
    from fmrt_sfm.synthetic.generate import generate_colmap

    tmp = tmp_path_factory.mktemp("mv")
    generate_colmap(tmp / "render", seed=1, scene="room", n_views=10, size=(640, 480), photos=str(PHOTOS),
                    n_points=500)
    root = tmp / "root"
    scene = root / "room"
    shutil.copytree(tmp / "render" / "images", scene / "images")
    (root / "not_a_scene").mkdir()
    ref = pycolmap.Reconstruction(str(tmp / "render" / "sparse" / "0"))
    cams = scene / "gt" / "gt_dense_cameras"
    cams.mkdir(parents=True)
    true = {}
    for im in ref.images.values():
        T = np.vstack([np.asarray(im.cam_from_world().matrix()), [0, 0, 0, 1]])
        true[im.name] = T
        K = ref.cameras[im.camera_id].calibration_matrix()
        R, C = T[:3, :3].T, -T[:3, :3].T @ T[:3, 3]  # Strecha stores R = world-from-camera rotation
        rows = [" ".join(f"{v:.10g}" for v in r) for r in K] + ["0 0 0"] + \
               [" ".join(f"{v:.12g}" for v in r) for r in R] + [" ".join(f"{v:.12g}" for v in C), "640 480"]
        (cams / f"{im.name}.camera").write_text("\n".join(rows) + "\n")
    return root, true


@pytest.fixture(scope="module")
def labels(mv_root, tmp_path_factory):
    root, _ = mv_root
    out = tmp_path_factory.mktemp("labels") / "set"
    index = label_scenes(root, out, matcher="sift", progress=False)
    return out, index


def test_gt_readers_read_back_known_cameras(mv_root, tmp_path):
    root, true = mv_root
    gt, kind = gt_cameras(root / "room")
    assert kind == "strecha" and set(gt) == set(true)
    for n in true:
        np.testing.assert_allclose(gt[n], true[n], atol=1e-8)
    # the same cameras as Middlebury *_par.txt (P = K[R|t]) and AliceVision <id>_P.txt (3×4 P)
    for fmt in ("middlebury", "alicevision"):
        scene = tmp_path / fmt
        (scene / "gt").mkdir(parents=True)
        (scene / "images").mkdir()
        K = np.array([[400.0, 0, 240], [0, 400, 180], [0, 0, 1]])
        lines = [str(len(true))]
        for n, T in true.items():
            stem = Path(n).stem
            (scene / "images" / (stem + "._c.jpg" if fmt == "alicevision" else stem + ".jpg")).write_bytes(b"")
            if fmt == "middlebury":
                lines.append(" ".join([stem + ".png"] + [f"{v:.12g}" for v in
                                                         (*K.ravel(), *T[:3, :3].ravel(), *T[:3, 3])]))
            else:
                P = -2.0 * K @ T[:3]  # any scale, even negative
                (scene / "gt" / f"{stem}_P.txt").write_text("\n".join(" ".join(f"{v:.12g}" for v in r) for r in P))
        if fmt == "middlebury":
            (scene / "gt" / "x_par.txt").write_text("\n".join(lines) + "\n")
        gt2, kind2 = gt_cameras(scene)
        assert kind2 == fmt and len(gt2) == len(true)
        for n, T in true.items():
            key = Path(n).stem + ("._c.jpg" if fmt == "alicevision" else ".jpg")
            np.testing.assert_allclose(gt2[key][:3, :3], T[:3, :3], atol=1e-6)
            np.testing.assert_allclose(gt2[key][:3, 3], T[:3, 3], atol=1e-6)


def test_compare_with_gt_is_zero_for_a_similar_copy_and_sees_a_wrong_camera():
    rng = np.random.default_rng(0)
    gt = {}
    for i in range(6):
        R = pycolmap.Rotation3d(rng.normal(size=3) * 0.3).matrix()
        gt[f"{i}.jpg"] = np.vstack([np.c_[R, rng.normal(size=3)], [0, 0, 0, 1]])
    S = np.eye(4)
    S[:3, :3] = 2.0 * pycolmap.Rotation3d(np.array([0.1, 0.2, 0.3])).matrix()
    S[:3, 3] = [1, 2, 3]  # world similarity: cam_from_world' = cam_from_world · S⁻¹ (scaled back)
    moved = {}
    for n, T in gt.items():
        M = T @ np.linalg.inv(S)
        M[:3, :3] *= 2.0
        moved[n] = M
    r = compare_with_gt(moved, gt)
    assert r["centre_err_max_pct"] < 1e-6 and r["rel_pose_auc"] == [100.0, 100.0, 100.0]
    bad = dict(moved)
    bad["0.jpg"] = bad["0.jpg"].copy()
    bad["0.jpg"][:3, :3] = pycolmap.Rotation3d(np.array([0.0, 0.0, 1.0])).matrix() @ bad["0.jpg"][:3, :3]
    assert compare_with_gt(bad, gt)["rel_pose_auc"][0] < 70


@pytest.mark.slow
def test_label_command_writes_a_checked_label_set(labels, mv_root):
    out, index = labels
    root, true = mv_root
    assert index["format"] == "fmrt-sfm-sfm-labels/2" and index["teachers"] == ["sift"]
    assert list(index["scenes"]) == ["room"]  # the folder without images/ is not a scene
    s = index["scenes"]["room"]
    assert s["teacher"] == "sift"
    assert s["images"] == s["images_given"] == 10 and s["pairs"] > 10
    gtc = s["gt_check"]  # SfM vs the true cameras
    assert gtc["kind"] == "strecha" and gtc["centre_err_median_pct"] < 2 and gtc["rel_pose_err_median_deg"] < 3
    assert s["camera_mode"] == "per_image"  # the rendered views have different focal lengths: GT picks per-image cameras
    assert read_index(out) == json.loads((out / "index.json").read_text())
    lab = SceneLabels(out / "room.h5")
    assert len(lab.images) == 10 and len(lab.pairs) == s["pairs"]
    assert np.all(np.isfinite(lab.gt_rel_err)) and np.median(lab.gt_rel_err) < 2
    # every labelled correspondence is one 3D point seen in both images, close to its reprojection
    for m in range(len(lab.pairs)):
        a, b = lab.pairs[m]
        i0, i1 = lab.correspondences(m)
        assert len(i0) == lab.shared[m] >= 16
        np.testing.assert_array_equal(lab.images[a].point3D[i0], lab.images[b].point3D[i1])
        assert np.median(np.linalg.norm(lab.images[a].xy[i0] - lab.images[a].reprojection[i0], axis=1)) < 1.5
    # a re-run reuses everything
    again = label_scenes(root, out, matcher="sift", progress=False)
    assert again["scenes"]["room"]["sha256"] == s["sha256"]


def test_a_label_set_records_each_scenes_teacher_and_takes_a_second_one(tmp_path):
    """Each scene names its teacher, so a set can grow with scenes labelled by another one; the
    committed sets name one for every scene."""
    root = tmp_path / "root"
    (root / "a" / "images").mkdir(parents=True)
    out = tmp_path / "labels"
    out.mkdir()
    (out / "a.h5").write_bytes(b"")  # labelled already: the command keeps it
    (out / "index.json").write_text(json.dumps({"format": "fmrt-sfm-sfm-labels/2", "scenes": {
        "a": {"images": 3, "teacher": "disk+lightglue"}, "b": {"images": 4, "teacher": "sift"}}}))
    index = label_scenes(root, out, matcher="sift", scenes=["a"], progress=False)
    assert "teacher" not in index and index["teachers"] == ["disk+lightglue", "sift"]
    assert index["scenes"]["a"]["teacher"] == "disk+lightglue"
    assert index["scenes"]["b"]["teacher"] == "sift"
    repo = Path(__file__).resolve().parents[1] / "data" / "labels"
    for name in ("train_multiview", "photo_pool"):
        committed = read_index(repo / name)
        assert "teacher" not in committed
        assert committed["teachers"] == sorted({e["teacher"] for e in committed["scenes"].values()})


def test_label_command_refuses_a_root_without_scenes(tmp_path):
    (tmp_path / "x").mkdir()
    with pytest.raises(UserError, match="no scenes"):
        label_scenes(tmp_path, tmp_path / "out", matcher="sift", progress=False)


@pytest.mark.slow
def test_real_pairs_carry_label_warps_that_agree_with_the_true_geometry(labels, mv_root):
    from fmrt_sfm.training.real_pairs import SfMLabelPairs
    from fmrt_sfm.training.supervision import coarse_supervision
    from fmrt_sfm.training.train import collate

    out, _ = labels
    ds = SfMLabelPairs(out, mv_root[0], size=(320, 240), length=16, split="all", min_shared=16, max_angle=30)
    n_gt = 0
    for k in range(6):
        it = ds[k]
        assert it["image0"].shape == (1, 240, 320) and it["w_pt0"].shape == (40 * 30, 2)
        assert it["valid0"].dtype == torch.bool and it["source"] == "sfm_labels"
        lab0 = torch.isfinite(it["w_pt0"]).all(-1)
        assert lab0.any() and not lab0.all()  # sparse: some cells labelled, not all
        spv = coarse_supervision(collate([it]))
        n_gt += int(spv["spv_num_gt"].sum())
        known0 = spv["spv_known0"][0]
        assert known0[spv["spv_i_ids"]].all() and int(known0.sum()) == len(spv["spv_i_ids"])
        assert lab0[spv["spv_i_ids"]].all()  # positives only where a label is
        w = spv["spv_w_pt0"][0, spv["spv_i_ids"]]
        assert torch.isfinite(w).all()
    assert n_gt > 50
    # deterministic in (seed, epoch, index)
    a, b = ds[3], ds[3]
    assert torch.equal(a["image1"], b["image1"]) and torch.allclose(a["w_pt1"], b["w_pt1"], equal_nan=True)


def test_real_pairs_name_the_scenes_that_train_nothing(labels, mv_root, tmp_path, caplog):
    """A scene of the split with no usable pair is named in the log and left out of the draws (it
    still counts in the declared split); with none left the source refuses, naming the folder."""
    import logging

    import h5py

    from fmrt_sfm.training.real_pairs import SfMLabelPairs

    out, _ = labels
    two = tmp_path / "two"
    shutil.copytree(out, two)
    shutil.copy(two / "room.h5", two / "empty.h5")
    with h5py.File(two / "empty.h5", "r+") as f:
        f["pairs"]["shared"][...] = 0  # no pair with enough shared points
    index = json.loads((two / "index.json").read_text())
    index["scenes"]["empty"] = dict(index["scenes"]["room"])
    (two / "index.json").write_text(json.dumps(index))
    with caplog.at_level(logging.INFO, logger="fmrt_sfm"):
        ds = SfMLabelPairs(two, mv_root[0], split="all", min_shared=16)
    assert ds.unused == ["empty"] and len(ds.scenes) == 1 and ds.scene_p.tolist() == [1.0]
    said = [r.getMessage() for r in caplog.records if "train nothing" in r.getMessage()]
    assert len(said) == 1 and said[0].endswith(": empty") and "1 of 2" in said[0]
    with pytest.raises(UserError, match=str(two)):
        SfMLabelPairs(two, mv_root[0], split="all", min_shared=10 ** 9)


def test_label_warps_match_the_exact_depth_warp(labels, mv_root, tmp_path):
    """On the rendered room the label warp of a cell centre (label depth, SfM cameras) and the
    exact warp (true depth, true cameras) land within about a pixel of each other."""
    from fmrt_sfm.training.real_pairs import labelled_cell_warps, similarity

    out, _ = labels
    lab = SceneLabels(out / "room.h5")
    m = int(np.argmax(lab.shared))
    a, b = (int(x) for x in lab.pairs[m])
    i0, i1 = lab.correspondences(m)
    ca = lab.images[a].camera
    s = 320 / ca.width
    A = similarity(np.zeros(2), np.zeros(2), s, 0.0)
    w = labelled_cell_warps(lab, a, b, i0, A, A, (320, 240))
    ok = np.isfinite(w).all(1)
    assert ok.sum() > 20
    # each labelled cell centre should map near the matching observation moved by the same offset
    from fmrt_sfm.model.fmb import coarse_grid

    g = coarse_grid(30, 40).numpy()
    xa = lab.images[a].xy[i0] * s
    xb = lab.images[b].xy[i1] * s
    errs = []
    for c in np.nonzero(ok)[0]:
        k = np.argmin(np.linalg.norm(xa - g[c], axis=1))
        if np.linalg.norm(xa[k] - g[c]) < 1.0:  # the label sits on the centre: the warp is its match
            errs.append(np.linalg.norm(w[c] - xb[k]))
    assert len(errs) >= 3 and np.median(errs) < 1.0


def test_coarse_loss_counts_negatives_only_where_labels_are():
    from fmrt_sfm import get_config
    from fmrt_sfm.training.losses import coarse_loss

    cfg = get_config("tiny")
    n = 6
    log_conf = torch.full((1, n, n), -5.0)
    log_conf[0, 0, 0] = -0.01  # the labelled match, confident
    spv = {"spv_b_ids": torch.tensor([0]), "spv_i_ids": torch.tensor([0]), "spv_j_ids": torch.tensor([0]),
           "spv_known0": torch.zeros(1, n, dtype=torch.bool), "spv_known1": torch.zeros(1, n, dtype=torch.bool)}
    spv["spv_known0"][0, 0] = spv["spv_known1"][0, 0] = True
    mask = torch.ones(1, 2, 3, dtype=torch.bool)
    base = coarse_loss(log_conf, spv, mask, mask, cfg)
    log_conf2 = log_conf.clone()
    log_conf2[0, 3, 4] = -0.01  # a confident match between two unlabelled cells: not penalised
    assert torch.allclose(coarse_loss(log_conf2, spv, mask, mask, cfg), base)
    log_conf3 = log_conf.clone()
    log_conf3[0, 0, 4] = -0.01  # a confident wrong match in a labelled row: penalised
    assert coarse_loss(log_conf3, spv, mask, mask, cfg) > base + 0.3


def test_epipolar_distances_match_lines_drawn_from_the_pose_alone():
    """Known answer: a general rotation and translation, two cameras with different focal lengths
    and principal points. The reference epipolar lines are drawn through the projections of two
    points of each ray into the other view (no essential matrix); the distance of every cell
    pair is the smaller of the two point-to-line distances, true matches lie on their lines, and
    the negatives mask is that distance over the threshold."""
    import cv2

    from fmrt_sfm.training.real_pairs import essential
    from fmrt_sfm.training.supervision import epipolar_distances, epipolar_negatives

    rng = np.random.default_rng(0)
    R = cv2.Rodrigues(np.array([0.10, -0.25, 0.05]))[0]
    t = np.array([0.4, -0.2, 0.9])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t  # cam1_from_cam0
    f0, c0, f1, c1 = 300.0, np.array([160.0, 120.0]), 450.0, np.array([150.0, 130.0])

    def proj(X, f, c):
        return X[:, :2] / X[:, 2:] * f + c

    def hom(r):
        return np.c_[r, np.ones(len(r))]

    def line_through(p, q):  # a²+b² = 1
        ln = np.cross(hom(p), hom(q))
        return ln / np.linalg.norm(ln[:, :2], axis=1, keepdims=True)

    X0 = np.c_[rng.uniform(-1, 1, (40, 2)), rng.uniform(3, 6, 40)]
    p0 = proj(X0, f0, c0)
    p1 = np.r_[proj(X0 @ R.T + t, f1, c1), rng.uniform(0, 320, (30, 2))]  # 40 true matches, 30 random
    r0, r1 = (p0 - c0) / f0, (p1 - c1) / f1
    l1 = line_through(proj(2 * hom(r0) @ R.T + t, f1, c1), proj(8 * hom(r0) @ R.T + t, f1, c1))
    Ri, ti = R.T, -R.T @ t
    l0 = line_through(proj(2 * hom(r1) @ Ri.T + ti, f0, c0), proj(8 * hom(r1) @ Ri.T + ti, f0, c0))
    want = np.minimum(np.abs(hom(p0) @ l0.T), np.abs(l1 @ hom(p1).T))
    data = {"epi_ray0": torch.tensor(r0).float()[None], "epi_ray1": torch.tensor(r1).float()[None],
            "E_0to1": torch.from_numpy(essential(T, X0[:, 2])).float()[None],
            "epi_f0": torch.tensor([f0]), "epi_f1": torch.tensor([f1])}
    d = epipolar_distances(data["epi_ray0"], data["epi_ray1"], data["E_0to1"], data["epi_f0"], data["epi_f1"])[0]
    assert np.abs(np.diag(d[:, :40].double().numpy())).max() < 1e-2
    assert np.allclose(d.double().numpy(), want, atol=1e-2, rtol=1e-4)
    assert want.max() > 50  # the random points are far from their lines: the check has teeth
    assert torch.equal(epipolar_negatives(data, 16.0)[0], d > 16.0)
    # a ray outside the photo (NaN) is never a negative; a baseline far below the depth gives none
    data["epi_ray0"][0, 3] = float("nan")
    assert not epipolar_negatives(data, 16.0)[0, 3].any()
    assert not essential(T, np.array([100.0])).any()
    data["E_0to1"] = torch.zeros(1, 3, 3)
    assert not epipolar_negatives(data, 16.0).any()


def test_real_pairs_carry_epipolar_geometry_their_labels_obey(labels, mv_root):
    """Every labelled coarse match of an augmented real pair lies within a few pixels of its
    epipolar lines, while most cell pairs lie far from them (the negatives the loss may use)."""
    from fmrt_sfm.training.real_pairs import SfMLabelPairs
    from fmrt_sfm.training.supervision import coarse_supervision, epipolar_distances, epipolar_negatives
    from fmrt_sfm.training.train import collate

    out, _ = labels
    ds = SfMLabelPairs(out, mv_root[0], size=(320, 240), length=16, split="all", min_shared=16, max_angle=30)
    gt, share = [], []
    for k in range(6):
        b = collate([ds[k]])
        assert b["epi_ray0"].shape == (1, 40 * 30, 2) and b["E_0to1"].abs().sum() > 0
        spv = coarse_supervision(b)
        d = epipolar_distances(b["epi_ray0"], b["epi_ray1"], b["E_0to1"], b["epi_f0"], b["epi_f1"])
        gt.append(d[spv["spv_b_ids"], spv["spv_i_ids"], spv["spv_j_ids"]])
        neg = epipolar_negatives(b, 16.0)
        assert not neg[spv["spv_b_ids"], spv["spv_i_ids"], spv["spv_j_ids"]].any()
        share.append(neg.float().mean())
        if k == 0:  # the rays' Jacobian predicts the ray 3 px away from a centre
            from fmrt_sfm.training.real_pairs import cell_rays, similarity, unproject

            cam = ds.scenes[0].images[0].camera
            A = similarity(np.array([cam.width / 2, cam.height / 2]), np.array([160.0, 120.0]), 0.6, 0.3)
            ray, jac = cell_rays(cam, A, np.ones((240, 320), bool), (320, 240), jacobian=True)
            cell, u = 17 * 40 + 21, np.array([3.0, -2.0])
            from fmrt_sfm.training.real_pairs import apply, invert

            p = np.array([21.0, 17.0]) * 8 + 4.5 + u
            want = unproject(cam, apply(invert(A), p[None]))[0]
            assert np.abs(ray[cell] + jac[cell] @ u - want).max() < 1e-5
            assert np.abs(jac[cell] @ u).max() > 1e-3
    gt = torch.cat(gt)
    assert len(gt) > 50 and torch.isfinite(gt).all() and gt.max() < 6.0  # cell centres: ≤ a cell's half-diagonal
    assert float(torch.stack(share).mean()) > 0.3


def test_the_epipolar_term_penalises_only_matches_off_the_epipolar_lines():
    """A confident match is penalised when it lies off the pair's epipolar lines — in an unlabelled
    row as in a labelled one — and not when it lies on them; the term is summed over the
    positives' count, so two positives halve it; without the geometry there is no term."""
    import dataclasses

    from fmrt_sfm import get_config
    from fmrt_sfm.training.losses import epipolar_loss
    from fmrt_sfm.training.real_pairs import essential

    cfg = dataclasses.replace(get_config("tiny"), coarse_epipolar_weight=1.0, coarse_epipolar_px=16.0)
    n = 6  # a 2×3 grid of cells; rectified cameras: epipolar lines are rows, and the rows are 48 px apart
    px = torch.tensor([[4.0 + 8 * (i % 3), 4.0 + 48.0 * (i // 3)] for i in range(n)])
    f = torch.tensor([100.0])
    T = np.eye(4)
    T[0, 3] = -1.0

    def spv(pos):
        return {"spv_b_ids": torch.zeros(len(pos), dtype=torch.long), "spv_i_ids": torch.tensor([i for i, _ in pos], dtype=torch.long),
                "spv_j_ids": torch.tensor([j for _, j in pos], dtype=torch.long), "epi_ray0": (px / 100.0)[None],
                "epi_ray1": (px / 100.0)[None], "E_0to1": torch.from_numpy(essential(T, np.array([2.0]))).float()[None],
                "epi_f0": f, "epi_f1": f}

    mask = torch.ones(1, 2, 3, dtype=torch.bool)
    log_conf = torch.full((1, n, n), -30.0)
    log_conf[0, 0, 0] = -0.01
    one = spv([(0, 0)])
    base = epipolar_loss(log_conf, one, mask, mask, cfg)
    assert float(base) < 1e-6
    on_line = log_conf.clone()
    on_line[0, 4, 5] = -0.01  # unlabelled cells of one row: may match
    assert torch.allclose(epipolar_loss(on_line, one, mask, mask, cfg), base)
    for i, j in ((4, 1), (0, 4)):  # off the line: in an unlabelled row, and in the labelled row 0
        off = log_conf.clone().requires_grad_(True)
        with torch.no_grad():
            off[0, i, j] = -0.01
        loss = epipolar_loss(off, one, mask, mask, cfg)
        assert loss > 4.0  # -log(1 - 0.99) ≈ 4.6, over one positive
        loss.backward()
        assert off.grad[0, i, j] > 0  # descent lowers that match's confidence
        two = epipolar_loss(off.detach(), spv([(0, 0), (1, 1)]), mask, mask, cfg)
        assert torch.allclose(two, loss.detach() / 2, rtol=1e-4)
    no_geometry = {k: v for k, v in one.items() if not k.startswith(("epi", "E_"))}
    assert epipolar_loss(log_conf, no_geometry, mask, mask, cfg) is None
    assert float(epipolar_loss(on_line, spv([]), mask, mask, cfg)) == 0.0  # no positives: no term


def test_fine_epipolar_term_is_the_refined_points_distance_to_its_line():
    """Known answer with a general pose and a pinhole view B at 2× (so the rays' Jacobian is
    I / (2f)): a refined point on the epipolar line costs nothing, one moved δ px across it costs
    δ / radius; samples with a GT offset and windows the line does not cross are left out."""
    import cv2

    from fmrt_sfm.training.losses import fine_epipolar_loss
    from fmrt_sfm.training.real_pairs import essential

    R = cv2.Rodrigues(np.array([0.05, 0.2, -0.1]))[0]
    t = np.array([0.6, 0.1, 0.2])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    f, c, s = 150.0, np.array([80.0, 60.0]), 2.0  # view B's network px = 2 × its photo px
    h, w = 15, 20  # coarse grid of a 160×120 view
    grid = np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1).reshape(-1, 2) * 8 + 4.5
    rays = (grid / s - c) / f
    X = np.array([[0.3, -0.2, 4.0]])
    x0 = X[0, :2] / X[0, 2]
    i = int(np.argmin(np.linalg.norm(rays - x0, axis=1)))
    ray0 = rays.copy()
    ray0[i] = x0  # cell i's ray is exactly X's
    line = essential(T, np.array([4.0])) @ np.r_[x0, 1.0]
    line_px = np.r_[line[:2] / (f * s), line[2] - line[:2] @ c / f]  # the line in B's network px
    line_px /= np.linalg.norm(line_px[:2])
    d_cells = np.abs(grid @ line_px[:2] + line_px[2])
    j_near = int(np.argmin(d_cells))  # a window the line crosses
    j_far = int(np.argmax(d_cells))
    foot = grid[j_near] - (grid[j_near] @ line_px[:2] + line_px[2]) * line_px[:2]  # on the line
    radius = 4.0
    data = {"epi_ray0": torch.tensor(ray0).float()[None], "epi_ray1": torch.tensor(rays).float()[None],
            "E_0to1": torch.from_numpy(essential(T, np.array([4.0]))).float()[None],
            "epi_jac1": torch.from_numpy(np.tile(np.eye(2) / (f * s), (h * w, 1, 1))).float()[None]}
    for delta in (0.0, 1.5):
        target = foot + delta * line_px[:2]
        elsewhere = target + 3.0 * line_px[:2]  # 3 px further off: counted, it would move the mean
        expec = torch.tensor(np.stack([(target - grid[j_near]) / radius, (elsewhere - grid[j_near]) / radius,
                                       (target - grid[j_near]) / radius])).float()
        out = {"batch_indexes": torch.zeros(3, dtype=torch.long), "i_ids": torch.tensor([i, i, i]),
               "j_ids": torch.tensor([j_near, j_near, j_far]), "expec_f": expec}
        ok = torch.tensor([False, True, False])  # the second has a GT offset; the third's window is off the line
        got = fine_epipolar_loss(out, data, ok, radius)
        assert abs(float(got) - delta / radius) < 1e-3
    out["j_ids"] = torch.tensor([j_far] * 3)
    assert fine_epipolar_loss(out, data, ok, radius) is None


def test_fmrt_loss_adds_the_epipolar_terms_with_their_weights_and_logs_them_apart():
    """L = L_c + w·L_epi + β·(L_f + w_f·L_f_epi); the parts are logged as loss_epi / loss_f_epi, only
    for batches that carry epipolar geometry; the default weights give the earlier loss."""
    import dataclasses

    import cv2

    from fmrt_sfm import get_config
    from fmrt_sfm.training.losses import coarse_loss, epipolar_loss, fine_epipolar_loss, fine_loss, fmrt_loss
    from fmrt_sfm.training.real_pairs import essential

    g = torch.Generator().manual_seed(0)
    h, w, f = 3, 4, 40.0
    n = h * w
    grid = torch.stack(torch.meshgrid(torch.arange(w), torch.arange(h), indexing="xy"), -1).reshape(-1, 2) * 8 + 4.5
    rays = (grid - torch.tensor([16.0, 12.0])) / f
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cv2.Rodrigues(np.array([0.02, 0.1, 0.0]))[0], np.array([0.5, 0.05, 0.1])
    data = {"image0": torch.zeros(1, 1, 8 * h, 8 * w), "image1": torch.zeros(1, 1, 8 * h, 8 * w),
            "spv_b_ids": torch.tensor([0, 0]), "spv_i_ids": torch.tensor([0, 5]), "spv_j_ids": torch.tensor([1, 5]),
            "spv_w_pt0": torch.full((1, n, 2), float("nan")),
            "epi_ray0": rays[None], "epi_ray1": rays[None], "epi_f0": torch.tensor([f]), "epi_f1": torch.tensor([f]),
            "E_0to1": torch.from_numpy(essential(T, np.array([3.0]))).float()[None],
            "epi_jac1": (torch.eye(2) / f).expand(n, 2, 2)[None]}
    data["spv_w_pt0"][0, 0] = grid[1] + torch.tensor([0.5, -0.3])
    data["spv_w_pt0"][0, 5] = grid[5]
    log_conf = torch.log_softmax(torch.randn(1, n, n, generator=g), -1)
    k = 6
    out = {"log_conf_matrix": log_conf, "conf_matrix": log_conf.exp(), "batch_indexes": torch.zeros(k, dtype=torch.long),
           "i_ids": torch.tensor([0, 5, 2, 3, 7, 9]), "j_ids": torch.tensor([1, 5, 2, 3, 6, 10]),
           "expec_f": torch.rand(k, 2, generator=g) * 2 - 1}
    cfg = dataclasses.replace(get_config("tiny"), coarse_epipolar_weight=0.7, fine_epipolar_weight=1.3,
                              coarse_epipolar_px=6.0)
    res = fmrt_loss(out, data, cfg, 4.0)
    m = torch.ones(1, h, w, dtype=torch.bool)
    lc = coarse_loss(log_conf, data, m, m, cfg)
    le = epipolar_loss(log_conf, data, m, m, cfg)
    fl = fine_loss(out, data, w, 4.0, cfg)
    lfe = fine_epipolar_loss(out, data, fl["fine_ok"], 4.0)
    assert le is not None and lfe is not None and float(le) > 0 and float(lfe) > 0
    want = lc + 0.7 * le + cfg.beta * (fl["loss_f"] + 1.3 * lfe)
    assert torch.allclose(res["loss"], want) and torch.allclose(res["loss_epi"], le)
    assert torch.allclose(res["loss_f_epi"], lfe) and "fine_ok" not in res
    plain = {k: v for k, v in data.items() if not k.startswith(("epi", "E_"))}
    res0 = fmrt_loss(out, plain, cfg, 4.0)
    assert "loss_epi" not in res0 and "loss_f_epi" not in res0
    assert torch.allclose(res0["loss"], lc + cfg.beta * fl["loss_f"])
    assert torch.allclose(fmrt_loss(out, data, get_config("tiny"), 4.0)["loss"], res0["loss"])
    with pytest.raises(ValueError, match="coarse_epipolar_px"):
        dataclasses.replace(cfg, coarse_epipolar_px=0.0)
    with pytest.raises(ValueError, match="≥ 0"):
        dataclasses.replace(cfg, fine_epipolar_weight=-1.0)


def test_a_longer_validation_choice_starts_with_the_shorter_one(labels, mv_root):
    """The fresh validation pairs (docs/training.md: the 96 after the 48) rely on it: the pairs after
    the first N of a longer choice are the ones the N-pair validation never scored."""
    from fmrt_sfm.training.validation import validation_pairs

    out, _ = labels
    long = [p.name for p in validation_pairs(out, mv_root[0], num_pairs=12, split="all", min_shared=16)]
    short = [p.name for p in validation_pairs(out, mv_root[0], num_pairs=5, split="all", min_shared=16)]
    assert len(long) == 12 and long[:5] == short and not set(long[5:]) & set(short)


def test_real_validation_scores_exact_matches_perfectly(labels, mv_root):
    from fmrt_sfm.training.validation import evaluate_pair, summarize, validation_pairs

    out, _ = labels
    pairs = validation_pairs(out, mv_root[0], num_pairs=4, split="all", min_shared=16)
    assert len(pairs) == 4
    recs = []
    for p in pairs:
        i0, i1 = p.labels.correspondences(p.m)
        k0 = p.labels.images[p.a].reprojection[i0]
        k1 = p.labels.images[p.b].reprojection[i1]
        recs.append(evaluate_pair(k0, k1, p))
        assert recs[-1]["err"] < 1.0 and np.median(recs[-1]["epi"]) < 0.05
        shuffled = evaluate_pair(k0, np.random.default_rng(0).permutation(k1), p)
        assert np.median(shuffled["epi"]) > 5
    s = summarize(recs, 1.0)
    assert s["real_auc@5"] > 80 and s["real_epi@1px"] > 0.95 and s["real_pairs"] == 4
    # repeated RANSAC runs: the first is the single-run protocol, the others draw other samples
    rng = np.random.default_rng(1)
    p = pairs[0]
    i0, i1 = p.labels.correspondences(p.m)
    k0 = p.labels.images[p.a].reprojection[i0] + rng.normal(0, 1.0, (len(i0), 2))
    k1 = p.labels.images[p.b].reprojection[i1].copy()
    out_ = rng.random(len(k1)) < 0.4  # 40 % outliers
    k1[out_] = rng.permutation(k1)[out_]
    one = evaluate_pair(k0, k1, p)
    many = evaluate_pair(k0, k1, p, ransac_runs=5)
    assert one["errs"] == [one["err"]] and many["err"] == one["err"] and len(many["errs"]) == 5
    assert len(set(many["errs"])) > 1 and all(np.isfinite(many["errs"]))
    s5 = summarize([many], 1.0)
    from fmrt_sfm.eval.metrics import pose_auc
    assert s5["real_auc@10"] == 100 * pose_auc(many["errs"], (5, 10, 20))["auc@10"]


def test_trunk_mnn_matches_are_mutual_cell_centres(tmp_path):
    from fmrt_sfm import FMRT, get_config, save_weights
    from fmrt_sfm.matchers.registry import get_conf, load_matcher

    torch.manual_seed(0)
    w = save_weights(FMRT(get_config("cpu")), tmp_path / "cpu.pt")
    conf = get_conf("trunk-mnn")
    conf["model"]["weights"] = str(w)
    conf["preprocessing"]["resize_max"] = 320
    m = load_matcher(conf)
    assert m.detector_free
    im = (np.random.default_rng(0).random((240, 320)) * 255).astype(np.uint8)
    f0, f1 = m.extract(m.prepare(im)), m.extract(m.prepare(np.roll(im, 16, axis=1)))
    r = m.match(f0, f1)
    assert r["keypoints0"].shape == r["keypoints1"].shape and len(r["scores"]) == len(r["keypoints0"]) > 100
    assert len(np.unique(r["keypoints0"], axis=0)) == len(r["keypoints0"])  # mutual: one match per cell
    assert len(np.unique(r["keypoints1"], axis=0)) == len(r["keypoints1"])
    assert np.allclose((r["keypoints0"] - 4.5) % 8, 0)  # cell centres (network = original size here)
    shift = r["keypoints1"][:, 0] - r["keypoints0"][:, 0]
    assert np.mean(np.abs(shift - 16) < 1) > 0.5  # the texture moved 16 px: most matches see it
    torch.manual_seed(0)
    tiny = save_weights(FMRT(get_config("tiny")), tmp_path / "tiny.pt")
    if not hasattr(FMRT(get_config("tiny")).backbone, "trunk"):
        conf["model"]["weights"] = str(tiny)
        with pytest.raises(UserError, match="no frozen trunk"):
            load_matcher(conf)


def test_label_set_and_multiview_folder_readers_and_specs(labels, mv_root):
    from fmrt_sfm.datasets.registry import open_dataset
    from fmrt_sfm.datasets.spec import check

    out, _ = labels
    root, _ = mv_root
    assert check("sfm_labels", out, split="all", min_shared=16) == []
    assert check("multiview_folder", root, scenes="room") == []
    ds = open_dataset("sfm_labels", out, images=str(root), split="all", min_shared=16)
    assert len(ds) > 5
    x = ds[0]
    assert x["name0"].startswith("room/images/") and x["image0"].ndim == 3
    # the labelled keypoints satisfy the epipolar geometry of K and T_0to1 (SfM, small distortion)
    from fmrt_sfm.eval.metrics import symmetric_epipolar_distance

    d = symmetric_epipolar_distance(x["meta"]["keypoints0"], x["meta"]["keypoints1"], x["T_0to1"], x["K0"], x["K1"])
    assert np.median(d) < 1e-4
    mv = open_dataset("multiview_folder", root, scenes="room")
    assert len(mv) == 45 and mv.names()[0][0].startswith("room/images/")
    with pytest.raises(UserError, match="split must be"):
        open_dataset("sfm_labels", out, split="test")


def test_gt_for_rotated_images_is_rolled_back_to_the_stored_frame(mv_root):
    from fmrt_sfm.datasets.sfm_labels import relative_pose_errors, roll_gt_to_images

    _, true = mv_root
    Rz = np.eye(4)
    Rz[:2, :2] = [[0, 1], [-1, 0]]  # GT given for images rotated by −90° about the optical axis
    gt = {n: Rz @ T for n, T in true.items()}
    assert np.median(list(relative_pose_errors(true, gt).values())) > 5
    rolled, k = roll_gt_to_images(true, gt)
    assert k == 1 and max(relative_pose_errors(true, rolled).values()) < 1e-4  # degrees (arccos round-off)
    assert roll_gt_to_images(true, true)[1] == 0


def test_a_second_label_set_is_a_second_source_and_the_card_lists_both(labels, mv_root):
    """``sources`` takes a further label set as ``sfm_labels:TAG`` (e.g. the photo pool's scenes
    beside train_multiview): both feed the mixture, the weight card's split names the scenes of
    both, and an unknown kind names the KIND:TAG form."""
    from fmrt_sfm.training.sources import build_sources
    from fmrt_sfm.training.train import TrainConfig, declared_split

    out, _ = labels
    root = str(mv_root[0])
    spec = {"labels": str(out), "images": root, "split": "all", "weight": 1.0}
    cfg = TrainConfig.from_dict(dict(sources={"sfm_labels": spec, "sfm_labels:pool": dict(spec, scenes=["room"])},
                                     size=[160, 120], epoch_steps=2, batch_size=1))
    ds = build_sources(cfg)
    assert len(ds.datasets) == 2 and all(type(d).__name__ == "SfMLabelPairs" for d in ds.datasets)
    assert ds[0]["source"] == "sfm_labels"
    split = declared_split(cfg)
    assert split["train"] == ["room", "room"] and [r["train"] for r in split["label_sets"]] == [["room"], ["room"]]
    gone = dict(spec, labels=str(out.parent / "missing"))
    card = declared_split(TrainConfig.from_dict(dict(sources={"sfm_labels": spec, "sfm_labels:gone": gone})))
    assert card["train"] == ["room"] and "error" in card["label_sets"][1]  # a set it could not read is named
    with pytest.raises(KeyError, match="KIND:TAG"):
        build_sources(TrainConfig.from_dict(dict(sources={"sfm_label:x": spec}, size=[160, 120])))


def test_paper_gpu_recipe_trains_on_real_label_sets(labels, mv_root, tmp_path):
    """The GPU script (pipelines/train_paper_gpu.py, --smoke on CPU) takes label sets as real
    sources beside its synthetic ones, and refuses a malformed --real, a share outside (0, 1) and
    a --val-real without validation scenes, each in one line."""
    from pipelines import train_paper_gpu

    out, _ = labels
    run = tmp_path / "run"
    spec = f"{out}={mv_root[0]}"
    train_paper_gpu.main(["--out", str(run), "--smoke", "--photos", str(PHOTOS),
                          "--real", spec, "--real", spec, "--real-weight", "0.6"])
    cfg = json.loads((run / "train_config.json").read_text())
    w = {k: v["weight"] for k, v in cfg["sources"].items()}
    assert w == pytest.approx({"homographic": 0.2, "rendered": 0.2, "sfm_labels": 0.3, "sfm_labels:1": 0.3})
    card = json.loads((run / "fmrt_paper.pt.json").read_text())
    assert card["card"]["split"]["train"] == ["room", "room"]  # each label set's scenes, in the declared split
    with pytest.raises(SystemExit, match="expected LABELS=IMAGES"):
        train_paper_gpu.main(["--out", str(run), "--smoke", "--real", str(out)])
    with pytest.raises(SystemExit, match="expected a share"):
        train_paper_gpu.main(["--out", str(run), "--smoke", "--real", spec, "--real-weight", "1.5"])
    with pytest.raises(SystemExit, match="none of the declared validation scenes"):
        train_paper_gpu.main(["--out", str(run), "--smoke", "--val-real", spec])
