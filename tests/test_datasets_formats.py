"""Dataset readers and `datasets check` on small real files written in tmp_path (HDF5, PNG/JPEG,
pickles, npz, MAT-files, COLMAP models), round-tripped value by value, plus malformed roots."""
from __future__ import annotations

import inspect
import json
import pickle
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import torch

from fmrt_sfm.datasets import registry
from fmrt_sfm.datasets.common import DatasetError
from fmrt_sfm.datasets.spec import VALIDATORS, check, list_formats, load_spec

MAT_DIR = Path(__file__).parent / "data" / "datasets" / "mat"


def _rng_image(rng, h, w):
    """Textured uint8 RGB image (smooth blobs + noise) that survives PNG exactly."""
    base = cv2.GaussianBlur(rng.uniform(0, 255, (h, w, 3)).astype(np.float32), (0, 0), 2)
    return np.clip(base * 3 - 255, 0, 255).astype(np.uint8)


def _write_rgb(path: Path, img: np.ndarray):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img[:, :, ::-1])


def _rot(ax, deg):
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    R = {"x": [[1, 0, 0], [0, c, -s], [0, s, c]], "y": [[c, 0, s], [0, 1, 0], [-s, 0, c]],
         "z": [[c, -s, 0], [s, c, 0], [0, 0, 1]]}[ax]
    return np.array(R, np.float64)


def _pose(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _problems_text(problems):
    return "\n".join(map(str, problems))


# ---------------------------------------------------------------------------------------- specs

def test_every_spec_matches_its_reader():
    """Spec ↔ code consistency: reader class, options = reader keyword arguments, validators, rules."""
    fmts = list_formats()
    assert set(fmts) == set(registry.READERS)
    for f in fmts:
        spec = load_spec(f)
        assert spec["reader"] == registry.READERS[f]
        cls = registry.reader_class(f)
        params = [p for p in inspect.signature(cls.__init__).parameters if p not in ("self", "root")]
        assert set(spec["options"]) == set(params), f
        mod = __import__(cls.__module__, fromlist=["RULES"])
        for lay in spec["layouts"]:
            assert lay["detect"] and lay["entries"]
            stack = list(lay["entries"])
            while stack:
                e = stack.pop()
                assert e.get("format", "any") in VALIDATORS, (f, e)
                assert "description" in e, (f, e)
                stack += e.get("entries", [])
            for r in lay.get("rules", []):
                assert r["id"] == "reader_loads" or r["id"] in mod.RULES, (f, r)
        for key in ("title", "description", "units", "conventions"):
            assert key in spec, (f, key)


# ---------------------------------------------------------------------------------------- pickles

class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("echo pwned",))


def test_restricted_unpickler_admits_numpy_and_refuses_code(tmp_path):
    from fmrt_sfm.datasets.safe_pickle import load_npz_or_pickle

    good = {"image_paths": np.array(["a.jpg", None], dtype=object), "poses": np.eye(4)[None].repeat(2, 0),
            "pair_infos": [((0, 1), 0.5, np.zeros((3, 2)))], "n": np.float32(2.5)}
    for proto in (2, 4, 5):
        p = tmp_path / f"good{proto}.npz"
        p.write_bytes(pickle.dumps(good, protocol=proto))
        d = load_npz_or_pickle(p)
        assert list(d["image_paths"]) == ["a.jpg", None] and d["n"] == np.float32(2.5)
        assert d["pair_infos"][0][0] == (0, 1) and d["pair_infos"][0][2].shape == (3, 2)
    # numpy 1.x pickles spell the helpers numpy.core.multiarray.* (LoFTR's released files)
    legacy = pickle.dumps({"poses": np.arange(3.0)}, protocol=2).replace(b"numpy._core.", b"numpy.core.")
    assert b"numpy.core.multiarray" in legacy
    (tmp_path / "legacy.npz").write_bytes(legacy)
    assert np.array_equal(load_npz_or_pickle(tmp_path / "legacy.npz")["poses"], np.arange(3.0))
    evil = tmp_path / "evil.npz"
    evil.write_bytes(pickle.dumps({"image_paths": _Evil()}))
    with pytest.raises(DatasetError, match=r"evil\.npz.*refusing to unpickle (posix|os|nt)\.system"):
        load_npz_or_pickle(evil)
    # a real .npz archive whose object member hides a payload is refused as well
    arc = tmp_path / "evil_archive.npz"
    np.savez(arc, image_paths=np.array([_Evil()], dtype=object), poses=np.eye(4))
    with pytest.raises(DatasetError, match=r"evil_archive\.npz\[image_paths\.npy\].*refusing"):
        load_npz_or_pickle(arc)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a pickle at all")
    with pytest.raises(DatasetError, match="junk.npz"):
        load_npz_or_pickle(junk)



def _attr_walk_payload(module: str, name: str, code: str) -> bytes:
    """Protocol-4 pickle: STACK_GLOBAL(module, name)('eval')(code) — the attribute walk that reached
    ``numpy.dtypes.__builtins__.get`` when a whole module was admitted."""
    def u(s):
        b = s.encode()
        return b"\x8c" + bytes([len(b)]) + b

    return (b"\x80\x04" + u(module) + u(name) + b"\x93" + u("eval") + b"\x85R" + u(code) + b"\x85R.")


