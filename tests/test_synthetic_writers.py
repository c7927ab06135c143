"""Rendered datasets in the standard formats: every writer's output passes `fmrt-sfm datasets
check`, is read back by the readers with identical values, and its geometry is exact."""
from __future__ import annotations

import json
import math
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from fmrt_sfm.datasets import check, open_dataset
from fmrt_sfm.datasets.matfile import loadmat
from fmrt_sfm.errors import UserError
from fmrt_sfm.synthetic import generate as gen
from fmrt_sfm.synthetic import render, visibility
from fmrt_sfm.synthetic.scene import Camera, intrinsics, plane_scene, yaw_pitch_rotation
from fmrt_sfm.synthetic.textures import TextureFactory
from fmrt_sfm.synthetic.writers import (qvec_to_rotmat, rotmat_to_qvec, write_hpatches_sequence, write_mat,
                                        write_megadepth_scene)


def _gray(img):
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32) if img.ndim == 3 else img.astype(np.float32)


def _ncc(a, b):
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / math.sqrt((a * a).sum() * (b * b).sum() + 1e-12))


# ------------------------------------------------------------------------------- small writers
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("compress", [True, False])
def test_mat_v5_roundtrip(tmp_path, dtype, compress):
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 7, 3)).astype(dtype)
    a[1, 2] = np.nan
    b = np.arange(6, dtype=dtype).reshape(2, 3)
    p = tmp_path / "x.jpg.mat"
    write_mat(p, {"XYZcut": a, "other": b}, compress=compress)
    raw = p.read_bytes()
    assert raw[:10] == b"MATLAB 5.0" and raw[126:128] == b"IM" and raw[124:126] == b"\x00\x01"
    m = loadmat(p)
    assert m["XYZcut"].dtype == dtype and m["XYZcut"].shape == (5, 7, 3)
    np.testing.assert_array_equal(m["XYZcut"], a)  # NaN positions included
    np.testing.assert_array_equal(m["other"], b)
    with pytest.raises(ValueError, match="float64/float32"):
        write_mat(tmp_path / "bad.mat", {"x": np.zeros(3, np.int32)})


def test_quaternion_roundtrip_matches_pycolmap():
    import pycolmap

    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        R = qvec_to_rotmat(q)
        q2 = rotmat_to_qvec(R)
        np.testing.assert_allclose(qvec_to_rotmat(q2), R, atol=1e-12)
        xyzw = pycolmap.Rotation3d(R).quat
        np.testing.assert_allclose(np.abs(np.r_[xyzw[3], xyzw[:3]] @ q2), 1.0, atol=1e-9)


def test_megadepth_writer_values_read_back_identically(tmp_path):
    rng = np.random.default_rng(1)
    n, H, W = 3, 24, 32
    imgs = [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(n)]
    depths = [rng.uniform(0.5, 9, (H, W)).astype(np.float32) * (rng.random((H, W)) > 0.2) for _ in range(n)]
    Ks = [intrinsics(W, H, 50 + 5 * i) for i in range(n)]
    poses = []
    for i in range(n):
        R = qvec_to_rotmat(rng.normal(size=4))
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, rng.normal(size=3)
        poses.append(T)
    pairs = [((0, 1), 0.5, np.zeros((0, 4))), ((1, 2), 0.25, np.ones((2, 4)))]
    write_megadepth_scene(tmp_path, "s0", [f"{i}.png" for i in range(n)], imgs, depths, Ks, poses, pairs)
    assert check("megadepth", tmp_path) == []
    ds = open_dataset("megadepth", tmp_path)
    assert len(ds) == 2
    for k, ((i, j), ov, _) in enumerate(pairs):
        s = ds[k]
        assert s["meta"]["overlap"] == ov
        np.testing.assert_array_equal(s["image0"], imgs[i])
        np.testing.assert_array_equal(s["depth1"], depths[j])
        np.testing.assert_array_equal(s["K0"], Ks[i])
        np.testing.assert_allclose(s["T_0to1"], poses[j] @ np.linalg.inv(poses[i]), atol=1e-12)


