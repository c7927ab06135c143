"""Known-answer geometry of the synthetic renderer (fmrt_sfm.synthetic)."""
from __future__ import annotations


import numpy as np
import pytest

from fmrt_sfm.errors import UserError
from fmrt_sfm.synthetic import (Camera, Quad, Scene, TextureFactory, covisible, intrinsics, look_at, photometric_rgb,
                                plane_scene, procedural, relative_pose, render, room_scene, street_scene)
from fmrt_sfm.synthetic.textures import check_photo_root


def _textures():
    return TextureFactory(None, size=128)  # procedural only: fast and independent of shared data


def locate(view, X, guess):
    """Sub-pixel position in ``view`` where the renderer put world point X, found from the
    rendered per-pixel 3D points alone (local linear model around the nearest pixel)."""
    x, y = int(round(guess[0])), int(round(guess[1]))
    H, W = view.depth.shape
    if not (1 <= x < W - 1 and 1 <= y < H - 1):
        return None
    q = view.quad[y - 1:y + 2, x - 1:x + 2]
    if np.any(q != q[1, 1]) or q[1, 1] < 0:
        return None
    P = view.xyz.astype(np.float64)
    J = np.stack([(P[y, x + 1] - P[y, x - 1]) / 2, (P[y + 1, x] - P[y - 1, x]) / 2], 1)
    d, res, *_ = np.linalg.lstsq(J, X - P[y, x], rcond=None)
    off_plane = np.linalg.norm(J @ d - (X - P[y, x]))
    return np.array([x + d[0], y + d[1]]), off_plane


def test_head_on_plane_has_analytic_depth_and_points():
    rng = np.random.default_rng(1)
    scene = plane_scene(rng, _textures(), size=20.0, photo=False)
    W, H = 160, 120
    K = intrinsics(W, H, hfov_deg=50.0)
    d = 3.7
    R = look_at([0.3, -0.2, d], [0.3, -0.2, 0.0])
    cam = Camera.from_center(K, R, [0.3, -0.2, d], W, H)
    v = render(scene, cam)
    assert v.valid.all()
    np.testing.assert_allclose(v.depth, d, rtol=1e-6)
    # X = C + d·Rᵀ K⁻¹ (x, y, 1)
    ys, xs = np.mgrid[0:H, 0:W]
    rays = np.stack([xs, ys, np.ones_like(xs)], -1).astype(np.float64) @ np.linalg.inv(K).T
    Xw = rays * d @ R + cam.center
    np.testing.assert_allclose(v.xyz, Xw, atol=1e-5)
    assert np.abs(v.xyz[..., 2]).max() < 1e-5


def test_zbuffer_equals_brute_force_raycast():
    rng = np.random.default_rng(2)
    scene = room_scene(rng, _textures())
    W, H = 160, 120
    cam = scene.sample_view(rng, intrinsics(W, H, 70), W, H)
    assert cam is not None
    v = render(scene, cam, with_rgb=False)
    ys, xs = rng.integers(0, H, 400), rng.integers(0, W, 400)
    dirs = np.stack([xs, ys, np.ones(400)], 1) @ np.linalg.inv(cam.K).T @ cam.R  # camera z = 1 ⇒ λ = depth
    lam, idx = scene.raycast(cam.center, dirs)
    np.testing.assert_allclose(v.depth[ys, xs], lam, rtol=1e-5)
    np.testing.assert_array_equal(v.quad[ys, xs], idx)


