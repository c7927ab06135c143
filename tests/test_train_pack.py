"""The GPU window (issue #40): the pack builder, run.sh in a copy of the tree with only torch,
numpy, h5py and OpenCV, the compact label files and the pieces of the training loop a window
relies on (time budget, mirror, compact resume, cosine-by-time lr, bf16 autocast).

Everything is built from repository-local inputs (a rendered room labelled with SIFT, the test
photo pool, the shipped weights), so no test here needs ../shared."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import torch

from fmrt_sfm.errors import UserError

REPO = Path(__file__).resolve().parents[1]
PHOTOS = REPO / "tests" / "data" / "photos"
DEMO = REPO / "fmrt_sfm" / "demo" / "lund" / "images"
LABELS = REPO / "data" / "labels"
# what the GPU machine's Python has that the training path may use (and torch's own requirements)
ALLOWED = ("torch", "torchgen", "functorch", "numpy", "numpy.libs", "h5py", "h5py.libs", "cv2",
           "opencv_python_headless.libs", "typing_extensions.py", "sympy", "mpmath", "networkx", "jinja2",
           "markupsafe", "filelock", "fsspec")


# -- fixtures -------------------------------------------------------------------------------------
VAL_SCENE = "vggsfm_british_museum"  # a declared validation scene's name


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """A multi-view root of two scenes holding the same rendered room (8 views at 640×480), one
    named as a training scene and one as a declared validation scene, and their label set,
    written by the real label command with the SIFT teacher."""
    from fmrt_sfm.sfm.labels import label_scenes
    from fmrt_sfm.synthetic.generate import generate_colmap

    tmp = tmp_path_factory.mktemp("room")
    # seed 1: 5 pairs pass the validation filter (overlap 0.1-0.7, ≥ 50 shared), stable over
    # relabelling; seed 3 left one pair, whose score moved with the teacher's nondeterministic mapping
    generate_colmap(tmp / "render", seed=1, scene="room", n_views=8, size=(640, 480), photos=str(PHOTOS),
                    n_points=500)
    root = tmp / "root"
    for scene in ("room", VAL_SCENE):
        shutil.copytree(tmp / "render" / "images", root / scene / "images")
    labels = tmp / "labels"
    label_scenes(root, labels, work=tmp / "work", matcher="sift", progress=False)  # the teacher's files stay out
    return root, labels


@pytest.fixture(scope="module")
def minimal_python(tmp_path_factory):
    """(python, PYTHONPATH) of a Python that sees only :data:`ALLOWED` of this venv's packages
    (``-S``: no site-packages, no .pth files, so neither pycolmap nor kornia nor the editable
    install of fmrt_sfm); what the device's Python has, less what the training path must not need."""
    import site

    sp = Path(next(p for p in site.getsitepackages() if (Path(p) / "torch").is_dir()))
    d = tmp_path_factory.mktemp("minpy")
    (d / "site").mkdir()
    for n in ALLOWED:
        if (sp / n).exists():
            (d / "site" / n).symlink_to(sp / n)
    py = d / "python"
    py.write_text(f'#!/bin/sh\nexec "{sys.executable}" -S "$@"\n')
    py.chmod(0o755)
    r = subprocess.run([str(py), "-c", "import torch, numpy, h5py, cv2\n"
                        "for m in ('pycolmap', 'kornia', 'fmrt_sfm', 'scipy', 'tqdm'):\n"
                        "    try:\n        __import__(m)\n    except ImportError:\n        pass\n"
                        "    else:\n        raise SystemExit(m + ' importable')"],
                       env={**_clean_env(), "PYTHONPATH": str(d / "site")}, capture_output=True, text=True, cwd=d)
    assert r.returncode == 0, r.stderr
    return py, d / "site"


def _clean_env():
    env = {k: v for k, v in os.environ.items() if k not in ("FMRT_SHARED_DATA", "PYTHONPATH", "OUT")}
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    return env