# ------------------------------------------------------------------------------- MegaDepth
@pytest.fixture(scope="module")
def megadepth_root(tmp_path_factory):
    out = tmp_path_factory.mktemp("md") / "md"
    info = gen.generate_megadepth(out, seed=3, n_views=8, size=(160, 120), photos="none", min_overlap=0.05)
    return out, info


def test_generated_megadepth_passes_check_and_geometry_is_exact(megadepth_root):
    root, info = megadepth_root
    assert check("megadepth", root, max_decode=None) == []
    ds = open_dataset("megadepth", root)
    assert len(ds) == info["scenes"][0]["pairs"] > 3
    si_path = next((root / "scene_info").glob("*.npz"))
    si = pickle.loads(si_path.read_bytes())
    ovs = []
    for k in range(len(ds)):
        s = ds[k]
        H, W = s["depth0"].shape
        np.testing.assert_allclose(s["K0"][:2, 2], [(W - 1) / 2, (H - 1) / 2])  # pixel-centre convention
        # warp every surface pixel of image 0 with depth0, K0, T_0to1, K1 into image 1
        ys, xs = np.nonzero(s["depth0"] > 0)
        z = s["depth0"][ys, xs].astype(np.float64)
        X0 = np.stack([xs, ys, np.ones_like(xs)], 1) @ np.linalg.inv(s["K0"]).T * z[:, None]
        X1 = X0 @ s["T_0to1"][:3, :3].T + s["T_0to1"][:3, 3]
        p = X1 @ s["K1"].T
        p = p[:, :2] / p[:, 2:]
        xi, yi = np.round(p[:, 0]).astype(int), np.round(p[:, 1]).astype(int)
        inb = (X1[:, 2] > 0) & (xi >= 0) & (yi >= 0) & (xi < W) & (yi < H)
        d1 = s["depth1"][yi[inb], xi[inb]]
        rel = np.abs(d1 - X1[inb, 2]) / X1[inb, 2]
        consistent = (rel < 0.05).sum() / len(z)
        ovs.append((consistent, s["meta"]["overlap"]))
    # the stored overlap is min(share 0→1, share 1→0); the 0→1 share seen from the read-back
    # depth maps is at least that (minus nearest-pixel effects at occlusion edges)
    for consistent, ov in ovs:
        assert consistent >= ov - 0.05, (consistent, ov)
    # central matches: exact correspondences through depth and pose
    (i, j), ov, cm = si["pair_infos"][0]
    s = ds[0]
    assert len(cm) > 10
    z = s["depth0"][cm[:, 1].astype(int), cm[:, 0].astype(int)].astype(np.float64)
    X0 = np.c_[cm[:, :2], np.ones(len(cm))] @ np.linalg.inv(s["K0"]).T * z[:, None]
    X1 = X0 @ s["T_0to1"][:3, :3].T + s["T_0to1"][:3, 3]
    p = X1 @ s["K1"].T
    np.testing.assert_allclose(p[:, :2] / p[:, 2:], cm[:, 2:], atol=2e-3)