def test_occlusion_by_nearer_surface():
    tex = [procedural("noise", np.random.default_rng(0), (64, 64))]
    wall = Quad([-5, 5, 3], [10, 0, 0], [0, 0, -6], 0, name="wall")  # y = 5 plane
    box = Quad([-0.5, 2, 0.5], [1, 0, 0], [0, 0, -1], 0, name="box")  # 1×1 m at y = 2
    scene = Scene([wall, box], tex, "test", free_lo=np.full(3, -9.0), free_hi=np.full(3, 9.0))
    W, H = 160, 120
    K = intrinsics(W, H, 60)
    cam0 = Camera.from_center(K, look_at([0, 0, 0], [0, 1, 0]), [0, 0, 0], W, H)
    v0 = render(scene, cam0)
    on_box = v0.quad == 1
    assert 0.02 < on_box.mean() < 0.5
    np.testing.assert_allclose(v0.depth[on_box], 2.0, rtol=1e-6)
    np.testing.assert_allclose(v0.depth[v0.quad == 0], 5.0, rtol=1e-6)
    # box pixels are exactly those whose ray passes through the 1×1 square at depth 2
    ys, xs = np.mgrid[0:H, 0:W]
    X2 = (xs - K[0, 2]) / K[0, 0] * 2, (ys - K[1, 2]) / K[1, 1] * 2  # camera x, y at z = 2
    inside = (np.abs(X2[0]) <= 0.5) & (np.abs(X2[1]) <= 0.5)
    np.testing.assert_array_equal(on_box, inside)
    # from a second camera off to the side, wall points hidden behind the box are not co-visible
    c1 = np.array([1.5, 0.0, 0.2])
    cam1 = Camera.from_center(K, look_at(c1, [0, 4, 0]), c1, W, H)
    v1 = render(scene, cam1)
    vis, uv = covisible(v0, v1)
    X = v0.xyz.reshape(-1, 3).astype(np.float64)
    ok = v0.valid.ravel()
    p1, z1 = cam1.project(X[ok])
    inside1 = (z1 > 0) & (p1[:, 0] > 0.5) & (p1[:, 0] < W - 1.5) & (p1[:, 1] > 0.5) & (p1[:, 1] < H - 1.5)
    d = X[ok] - c1
    dist = np.linalg.norm(d, axis=1)
    lam, _ = scene.raycast(c1, d / dist[:, None])
    hidden = lam < dist * (1 - 1e-6) - 1e-6
    assert hidden[inside1].sum() > 50
    got = vis.ravel()[ok]
    # exact except within a pixel of the box silhouette in view 1 (nearest-pixel visibility)
    q1 = v1.quad
    xi, yi = np.round(p1[:, 0]).clip(0, W - 1).astype(int), np.round(p1[:, 1]).clip(0, H - 1).astype(int)
    edge = np.zeros(len(xi), bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            edge |= q1[(yi + dy).clip(0, H - 1), (xi + dx).clip(0, W - 1)] != q1[yi, xi]
    sel = inside1 & ~edge
    np.testing.assert_array_equal(got[sel], ~hidden[sel])


@pytest.mark.parametrize("builder", [room_scene, street_scene])
def test_reprojection_with_depth_lands_on_the_same_surface_point(builder):
    """Pixel + depth in view 0 → 3D → projected into view 1 lands (sub-pixel) where the renderer
    put that surface point in view 1, found from view 1's own ray–plane intersections."""
    rng = np.random.default_rng(3)
    scene = builder(rng, _textures())
    W, H = 320, 240
    K0, K1 = intrinsics(W, H, 60), intrinsics(W, H, 75)
    checked = 0
    errs, offs = [], []
    for _ in range(8):
        cam0 = scene.sample_view(rng, K0, W, H)
        if cam0 is None:
            continue
        fo = min(scene.focus, key=lambda f: np.linalg.norm(f.point - (cam0.center + cam0.R[2] * 2)))
        d0 = (cam0.center - fo.point) / np.linalg.norm(cam0.center - fo.point)
        cam1 = scene.sample_view(rng, K1, W, H, focus=fo, around=d0, angle_range=(10, 45))
        if cam1 is None:
            continue
        v0, v1 = render(scene, cam0), render(scene, cam1)
        ys, xs = np.mgrid[4:H - 4:7, 4:W - 4:7]
        xs, ys = xs.ravel(), ys.ravel()
        z = v0.depth[ys, xs]
        keep = z > 0
        xs, ys, z = xs[keep], ys[keep], z[keep]
        X = cam0.backproject(np.stack([xs, ys], 1), z)
        # the same via T_0to1 on camera-0 points, as training supervision does
        T = relative_pose(cam0, cam1)
        Xc0 = np.stack([xs, ys, np.ones_like(xs)], 1) @ np.linalg.inv(K0).T * z[:, None]
        Xc1 = Xc0 @ T[:3, :3].T + T[:3, 3]
        p1 = (Xc1 @ K1.T)[:, :2] / Xc1[:, 2:]
        p1b, _ = cam1.project(X)
        np.testing.assert_allclose(p1, p1b, atol=1e-6)
        for i in range(len(xs)):
            r = locate(v1, X[i], p1[i])
            if r is None:
                continue
            loc, off = r
            # occluded in view 1: the pixel shows a nearer surface (then off-plane residual is large)
            if off > 1e-3 or abs(v1.depth[int(round(p1[i, 1])), int(round(p1[i, 0]))] - Xc1[i, 2]) > 0.02 * Xc1[i, 2]:
                continue
            errs.append(np.linalg.norm(loc - p1[i]))
            offs.append(off)
            checked += 1
    assert checked > 300
    errs = np.array(errs)
    assert np.max(errs) < 0.05, f"max reprojection disagreement {np.max(errs):.4f} px"
    assert np.median(errs) < 0.01


def test_corresponding_pixels_have_matching_colours():
    rng = np.random.default_rng(4)
    scene = room_scene(rng, _textures())
    W, H = 320, 240
    K = intrinsics(W, H, 65)
    for _ in range(20):
        cam0 = scene.sample_view(rng, K, W, H)
        fo = min(scene.focus, key=lambda f: np.linalg.norm(f.point - (cam0.center + cam0.R[2] * 2)))
        d0 = (cam0.center - fo.point) / np.linalg.norm(cam0.center - fo.point)
        cam1 = scene.sample_view(rng, K, W, H, focus=fo, around=d0, angle_range=(5, 25), dist_scale=(0.9, 1.1))
        if cam1 is None:
            continue
        v0, v1 = render(scene, cam0), render(scene, cam1)
        vis, uv = covisible(v0, v1)
        if vis.mean() > 0.3:
            break
    else:
        pytest.fail("no overlapping pair sampled")
    import cv2

    ys, xs = np.nonzero(vis)
    pick = rng.choice(len(ys), min(len(ys), 5000), replace=False)
    ys, xs = ys[pick], xs[pick]
    m = uv[ys, xs].astype(np.float32)
    c1 = cv2.remap(v1.rgb, m[:, 0][None], m[:, 1][None], cv2.INTER_LINEAR)[0].astype(np.float32)
    c0 = v0.rgb[ys, xs].astype(np.float32)
    diff = np.abs(c0 - c1).mean()
    shuffled = np.abs(c0 - c1[rng.permutation(len(c1))]).mean()
    assert diff < 0.35 * shuffled, (diff, shuffled)


def test_deterministic_from_seed():
    def make(seed):
        rng = np.random.default_rng(seed)
        scene = street_scene(rng, _textures())
        cam = scene.sample_view(rng, intrinsics(160, 120), 160, 120)
        return render(scene, cam)

    a, b, c = make(7), make(7), make(8)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.depth, b.depth)
    assert not np.array_equal(a.rgb, c.rgb)