def _copy_tree(dst: Path) -> Path:
    """What a device call sends of the repository (its tracked files as they are in the working tree,
    and untracked files git does not ignore) in a fresh git checkout."""
    names = subprocess.run(["git", "-C", str(REPO), "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                           capture_output=True, check=True).stdout.decode().split("\0")
    for n in filter(None, names):
        src = REPO / n
        if src.is_file():
            (dst / n).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / n)
    subprocess.run(["git", "init", "-q", str(dst)], check=True)
    subprocess.run(["git", "-C", str(dst), "add", "-A"], check=True)
    return dst


def _cli(args, cwd, python=sys.executable, pythonpath=None, **kw):
    env = _clean_env()
    env["PYTHONPATH"] = os.pathsep.join(str(p) for p in [pythonpath, cwd] if p)
    return subprocess.run([str(python), "-m", "fmrt_sfm", *args], cwd=cwd, env=env, capture_output=True, text=True,
                          **kw)


# -- the numpy cameras ----------------------------------------------------------------------------
def test_numpy_cameras_agree_with_pycolmap_on_every_committed_label_camera():
    """Training reads the labels without pycolmap: the numpy models must project and unproject as
    pycolmap does, for the cameras the label files hold (and the other models it implements)."""
    import pycolmap

    from fmrt_sfm.geometry import NumpyCamera

    rng = np.random.default_rng(0)
    cams = []
    for p in sorted(LABELS.glob("*/*.h5")):
        with h5py.File(p, "r") as f:
            cams += [(a["camera_model"], int(a["width"]), int(a["height"]), list(a["params"]))
                     for a in (f["images"][k].attrs for k in f["images"])]
    assert len(cams) > 300
    cams += [("OPENCV", 640, 480, [500, 510, 320, 240, -0.1, 0.02, 0.001, -0.002]),
             ("RADIAL", 640, 480, [500, 320, 240, -0.1, 0.02]), ("PINHOLE", 640, 480, [500, 510, 320, 240]),
             ("SIMPLE_PINHOLE", 640, 480, [500, 320, 240])]
    folded = 0
    for model, w, h, params in cams:
        ref = pycolmap.Camera(model=str(model), width=w, height=h, params=params)
        cam = NumpyCamera(model, w, h, params)
        px = rng.uniform([0, 0], [w, h], (200, 2))
        mine, theirs = cam.cam_from_img(px), np.asarray(ref.cam_from_img(px))
        both = np.isfinite(mine).all(1) & np.isfinite(theirs).all(1)
        np.testing.assert_allclose(mine[both], theirs[both], rtol=0, atol=1e-7)  # pycolmap stops at a 1e-5 step
        differ = np.isfinite(mine).all(1) != np.isfinite(theirs).all(1)
        if differ.any():  # only beyond the radius where the distortion folds back, where this says none
            assert model == "SIMPLE_RADIAL" and params[3] < 0 and np.isnan(mine[differ]).all()
            rd = np.linalg.norm((px[differ] - params[1:3]) / params[0], axis=1)
            assert (rd >= (2 / 3) / np.sqrt(-3 * params[3])).all()
            folded += int(differ.sum())
        X = np.concatenate([rng.uniform(-0.6, 0.6, (200, 2)), rng.uniform(0.5, 3, (200, 1))], 1)
        np.testing.assert_allclose(cam.img_from_cam(X), ref.img_from_cam(X), rtol=0, atol=1e-8)
        assert cam.mean_focal_length() == pytest.approx(ref.mean_focal_length())
        np.testing.assert_allclose(cam.calibration_matrix(), ref.calibration_matrix())
        assert cam.model.name == ref.model.name and cam.focal_length_x == pytest.approx(ref.focal_length_x)
    assert folded < 1e-3 * 200 * len(cams)  # one degenerate SfM camera (castle P19, k = -385)
    behind = NumpyCamera("SIMPLE_RADIAL", 640, 480, [500, 320, 240, 0.01]).img_from_cam([[0.1, 0.2, -1.0]])
    assert np.isnan(behind).all()
    with pytest.raises(ValueError, match="needs pycolmap"):
        NumpyCamera("FISHEYE", 640, 480, [1, 2, 3])


# -- compact label files --------------------------------------------------------------------------
def _as_written_before_compaction(src: Path, dst: Path) -> None:
    """A label file in the layout the writer used before compaction: uncompressed datasets,
    3D points in float64 and each image's reprojections stored."""
    from fmrt_sfm.datasets.sfm_labels import SceneLabels

    lab = SceneLabels(src)
    with h5py.File(src, "r") as f, h5py.File(dst, "w") as g:
        def copy(a, b):
            b.attrs.update(dict(a.attrs))
            for k, v in a.items():
                if isinstance(v, h5py.Group):
                    copy(v, b.create_group(k))
                else:
                    data = v[()]
                    b.create_dataset(k, data=data.astype(np.float64) if data.dtype == np.float32 else data)
        copy(f, g)
        for k, im in enumerate(lab.images):
            if "reprojection" not in g["images"][str(k)]:
                g["images"][str(k)].create_dataset("reprojection", data=np.asarray(im.reprojection, np.float64))


@pytest.mark.slow
def test_compact_labels_keep_what_readers_see_and_the_index_in_step(tmp_path):
    from fmrt_sfm.datasets.sfm_labels import SceneLabels, compact_label_set, read_index
    from fmrt_sfm.io.atomic import file_sha256

    src = LABELS / "train_multiview"
    scenes = ["bundler_et", "vggsfm_cake"]
    index = read_index(src)
    index["scenes"] = {s: index["scenes"][s] for s in scenes}
    d = tmp_path / "set"
    d.mkdir()
    for s in scenes:  # the committed sets are compact already: write them out as the old writer did
        _as_written_before_compaction(src / f"{s}.h5", d / f"{s}.h5")
        index["scenes"][s]["sha256"] = file_sha256(d / f"{s}.h5")
    (d / "index.json").write_text(json.dumps(index, indent=1, sort_keys=True) + "\n")
    before = {s: SceneLabels(d / f"{s}.h5") for s in scenes}
    before_size = {s: (d / f"{s}.h5").stat().st_size for s in scenes}
    r = _cli(["datasets", "compact-labels", str(d)], cwd=REPO, pythonpath=REPO)
    assert r.returncode == 0, r.stderr
    sizes = {s: (d / f"{s}.h5").stat().st_size for s in scenes}
    for s in scenes:
        a, b = before[s], SceneLabels(d / f"{s}.h5")
        assert sizes[s] < 0.6 * before_size[s]
        assert read_index(d)["scenes"][s]["sha256"] == file_sha256(d / f"{s}.h5")
        np.testing.assert_array_equal(a.pairs, b.pairs)
        np.testing.assert_array_equal(a.overlap, b.overlap)
        for ia, ib in zip(a.images, b.images):
            assert ia.name == ib.name
            np.testing.assert_array_equal(ia.xy, ib.xy)
            np.testing.assert_array_equal(ia.point3D, ib.point3D)
            np.testing.assert_allclose(ib.reprojection, ia.reprojection, atol=1e-3)  # now projected on reading
        for m in range(len(a.pairs)):
            for x, y in zip(a.correspondences(m), b.correspondences(m)):
                np.testing.assert_array_equal(x, y)
        np.testing.assert_allclose(b.xyz, a.xyz, rtol=1e-6)
    ok = _cli(["datasets", "check", "sfm_labels", str(d)], cwd=REPO, pythonpath=REPO)
    assert "sha256 differs" not in ok.stdout + ok.stderr
    # a second run changes nothing; a file changed after labelling is refused, not blessed
    sha = file_sha256(d / "bundler_et.h5")
    assert compact_label_set(d)["bundler_et"][1] == sizes["bundler_et"] and file_sha256(d / "bundler_et.h5") == sha
    with h5py.File(d / "vggsfm_cake.h5", "a") as f:
        f.attrs["scene"] = "edited"
    with pytest.raises(UserError, match="sha256 differs"):
        compact_label_set(d)


# -- the pack -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tree(room, tmp_path_factory):
    """A copy of the repository (no ../shared beside it) holding the room's label set, and a pack
    built in it from the room's photos downscaled to 320 px and the test photo pool."""
    root, labels = room
    base = tmp_path_factory.mktemp("copy")
    repo = _copy_tree(base / "repo")
    shutil.copytree(labels, repo / "data" / "labels" / "room")
    r = _cli(["train-pack", "--out", "pack", "--labels", "data/labels/room", "--images", str(root),
              "--photos", "tests/data/photos", "--max-side", "320"], cwd=repo, pythonpath=repo)
    assert r.returncode == 0, r.stderr
    return repo, root, r.stdout


@pytest.mark.slow
def test_pack_holds_downscaled_photos_a_config_inside_the_tree_and_states_its_sizes(tree):
    repo, root, stdout = tree
    pack = repo / "pack"
    m = json.loads((pack / "manifest.json").read_text())
    assert "pack: pack" in stdout and "tree:" in stdout and "MiB" in stdout
    assert m["labels"]["train_scenes"] == ["room"] and m["labels"]["validation_scenes"] == [VAL_SCENE]
    labelled = 0
    for f in (repo / "data" / "labels" / "room").glob("*.h5"):
        with h5py.File(f, "r") as h:
            labelled += len(h["images"])
    assert m["jpeg"]["max_side"] == 320 and m["images"]["photos"] == labelled >= 14  # every labelled image
    img = cv2.imread(str(pack / "train_multiview" / "room" / "images" / sorted(os.listdir(root / "room" / "images"))[0]))
    assert img.shape[:2] == (240, 320)
    assert sorted(p.name for p in (pack / "photos").iterdir()) == sorted(p.name for p in PHOTOS.iterdir())
    cfg = json.loads((pack / "config.json").read_text())
    paths = [cfg["init_weights"]] + [v for s in cfg["sources"].values() for k, v in s.items()
                                     if k in ("labels", "images", "root", "photos")]
    for p in paths:  # relative, inside the pack or the tree, and there
        assert not Path(p).is_absolute() and (repo / p).exists(), p
    assert "pack/run.sh" in (pack / "README.md").read_text() and "fmrt-sfm train score" in (pack / "README.md").read_text()
    assert sum(p.stat().st_size for p in pack.rglob("*") if p.is_file()) == m["bytes"]["pack"]
    ignored = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--ignored", "pack"],
                             capture_output=True, text=True).stdout
    assert ignored.startswith("!!")  # the pack is ignored: it travels only when a call carries it


