"""The trust model (issue #38): nothing outside --out is written, locked or deleted, links are never
followed inside --out, an image folder's links are followed only where they stay inside it, and a
changed image is seen even when its size and mtime are put back. Every test keeps a sentinel file
outside the run's folders whose bytes must not change."""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from fmrt_sfm.errors import UserError
from fmrt_sfm.io.stage import ForeignLinkError, open_stage
from fmrt_sfm.match import run_match_stage
from fmrt_sfm.sfm.reconstruct import STATE_FILE, STATE_FORMAT, ReconstructOptions, reconstruct

REPO = Path(__file__).resolve().parents[1]
LUND = REPO / "tests" / "data" / "lund_320"  # 8 real frames, 320×240
SIFT = {"model": {"name": "sift", "backend": "opencv", "max_num_features": 500}, "preprocessing": {"resize_max": 320}}
SENTINEL = b"another user's file\n"


# the demo's frames at 640×480, for tests that need a model: SIFT maps 8 of them 8/8 on every run,
# where on lund_320's 8 frames at 320 px it registers 0-3 from run to run
DEMO = REPO / "fmrt_sfm" / "demo" / "lund" / "images"


def _images(tmp_path: Path, n: int = 4, name: str = "images", src: Path = LUND) -> Path:
    d = tmp_path / name
    d.mkdir(parents=True)
    for i in range(1, n + 1):
        shutil.copy(src / f"{i:02d}.jpg", d / f"{i:02d}.jpg")
    return d


@pytest.fixture()
def elsewhere(tmp_path):
    """A folder outside every --out, holding a sentinel file."""
    d = tmp_path / "elsewhere"
    d.mkdir()
    (d / "victim.txt").write_bytes(SENTINEL)
    return d


def _intact(elsewhere: Path) -> bool:
    return sorted(p.name for p in elsewhere.iterdir()) == ["victim.txt"] and \
        (elsewhere / "victim.txt").read_bytes() == SENTINEL


def _one_line(e: BaseException) -> str:
    msg = str(e)
    assert "\n" not in msg
    return msg


# -- the output folder: states, output names, locks ---------------------------------------------
@pytest.mark.parametrize("overwrite", [False, True])
def test_a_state_listing_paths_through_a_link_removes_nothing_outside(tmp_path, elsewhere, overwrite):
    out = tmp_path / "out"
    out.mkdir()
    (out / "link").symlink_to(elsewhere, target_is_directory=True)
    state = {"format": "stage/1", "status": "running", "fingerprint": {"x": 1}, "fingerprint_sha256": "0",
             "outputs": ["link/victim.txt", "result/../link/victim.txt", str(elsewhere / "victim.txt")]}
    (out / "s_state.json").write_text(json.dumps(state))
    with open_stage(out, "s", "stage/1", {"x": 2}, outputs=["result"], overwrite=overwrite) as run:
        run.begin()
        (out / "result").write_text("new\n")
        run.finish()
    assert _intact(elsewhere) and (out / "link").is_symlink()


@pytest.mark.parametrize("name", ["result", "sub/deeper"])
def test_an_output_that_is_a_link_is_refused_and_its_target_kept(tmp_path, elsewhere, name):
    out = tmp_path / "out"
    (out / Path(name).parent).mkdir(parents=True, exist_ok=True)
    (out / name).symlink_to(elsewhere, target_is_directory=True)
    outputs = [name.split("/")[0]]
    for overwrite in (False, True):
        with pytest.raises(ForeignLinkError) as e:
            with open_stage(out, "s", "stage/1", {"x": 1}, outputs=outputs, overwrite=overwrite):
                pass
        assert str(out / name) in _one_line(e.value) and "symbolic link" in str(e.value)
    assert _intact(elsewhere) and (out / name).is_symlink()