def test_sky_has_no_depth_and_room_is_closed():
    rng = np.random.default_rng(5)
    st = street_scene(rng, _textures())
    W, H = 160, 120
    K = intrinsics(W, H, 70)
    c = np.array([10.0, 0.0, 1.6])
    cam = Camera.from_center(K, look_at(c, c + [1, 0, 0.6]), c, W, H)  # looking up the street
    v = render(st, cam)
    sky = ~v.valid
    assert sky.mean() > 0.05
    assert np.all(v.depth[sky] == 0) and np.all(np.isnan(v.xyz[sky]))
    room = room_scene(rng, _textures())
    for _ in range(3):
        cam = room.sample_view(rng, K, W, H)
        assert render(room, cam, with_rgb=False).valid.all()


def test_photometric_changes():
    rng = np.random.default_rng(6)
    scene = room_scene(rng, _textures())
    cam = scene.sample_view(rng, intrinsics(160, 120), 160, 120)
    img = render(scene, cam).rgb
    np.testing.assert_array_equal(photometric_rgb(img, rng, 0.0), img)
    day = photometric_rgb(img, np.random.default_rng(1), 1.0, night=False)
    night = photometric_rgb(img, np.random.default_rng(1), 1.0, night=True)
    assert day.shape == img.shape and day.dtype == np.uint8
    assert not np.array_equal(day, img)
    assert night.mean() < 0.6 * day.mean()


def test_mip_levels_preserve_mean_colour():
    t = procedural("bricks", np.random.default_rng(0), (128, 128))
    assert len(t.mips) > 3
    for m in t.mips[1:]:
        assert abs(float(m.mean()) - float(t.mips[0].mean())) < 1.5
    assert t.mips[1].shape == (64, 64, 3)


def test_quads_must_be_rectangles():
    with pytest.raises(ValueError, match="orthogonal"):
        Quad([0, 0, 0], [1, 0, 0], [1, 1, 0], 0, name="skewed")


def test_evaluation_photos_are_refused(tmp_path):
    ev = tmp_path / "data" / "eval" / "homography"
    ev.mkdir(parents=True)
    with pytest.raises(UserError, match="evaluation"):
        check_photo_root(ev)
    with pytest.raises(UserError, match="not found"):
        check_photo_root(tmp_path / "missing")


def test_textures_from_real_photos_read_upright(shared_data):
    """Photo textures on walls are not mirrored: the texture's left column appears on the left."""
    from fmrt_sfm.synthetic import PhotoPool

    pool = PhotoPool.from_folder(shared_data / "photos", max_side=256)
    rng = np.random.default_rng(0)
    tex = pool.crop(rng, (128, 64))
    scene = Scene([], [tex], "t", free_lo=np.full(3, -9.0), free_hi=np.full(3, 9.0))
    from fmrt_sfm.synthetic.scene import _oriented

    o, u = _oriented([-2, 4, 2], [4, 0, 0], [0, 0, -2], facing=(0, -1, 0))  # wall y = 4 seen from y < 4
    scene.add(Quad(o, u, [0, 0, -2], 0))
    W, H = 256, 128
    f = 0.5 * W / (2 / 4)  # the 4 m wide wall at 4 m fills the image width
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    cam = Camera.from_center(K, look_at([0, 0, 1], [0, 4, 1]), [0, 0, 1], W, H)
    img = render(scene, cam).rgb.astype(np.float32)
    ref = np.asarray(__import__("cv2").resize(tex.image, (W, H)), np.float32)
    direct = np.abs(img - ref).mean()
    mirrored = np.abs(img - ref[:, ::-1]).mean()
    assert direct < 0.5 * mirrored