@pytest.mark.slow
def test_pack_refuses_a_budget_it_cannot_fit_and_writes_nothing(tree):
    repo, root, _ = tree
    args = ["train-pack", "--labels", "data/labels/room", "--images", str(root), "--photos", "tests/data/photos",
            "--max-side", "320"]
    tracked = sum((repo / n).stat().st_size for n in subprocess.run(
        ["git", "-C", str(repo), "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        capture_output=True).stdout.decode().split("\0") if n and (repo / n).is_file())
    budget = f"{(tracked + 50_000) / 2 ** 20:.4f}"  # room for 50 kB: less than the photos take
    (repo / "runs").mkdir(exist_ok=True)
    r = _cli([*args, "--out", "runs/pack2", "--budget-mib", budget], cwd=repo, pythonpath=repo)  # runs/ is ignored
    assert r.returncode == 2 and "does not fit" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert list((repo / "runs").iterdir()) == []  # nothing half-written
    before = (repo / "pack" / "manifest.json").read_text()
    r = _cli([*args, "--out", "pack", "--budget-mib", budget], cwd=repo, pythonpath=repo)
    assert r.returncode == 2 and (repo / "pack" / "manifest.json").read_text() == before  # the old pack stays
    r = _cli([*args, "--out", "data/not_ignored"], cwd=repo, pythonpath=repo)
    assert r.returncode == 2 and "not ignored" in r.stderr and not (repo / "data" / "not_ignored").exists()


@pytest.mark.slow
def test_run_sh_smoke_trains_from_the_pack_alone_without_pycolmap_and_resumes(tree, minimal_python, tmp_path):
    """`bash pack/run.sh --smoke` in the copy, in a Python with only torch, numpy, h5py and OpenCV,
    with no ../shared and FMRT_SHARED_DATA unset; then a second call resumes from the returned
    resume.pt copied into the pack (a fresh machine: the first call's run folder is gone); its
    weights load in `fmrt-sfm match --weights`."""
    repo, _, _ = tree
    py, site = minimal_python
    assert not (repo.parent / "shared").exists()
    env = {**_clean_env(), "PYTHON": str(py), "PYTHONPATH": str(site)}
    out1, out2 = tmp_path / "out1", tmp_path / "out2"
    r = subprocess.run(["bash", "pack/run.sh", "--smoke"], cwd=repo, env={**env, "OUT": str(out1)},
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    files = {p.name: p.stat().st_size for p in out1.iterdir()}
    assert {"fmrt_cpu_gpu.pt", "fmrt_cpu_gpu.pt.json", "resume.pt", "log.jsonl", "train.log"} <= set(files)
    assert len(files) <= 8 and max(files.values()) < 16 * 2 ** 20
    steps = [json.loads(line)["step"] for line in (out1 / "log.jsonl").read_text().splitlines()]
    assert steps == [1, 2]
    resume = torch.load(out1 / "resume.pt", map_location="cpu", weights_only=True)
    assert resume["step"] == 2 and resume["optim"] is not None  # the moments fit: a true resume
    assert all(v.dtype == torch.float16 for v in resume["model"].values() if v.is_floating_point())
    r = _cli(["train-pack", "--out", "pack", "--labels", "data/labels/room", "--images", str(tree[1]), "--photos",
              "tests/data/photos", "--max-side", "320", "--resume", str(out1 / "resume.pt")], cwd=repo, pythonpath=repo)
    assert r.returncode == 0, r.stderr
    m = json.loads((repo / "pack" / "manifest.json").read_text())
    assert m["resume"]["step"] == 2 and m["bytes"]["pack"] == sum(
        p.stat().st_size for p in (repo / "pack").rglob("*") if p.is_file())  # the resume state counts
    shutil.rmtree(repo / "runs")  # a fresh machine: only the pack and the tree
    try:
        r = subprocess.run(["bash", "pack/run.sh", "--smoke"], cwd=repo, env={**env, "OUT": str(out2)},
                           capture_output=True, text=True, timeout=900)
    finally:
        (repo / "pack" / "resume.pt").unlink()
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "resumed from" in r.stdout and "at step 2" in r.stdout
    assert [json.loads(line)["step"] for line in (out2 / "log.jsonl").read_text().splitlines()] == [3, 4]
    card = json.loads((out2 / "fmrt_cpu_gpu.pt.json").read_text())["card"]
    assert card["steps"] == 4 and card["initialised_from"]["file"] == "fmrt_sfm/weights/fmrt_cpu.pt"
    assert card["total"]["pairs_seen"] == card["initialised_from"]["card"]["total"]["pairs_seen"] + 8
    assert card["split"]["train"] == ["room"]
    # the returned weights are an ordinary weight file, here in the normal Python
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("01.jpg 02.jpg\n")
    r = _cli(["match", "--images", str(DEMO), "--pairs", f"file:{pairs}", "--out", str(tmp_path / "m"),
              "--weights", str(out2 / "fmrt_cpu_gpu.pt"), "--matcher", "fmrt-fast", "--resize", "320",
              "--no-progress"], cwd=repo, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    found = []
    with h5py.File(tmp_path / "m" / "matches.h5", "r") as f:
        f.visititems(lambda n, o: found.append(int((o[()] >= 0).sum())) if n.endswith("matches0") else None)
    assert len(found) == 1 and found[0] > 20


# -- downscaled photos keep the labels' pixels ---------------------------------------------------
@pytest.mark.slow
def test_a_downscaled_pack_shows_the_labelled_pixels_where_the_full_photos_do(tree, tmp_path):
    """The real-pair source on the pack's 320 px copies: the same warps and labels as on the
    640 px photos, and the warped images line up with the full-size ones to a fraction of a pixel."""
    from fmrt_sfm.training.real_pairs import SfMLabelPairs
    from fmrt_sfm.training.validation import validation_pairs

    repo, root, _ = tree
    labels = repo / "data" / "labels" / "room"
    full = SfMLabelPairs(labels, root, size=(320, 240), length=16, seed=0, photometric_strength=0.0, min_shared=16)
    small = SfMLabelPairs(labels, repo / "pack" / "train_multiview", size=(320, 240), length=16, seed=0,
                          photometric_strength=0.0, min_shared=16)
    shifts = []
    for i in range(8):
        a, b = full[i], small[i]
        np.testing.assert_array_equal(a["w_pt0"].numpy(), b["w_pt0"].numpy())
        for k in ("image0", "image1"):
            x, y = a[k][0].numpy(), b[k][0].numpy()
            ok = (a["valid" + k[-1]] & b["valid" + k[-1]]).numpy()
            if ok.mean() < 0.5:
                continue
            win = cv2.createHanningWindow(x.shape[::-1], cv2.CV_64F) * ok
            (dx, dy), _ = cv2.phaseCorrelate(x.astype(np.float64), y.astype(np.float64), win)
            shifts.append(np.hypot(dx, dy))
    # measured: median 0.05 px (blur and JPEG); the map without the pixel-centre terms gives 0.56
    assert len(shifts) >= 8 and np.median(shifts) < 0.15, shifts
    # validation on the copies: keypoints in stored pixels map back to the labels' pixels
    p = validation_pairs(labels, repo / "pack" / "train_multiview", num_pairs=1, split="all", min_shared=16)[0]
    im0, _ = p.images()
    assert im0.shape[:2] == (240, 320)
    i0, i1 = p.labels.correspondences(p.m)
    k0, k1 = p.labels.images[p.a].xy[i0], p.labels.images[p.b].xy[i1]
    s0, s1 = ((k + 0.5) * 0.5 - 0.5 for k in (k0, k1))  # 640 → 320 px, pixel-centre convention
    b0, b1 = p.to_label_pixels(s0, s1)
    np.testing.assert_allclose(b0, k0, atol=1e-4)
    np.testing.assert_allclose(b1, k1, atol=1e-4)
    # photos of another size that no DOWNSCALED.json declares are refused
    bare = tmp_path / "bare"
    shutil.copytree(repo / "pack" / "train_multiview", bare)
    (bare / "DOWNSCALED.json").unlink()
    with pytest.raises(UserError, match="but was labelled at 640×480"):
        SfMLabelPairs(labels, bare, size=(320, 240), length=1, min_shared=16)[0]


# -- the training loop's window pieces ------------------------------------------------------------
def _tiny_cfg(tmp_path, **kw):
    from fmrt_sfm.training.train import TrainConfig

    return TrainConfig(out=str(tmp_path / "run"), preset="tiny", size=[64, 48], batch_size=2, epoch_steps=50,
                       max_steps=1000, workers=0, threads=1, log_every=1, val_every=0,
                       sources={"homographic": {"root": str(PHOTOS), "weight": 1.0}}, **kw)


def test_a_run_stops_at_its_deadline_and_mirrors_a_resumable_checkpoint(tmp_path):
    from fmrt_sfm.training.train import read_resume, train

    mirror = tmp_path / "mirror"
    cfg = _tiny_cfg(tmp_path, stop_at=time.time() + 1.0, mirror_dir=str(mirror), ckpt_every=10_000,
                    export_name="w.pt")
    train(cfg)
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert 1 <= log[-1]["step"] < 1000  # the deadline, not max_steps, ended it
    assert sorted(p.name for p in mirror.iterdir()) == ["log.jsonl", "resume.pt", "w.pt", "w.pt.json"]
    st = read_resume(mirror / "resume.pt")
    assert st["step"] == log[-1]["step"] and st["optim"] is not None
    raw = torch.load(mirror / "resume.pt", weights_only=True)["optim"]["state"]
    assert {v["exp_avg_sq"].dtype for v in raw.values()} == {torch.bfloat16}  # fp16 would flush them to zero
    last = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    for v in last["optim"]["state"].values():
        v["step"] = torch.tensor(4001.0)  # not a bf16 number
    import io

    from fmrt_sfm.training.train import compact_resume

    back = torch.load(io.BytesIO(compact_resume(last, 15.5)[0]), weights_only=True)
    assert {float(v["step"]) for v in back["optim"]["state"].values()} == {4001.0}  # AdamW's counts stay exact
    # a small size limit drops the moments first; the resume then restarts AdamW, and says so
    data, dropped = compact_resume(torch.load(tmp_path / "run" / "last.pt", weights_only=True), max_mib=0.001)
    assert dropped == ["optim"]
    (tmp_path / "small.pt").write_bytes(data)
    cfg2 = _tiny_cfg(tmp_path / "again", resume_from=str(tmp_path / "small.pt"), max_new_steps=1,
                     export_name="w.pt")
    train(cfg2)
    log2 = [json.loads(line) for line in (tmp_path / "again" / "run" / "log.jsonl").read_text().splitlines()]
    assert log2[-1]["step"] == st["step"] + 1


def test_cosine_time_schedule_warms_up_each_run_and_ends_at_its_floor(tmp_path):
    from fmrt_sfm.training.train import lr_at

    cfg = _tiny_cfg(tmp_path, lr_schedule="cosine_time", stop_at=time.time() + 60, warmup_epochs=2, lr_floor=0.05)
    warm = 2 * cfg.epoch_steps
    assert lr_at(5000, cfg, 1.0, 0.3, first_step=5000) == pytest.approx(0.1)  # a resumed run warms up again
    assert lr_at(5000 + warm, cfg, 1.0, 0.0, first_step=5000) == pytest.approx(1.0)
    assert lr_at(5000 + warm, cfg, 1.0, 0.5, first_step=5000) == pytest.approx(0.525)
    assert lr_at(5000 + warm, cfg, 1.0, 1.0, first_step=5000) == pytest.approx(0.05)
    with pytest.raises(UserError, match="stop_at or max_minutes"):
        _tiny_cfg(tmp_path, lr_schedule="cosine_time")


@pytest.mark.slow
def test_the_cpu_preset_trains_under_bf16_autocast(tree):
    """The window trains in bf16 autocast; CPU autocast runs the same dtype paths (the loss, the
    supervision and the fine stage in mixed precision): finite losses and gradients that agree
    with fp32's, on a real-pair batch of the pack."""
    from fmrt_sfm.config import get_config
    from fmrt_sfm.training.collate import collate
    from fmrt_sfm.training.losses import fmrt_loss
    from fmrt_sfm.training.real_pairs import SfMLabelPairs
    from fmrt_sfm.training.supervision import coarse_supervision
    from fmrt_sfm.weights import load_model

    repo, _, _ = tree
    ds = SfMLabelPairs(repo / "data" / "labels" / "room", repo / "pack" / "train_multiview", size=(160, 120),
                       length=2, seed=0, min_shared=16)
    batch = collate([ds[0], ds[1]])
    batch.update(coarse_supervision(batch))
    mcfg = get_config("cpu", train_coarse_percent=0.25, train_pad_num_gt_min=96)
    model = load_model(REPO / "fmrt_sfm" / "weights" / "fmrt_cpu.pt", config=mcfg).train()
    out = {}
    for amp in (False, True):
        torch.manual_seed(0)
        model.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
            res = model(dict(batch))
        loss = fmrt_loss(res, batch, mcfg, model.fmb.radius_px)
        loss["loss"].backward()
        g = torch.cat([p.grad.float().flatten() for p in model.parameters() if p.grad is not None])
        out[amp] = (float(loss["loss"].detach()), g)
    assert np.isfinite(out[True][0]) and torch.isfinite(out[True][1]).all()
    assert out[True][0] == pytest.approx(out[False][0], rel=0.05)
    assert torch.nn.functional.cosine_similarity(out[True][1], out[False][1], dim=0) > 0.9


# -- back on the CPU: score, and ship only a winner -------------------------------------------------
@pytest.mark.slow
def test_train_score_ships_weights_only_when_they_win(tree, tmp_path):
    """`fmrt-sfm train score` in the copy of the tree (its shipped weights are the copy's): weights
    that beat the ones named by --against by the margin are shipped with their scores in the card;
    weights that do not are not, and the command says so with exit status 1."""
    from fmrt_sfm import FMRT, get_config, save_weights
    from fmrt_sfm.training.validation import WIN_MARGIN_AUC10, wins

    repo, root, _ = tree
    shipped = repo / "fmrt_sfm" / "weights" / "fmrt_cpu.pt"
    torch.manual_seed(0)
    save_weights(FMRT(get_config("tiny")), tmp_path / "random.pt")  # untrained: matches nothing right
    cand = tmp_path / "cand.pt"
    shutil.copy2(shipped, cand)
    base = ["train", "score", "--labels", "data/labels/room", "--images", str(root), "--threads", "1", "--ship"]
    before = shipped.read_bytes()
    r = _cli([*base, str(tmp_path / "random.pt")], cwd=repo, pythonpath=repo, timeout=1800)
    assert r.returncode == 1 and "does not win" in r.stdout and "not shipped" in r.stdout, r.stdout[-3000:] + r.stderr[-2000:]
    assert shipped.read_bytes() == before
    r = _cli([*base, str(cand), "--against", str(tmp_path / "random.pt"), "--json", str(tmp_path / "s.json")],
             cwd=repo, pythonpath=repo, timeout=1800)
    assert r.returncode == 0 and "WINS" in r.stdout and "shipped:" in r.stdout, r.stdout[-3000:] + r.stderr[-2000:]
    card = json.loads((repo / "fmrt_sfm" / "weights" / "fmrt_cpu.pt.json").read_text())["card"]
    got = json.loads((tmp_path / "s.json").read_text())["scores"]
    assert card["shipped_on"]["scores"] == got[str(cand)]
    assert card["shipped_on"]["scores"]["pairs48"]["real_ransac_runs"] == 16
    assert card["total"]["pairs_seen"] >= 19400  # the shipped lineage, carried over
    # the rule's margin, on numbers
    s = {"pairs48": {"real_auc@10": 40.0}, "fresh96": {"real_auc@10": 60.0}}
    assert not wins({"pairs48": {"real_auc@10": 40.0 + WIN_MARGIN_AUC10 - 0.1}, "fresh96": {"real_auc@10": 70.0}}, s)[0]
    assert not wins({"pairs48": {"real_auc@10": 45.0}, "fresh96": {"real_auc@10": 59.9}}, s)[0]
    assert wins({"pairs48": {"real_auc@10": 41.0}, "fresh96": {"real_auc@10": 60.0}}, s)[0]