def test_overlap_scores_span_small_to_wide_baselines(megadepth_root):
    root, info = megadepth_root
    ds = open_dataset("megadepth", root)
    ovs = np.array([ds[k]["meta"]["overlap"] for k in range(len(ds))])
    assert ovs.min() < 0.5 < ovs.max()
    angles = []
    for k in range(len(ds)):
        R = ds[k]["T_0to1"][:3, :3]
        angles.append(math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
    assert min(angles) < 15 and max(angles) > 30


# ------------------------------------------------------------------------------- HPatches
def test_plane_homography_is_exact():
    rng = np.random.default_rng(5)
    sc = plane_scene(rng, TextureFactory(None, size=128), photo=False)
    cams = gen._plane_views(sc, rng, 160, 120, 4)
    views = [render(sc, c) for c in cams]
    assert all(v.valid.all() for v in views)  # the plane fills every view
    G0 = gen.plane_homography(cams[0])
    ys, xs = np.mgrid[2:118:5, 2:158:5]
    p0 = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], 1)
    X = views[0].xyz[ys.ravel(), xs.ravel()].astype(np.float64)
    for c, v in zip(cams[1:], views[1:]):
        Hm = gen.plane_homography(c) @ np.linalg.inv(G0)
        q = p0 @ Hm.T
        q = q[:, :2] / q[:, 2:]
        # H agrees with projecting view 0's rendered 3D points into view k ...
        np.testing.assert_allclose(q, c.project(X)[0], atol=1e-3)
        # ... and view k's renderer shows those points there (its own ray-plane hits)
        vis, uv = visibility(v, X, views[0].quad[ys.ravel(), xs.ravel()])
        assert vis.mean() > 0.5
        for k in np.nonzero(vis)[0][:50]:
            x, y = int(round(q[k, 0])), int(round(q[k, 1]))
            if not (1 <= x < 159 and 1 <= y < 119):
                continue
            P = v.xyz.astype(np.float64)
            J = np.stack([(P[y, x + 1] - P[y, x - 1]) / 2, (P[y + 1, x] - P[y - 1, x]) / 2], 1)
            d = np.linalg.lstsq(J, X[k] - P[y, x], rcond=None)[0]
            assert np.hypot(x + d[0] - q[k, 0], y + d[1] - q[k, 1]) < 0.02