def _npy_with_object_payload(payload: bytes) -> bytes:
    import io

    fp = io.BytesIO()
    np.lib.format.write_array_header_1_0(fp, {"descr": "|O", "fortran_order": False, "shape": ()})
    return fp.getvalue() + payload


@pytest.mark.parametrize("module,name", [
    ("numpy.dtypes", "__builtins__.get"),            # the reported hole
    ("numpy", "dtype.__init__.__globals__.get"),     # an allowed global, walked
    ("numpy.dtypes", "Float64DType.__init__.__globals__.get"),
    ("numpy._core.multiarray", "_reconstruct.__globals__.get"),
    ("builtins", "getattr"), ("numpy", "load"), ("numpy.dtypes", "np"),
])
def test_restricted_unpickler_refuses_attribute_walks(tmp_path, module, name):
    import zipfile

    from fmrt_sfm.datasets.safe_pickle import load_npz_or_pickle

    sentinel = tmp_path / "pwned"
    payload = _attr_walk_payload(module, name, f"open({str(sentinel)!r}, 'w').write('x')")
    if (module, name) == ("numpy.dtypes", "__builtins__.get"):
        # the payload is live: the standard unpickler runs it
        pickle.loads(payload)
        assert sentinel.is_file()
        sentinel.unlink()
    plain = tmp_path / "scene_info.npz"
    plain.write_bytes(payload)
    npy = tmp_path / "scene_info.npy"
    npy.write_bytes(_npy_with_object_payload(payload))
    member = tmp_path / "member.npz"
    with zipfile.ZipFile(member, "w") as z:
        z.writestr("image_paths.npy", _npy_with_object_payload(payload))
    for path in (plain, npy, member):
        with pytest.raises(DatasetError, match=rf"{path.name}.*refusing to unpickle"):
            load_npz_or_pickle(path)
        assert not sentinel.exists(), f"{path.name}: the payload ran"


def test_restricted_unpickler_admits_numpy2_dtype_classes(tmp_path):
    from fmrt_sfm.datasets.safe_pickle import load_npz_or_pickle

    p = tmp_path / "dtypes.npz"
    p.write_bytes(pickle.dumps({"t": type(np.dtype("f8")), "a": np.zeros(2, np.float32)}, protocol=4))
    d = load_npz_or_pickle(p)
    assert d["t"] is type(np.dtype("f8")) and d["a"].dtype == np.float32

# ---------------------------------------------------------------------------------------- MAT files

def test_matfile_reads_matlab_written_files():
    from fmrt_sfm.datasets.matfile import loadmat

    expect3d = np.arange(1, 25, dtype=np.float64).reshape(2, 3, 4, order="F")
    for f in ("test3dmatrix_7.4_GLNX86.mat", "test3dmatrix_6.5.1_GLNX86.mat"):
        a = loadmat(MAT_DIR / f)["test3dmatrix"]
        assert a.dtype == np.float64 and np.array_equal(a, expect3d), f
    big_endian = loadmat(MAT_DIR / "testdouble_6.1_SOL2.mat")["testdouble"]
    v73 = loadmat(MAT_DIR / "testhdf5_7.4_GLNX86.mat")["testdouble"]
    for a in (big_endian, v73):
        assert a.shape == (1, 9) and np.allclose(a, np.arange(9) * np.pi / 4)
    assert loadmat(MAT_DIR / "teststring_7.4_GLNX86.mat")["teststring"] == '"Do nine men interpret?" "Nine men," I nod.'
    ref = np.load(MAT_DIR / "xyzcut_expected.npy")
    m = loadmat(MAT_DIR / "xyzcut_scipy_v5_compressed.mat", ["XYZcut"])
    assert np.array_equal(m["XYZcut"], ref, equal_nan=True)
    m = loadmat(MAT_DIR / "xyzcut_scipy_v5_plain.mat")
    assert m["XYZcut"].dtype == np.float32 and np.array_equal(m["XYZcut"], ref.astype(np.float32), equal_nan=True)


def test_matfile_errors_name_the_file(tmp_path):
    from fmrt_sfm.datasets.matfile import loadmat

    raw = (MAT_DIR / "xyzcut_scipy_v5_plain.mat").read_bytes()
    cut = tmp_path / "cut.jpg.mat"
    cut.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DatasetError, match=r"cut\.jpg\.mat: truncated"):
        loadmat(cut, ["XYZcut"])
    with pytest.raises(DatasetError, match=r"xyzcut_scipy_v5_plain\.mat: MAT-file has no variable 'RGBcut'"):
        loadmat(MAT_DIR / "xyzcut_scipy_v5_plain.mat", ["RGBcut"])


# ---------------------------------------------------------------------------------------- MegaDepth

def _plane_scene(rng, h=96, w=128, depth_m=4.0):
    """Two views of a fronto-parallel textured plane: depth maps, K, world→camera poses."""
    K = np.array([[100.0, 0, w / 2 - 0.5], [0, 100.0, h / 2 - 0.5], [0, 0, 1]])
    T0 = _pose(np.eye(3), [0, 0, 0])
    T1 = _pose(_rot("y", 2.0), [-0.3, 0.05, 0.1])
    imgs, depths = [], []
    for T in (T0, T1):
        # depth of the plane z_world = depth_m seen from camera T (world→cam)
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # camera rays
        Rwc, c = T[:3, :3].T, -T[:3, :3].T @ T[:3, 3]
        dw = rays @ Rwc.T  # world directions
        s = (depth_m - c[2]) / dw[..., 2]
        depths.append((s * rays[..., 2]).astype(np.float32))
        imgs.append(_rng_image(rng, h, w))
    return K, [T0, T1], imgs, depths