def test_a_lock_file_that_is_a_link_or_a_hard_link_is_not_written(tmp_path, elsewhere):
    out = tmp_path / "out"
    out.mkdir()
    victim = elsewhere / "victim.txt"
    (out / ".s.lock").symlink_to(victim)
    with pytest.raises(ForeignLinkError) as e:
        with open_stage(out, "s", "stage/1", {"x": 1}, outputs=["result"]):
            pass
    assert ".s.lock" in _one_line(e.value) and "symbolic link" in str(e.value)
    (out / ".s.lock").unlink()
    os.link(victim, out / ".s.lock")
    with pytest.raises(ForeignLinkError) as e:
        with open_stage(out, "s", "stage/1", {"x": 1}, outputs=["result"]):
            pass
    assert "hard link" in _one_line(e.value)
    assert victim.read_bytes() == SENTINEL


def test_overwrite_removes_files_and_folders_but_never_follows_a_link(tmp_path, elsewhere):
    out = tmp_path / "out"
    with open_stage(out, "s", "stage/1", {"x": 1}, outputs=["result"]) as run:
        run.begin()
        (out / "result" / "a").mkdir(parents=True)
        (out / "result" / "a" / "f.txt").write_text("ours\n")
        run.finish()
    (out / "result" / "a" / "planted").symlink_to(elsewhere, target_is_directory=True)
    with pytest.raises(ForeignLinkError):
        with open_stage(out, "s", "stage/1", {"x": 2}, outputs=["result"], overwrite=True):
            pass
    assert (out / "result" / "a" / "f.txt").is_file()  # refused before anything was removed
    (out / "result" / "a" / "planted").unlink()
    with open_stage(out, "s", "stage/1", {"x": 2}, outputs=["result"], overwrite=True) as run:
        assert not (out / "result").exists()
        run.begin()
        run.finish()
    assert _intact(elsewhere)