def test_generated_hpatches_passes_check_and_H_aligns_images(tmp_path):
    out = tmp_path / "hp"
    gen.generate_hpatches(out, seed=2, n_illumination=1, n_viewpoint=1, n_images=4, size=(160, 120), photos="none")
    assert check("hpatches", out, max_decode=None) == []
    ds = open_dataset("hpatches", out)
    assert len(ds) == 6
    for k in range(len(ds)):
        s = ds[k]
        seq, kk = s["name1"].split("/")
        Hf = np.loadtxt(out / seq / f"H_1_{Path(kk).stem}")
        np.testing.assert_array_equal(s["H_0to1"], Hf / Hf[2, 2])
        g0, g1 = _gray(s["image0"]), _gray(s["image1"])
        if s["meta"]["split"] == "illumination":
            np.testing.assert_array_equal(s["H_0to1"], np.eye(3))
            assert not np.array_equal(s["image0"], s["image1"])
            continue
        # warp image k into image 1 with H: the images align (vs. not aligned without H)
        back = cv2.warpPerspective(g1, s["H_0to1"], (160, 120), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        m = np.s_[10:-10, 10:-10]
        gx = lambda g: cv2.Sobel(g, cv2.CV_32F, 1, 0)[m]  # noqa: E731
        aligned, unaligned = _ncc(gx(g0), gx(back)), _ncc(gx(g0), gx(g1))
        assert aligned > 0.6 and aligned > unaligned + 0.3, (aligned, unaligned)


def test_hpatches_writer_refuses_missing_homographies(tmp_path):
    with pytest.raises(ValueError, match="one homography per"):
        write_hpatches_sequence(tmp_path, "v_x", [np.zeros((8, 8, 3), np.uint8)] * 3, [np.eye(3)])


# ------------------------------------------------------------------------------- InLoc
@pytest.fixture(scope="module")
def inloc_root(tmp_path_factory):
    out = tmp_path_factory.mktemp("inloc") / "inloc"
    info = gen.generate_inloc(out, seed=1, scans=1, yaw_step=90, pitches=(0, 30), cutout_size=(160, 120),
                              query_size=(160, 120), queries=2, unmatchable=1, photos="none", topk=5)
    return out, info


def test_generated_inloc_passes_check(inloc_root):
    root, info = inloc_root
    assert check("inloc", root, max_decode=None, pairs="pairs-query-covis5.txt") == []
    names = sorted(p.name for p in (root / "query" / "iphone7").glob("*.JPG"))
    assert len(names) == 6
    gt = {l.split()[0]: l.split() for l in (root / "query" / "gt_poses.txt").read_text().splitlines()}
    assert sorted(gt) == names and {g[8] for g in gt.values()} == {"DUC1", "DUC2"}
    unm = (root / "query" / "unmatchable.txt").read_text().split()
    assert len(unm) == 2 and set(unm) <= set(names)
    # both floors have their own scans; alignment files carry a different P_before_GICP
    from fmrt_sfm.datasets.inloc import load_alignment, read_alignment

    for floor, fi in info["floors"].items():
        for scan in fi["scans"]:
            p = root / "database" / "alignments" / floor / "transformations" / f"DUC_trans_{scan}.txt"
            lines = p.read_text().splitlines()
            before = np.array([[float(v) for v in r.split()] for r in lines[1:5]])
            after = np.array([[float(v) for v in r.split()] for r in lines[7:11]])
            np.testing.assert_array_equal(read_alignment(p), after)
            np.testing.assert_array_equal(load_alignment(root, floor, scan), after)
            assert np.abs(before - after).max() > 1e-3


def _cutout_camera(root, info, cut_rel):
    from fmrt_sfm.datasets.inloc import load_alignment, parse_cutout

    c = parse_cutout(cut_rel)
    P = load_alignment(root, c.floor, c.scan)  # scan → floor
    T_cs = np.eye(4)
    T_cs[:3, :3] = yaw_pitch_rotation(c.yaw, c.pitch)
    T_cf = T_cs @ np.linalg.inv(P)
    W, H = info["cutout_size"]
    return Camera(np.array(info["cutout_K"]), T_cf[:3, :3], T_cf[:3, 3], W, H), c


def test_inloc_xyzcut_is_in_the_scan_frame_along_cutout_rays(inloc_root):
    from fmrt_sfm.datasets.inloc import list_cutouts, load_xyzcut

    root, info = inloc_root
    K = np.array(info["cutout_K"])
    for c in list_cutouts(root)[::3]:
        xyz = load_xyzcut(root, c, np.float64)
        assert xyz.dtype == np.float64 and np.isfinite(xyz).all()  # closed rooms: every pixel has a point
        H, W = xyz.shape[:2]
        ys, xs = np.mgrid[0:H, 0:W]
        rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T @ yaw_pitch_rotation(c.yaw, c.pitch)
        d = xyz / np.linalg.norm(xyz, axis=-1, keepdims=True)
        r = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
        assert np.abs(d - r).max() < 1e-5  # the scanner (scan-frame origin) sees each point along its pixel ray


def test_inloc_query_ground_truth_is_exact(inloc_root):
    """Cutout pixels → reader's XYZcut (floor frame) → GT query pose (cam_from_world) and query K
    → query pixel and depth; the query's rendered depth there agrees to 1e-4 (inverse depth is
    affine in pixel coordinates on a plane, so it is interpolated exactly on planar 2×2 cells)
    unless the point is hidden from the query (then the query sees something nearer)."""
    from fmrt_sfm.datasets.inloc import cutout_points, parse_cutout
    from fmrt_sfm.datasets.megadepth import read_depth_h5

    root, info = inloc_root
    ds = open_dataset("inloc", root, pairs="pairs-query-covis5.txt")
    unm = set((root / "query" / "unmatchable.txt").read_text().split())
    floors = {l.split()[0]: l.split()[8] for l in (root / "query" / "gt_poses.txt").read_text().splitlines()}
    best_same = {}
    for k in range(len(ds)):
        s = ds[k]
        q = Path(s["name0"]).name
        assert s["meta"]["floor"] == floors[q]  # oracle retrieval stays on the query's floor
        T = s["meta"]["T_world0"]
        depth = read_depth_h5(root / "query" / "depth" / (Path(q).stem + ".h5")).astype(np.float64)
        H, W = depth.shape
        xyz1 = s["xyz1"].reshape(-1, 3).astype(np.float64)
        np.testing.assert_allclose(cutout_points(root, parse_cutout(s["name1"]), "floor").reshape(-1, 3), xyz1,
                                   atol=1e-5)
        Xc = xyz1 @ T[:3, :3].T + T[:3, 3]
        zq = Xc[:, 2]
        uv = (Xc @ s["K0"].T)[:, :2] / zq[:, None]
        ok = (zq > 0.05) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < W - 1) & (uv[:, 1] < H - 1)
        u, v, zq = uv[ok, 0], uv[ok, 1], zq[ok]
        x0, y0 = np.floor(u).astype(int), np.floor(v).astype(int)
        fx, fy = u - x0, v - y0
        d = [depth[y0, x0], depth[y0, x0 + 1], depth[y0 + 1, x0], depth[y0 + 1, x0 + 1]]
        has = np.all([di > 0 for di in d], 0)
        i00, i01, i10, i11 = (1 / np.where(has, di, 1) for di in d)
        planar = has & (np.abs(i00 + i11 - i01 - i10) < 5e-7 * i00)  # not straddling an edge
        inv = (1 - fy) * ((1 - fx) * i00 + fx * i01) + fy * ((1 - fx) * i10 + fx * i11)
        zi = 1 / inv
        same = planar & (np.abs(zi - zq) < 1e-4 * zq)
        hidden = planar & (zq > zi * (1 + 1e-3))
        in_front = planar & (zq < zi * (1 - 1e-3))  # the query would see through this point
        assert in_front.sum() <= 0.01 * planar.sum() + 2, (q, s["name1"], in_front.sum(), planar.sum())
        assert same.sum() + hidden.sum() >= 0.995 * planar.sum()
        best_same[q] = max(best_same.get(q, 0), int(same.sum()))
        if q in unm:  # textureless image: almost no gradient energy
            g = _gray(s["image0"])
            assert np.abs(cv2.Laplacian(cv2.GaussianBlur(g, (0, 0), 1.0), cv2.CV_32F)).mean() < 1.0
    assert len(best_same) == 6
    assert all(n > 500 for n in best_same.values()), best_same  # every query is covered by a cutout
    # the query camera follows docs/conventions.md §6 (f = W·28/36, centre principal point)
    from fmrt_sfm.datasets.inloc import query_K

    np.testing.assert_allclose(np.array(info["query_K"]), query_K(160, 120))