def _objects(items):
    arr = np.empty(len(items), dtype=object)
    for i, v in enumerate(items):
        arr[i] = v
    return arr


def _write_megadepth(root: Path, rng, variant="pickle", n=3):
    K, (T0, T1), imgs, depths = _plane_scene(rng)
    T2 = _pose(_rot("x", -3.0), [0.2, 0.0, 0.0])
    poses = [T0, T1, T2][:n]
    img_paths, depth_paths = [], []
    for i in range(n):
        ip = f"Undistorted_SfM/0001/images/im{i}.png"
        dp = f"phoenix/S6/MegaDepth_v1/0001/dense0/depths/im{i}.h5"
        _write_rgb(root / ip, imgs[i % 2])
        (root / dp).parent.mkdir(parents=True, exist_ok=True)
        with h5py.File(root / dp, "w") as f:
            f.create_dataset("depth", data=depths[i % 2])
        img_paths.append(ip)
        depth_paths.append(dp)
    info = {"image_paths": np.array(img_paths + [None], dtype=object),
            "depth_paths": np.array(depth_paths + [None], dtype=object),
            "intrinsics": _objects([K] * n + [None]), "poses": _objects(poses + [None]),  # LoFTR: None if unused
            "pair_infos": np.array([((0, 1), 0.6, np.zeros((4, 2))), ((0, 2), 0.05, np.zeros((1, 2))),
                                    ((1, 2), 0.3, np.zeros((2, 2)))], dtype=object)}
    out = root / "scene_info" / "0001.npz"
    out.parent.mkdir(parents=True, exist_ok=True)
    if variant == "pickle":
        out.write_bytes(pickle.dumps(info, protocol=4))
    else:
        np.savez(out, **info)
    return K, poses, imgs, depths


@pytest.mark.parametrize("variant", ["pickle", "npz"])
def test_megadepth_roundtrip(tmp_path, variant):
    rng = np.random.default_rng(1)
    K, poses, imgs, depths = _write_megadepth(tmp_path, rng, variant)
    assert check("megadepth", tmp_path, max_decode=None) == []
    ds = registry.open_dataset("megadepth", tmp_path)
    assert len(ds) == 3 and ds.names()[0] == ("Undistorted_SfM/0001/images/im0.png", "Undistorted_SfM/0001/images/im1.png")
    s = ds[0]
    assert np.array_equal(s["image0"], imgs[0]) and np.array_equal(s["image1"], imgs[1])
    assert np.array_equal(s["depth0"], depths[0]) and s["depth0"].dtype == np.float32
    assert np.allclose(s["K0"], K) and np.allclose(s["T_0to1"], poses[1] @ np.linalg.inv(poses[0]))
    assert s["meta"]["overlap"] == 0.6 and s["meta"]["format"] == "megadepth"
    assert len(registry.open_dataset("megadepth", tmp_path, min_overlap=0.1)) == 2
    assert len(registry.open_dataset("megadepth", tmp_path, max_overlap=0.5)) == 2
    # LoFTR layout: index/ beside train/ — paths resolve under ROOT/train automatically
    loftr = tmp_path / "loftr"
    (loftr / "index" / "scene_info_0.1_0.7").mkdir(parents=True)
    (tmp_path / "scene_info" / "0001.npz").rename(loftr / "index" / "scene_info_0.1_0.7" / "0001.npz")
    (loftr / "train").mkdir()
    for d in ("Undistorted_SfM", "phoenix"):
        (tmp_path / d).rename(loftr / "train" / d)
    assert check("megadepth", loftr, max_decode=None) == []
    assert np.array_equal(registry.open_dataset("megadepth", loftr)[0]["depth1"], depths[1])
    tmp_path = loftr / "train"
    (tmp_path / "scene_info").mkdir()
    (loftr / "index" / "scene_info_0.1_0.7" / "0001.npz").rename(tmp_path / "scene_info" / "0001.npz")
    small = registry.open_dataset("megadepth", tmp_path, resize_max=64)[0]
    assert small["image0"].shape[:2] == (48, 64) and small["depth0"].shape == (48, 64)
    assert np.allclose(small["scale0"], [2, 2])
    # the warp with the scaled K still maps pixels consistently (pixel-centre convention)
    assert np.allclose(small["K0"][:2, 2], (K[:2, 2] + 0.5) / 2 - 0.5)


