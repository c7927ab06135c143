"""`fmrt-sfm reconstruct` end to end: known-answer scenes, real photos with reference poses,
known-pose triangulation, stage reuse, and the failure messages."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from fmrt_sfm.errors import UserError
from fmrt_sfm.sfm.colmap import align_to_reference_centres, camera_centres
from fmrt_sfm.sfm.reconstruct import ReconstructOptions, StageFailed, reconstruct
from fmrt_sfm.weights import DEFAULT_WEIGHTS

PHOTOS = Path(__file__).parent / "data" / "photos"


def _extent(centres):
    c = np.stack(list(centres.values()))
    return float(np.linalg.norm(c - c.mean(0), axis=1).max())


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """A rendered room: 10 views at 640×480 with exact cameras (COLMAP model in sparse/0)."""
    from fmrt_sfm.synthetic.generate import generate_colmap

    out = tmp_path_factory.mktemp("room") / "scene"
    generate_colmap(out, seed=1, scene="room", n_views=10, size=(640, 480), photos=str(PHOTOS), n_points=2000)
    return out


@pytest.mark.slow
def test_sift_reconstruction_of_a_rendered_room_matches_the_true_cameras(room, tmp_path):
    out = tmp_path / "rec"
    s = reconstruct(room / "images", out, ReconstructOptions(matcher="sift", pairs="exhaustive"), progress=False)
    assert s["images_registered"] == s["images_given"] == 10
    assert s["points3D"] > 500 and s["mean_reprojection_error"] < 1.0
    for f in ("model/cameras.bin", "model/images.bin", "model/points3D.bin", "model/text/images.txt",
              "model/points3D.ply", "summary.json", "database.db", "matches/features.h5", "matches/matches.h5"):
        assert (out / f).is_file(), f
    gt = camera_centres(pycolmap.Reconstruction(str(room / "sparse" / "0")))
    _, err = align_to_reference_centres(pycolmap.Reconstruction(str(out / "model")), gt)
    assert len(err) == 10
    # stated tolerance, in % of the cameras' spread: median 2 %, worst camera 5 %
    assert np.median(list(err.values())) < 0.02 * _extent(gt) and max(err.values()) < 0.05 * _extent(gt)
    assert json.loads((out / "summary.json").read_text())["images_registered"] == 10


@pytest.mark.slow
def test_rerun_reuses_finished_stages_and_other_options_need_overwrite(room, tmp_path, caplog):
    out = tmp_path / "rec"
    opts = ReconstructOptions(matcher="sift", pairs="sequential:3")
    reconstruct(room / "images", out, opts, progress=False)
    caplog.clear()
    with caplog.at_level("INFO", logger="fmrt_sfm"):
        reconstruct(room / "images", out, opts, progress=False)
    text = caplog.text
    assert "nothing to do" in text and "database: reusing" in text and "mapping: reusing" in text
    caplog.clear()  # the default precision spelled out is the same run
    with caplog.at_level("INFO", logger="fmrt_sfm"):
        reconstruct(room / "images", out, ReconstructOptions(matcher="sift", pairs="sequential:3", precision="fp32"),
                    progress=False)
    assert "nothing to do" in caplog.text and "mapping: reusing" in caplog.text
    with pytest.raises(UserError, match="other inputs or options"):
        reconstruct(room / "images", out, ReconstructOptions(matcher="sift", pairs="exhaustive"), progress=False)
    s = reconstruct(room / "images", out, ReconstructOptions(matcher="sift", pairs="exhaustive"), overwrite=True,
                    progress=False)
    assert s["pairs"] == "exhaustive"
    # states of earlier releases (format 1; the layout from before fmrt_sfm.io.stage) are not resumed
    state = json.loads((out / "reconstruct_state.json").read_text())
    for old in ({**state, "format": "fmrt-sfm-reconstruct/1"},
                {"options": state["fingerprint"], "stages": state["stages"]}):
        (out / "reconstruct_state.json").write_text(json.dumps(old))
        with pytest.raises(UserError, match=r"reconstruct_state.json: unreadable or foreign reconstruct state.*"
                                            r"--overwrite"):
            reconstruct(room / "images", out, ReconstructOptions(matcher="sift", pairs="exhaustive"), progress=False)


@pytest.mark.slow
def test_known_pose_triangulation_keeps_the_cameras_and_fits_them(room, tmp_path):
    ref_dir = room / "sparse" / "0"
    out = tmp_path / "tri"
    s = reconstruct(room / "images", out, ReconstructOptions(matcher="sift", pairs="exhaustive",
                                                            reference=str(ref_dir)), progress=False)
    assert s["mapper"] == "triangulation" and s["images_registered"] == 10
    ref = pycolmap.Reconstruction(str(ref_dir))
    rec = pycolmap.Reconstruction(str(out / "model"))
    assert rec.num_points3D() > 500
    for iid, im in ref.images.items():  # poses are the given ones, untouched
        np.testing.assert_allclose(rec.images[iid].cam_from_world().matrix(), im.cam_from_world().matrix(), atol=1e-9)
    # every new point reprojects onto its observations in the given cameras and lies in front of them
    errs = []
    for p in rec.points3D.values():
        for el in p.track.elements:
            im = rec.images[el.image_id]
            X = im.cam_from_world() * p.xyz
            assert X[2] > 0
            uv = rec.cameras[im.camera_id].img_from_cam(X)
            errs.append(np.linalg.norm(uv - im.points2D[el.point2D_idx].xy))
    assert np.median(errs) < 0.7 and np.percentile(errs, 99) < 4.0


def test_reference_naming_images_that_are_missing_is_a_clear_error(room, tmp_path):
    imgs = tmp_path / "imgs"
    shutil.copytree(room / "images", imgs)
    (imgs / "0003.jpg").unlink()
    with pytest.raises(UserError, match="not in"):
        reconstruct(imgs, tmp_path / "o", ReconstructOptions(matcher="sift", reference=str(room / "sparse" / "0")),
                    progress=False)


def _cut(path: Path, how: str) -> None:
    data = path.read_bytes()
    path.write_bytes({"empty": b"", "mid": data[: len(data) // 2], "last-byte": data[:-1]}[how])


def _limit_memory():
    import resource

    cap = 4 << 30  # pycolmap took 22 GB for an empty points3D.bin
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))


@pytest.mark.parametrize("name,how", [("points3D.bin", "empty"), ("images.bin", "mid"), ("cameras.bin", "last-byte"),
                                      ("points3D.bin", "last-byte")])
@pytest.mark.slow
def test_a_damaged_reference_is_one_line_before_any_work(room, tmp_path, name, how):
    ref = tmp_path / "ref"
    shutil.copytree(room / "sparse" / "0", ref)
    _cut(ref / name, how)
    r = subprocess.run([sys.executable, "-m", "fmrt_sfm", "reconstruct", "--images", str(room / "images"), "--matcher",
                        "sift", "--reference", str(ref), "--out", str(tmp_path / "o"), "--no-progress"],
                       capture_output=True, text=True, timeout=600, preexec_fn=_limit_memory)
    err = [ln for ln in r.stderr.splitlines() if ": error: " in ln]
    assert r.returncode == 2 and len(err) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert err[0].startswith(f"fmrt-sfm reconstruct: error: {ref / name}: damaged COLMAP model file: ")
    assert not (tmp_path / "o").exists()  # refused before any stage started


@pytest.mark.slow
def test_unrelated_photos_fail_at_verification_with_a_message(tmp_path):
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    shutil.copy(PHOTOS / "berlin__01.jpg", imgs / "a.jpg")
    shutil.copy(PHOTOS / "kitti__000100.jpg", imgs / "b.jpg")
    # SIFT may find a handful of chance "inliers" between two street scenes: then verification
    # passes and mapping is the stage that fails; either way the message names the stage
    with pytest.raises(StageFailed, match=r"^(geometric verification|mapping \(incremental\)): "):
        reconstruct(imgs, tmp_path / "o", ReconstructOptions(matcher="sift"), progress=False)
    r = subprocess.run([sys.executable, "-m", "fmrt_sfm", "reconstruct", "--images", str(imgs), "--matcher", "sift",
                        "--out", str(tmp_path / "o2")], capture_output=True, text=True)
    assert r.returncode == 3
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("fmrt-sfm reconstruct: error: ") and "Traceback" not in r.stderr


def test_bad_inputs_give_one_line_errors(tmp_path):
    one = tmp_path / "one"
    one.mkdir()
    shutil.copy(PHOTOS / "berlin__01.jpg", one / "a.jpg")
    with pytest.raises(UserError, match="at least 2"):
        reconstruct(one, tmp_path / "o", ReconstructOptions(matcher="sift"), progress=False)
    with pytest.raises(UserError, match="not found"):
        reconstruct(tmp_path / "nope", tmp_path / "o", ReconstructOptions(matcher="sift"), progress=False)
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "precious.txt").write_text("user data")
    two = tmp_path / "two"
    shutil.copytree(one, two)
    shutil.copy(PHOTOS / "kitti__000100.jpg", two / "b.jpg")
    (busy / "model").mkdir()  # an output name of the pipeline, not written by it
    with pytest.raises(UserError, match=r"already holds model not written by a fmrt-sfm reconstruct run.*--overwrite"):
        reconstruct(two, busy, ReconstructOptions(matcher="sift"), progress=False)
    assert (busy / "precious.txt").read_text() == "user data"
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    (damaged / "reconstruct_state.json").write_text('{"options": {"images": [')  # cut-off write
    with pytest.raises(UserError, match=r"reconstruct_state.json: unreadable or foreign reconstruct state.*--overwrite"):
        reconstruct(two, damaged, ReconstructOptions(matcher="sift"), progress=False)
    assert (damaged / "reconstruct_state.json").read_text().startswith('{"options"')



def test_camera_mode_auto_shares_a_camera_per_folder_size_and_exif_camera(tmp_path):
    """--camera-mode auto: the demo's frames (one phone, EXIF focal) share one camera with its EXIF
    focal as prior; frames without EXIF (a camera each, as COLMAP: a shared camera without a focal
    prior crashed pycolmap's verification), one of another size and one in another folder get their
    own (pycolmap's AUTO alone gives every image its own camera)."""
    from fmrt_sfm.sfm.colmap import create_database
    from fmrt_sfm.sfm.demo import DEMO_DIR

    imgs = tmp_path / "images"
    (imgs / "other").mkdir(parents=True)
    src = sorted((DEMO_DIR / "images").glob("*.jpg"))
    for f in src[:4]:
        shutil.copy(f, imgs / f.name)
    shutil.copy(src[4], imgs / "other" / src[4].name)
    im = cv2.imread(str(src[5]))
    cv2.imwrite(str(imgs / "no_exif.jpg"), im)  # re-encoded: no EXIF, no focal prior: a camera each
    cv2.imwrite(str(imgs / "no_exif2.jpg"), im)
    cv2.imwrite(str(imgs / "small.jpg"), cv2.resize(im, (320, 240)))
    names = sorted(str(p.relative_to(imgs)) for p in imgs.rglob("*.jpg"))
    ids = create_database(tmp_path / "db.db", imgs, names, "auto")
    with pycolmap.Database.open(tmp_path / "db.db") as db:
        cam_of = {im.name: db.read_camera(im.camera_id) for im in db.read_all_images()}
    assert set(ids) == set(names) and len({c.camera_id for c in cam_of.values()}) == 5
    assert len({cam_of[f.name].camera_id for f in src[:4]}) == 1
    phone = cam_of[src[0].name]
    assert phone.has_prior_focal_length and not cam_of["no_exif.jpg"].has_prior_focal_length
    assert phone.params[0] == pytest.approx(pycolmap.infer_camera_from_image(src[0]).params[0])
    assert cam_of["small.jpg"].width == 320 and cam_of[f"other/{src[4].name}"].camera_id != phone.camera_id
    # an image with given intrinsics gets a camera of its own; its group keeps the EXIF guess
    given = pycolmap.Camera(model="PINHOLE", width=phone.width, height=phone.height, params=[500, 500, 320, 240])
    create_database(tmp_path / "db2.db", imgs, names, "auto", intrinsics={src[0].name: given})
    with pycolmap.Database.open(tmp_path / "db2.db") as db:
        cam_of = {im.name: db.read_camera(im.camera_id) for im in db.read_all_images()}
    assert len({c.camera_id for c in cam_of.values()}) == 6 and list(cam_of[src[0].name].params) == [500, 500, 320, 240]
    assert len({cam_of[f.name].camera_id for f in src[1:4]}) == 1 and cam_of[src[1].name].params[0] == phone.params[0]

def test_precision_auto_is_bf16_only_for_fmrt_on_a_cpu_with_native_bfloat16(monkeypatch):
    """reconstruct's default precision: bf16 where FMRT runs on a CPU that computes it natively, fp32 on
    any other device or CPU; matchers without a precision get none; an explicit value is kept."""
    import fmrt_sfm.inference.core as core
    from fmrt_sfm.sfm.reconstruct import matcher_conf

    assert ReconstructOptions().precision == "auto"
    monkeypatch.setattr(core, "cpu_has_native_bf16", lambda: True)
    assert matcher_conf(ReconstructOptions())["model"]["precision"] == "bf16"
    assert "precision" not in matcher_conf(ReconstructOptions(device="cuda"))["model"]
    assert "precision" not in matcher_conf(ReconstructOptions(precision="fp32"))["model"]
    assert "precision" not in matcher_conf(ReconstructOptions(matcher="sift"))["model"]
    monkeypatch.setattr(core, "cpu_has_native_bf16", lambda: False)
    assert "precision" not in matcher_conf(ReconstructOptions())["model"]
    assert matcher_conf(ReconstructOptions(precision="bf16"))["model"]["precision"] == "bf16"
    with pytest.raises(UserError, match=r"--precision 'fp16': expected one of fp32, bf16, auto"):
        ReconstructOptions(precision="fp16").validate()
    assert core.resolve_precision("fp32", "cuda") == "fp32" and core.resolve_precision("bf16") == "bf16"
    with pytest.raises(ValueError, match="'fp16'"):  # the library call refuses what it cannot run
        core.resolve_precision("fp16")

# -- real photographs with reference poses (../shared/data/eval/multiview/sceaux) -------------
def _sceaux(shared_data: Path, tmp: Path, side: int, names=None):
    from fmrt_sfm.datasets.multiview import MultiViewDataset  # reference poses (openMVG frame)

    src = shared_data / "eval" / "multiview" / "sceaux"

    imgs = tmp / "sceaux"
    imgs.mkdir(parents=True, exist_ok=True)
    files = sorted(src.glob("100_71*.JPG"))
    if names is not None:
        files = [f for f in files if f.name in names]
    for f in files:
        im = cv2.imread(str(f))
        s = side / max(im.shape[:2])
        cv2.imwrite(str(imgs / f.name), cv2.resize(im, None, fx=s, fy=s, interpolation=cv2.INTER_AREA),
                    [cv2.IMWRITE_JPEG_QUALITY, 92])
    return imgs, MultiViewDataset(src).cameras()


def _reference_centres(cams, names):
    """Camera centres c = −Rᵀt of the reference cam_from_world poses."""
    out = {}
    for n in names:
        T = cams[n]["cam_from_world"]
        out[n] = -T[:3, :3].T @ T[:3, 3]
    return out


@pytest.mark.slow
@pytest.mark.shared
def test_sift_reconstructs_sceaux_close_to_the_reference_poses(shared_data, tmp_path):
    imgs, poses = _sceaux(shared_data, tmp_path, 1000)
    s = reconstruct(imgs, tmp_path / "rec", ReconstructOptions(matcher="sift", pairs="exhaustive",
                                                              camera_mode="single"), progress=False)
    assert s["images_registered"] == s["images_given"] == 11
    ref = _reference_centres(poses, [p.name for p in imgs.iterdir()])
    _, err = align_to_reference_centres(pycolmap.Reconstruction(str(tmp_path / "rec" / "model")), ref)
    assert len(err) == 11 and max(err.values()) < 0.02 * _extent(ref)


@pytest.mark.slow
@pytest.mark.shared
@pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="shipped FMRT weights not present")
def test_fmrt_reconstructs_sceaux_close_to_the_reference_poses(shared_data, tmp_path):
    names = [f"100_71{i:02d}.JPG" for i in (0, 1, 2, 3, 4, 5)]
    imgs, poses = _sceaux(shared_data, tmp_path, 640, names)
    s = reconstruct(imgs, tmp_path / "rec", ReconstructOptions(matcher="fmrt", pairs="exhaustive", resize=640,
                                                              camera_mode="single"), progress=False)
    assert s["images_registered"] == s["images_given"] == 6
    ref = _reference_centres(poses, names)
    _, err = align_to_reference_centres(pycolmap.Reconstruction(str(tmp_path / "rec" / "model")), ref)
    # stated tolerance at 640 px (image-0 points are 8-px cell centres, quantized to 4-px cells):
    # median 3 %, worst camera 8 % of the cameras' spread
    assert len(err) == 6
    assert np.median(list(err.values())) < 0.03 * _extent(ref) and max(err.values()) < 0.08 * _extent(ref)


@pytest.mark.slow
def test_reconstruct_decodes_each_image_once_in_full(room, tmp_path, monkeypatch):
    """Our code decodes each photo once at full size (feature extraction) plus once at 1/8 size (the
    up-front readability check); COLMAP's own reads (database import, point colours) are separate."""
    import fmrt_sfm.image as image_mod

    real_cv2 = image_mod.cv2
    calls = {"full": 0, "reduced": 0}

    class Spy:
        def __getattr__(self, name):
            return getattr(real_cv2, name)

        def imdecode(self, data, flags):
            reduced = flags & real_cv2.IMREAD_REDUCED_GRAYSCALE_8 == real_cv2.IMREAD_REDUCED_GRAYSCALE_8
            img = real_cv2.imdecode(data, flags)
            if not reduced or img is None or min(img.shape[:2]) * 8 <= 2 * image_mod.MIN_IMAGE_SIDE:
                calls["full" if not reduced else "reduced"] += 1
            else:
                calls["reduced"] += 1
            return img

    monkeypatch.setattr(image_mod, "cv2", Spy())
    s = reconstruct(room / "images", tmp_path / "rec", ReconstructOptions(matcher="sift", pairs="exhaustive"),
                    progress=False)
    assert s["images_registered"] == 10
    assert calls == {"full": 10, "reduced": 10}


@pytest.mark.slow
def test_geometric_verification_is_reproducible(tmp_path):
    """Two verifications of the same matches keep the same inliers on every pair (COLMAP's RANSAC
    draws afresh by default; with FMRT's matches on these frames two runs differed on most pairs)."""
    from fmrt_sfm.sfm import colmap as C

    lund = Path(__file__).parent / "data" / "lund_320"
    try:
        reconstruct(lund, tmp_path / "r", ReconstructOptions(matcher="fmrt", pairs="exhaustive", resize=320),
                    progress=False)
    except StageFailed:
        pass  # mapping may fail on these small frames; the database is written before it
    db0 = tmp_path / "r" / "database.db"
    with pycolmap.Database.open(db0) as db:
        ids = {im.image_id: im.name for im in db.read_all_images()}
        pairs = [(ids[a], ids[b]) for a, b in (pycolmap.pair_id_to_image_pair(p) for p in db.read_two_view_geometries()[0])]
    assert len(pairs) >= 20
    inliers = []
    for i in range(2):
        db_path = tmp_path / f"db{i}" / "database.db"
        db_path.parent.mkdir()
        shutil.copy(db0, db_path)
        with pycolmap.Database.open(db_path) as db:
            db.clear_two_view_geometries()
        C.verify(db_path, pairs)
        with pycolmap.Database.open(db_path) as db:
            inliers.append({p: np.asarray(g.inlier_matches).tobytes() for p, g in zip(*db.read_two_view_geometries())})
    assert inliers[0] == inliers[1]


@pytest.mark.slow
def test_single_threaded_mapping_is_bit_reproducible(tmp_path):
    """`--mapping-threads 1`: two reconstructions of the same matches give the same model."""
    lund = Path(__file__).parent / "data" / "lund_320"
    models = []
    for i in range(2):
        o = ReconstructOptions(matcher="fmrt", pairs="exhaustive", resize=320, mapping_threads=1,
                               matches=str(tmp_path / "matches"))
        try:
            reconstruct(lund, tmp_path / f"r{i}", o, progress=False)
        except StageFailed:
            pass
        sparse = tmp_path / f"r{i}" / "sparse"
        models.append({str(p.relative_to(sparse)): p.read_bytes() for p in sorted(sparse.rglob("*.bin"))})
    assert models[0] and models[0] == models[1]


def test_a_per_pair_matcher_on_a_sequence_maps_with_forward_motion_first(tmp_path):
    """(#41) FMRT on numbered frames starts with the forward-motion initialisation, distortion refined
    (COLMAP's defaults spent minutes on Lund growing models that failed); SIFT, and any matcher on
    unordered photos, keep COLMAP's defaults first. The fallback itself is set, not left to pycolmap."""
    from fmrt_sfm.matchers.registry import conf_for
    from fmrt_sfm.sfm import colmap as C
    from fmrt_sfm.sfm.reconstruct import per_pair_cost

    assert per_pair_cost(conf_for("fmrt")) and not per_pair_cost(conf_for("sift"))
    assert C.SEQUENCE_ORDER[0] == "forward-motion" and C.STRUCTURE_LESS_FALLBACK is True
    assert sorted(C.SEQUENCE_ORDER) == sorted(a["name"] for a in C.MAPPING_ATTEMPTS)
    lund = Path(__file__).parent / "data" / "lund_320"
    out = tmp_path / "rec"
    reconstruct(lund, out, ReconstructOptions(matcher="sift", pairs="exhaustive", mapping_threads=1), progress=False)
    state = json.loads((out / "reconstruct_state.json").read_text())
    assert state["mapping_attempts"][0]["name"] == "colmap-defaults"  # SIFT: COLMAP's defaults first
    log = []
    C.map_scene(out / "database.db", lund, tmp_path / "sparse", attempts_log=log, order=C.SEQUENCE_ORDER,
                num_threads=1)
    assert log[0]["name"] == "forward-motion"
    # COLMAP's INFO lines reach the run's own log (how many frames register here varies with the
    # 320 px frames; the mapper's search for an initial pair is logged every time)
    assert "Finding good initial image pair" in (tmp_path / "colmap.log").read_text()


@pytest.mark.parametrize("points, thin", [(100, False), (16, False), (14, True)])
def test_a_model_whose_images_see_few_3d_points_is_thin(points, thin):
    """(#41) A model whose images average fewer than half of COLMAP's minimum 2D-3D inliers (30)
    observed points neither stops the mapping chain nor beats one that is not thin: on one-thread
    numbers the demo mapped 11 of 12 frames with 9 points and the chain stopped there."""
    from fmrt_sfm.sfm import colmap as C

    o = pycolmap.SyntheticDatasetOptions()
    o.num_points3D, o.num_points2D_without_point3D = points, 10
    rec = pycolmap.synthesize_dataset(o)  # 10 images, every point seen by all of them
    assert rec.compute_mean_observations_per_reg_image() == points
    assert C.is_thin(rec, pycolmap.IncrementalPipelineOptions().mapper.abs_pose_min_num_inliers) is thin
    assert not C.is_thin(None, 30) and not C.is_thin(pycolmap.Reconstruction(), 30)
