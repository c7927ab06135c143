"""`fmrt-sfm export` (issue #18): pycolmap's undistortion into the gaussian-splatting layout, and
nerfstudio's transforms.json, read back and checked against the model (known answer)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from fmrt_sfm.cli import main as cli_main
from fmrt_sfm.errors import UserError
from fmrt_sfm.sfm.export import export_model

PHOTOS = Path(__file__).parent / "data" / "photos"


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    """A rendered room's exact model (PINHOLE) turned into SIMPLE_RADIAL with k1 = 0.05, so that
    undistortion has work to do and the undistorted images are what the cameras project to."""
    from fmrt_sfm.synthetic.generate import generate_colmap

    root = tmp_path_factory.mktemp("exp") / "scene"
    generate_colmap(root, seed=2, scene="room", n_views=4, size=(320, 240), photos=str(PHOTOS), n_points=300)
    rec = pycolmap.Reconstruction(str(root / "sparse" / "0"))
    for cam in rec.cameras.values():
        f, cx, cy = cam.params[0], cam.params[2], cam.params[3]
        rec.cameras[cam.camera_id] = pycolmap.Camera(model="SIMPLE_RADIAL", width=cam.width, height=cam.height,
                                                     params=[f, cx, cy, 0.05], camera_id=cam.camera_id)
    dist = root / "distorted"
    dist.mkdir()
    rec.write_binary(str(dist))
    return root, dist, pycolmap.Reconstruction(str(dist))


def _centres(rec):
    return {im.name: np.asarray(im.projection_center()) for im in rec.images.values() if im.has_pose}


def test_colmap_undistorted_layout_reads_back_with_the_same_cameras(model, tmp_path):
    root, dist, rec = model
    out = export_model(dist, root / "images", tmp_path / "gs", "colmap-undistorted")
    und = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert {c.model.name for c in und.cameras.values()} <= {"PINHOLE", "SIMPLE_PINHOLE"}
    assert sorted(p.name for p in (out / "images").iterdir()) == sorted(im.name for im in rec.images.values())
    a, b = _centres(rec), _centres(und)
    assert a.keys() == b.keys() and all(np.allclose(a[n], b[n], atol=1e-9) for n in a)
    assert und.num_points3D() == rec.num_points3D()
    # a 3D point projects in the undistorted model where the distorted camera's point, undistorted, is
    p = next(iter(rec.points3D.values()))
    el = p.track.elements[0]
    im_d, im_u = rec.images[el.image_id], und.images[el.image_id]
    xy_d = rec.cameras[im_d.camera_id].img_from_cam(np.asarray([im_d.cam_from_world() * p.xyz]))
    ray = rec.cameras[im_d.camera_id].cam_from_img(xy_d)
    xy_u = und.cameras[im_u.camera_id].img_from_cam(np.c_[ray, np.ones(len(ray))])
    assert np.allclose(xy_u, und.cameras[im_u.camera_id].img_from_cam(np.asarray([im_u.cam_from_world() * p.xyz])),
                       atol=1e-6)
    # re-running is a no-op; another format into the same folder needs --overwrite
    assert export_model(dist, root / "images", out, "colmap-undistorted") == out
    with pytest.raises(UserError, match="other inputs or options"):
        export_model(dist, root / "images", out, "nerfstudio")


def test_nerfstudio_transforms_reproduce_the_cameras(model, tmp_path, capsys):
    root, dist, rec = model
    rc = cli_main(["export", str(dist), "--format", "nerfstudio", "--images", str(root / "images"),
                   "--out", str(tmp_path / "ns")])
    assert rc == 0
    t = json.loads((tmp_path / "ns" / "transforms.json").read_text())
    und = pycolmap.Reconstruction(str(tmp_path / "ns" / "sparse" / "0"))
    by = {im.name: im for im in und.images.values()}
    assert t["camera_model"] == "PINHOLE" and len(t["frames"]) == len(by)
    X = np.array([p.xyz for p in list(und.points3D.values())[:50]])
    for fr in t["frames"]:
        name = fr["file_path"].split("/", 1)[1]
        assert (tmp_path / "ns" / fr["file_path"]).is_file()
        c2w = np.array(fr["transform_matrix"])
        im = by[name]
        assert np.allclose(c2w[:3, 3], im.projection_center(), atol=1e-9)  # camera centre
        # OpenGL camera: a point in front has z < 0; project with fl/cx/cy and y flipped
        Xc = (np.linalg.inv(c2w) @ np.c_[X, np.ones(len(X))].T).T[:, :3]
        front = Xc[:, 2] < 0
        u = fr["fl_x"] * Xc[front, 0] / -Xc[front, 2] + fr["cx"]
        v = -fr["fl_y"] * Xc[front, 1] / -Xc[front, 2] + fr["cy"]
        ref = und.cameras[im.camera_id].img_from_cam(np.asarray([im.cam_from_world() * x for x in X[front]]))
        assert front.any() and np.allclose(np.c_[u, v], ref, atol=1e-6)


def test_bad_export_input_is_one_line(model, tmp_path, capsys):
    root, dist, _ = model
    rc = cli_main(["export", str(tmp_path / "nope"), "--images", str(root / "images"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "model folder not found" in err[0] and not (tmp_path / "o").exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    rc = cli_main(["export", str(dist), "--images", str(empty), "--out", str(tmp_path / "o")])
    assert rc == 2 and "are not there" in capsys.readouterr().err


def _cut(path: Path, how: str) -> None:
    data = path.read_bytes()
    path.write_bytes({"empty": b"", "mid": data[: len(data) // 2], "last-byte": data[:-1]}[how])


def _limit_memory():
    import resource

    cap = 4 << 30  # pycolmap took 22 GB for an empty points3D.bin
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))


@pytest.mark.parametrize("name,how", [("points3D.bin", "empty"), ("images.bin", "mid"), ("cameras.bin", "last-byte")])
def test_a_damaged_export_input_is_one_line_naming_the_file(model, tmp_path, name, how):
    import shutil
    import subprocess
    import sys

    root, dist, _ = model
    bad = tmp_path / "model"
    shutil.copytree(dist, bad)
    _cut(bad / name, how)
    r = subprocess.run([sys.executable, "-m", "fmrt_sfm", "export", str(bad), "--images", str(root / "images"),
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=600,
                       preexec_fn=_limit_memory)
    err = [ln for ln in r.stderr.splitlines() if ": error: " in ln]
    assert r.returncode == 2 and len(err) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert err[0].startswith(f"fmrt-sfm export: error: {bad / name}: damaged COLMAP model file: ")
    assert not (tmp_path / "o").exists()


def test_a_damaged_export_in_out_is_exported_again(model, tmp_path, caplog):
    root, dist, _ = model
    out = export_model(dist, root / "images", tmp_path / "e")
    sparse = out / "sparse" / "0"
    good = {p.name: p.read_bytes() for p in sorted(sparse.iterdir())}
    _cut(sparse / "points3D.bin", "empty")  # e.g. a full disk during the first export
    with caplog.at_level("INFO", logger="fmrt_sfm"):
        export_model(dist, root / "images", out)
    assert "up to date" not in caplog.text and "points3D.bin: damaged COLMAP model file" in caplog.text
    assert "exporting again" in caplog.text
    assert {p.name: p.read_bytes() for p in sorted(sparse.iterdir())} == good