def test_megadepth_malformed_roots_name_the_file(tmp_path):
    rng = np.random.default_rng(2)
    _write_megadepth(tmp_path, rng)
    bad_depth = tmp_path / "phoenix/S6/MegaDepth_v1/0001/dense0/depths/im1.h5"
    with h5py.File(bad_depth, "r+") as f:
        d = f["depth"][()]
        d[3, 4] = np.nan
        f["depth"][...] = d
    (tmp_path / "Undistorted_SfM/0001/images/im2.png").unlink()
    with h5py.File(tmp_path / "phoenix/S6/MegaDepth_v1/0001/dense0/depths/im0.h5", "w") as f:
        f.create_dataset("depth", data=np.ones((10, 10), np.float32))
    probs = check("megadepth", tmp_path, max_decode=None)
    text = _problems_text(probs)
    assert f"{bad_depth}: depth contains 1 NaN/infinite values" in text
    assert f"{tmp_path / 'Undistorted_SfM/0001/images/im2.png'}: missing image" in text
    assert "im0.h5: depth is 10x10, image im0.png is 128x96" in text
    with pytest.raises(DatasetError, match=r"im0\.h5: depth is 10x10 but its image .*im0\.png is 128x96"):
        registry.open_dataset("megadepth", tmp_path, min_overlap=0.5)[0]
    from fmrt_sfm.datasets.megadepth import read_depth_h5

    with pytest.raises(DatasetError, match=r"im1\.h5: depth contains 1 NaN"):
        read_depth_h5(bad_depth)


def test_megadepth_training_source_feeds_supervision(tmp_path):
    from fmrt_sfm.training.sources import SOURCES  # every source is registered there, explicitly
    from fmrt_sfm.training.supervision import coarse_supervision
    from fmrt_sfm.training.train import TrainConfig, collate

    rng = np.random.default_rng(3)
    _write_megadepth(tmp_path, rng)
    cfg = TrainConfig(size=[96, 64], batch_size=2, sources={"megadepth": {"root": str(tmp_path)}})
    ds = SOURCES["megadepth"]({"root": str(tmp_path), "min_overlap": 0.2}, cfg, 0)
    assert len(ds) == 2
    item = ds[0]
    assert item["source"] == "megadepth"
    assert item["image0"].shape == (1, 64, 96) and item["mask0"].shape == (8, 12)
    assert item["depth0"].shape == (64, 96) and item["K0"].shape == (3, 3) and item["T_0to1"].shape == (4, 4)
    # 128×96 fitted into 96×64 keeps the aspect: 85×64 → 80×64 (floored to /8), padding on the right
    assert item["mask0"][:, :10].all() and not item["mask0"][:, 10:].any()
    assert (item["depth0"][:, 80:] == 0).all() and (item["depth0"][:, :80] > 0).all()
    spv = coarse_supervision(collate([ds[0], ds[1]]))
    assert int(spv["spv_num_gt"].min()) > 20  # geometric GT exists: depth, K and T_0to1 agree
    with pytest.raises(DatasetError, match="unknown keys"):
        SOURCES["megadepth"]({"root": str(tmp_path), "bogus": 1}, cfg, 0)
    from fmrt_sfm.training.sources import build_sources  # the training loop's entry point finds it by name

    mixed = build_sources(TrainConfig(size=[96, 64], batch_size=2, epoch_steps=2,
                                      sources={"megadepth": {"root": str(tmp_path), "weight": 1.0}}))
    direct = SOURCES["megadepth"]({"root": str(tmp_path)}, cfg, 0)
    assert mixed[0]["source"] == "megadepth" and len(mixed) == 4
    assert torch.equal(mixed[1]["image0"], direct[1]["image0"]) and torch.equal(mixed[1]["depth1"], direct[1]["depth1"])


# ---------------------------------------------------------------------------------------- ScanNet

def test_rotate_quarter_matches_pixel_rotation():
    from fmrt_sfm.datasets.scannet import rotate_quarter

    rng = np.random.default_rng(4)
    img = rng.integers(0, 255, (6, 10), dtype=np.uint8)
    K = np.array([[50.0, 0, 4.2], [0, 55.0, 2.7], [0, 0, 1]])
    X = np.array([0.3, -0.2, 2.0, 1.0])
    for rot in range(4):
        im2, K2, R = rotate_quarter(img, K, rot)
        assert np.array_equal(im2, np.rot90(img, rot))
        p = K @ X[:3]
        p = p[:2] / p[2]
        q = K2 @ (R @ X)[:3]
        q = q[:2] / q[2]
        # move p through `rot` quarter turns of pixel coordinates: (x, y) → (y, W−1−x)
        w, h = img.shape[1], img.shape[0]
        for _ in range(rot):
            p = np.array([p[1], w - 1 - p[0]])
            w, h = h, w
        assert np.allclose(p, q), rot