@pytest.mark.parametrize("planted", ["colmap.log", "database.db", "model", "lock"])
def test_reconstruct_writes_nothing_through_links_in_out(tmp_path, elsewhere, planted):
    imgs = _images(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    if planted == "model":
        (out / "model").symlink_to(elsewhere, target_is_directory=True)
    elif planted == "lock":
        (out / ".reconstruct.lock").symlink_to(elsewhere / "victim.txt")
    elif planted == "database.db":
        (out / planted).symlink_to(elsewhere / "new.db")  # dangling: must not be created
    else:
        (out / planted).symlink_to(elsewhere / "victim.txt")
    for overwrite in (False, True):
        with pytest.raises(UserError) as e:
            reconstruct(imgs, out, ReconstructOptions(matcher="sift-opencv"), overwrite=overwrite, progress=False)
        assert "symbolic link" in _one_line(e.value)
    assert _intact(elsewhere)


def test_reconstruct_with_a_stale_foreign_state_deletes_nothing_outside(tmp_path, elsewhere):
    imgs = _images(tmp_path, 8, src=DEMO)
    out = tmp_path / "out"
    out.mkdir()
    (out / "link").symlink_to(elsewhere, target_is_directory=True)
    state = {"format": STATE_FORMAT, "status": "running", "fingerprint": {}, "fingerprint_sha256": "x",
             "outputs": ["link/victim.txt", "matches/../link/victim.txt"]}
    (out / STATE_FILE).write_text(json.dumps(state))
    s = reconstruct(imgs, out, ReconstructOptions(matcher="sift", pairs="exhaustive"), progress=False)
    assert s["images_registered"] >= 2
    assert _intact(elsewhere)


# -- the image folder: links followed only inside it --------------------------------------------
def test_links_leading_out_of_the_image_folder_are_skipped_unless_asked(tmp_path, elsewhere, caplog):
    imgs = _images(tmp_path, 3)
    (imgs / "root").symlink_to("/", target_is_directory=True)  # the whole file system
    shutil.copy(LUND / "04.jpg", elsewhere / "04.jpg")
    (imgs / "04.jpg").symlink_to(elsewhere / "04.jpg")
    out = tmp_path / "out"
    with caplog.at_level("WARNING", logger="fmrt_sfm"):
        r = run_match_stage(imgs, "exhaustive", SIFT, out, progress=False)
    assert r.num_images == 3 and r.num_pairs == 3
    assert "skipped 2 symbolic link(s) that lead outside" in caplog.text
    # a pairs file naming the linked image is refused unless --follow-links
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("01.jpg 04.jpg\n")
    with pytest.raises(UserError) as e:
        run_match_stage(imgs, f"file:{pairs}", SIFT, tmp_path / "out2", progress=False)
    assert "04.jpg" in _one_line(e.value) and "--follow-links" in str(e.value)
    r = run_match_stage(imgs, f"file:{pairs}", SIFT, tmp_path / "out3", progress=False, follow_links=True)
    assert r.num_pairs == 1


# -- change detection ----------------------------------------------------------------------------
def test_an_image_changed_with_its_size_and_mtime_put_back_is_matched_again(tmp_path, caplog):
    imgs = _images(tmp_path, 3)
    out = tmp_path / "out"
    run_match_stage(imgs, "exhaustive", SIFT, out, progress=False)
    p = imgs / "02.jpg"
    st = p.stat()
    flipped = bytearray(p.read_bytes())
    flipped[len(flipped) // 2] ^= 0xFF  # same size
    p.write_bytes(bytes(flipped))
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert p.stat().st_size == st.st_size and p.stat().st_mtime_ns == st.st_mtime_ns
    with caplog.at_level("WARNING", logger="fmrt_sfm"):
        r = run_match_stage(imgs, "exhaustive", SIFT, out, progress=False)
    assert "1 image(s) changed since they were matched" in caplog.text
    assert not r.stats.get("up_to_date")


# -- resource exhaustion from small inputs --------------------------------------------------------
def _png_header_only(path: Path, w: int, h: int) -> Path:
    """A PNG whose header claims w×h pixels (its data is a stub: the header is what decoders size by)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
                     + chunk(b"IEND", b""))
    return path


def test_an_image_too_large_to_decode_is_refused_from_its_header(tmp_path):
    from fmrt_sfm.image import decoded_size, header_size, read_image

    p = _png_header_only(tmp_path / "huge.png", 200_000, 200_000)  # 40 G px: ≈ 280 GB to decode
    assert header_size(p) == (200_000, 200_000)
    for read in (lambda: read_image(p), lambda: read_image(p, grayscale=True), lambda: decoded_size(p)):
        with pytest.raises(UserError) as e:
            read()
        assert "200000×200000" in _one_line(e.value) and "memory" in str(e.value) and str(p) in str(e.value)


def test_a_scene_info_whose_members_unpack_beyond_the_bound_is_refused_before_reading(tmp_path, monkeypatch):
    import zipfile

    import numpy as np

    from fmrt_sfm.datasets import safe_pickle
    from fmrt_sfm.datasets.common import DatasetError

    p = tmp_path / "scene.npz"
    np.savez_compressed(p, depth=np.zeros((1024, 1024, 8), np.float32))  # 32 MiB unpacked, ~30 KiB packed
    assert p.stat().st_size < 2 ** 20
    monkeypatch.setattr(safe_pickle, "MAX_SCENE_INFO_BYTES", 16 * 2 ** 20)
    with pytest.raises(DatasetError) as e:
        safe_pickle.load_npz_or_pickle(p)
    assert "more than a scene-info file holds" in _one_line(e.value)
    # a member whose .npy header claims more than the member holds is refused, not allocated
    bad = tmp_path / "bad.npz"
    with zipfile.ZipFile(bad, "w") as z:
        header = np.lib.format.header_data_from_array_1_0(np.zeros(1, np.float64))
        header["shape"] = (2 ** 40,)
        import io

        buf = io.BytesIO()
        np.lib.format.write_array_header_1_0(buf, header)
        z.writestr("pairs.npy", buf.getvalue() + b"\0" * 64)
    with pytest.raises(DatasetError) as e:
        safe_pickle.load_npz_or_pickle(bad)
    assert "header claims" in _one_line(e.value)


def test_more_workers_than_cores_are_capped_with_a_word(caplog):
    from fmrt_sfm.cluster import local_workers

    with caplog.at_level("WARNING", logger="fmrt_sfm"):
        n = local_workers(1000)
    assert 1 <= n <= (os.cpu_count() or 1)
    assert "--workers 1000: starting" in caplog.text


def test_a_large_exhaustive_pair_list_for_a_per_pair_matcher_gets_a_warning(caplog):
    from fmrt_sfm.match import MANY_PAIRS, warn_many_pairs
    from fmrt_sfm.matchers.registry import load_matcher  # the plugin path a user takes
    from fmrt_sfm.pairs import pairs_exhaustive

    names = [f"{i:03d}.jpg" for i in range(300)]
    pairs = pairs_exhaustive(names)
    assert len(pairs) == 44850 > MANY_PAIRS
    matcher = load_matcher("fmrt")
    with caplog.at_level("WARNING", logger="fmrt_sfm"):
        warn_many_pairs(pairs, names, matcher, "--pairs exhaustive")
    assert "44850 pairs for 300 images" in caplog.text and "h at" in caplog.text
    assert "`--pairs sequential:5+retrieval:5`" in caplog.text  # 000.jpg … 299.jpg: a sequence
    caplog.clear()
    with caplog.at_level("WARNING", logger="fmrt_sfm"):
        warn_many_pairs(pairs, names, load_matcher("sift-opencv"), "--pairs exhaustive")  # per-image cost
    assert caplog.text == ""


# -- every bad option is one line before any work --------------------------------------------------
@pytest.mark.parametrize("extra,expect", [
    (["--min-inliers", "-1"], "--min-inliers"),
    (["--plots", "-1"], "--plots"),
    (["--camera-model", "BOGUS"], "unknown camera model 'BOGUS'"),
    (["--workers", "0"], "--workers"),
    (["--workers", "-1"], "--workers"),
    (["--cluster", "xyz://h:1"], "--cluster 'xyz://h:1'"),
    (["--cluster", "tcp://h:notaport"], "--cluster 'tcp://h:notaport'"),
    (["--mapping-threads", "0"], "--mapping-threads"),
    (["--resize", "8"], "--resize"),
])
def test_bad_reconstruct_options_are_one_line_before_any_work(tmp_path, capsys, extra, expect):
    from fmrt_sfm.cli import main

    imgs = _images(tmp_path, 2)
    out = tmp_path / "out"
    try:
        rc = main(["reconstruct", "--images", str(imgs), "--out", str(out), "--no-progress", *extra])
    except SystemExit as e:  # argparse's exit
        rc = e.code
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and expect in err[0], err
    assert not out.exists()


def test_evaluate_poses_json_into_an_unwritable_place_is_one_line_before_work(tmp_path, capsys):
    from fmrt_sfm.cli import main

    poses = tmp_path / "p.txt"
    poses.write_text("a.jpg 1 0 0 0 0 0 0\n")
    blocker = tmp_path / "afile"
    blocker.write_text("")
    rc = main(["evaluate-poses", "--pred", str(poses), "--gt", str(poses), "--json", str(blocker / "r.json")])
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "not a writable folder" in err[0]
    assert captured.out == ""  # refused before the table was computed


# -- wrong answers with exit 0 ---------------------------------------------------------------------
def test_a_byte_order_mark_does_not_drop_the_first_pose(tmp_path):
    from fmrt_sfm.localize.poses import evaluate_files, read_poses

    lines = "a.jpg 1 0 0 0 0 0 0\nb.jpg 1 0 0 0 1 0 0\n"
    gt = tmp_path / "gt.txt"
    gt.write_text(lines)
    pred = tmp_path / "pred.txt"
    pred.write_bytes(b"\xef\xbb\xbf" + lines.encode())
    assert sorted(read_poses(pred)) == ["a.jpg", "b.jpg"]
    rep = evaluate_files(pred, gt)
    assert rep.to_dict()["splits"]["all"]["accuracy"] == [100.0, 100.0, 100.0]  # not 50 %


@pytest.mark.parametrize("focal", ["-500", "nan", "0", "inf"])
def test_non_positive_or_non_finite_intrinsics_are_refused_with_one_line(tmp_path, focal):
    from fmrt_sfm.localize.run import LocalizeOptions
    from fmrt_sfm.sfm.colmap import read_intrinsics_file

    with pytest.raises(UserError) as e:
        LocalizeOptions(camera=f"SIMPLE_PINHOLE 640 480 {focal} 320 240").validate()
    assert "--camera" in _one_line(e.value)
    f = tmp_path / "intr.txt"
    f.write_text(f"01.jpg SIMPLE_RADIAL 320 240 {focal} 160 120 0\n")
    with pytest.raises(UserError) as e:
        read_intrinsics_file(f)
    assert f"{f}:1" in _one_line(e.value)
    imgs = _images(tmp_path, 2)
    with pytest.raises(UserError):
        reconstruct(imgs, tmp_path / "out", ReconstructOptions(matcher="sift-opencv", intrinsics=str(f)),
                    progress=False)
    assert not (tmp_path / "out").exists()


# -- dataset files that are HDF5 underneath read nothing else ---------------------------------------
def test_inloc_mat_and_megadepth_depth_files_never_read_another_file(tmp_path, elsewhere):
    import h5py
    import numpy as np

    from fmrt_sfm.datasets.common import DatasetError
    from fmrt_sfm.datasets.matfile import loadmat
    from fmrt_sfm.datasets.megadepth import read_depth_h5

    secret = elsewhere / "victim.txt"
    mat = tmp_path / "cutout.jpg.mat"  # MATLAB v7.3 = HDF5 with a 512-byte user block
    with h5py.File(mat, "w", userblock_size=512) as f:
        f.create_dataset("XYZcut", shape=(len(SENTINEL),), dtype="u1", external=[(str(secret), 0, len(SENTINEL))])
    with pytest.raises(DatasetError) as e:
        loadmat(mat, ["XYZcut"])
    assert "external file" in _one_line(e.value) and "XYZcut" in str(e.value)
    depth = tmp_path / "depth.h5"
    with h5py.File(tmp_path / "other.h5", "w") as g:
        g["depth"] = np.ones((4, 4), np.float32)
    with h5py.File(depth, "w") as f:
        f["depth"] = h5py.ExternalLink(str(tmp_path / "other.h5"), "/depth")
    with pytest.raises(DatasetError) as e:
        read_depth_h5(depth)
    assert "external link" in _one_line(e.value)


@pytest.mark.slow
def test_colmap_logs_into_out_and_writes_no_log_files_elsewhere(tmp_path):
    """glog (inside pycolmap) would write .INFO/.WARNING files into $TMPDIR; the run's COLMAP lines,
    INFO included (registrations, structure-less fallbacks), go to OUT/colmap.log instead."""
    import subprocess
    import sys

    imgs = _images(tmp_path, 8, src=DEMO)  # a run that registered none would log no registration
    tmpdir = tmp_path / "tmpdir"
    tmpdir.mkdir()
    env = {**os.environ, "TMPDIR": str(tmpdir), "OMP_NUM_THREADS": "1"}
    env.pop("GLOG_logtostderr", None)
    env.pop("GLOG_minloglevel", None)
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "fmrt_sfm", "reconstruct", "--images", str(imgs), "--out", str(out),
                        "--matcher", "sift", "--pairs", "exhaustive", "--no-progress"], env=env, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert sorted(p.name for p in tmpdir.iterdir()) == []
    log = (out / "colmap.log").read_text()
    assert "Registering image #" in log and "=> Image sees" in log