# ------------------------------------------------------------------------------- COLMAP
def test_generated_colmap_model_is_exact(tmp_path):
    import pycolmap

    out = tmp_path / "cm"
    info = gen.generate_colmap(out, seed=4, n_views=6, size=(160, 120), photos="none", n_points=400)
    assert check("colmap", out, max_decode=None) == []
    model = out / "sparse" / "0"
    assert all((model / f"{b}.{e}").is_file() for b in ("cameras", "images", "points3D") for e in ("bin", "txt"))
    rec = pycolmap.Reconstruction(str(model))
    assert rec.num_points3D() == info["points3D"] == 400
    ds = open_dataset("colmap", out, pairs="all")
    cams = ds.cameras()
    for iid, im in rec.images.items():
        c = cams[im.name]
        T = c["cam_from_world"]
        for p2 in im.points2D:
            if not p2.has_point3D():
                continue
            X = rec.points3D[p2.point3D_id].xyz
            x = c["K"] @ (T[:3, :3] @ X + T[:3, 3])
            # reader K is pixel-centre; COLMAP observations are +0.5
            np.testing.assert_allclose(x[:2] / x[2], np.asarray(p2.xy) - 0.5, atol=1e-6)
    rec.update_point_3d_errors()
    assert rec.compute_mean_reprojection_error() < 1e-6
    assert info["mean_track_length"] >= 2
    # the text copy holds the same model
    txt = tmp_path / "txt"
    txt.mkdir()
    for f in model.glob("*.txt"):
        (txt / f.name).write_text(f.read_text())
    rec_t = pycolmap.Reconstruction(str(txt))
    for iid, im in rec.images.items():
        np.testing.assert_allclose(rec_t.images[iid].cam_from_world().matrix(), im.cam_from_world().matrix(),
                                   atol=1e-12)
    for pid, p in rec.points3D.items():
        np.testing.assert_allclose(rec_t.points3D[pid].xyz, p.xyz, atol=1e-12)
    s = ds[0]
    T0, T1 = cams[s["name0"]]["cam_from_world"], cams[s["name1"]]["cam_from_world"]
    np.testing.assert_allclose(s["T_0to1"], T1 @ np.linalg.inv(T0), atol=1e-12)