def test_scannet_superglue_roundtrip_and_errors(tmp_path):
    rng = np.random.default_rng(5)
    imgs = [_rng_image(rng, 48, 64) for _ in range(2)]
    for i, im in enumerate(imgs):
        _write_rgb(tmp_path / "images" / f"scene0001_00_frame-00000{i}.png", im)
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    T = _pose(_rot("z", 10) @ _rot("y", 5), [0.1, -0.2, 0.3])
    line = lambda r0, r1: " ".join(["scene0001_00_frame-000000.png", "scene0001_00_frame-000001.png", str(r0), str(r1)]
                                   + [f"{v:.10g}" for v in np.concatenate([K.ravel(), K.ravel(), T.ravel()])])
    (tmp_path / "pairs_with_gt.txt").write_text(line(0, 0) + "\n" + line(1, 2) + "\n")
    assert check("scannet", tmp_path, max_decode=None) == []
    ds = registry.open_dataset("scannet", tmp_path)
    s = ds[0]
    assert np.array_equal(s["image0"], imgs[0]) and np.allclose(s["K1"], K) and np.allclose(s["T_0to1"], T)
    r = ds[1]
    assert r["image0"].shape == (64, 48, 3) and r["image1"].shape == (48, 64, 3)
    # a camera-0 point projects consistently in the rotated frames
    X0 = np.array([0.2, 0.1, 3.0, 1.0])
    X1 = T @ X0
    p1 = K @ X1[:3]
    p1 = p1[:2] / p1[2]
    # image 1 turned twice: (x, y) → (W−1−x, H−1−y); image 0 turned once: X0 → R0·X0 in its camera
    from fmrt_sfm.datasets.scannet import rotate_quarter

    _, _, R0 = rotate_quarter(imgs[0], K, 1)
    X0r = R0 @ X0
    q = r["K1"] @ (r["T_0to1"] @ X0r)[:3]
    q = q[:2] / q[2]
    assert np.allclose(q, [63 - p1[0], 47 - p1[1]])
    (tmp_path / "pairs_with_gt.txt").write_text(line(0, 0) + "\n" + line(0, 0).rsplit(" ", 1)[0] + "\n")
    probs = check("scannet", tmp_path)
    assert any(p.path == f"{tmp_path / 'pairs_with_gt.txt'}:2" and "expected 38 fields, found 37" in p.message
               for p in probs), _problems_text(probs)
    (tmp_path / "pairs_with_gt.txt").write_text(line(0, 0).replace("scene0001_00_frame-000001.png", "missing.png"))
    assert f"{tmp_path / 'images' / 'missing.png'}: missing image named on line 1" in _problems_text(check("scannet", tmp_path))


def test_scannet_loftr_npz_roundtrip(tmp_path):
    rng = np.random.default_rng(6)
    scene = tmp_path / "scene0707_00"
    c2w = [_pose(_rot("y", 0), [1, 2, 3]), _pose(_rot("y", 8), [1.1, 2, 3.05])]
    colors = [_rng_image(rng, 96, 128) for _ in range(2)]
    depths = [rng.integers(500, 4000, (48, 64)).astype(np.uint16) for _ in range(2)]
    depths[0][0, 0] = 0
    for f, (c, d, T) in zip((15, 30), zip(colors, depths, c2w)):
        (scene / "color").mkdir(parents=True, exist_ok=True)
        (scene / "depth").mkdir(exist_ok=True)
        (scene / "pose").mkdir(exist_ok=True)
        cv2.imwrite(str(scene / "color" / f"{f}.jpg"), c[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
        cv2.imwrite(str(scene / "depth" / f"{f}.png"), d)
        np.savetxt(scene / "pose" / f"{f}.txt", T)
    K = np.array([[58.0, 0, 31.5], [0, 58.0, 23.5], [0, 0, 1]])
    np.savez(tmp_path / "intrinsics.npz", scene0707_00=K)
    np.savez(tmp_path / "test.npz", name=np.array([[707, 0, 15, 30]]), score=np.array([0.5]))
    assert check("scannet", tmp_path, max_decode=None) == []
    s = registry.open_dataset("scannet", tmp_path)[0]
    assert s["name0"] == "scene0707_00/color/15.jpg" and s["image0"].shape == (48, 64, 3)
    assert np.allclose(s["scale0"], [2, 2]) and np.allclose(s["K0"], K)
    assert np.allclose(s["depth1"], depths[1] / 1000.0) and s["depth0"][0, 0] == 0
    assert np.allclose(s["T_0to1"], np.linalg.inv(c2w[1]) @ c2w[0])
    (scene / "pose" / "30.txt").write_text("-inf " * 16)
    (scene / "depth" / "15.png").unlink()
    text = _problems_text(check("scannet", tmp_path))
    assert f"{scene / 'pose' / '30.txt'}: pose contains NaN or infinite values" in text
    assert f"{scene / 'depth' / '15.png'}: missing depth file of frame 15" in text


# ---------------------------------------------------------------------------------------- HPatches

def test_hpatches_roundtrip_and_missing_files(tmp_path):
    rng = np.random.default_rng(7)
    Hs = {}
    for seq in ("i_fake", "v_fake"):
        ref = _rng_image(rng, 40, 50)
        (tmp_path / seq).mkdir()
        cv2.imwrite(str(tmp_path / seq / "1.ppm"), ref[:, :, ::-1])
        for k in (2, 3):
            H = np.array([[1.0 + 0.01 * k, 0.02, 3.0 * k], [-0.01, 0.98, 1.5], [1e-4, 2e-5, 1.0]]) * 2.0
            np.savetxt(tmp_path / seq / f"H_1_{k}", H)
            cv2.imwrite(str(tmp_path / seq / f"{k}.ppm"), cv2.warpPerspective(ref, H, (50, 40))[:, :, ::-1])
            Hs[(seq, k)] = H
    assert check("hpatches", tmp_path, max_decode=None) == []
    ds = registry.open_dataset("hpatches", tmp_path)
    assert len(ds) == 4
    splits = set()
    for s in ds:
        seq, k = s["name1"].split("/")[0], int(s["name1"][-5])
        H = Hs[(seq, k)]
        assert np.allclose(s["H_0to1"], H / H[2, 2]) and s["H_0to1"][2, 2] == 1
        assert np.array_equal(s["image1"], cv2.imread(str(tmp_path / s["name1"]))[:, :, ::-1])
        splits.add(s["meta"]["split"])
    assert splits == {"illumination", "viewpoint"}
    assert len(registry.open_dataset("hpatches", tmp_path, exclude=["v_fake"])) == 2
    (tmp_path / "v_fake" / "H_1_3").unlink()
    (tmp_path / "i_fake" / "H_1_2").write_text("1 0 0\n0 1 0\n0 0\n")
    text = _problems_text(check("hpatches", tmp_path))
    assert f"{tmp_path / 'v_fake' / 'H_1_3'}: missing homography for image 3.ppm" in text
    assert f"{tmp_path / 'i_fake' / 'H_1_2'}: homography must have 3x3 = 9 numbers, found 8" in text


# ---------------------------------------------------------------------------------------- 7-Scenes

def test_7scenes_depth_registration_and_missing_pose(tmp_path):
    from fmrt_sfm.datasets.rgbd7scenes import COLOR_K, DEPTH_K, register_depth

    d = np.full((480, 640), 2.0, np.float32)
    d[240, 320] = 3.0
    r = register_depth(d)
    assert r[240, 320] == 3.0 and r[240, 321] == 2.0
    assert r[0, 0] == 0 and r[240, 10] == 0  # colour rays outside the narrower depth view
    # a colour pixel and the depth pixel on the same ray carry the same value
    u = 500
    xd = 320 + DEPTH_K[0, 0] / COLOR_K[0, 0] * (u - 320)
    d2 = np.zeros_like(d)
    d2[100:380, int(round(xd))] = 5.0
    assert register_depth(d2)[240, u] == 5.0

    rng = np.random.default_rng(8)
    seq = tmp_path / "seq-01"
    seq.mkdir()
    c2w = [_pose(np.eye(3), [0, 0, 0]), _pose(_rot("y", 3), [0.05, 0, 0])]
    for i in range(2):
        _write_rgb(seq / f"frame-00000{i}.color.png", _rng_image(rng, 480, 640))
        dep = np.full((480, 640), 1500, np.uint16)
        dep[:10] = 65535
        cv2.imwrite(str(seq / f"frame-00000{i}.depth.png"), dep)
        np.savetxt(seq / f"frame-00000{i}.pose.txt", c2w[i])
    (tmp_path / "TestSplit.txt").write_text("sequence1\n")
    (tmp_path / "TrainSplit.txt").write_text("sequence1\nsequence2\n")
    text = _problems_text(check("7scenes", tmp_path))
    assert f"{tmp_path / 'seq-02'}: sequence2 listed in TrainSplit.txt not found" in text
    (tmp_path / "TrainSplit.txt").write_text("sequence1\n")
    assert check("7scenes", tmp_path, max_decode=None) == []
    s = registry.open_dataset("7scenes", tmp_path, depth="raw")[0]
    assert np.allclose(s["T_0to1"], np.linalg.inv(c2w[1]) @ c2w[0])
    assert (s["depth0"][:10] == 0).all() and np.allclose(s["depth0"][10:], 1.5)
    (seq / "frame-000001.pose.txt").unlink()
    assert f"{seq / 'frame-000001.pose.txt'}: missing pose of seq-01/frame-000001.color.png" in \
        _problems_text(check("7scenes", tmp_path))


# ---------------------------------------------------------------------------------------- COLMAP

def _write_colmap(root: Path, rng, model_name="PINHOLE", params=(80.0, 80.0, 32.0, 24.0)):
    import pycolmap

    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model=model_name, width=64, height=48, params=list(params), camera_id=1)
    rec.add_camera_with_trivial_rig(cam)
    poses = [pycolmap.Rigid3d(pycolmap.Rotation3d(_rot("y", 4 * i)), np.array([-0.2 * i, 0, 0])) for i in range(3)]
    # 30 3D points: the first 20 seen by all three images, the others by images 0 and 1 only
    pts = rng.uniform([-1, -1, 4], [1, 1, 6], (30, 3))
    seen = [(0, 1, 2) if k < 20 else (0, 1) for k in range(30)]
    obs = {i: [] for i in range(3)}  # image → list of (point index, uv)
    for k, X in enumerate(pts):
        for i in seen[k]:
            xc = poses[i].matrix() @ np.append(X, 1)
            obs[i].append((k, np.array([80 * xc[0] / xc[2] + 32, 80 * xc[1] / xc[2] + 24])))
    for i, P in enumerate(poses):
        im = pycolmap.Image(name=f"im{i}.png", camera_id=1, image_id=i + 1,
                            points2D=[pycolmap.Point2D(uv) for _, uv in obs[i]])
        rec.add_image_with_trivial_frame(im, P)
        _write_rgb(root / "images" / f"im{i}.png", _rng_image(rng, 48, 64))
    for k, X in enumerate(pts):
        track = pycolmap.Track()
        for i in seen[k]:
            track.add_element(i + 1, [o[0] for o in obs[i]].index(k))
        rec.add_point3D(X, track)
    out = root / "sparse" / "0"
    out.mkdir(parents=True)
    rec.write(str(out))
    return [np.vstack([P.matrix(), [0, 0, 0, 1]]) for P in poses]


def test_colmap_roundtrip(tmp_path):
    rng = np.random.default_rng(9)
    poses = _write_colmap(tmp_path, rng)
    assert check("colmap", tmp_path, max_decode=None) == []
    ds = registry.open_dataset("colmap", tmp_path, min_covisible=15)
    assert ds.names() == [("im0.png", "im1.png"), ("im0.png", "im2.png"), ("im1.png", "im2.png")]
    assert len(registry.open_dataset("colmap", tmp_path, min_covisible=25)) == 1  # only (0,1) shares 30
    s = ds[0]
    assert np.allclose(s["K0"], [[80, 0, 31.5], [0, 80, 23.5], [0, 0, 1]])  # COLMAP (0.5,0.5) → our (0,0)
    assert np.allclose(s["T_0to1"], poses[1] @ np.linalg.inv(poses[0]))
    assert s["meta"]["covisible"] == 30
    (tmp_path / "images" / "im2.png").unlink()
    assert f"{tmp_path / 'images' / 'im2.png'}: missing image registered in the model" in \
        _problems_text(check("colmap", tmp_path))


def test_colmap_refuses_distorted_cameras(tmp_path):
    rng = np.random.default_rng(10)
    _write_colmap(tmp_path, rng, "SIMPLE_RADIAL", (80.0, 32.0, 24.0, 0.05))
    with pytest.raises(DatasetError, match="distortion; undistort the model"):
        registry.open_dataset("colmap", tmp_path)
    assert len(registry.open_dataset("colmap", tmp_path, allow_distorted=True)) == 3


# ---------------------------------------------------------------------------------------- InLoc

def _write_inloc(root: Path, rng):
    import shutil

    q = root / "query" / "iphone7"
    q.mkdir(parents=True)
    cv2.imwrite(str(q / "IMG_0001.JPG"), _rng_image(rng, 60, 80))
    P = _pose(_rot("z", 30), [10.0, -2.0, 0.5])
    xyz = np.load(MAT_DIR / "xyzcut_expected.npy")
    for k, (floor, scan) in enumerate([("DUC1", "024"), ("DUC2", "100")]):
        d = root / "database" / "cutouts" / floor / scan
        d.mkdir(parents=True)
        name = f"DUC_cutout_{scan}_30_0.jpg"
        cv2.imwrite(str(d / name), _rng_image(rng, 6, 8))
        if k == 0:
            shutil.copy(MAT_DIR / "xyzcut_scipy_v5_compressed.mat", d / (name + ".mat"))
        else:  # MATLAB v7.3 layout: HDF5 with a 512-byte user block, axes reversed
            with h5py.File(d / (name + ".mat"), "w", userblock_size=512) as f:
                ds = f.create_dataset("XYZcut", data=xyz.T)
                ds.attrs["MATLAB_class"] = np.bytes_(b"double")
            with open(d / (name + ".mat"), "r+b") as f:
                f.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64".ljust(116, b" "))
        t = root / "database" / "alignments" / floor / "transformations"
        t.mkdir(parents=True)
        lines = ["scan alignment", "P_before"] + [" ".join(map(str, r)) for r in np.eye(4)] + ["P_after_GICP"] + \
                [" ".join(f"{v:.12g}" for v in r) for r in P] + [""]
        (t / f"DUC_trans_{scan}.txt").write_text("\n".join(lines))
    (root / "query" / "gt_poses.txt").write_text("IMG_0001.JPG 0.7071067811865476 0 0.7071067811865476 0 1 2 3 DUC2\n")
    (root / "pairs.txt").write_text("query/iphone7/IMG_0001.JPG database/cutouts/DUC1/024/DUC_cutout_024_30_0.jpg\n"
                                    "query/iphone7/IMG_0001.JPG database/cutouts/DUC2/100/DUC_cutout_100_30_0.jpg\n")
    return P, xyz


def test_inloc_helpers_and_reader(tmp_path):
    from fmrt_sfm.datasets import inloc

    rng = np.random.default_rng(11)
    P, xyz = _write_inloc(tmp_path, rng)
    assert check("inloc", tmp_path, max_decode=None, pairs="pairs.txt") == []
    assert inloc.list_queries(tmp_path) == ["query/iphone7/IMG_0001.JPG"]
    cuts = inloc.list_cutouts(tmp_path, "DUC1")
    assert [c.name for c in cuts] == ["database/cutouts/DUC1/024/DUC_cutout_024_30_0.jpg"]
    assert (cuts[0].floor, cuts[0].scan, cuts[0].building, cuts[0].yaw, cuts[0].pitch) == ("DUC1", "024", "DUC", 30, 0)
    assert len(inloc.list_cutouts(tmp_path)) == 2
    assert np.allclose(inloc.load_alignment(tmp_path, "DUC2", "100"), P)
    for c in inloc.list_cutouts(tmp_path):
        assert np.array_equal(inloc.load_xyzcut(tmp_path, c, np.float64), xyz, equal_nan=True)
        fl = inloc.cutout_points(tmp_path, c)
        expect = xyz @ P[:3, :3].T + P[:3, 3]
        assert np.allclose(fl, expect, equal_nan=True, atol=1e-5) and np.isnan(fl[0, 0]).all()
    cam = inloc.query_camera(4032, 3024)
    assert cam["model"] == "SIMPLE_PINHOLE" and np.allclose(cam["params"], [3136.0, 2016.0, 1512.0])
    assert np.allclose(inloc.query_K(1008, 756), [[784, 0, 503.5], [0, 784, 377.5], [0, 0, 1]])
    ds = registry.open_dataset("inloc", tmp_path, pairs="pairs.txt")
    s = ds[1]
    assert s["image1"].shape == (6, 8, 3) and s["xyz1"].shape == (6, 8, 3) and s["meta"]["floor"] == "DUC2"
    assert np.allclose(s["K0"], inloc.query_K(80, 60))
    T = s["meta"]["T_world0"]  # from query/gt_poses.txt, looked up by basename (hloc's InLoc naming)
    assert np.allclose(T[:3, :3], _rot("y", 90), atol=1e-9) and np.allclose(T[:3, 3], [1, 2, 3])
    assert s["meta"]["gt_floor"] == "DUC2"
    gt = tmp_path / "query" / "gt_poses.txt"
    gt.write_text(gt.read_text() + "IMG_9999.JPG 1 0 0 0 0 0 0\n")
    assert f"{gt}: pose for unknown query 'IMG_9999.JPG'" in _problems_text(check("inloc", tmp_path))
    # malformed: missing .mat, broken alignment
    (tmp_path / "database/cutouts/DUC1/024/DUC_cutout_024_30_0.jpg.mat").unlink()
    al = tmp_path / "database/alignments/DUC2/transformations/DUC_trans_100.txt"
    al.write_text(al.read_text().replace("P_after_GICP\n", "P_after_GICP\n1 2\n"))
    text = _problems_text(check("inloc", tmp_path))
    assert "DUC_cutout_024_30_0.jpg.mat: missing XYZcut file of cutout DUC_cutout_024_30_0.jpg" in text
    assert f"{al}: P_after_GICP must be 4x4" in text or f"{al}: P_after_GICP rows" in text, text


# ---------------------------------------------------------------------------------------- multiview / folder / CLI

def test_multiview_name_resolution_and_poses(tmp_path):
    rng = np.random.default_rng(12)
    Ts = [_pose(_rot("y", 5 * i), [0, 0, 0]) for i in range(3)]
    lines = ["# K = 100 0 31.5 0 100 23.5 0 0 1", "# image R C"]
    for i, T in enumerate(Ts):
        _write_rgb(tmp_path / f"100_71{i:02d}.png", _rng_image(rng, 48, 64))
        C = np.array([0.1 * i, 0.2, -0.3])
        T[:3, 3] = -T[:3, :3] @ C
        lines.append(f"images/{i:05d}.jpg " + " ".join(map(str, T[:3, :3].ravel())) + " " + " ".join(map(str, C)))
    (tmp_path / "poses_openmvg.txt").write_text("\n".join(lines) + "\n")
    assert check("multiview", tmp_path, max_decode=None) == []
    ds = registry.open_dataset("multiview", tmp_path)
    assert ds.names() == [("100_7100.png", "100_7101.png"), ("100_7100.png", "100_7102.png"), ("100_7101.png", "100_7102.png")]
    assert np.allclose(ds[2]["T_0to1"], Ts[2] @ np.linalg.inv(Ts[1]))
    assert np.allclose(ds.cameras()["100_7101.png"]["cam_from_world"], Ts[1])
    with pytest.raises(DatasetError, match="K.txt: intrinsics file not found"):
        registry.open_dataset("multiview", tmp_path, intrinsics="file")
    (tmp_path / "poses_openmvg.txt").write_text("\n".join(lines[:2] + [lines[2].replace(" 0.2 ", " x ")]))
    assert "poses_openmvg.txt:3" in _problems_text(check("multiview", tmp_path))


def test_folder_and_cli(tmp_path, capsys):
    from fmrt_sfm.cli import main

    rng = np.random.default_rng(13)
    for n in ("a.png", "sub/b.jpg", "c.png"):
        _write_rgb(tmp_path / n, _rng_image(rng, 20, 30))
    ds = registry.open_dataset("folder", tmp_path, pairs="all")
    assert ds.names() == [("a.png", "c.png"), ("a.png", "sub/b.jpg"), ("c.png", "sub/b.jpg")]
    assert main(["datasets", "check", "folder", str(tmp_path)]) == 0
    assert "OK" in capsys.readouterr().out
    (tmp_path / "pairs.txt").write_text("a.png sub/zzz.jpg\n")
    assert main(["datasets", "check", "folder", str(tmp_path), "-o", "pairs=pairs.txt"]) == 1
    out = capsys.readouterr().out
    assert f"{tmp_path / 'sub/zzz.jpg'}: image named in pairs.txt not found" in out
    (tmp_path / "c.png").write_bytes(b"\x89PNG broken")
    assert main(["datasets", "check", "folder", str(tmp_path), "--json"]) == 1
    rep = json.loads(capsys.readouterr().out)
    assert any(p["path"] == str(tmp_path / "c.png") and "cannot decode" in p["message"] for p in rep["problems"])
    assert main(["datasets", "check", "nope", str(tmp_path)]) == 2
    assert "unknown dataset format 'nope'" in capsys.readouterr().err
    assert main(["datasets", "check", "folder", str(tmp_path), "-o", "bogus=1"]) == 2
    assert main(["datasets", "formats"]) == 0 and "megadepth" in capsys.readouterr().out