# ------------------------------------------------------------------------------- safety
def _tiny_hpatches(out, seed=0, **kw):
    return gen.generate_hpatches(out, seed=seed, n_illumination=1, n_viewpoint=1, n_images=3, size=(64, 48),
                                 photos="none", **kw)


def _tree(root: Path):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes_other_seed_differs(tmp_path):
    _tiny_hpatches(tmp_path / "a", seed=7)
    _tiny_hpatches(tmp_path / "b", seed=7)
    _tiny_hpatches(tmp_path / "c", seed=8)
    a, b, c = _tree(tmp_path / "a"), _tree(tmp_path / "b"), _tree(tmp_path / "c")
    assert a == b
    assert a.keys() == c.keys() and a != c


def test_existing_output_needs_overwrite_and_failures_leave_nothing_half_written(tmp_path, monkeypatch):
    out = tmp_path / "hp"
    _tiny_hpatches(out, seed=1)
    before = _tree(out)
    with pytest.raises(UserError, match="--overwrite"):
        _tiny_hpatches(out, seed=2)
    assert _tree(out) == before
    calls = []

    def boom(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("disk full")
        return write_hpatches_sequence(*a, **k)

    monkeypatch.setattr(gen, "write_hpatches_sequence", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        _tiny_hpatches(out, seed=2, overwrite=True)
    assert _tree(out) == before  # old dataset intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hp"]  # no temp folders left
    monkeypatch.undo()
    _tiny_hpatches(out, seed=2, overwrite=True)
    assert _tree(out) != before
    assert json.loads((out / "synthetic.json").read_text())["seed"] == 2


def test_bad_arguments_are_clear_errors(tmp_path):
    with pytest.raises(UserError, match="--size"):
        gen.generate_megadepth(tmp_path / "x", size=(4, 4), photos="none")
    with pytest.raises(UserError, match="--yaw-step"):
        gen.generate_inloc(tmp_path / "x", yaw_step=7, photos="none")
    with pytest.raises(UserError, match="--scene"):
        gen.generate_colmap(tmp_path / "x", scene="castle", photos="none")
    ev = tmp_path / "data" / "eval"
    ev.mkdir(parents=True)
    cv2.imwrite(str(ev / "a.png"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(UserError, match="evaluation"):
        gen.generate_hpatches(tmp_path / "x", photos=ev)
    assert not (tmp_path / "x").exists()


def test_cli_generate_and_check(tmp_path, capsys):
    from fmrt_sfm.cli import main

    out = tmp_path / "hp"
    args = ["datasets", "generate", "hpatches", "--out", str(out), "--size", "64", "48", "--illumination", "1",
            "--viewpoint", "1", "--images", "3", "--photos", "none"]
    assert main(args + ["--check"]) == 0
    assert "OK" in capsys.readouterr().out
    assert main(args) == 2  # exists
    assert "--overwrite" in capsys.readouterr().err
    assert main(args + ["--overwrite", "--seed", "3"]) == 0
    assert main(["datasets", "generate", "colmap", "--out", str(tmp_path / "c"), "--size", "8", "8"]) == 2
    assert "--size" in capsys.readouterr().err


def test_generate_with_real_photo_textures(tmp_path, shared_data):
    out = tmp_path / "md"
    gen.generate_megadepth(out, seed=0, scene="street", n_views=6, size=(160, 120), photos=shared_data / "photos",
                           min_overlap=0.0)
    assert check("megadepth", out) == []
    imgs = sorted(out.rglob("*.jpg"))
    assert len(imgs) == 6
