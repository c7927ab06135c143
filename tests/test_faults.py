"""Bad input, faults and races (issue #15): --overwrite never touches inputs, one writer per output
folder, symlink loops, damaged outputs redone on re-run, and one clear line where a traceback was."""
from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import torch

from fmrt_sfm import FMRT, get_config, save_weights
from fmrt_sfm.cli import main as cli_main
from fmrt_sfm.errors import UserError
from fmrt_sfm.io import h5 as h5io
from fmrt_sfm.io.stage import OutputExistsError, StageBusyError, open_stage
from fmrt_sfm.match import run_match_stage
from fmrt_sfm.pairs import list_images
from fmrt_sfm.sfm.reconstruct import ReconstructOptions, reconstruct

REPO = Path(__file__).resolve().parents[1]
LUND = REPO / "tests" / "data" / "lund_320"  # 8 real frames, 320×240
SIFT = {"model": {"name": "sift", "backend": "opencv", "max_num_features": 1000}, "preprocessing": {"resize_max": 320}}


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    torch.manual_seed(0)
    return save_weights(FMRT(get_config("tiny", match_threshold=0.0)), tmp_path_factory.mktemp("w") / "tiny.pt")


def fmrt_conf(weights):
    return {"model": {"name": "fmrt", "weights": str(weights)}, "preprocessing": {"resize_max": 320}}


def _tree_hashes(root: Path):
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


# the demo's frames at 640×480, for tests that need a model: SIFT maps 8 of them 8/8 on every run,
# where on lund_320's 8 frames at 320 px it registers 0-3 from run to run
DEMO = REPO / "fmrt_sfm" / "demo" / "lund" / "images"


def _images(tmp_path: Path, n: int = 4, name: str = "images", src: Path = LUND) -> Path:
    d = tmp_path / name
    d.mkdir(parents=True)
    for i in range(1, n + 1):
        shutil.copy(src / f"{i:02d}.jpg", d / f"{i:02d}.jpg")
    return d


def _cli(*args):
    return [sys.executable, "-m", "fmrt_sfm", *map(str, args)]


ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


# -- --overwrite removes only what the stage wrote ------------------------------------------------
@pytest.mark.slow
def test_reconstruct_overwrite_into_the_images_parent_keeps_every_input(tmp_path):
    scene = tmp_path / "scene"
    imgs = _images(scene, 8, src=DEMO)
    (scene / "notes.txt").write_text("the user's notes")
    before = _tree_hashes(scene)
    opts = ReconstructOptions(matcher="sift", pairs="exhaustive")
    reconstruct(imgs, scene, opts, progress=False)  # COLMAP's layout: OUT/images beside OUT/model
    assert (scene / "model" / "images.bin").is_file()
    reconstruct(imgs, scene, ReconstructOptions(matcher="sift", pairs="sequential:3"), overwrite=True,
                progress=False)
    after = _tree_hashes(scene)
    assert {k: v for k, v in after.items() if k in before} == before  # inputs and unrelated files intact
    state = json.loads((scene / "reconstruct_state.json").read_text())
    assert state["status"] == "done" and "images" not in state["outputs"]


@pytest.mark.parametrize("where", ["images", "images/sub"])
def test_reconstruct_refuses_an_out_inside_the_images(tmp_path, where):
    imgs = _images(tmp_path)
    before = _tree_hashes(imgs)
    with pytest.raises(UserError, match=r"input folder .*choose an --out outside it"):
        reconstruct(imgs, tmp_path / where, ReconstructOptions(matcher="sift-opencv"), overwrite=True,
                    progress=False)
    assert _tree_hashes(imgs) == before and not (tmp_path / "images" / "sub").exists()


def test_overwrite_never_removes_an_input_inside_an_output(tmp_path):
    out = tmp_path / "out"
    imgs = _images(out / "model", name="photos")  # the images live where the model would be written
    with pytest.raises(UserError, match="lies inside"):
        reconstruct(imgs, out, ReconstructOptions(matcher="sift-opencv"), overwrite=True, progress=False)
    assert len(list(imgs.iterdir())) == 4


# -- one writer per output folder ---------------------------------------------------------------
@pytest.mark.slow
def test_a_second_match_run_into_a_busy_folder_is_refused_and_the_first_result_stays(tiny_weights, tmp_path):
    imgs = _images(tmp_path, 8)
    out = tmp_path / "out"
    common = ["--images", imgs, "--weights", tiny_weights, "--resize", "320", "--out", out, "--no-progress"]
    first = subprocess.Popen(_cli("match", "--pairs", "exhaustive", *common), env=ENV, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (out / "raw" / "pairs").is_dir():
        time.sleep(0.002)
    first.send_signal(signal.SIGSTOP)  # hold it mid-run, lock taken, so that the race is certain
    try:
        assert first.poll() is None, "the first run finished before the second could start"
        second = subprocess.run(_cli("match", "--pairs", "sequential:1", *common), env=ENV, capture_output=True,
                                text=True, timeout=120)
    finally:
        first.send_signal(signal.SIGCONT)
    assert second.returncode == 2
    err = [ln for ln in second.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and "another fmrt-sfm match run (pid" in err[0] and str(out) in err[0]
    assert first.wait(timeout=300) == 0, first.stderr
    assert (out / "pairs.txt").read_text().count("\n") == 28  # the first run's 28 pairs, not the second's 7
    # once the first is done, the other inputs are refused (not silently replaced)
    third = subprocess.run(_cli("match", "--pairs", "sequential:1", *common), env=ENV, capture_output=True,
                           text=True, timeout=120)
    assert third.returncode == 2 and "other inputs or options" in third.stderr
    assert (out / "pairs.txt").read_text().count("\n") == 28


def test_a_second_reconstruct_into_a_busy_folder_is_one_line(tmp_path, capsys):
    imgs = _images(tmp_path)
    out = tmp_path / "rec"
    with open_stage(out, "reconstruct", "test/1", {"a": 1}, outputs=[]):  # another run holds the folder
        with pytest.raises(StageBusyError, match=r"another fmrt-sfm reconstruct run \(pid \d+\) is writing"):
            reconstruct(imgs, out, ReconstructOptions(matcher="sift-opencv"), progress=False)
        rc = cli_main(["reconstruct", "--images", str(imgs), "--matcher", "sift-opencv", "--out", str(out)])
        assert rc == 2
        lines = [ln for ln in capsys.readouterr().err.splitlines() if "error" in ln]
        assert len(lines) == 1 and "is writing this folder" in lines[0]


# -- symlink loops ------------------------------------------------------------------------------
def test_symlink_loops_are_listed_once_and_end(tmp_path, caplog):
    imgs = _images(tmp_path, 2)
    (imgs / "loop").symlink_to(".", target_is_directory=True)
    (imgs / "sub").mkdir()
    shutil.copy(LUND / "03.jpg", imgs / "sub" / "03.jpg")
    (imgs / "sub" / "up").symlink_to("..", target_is_directory=True)
    (imgs / "sub" / "again").symlink_to("../sub", target_is_directory=True)
    t = time.monotonic()
    with caplog.at_level("WARNING", logger="fmrt_sfm"):
        names = list_images(imgs)
    assert time.monotonic() - t < 10
    assert names == ["01.jpg", "02.jpg", "sub/03.jpg"]
    assert "skipped 3 symlinked folder(s)" in caplog.text and "loop" in caplog.text
    # a link to a folder or file outside the root is skipped with a word, followed only when asked
    other = _images(tmp_path, 1, name="elsewhere")
    (imgs / "more").symlink_to(other, target_is_directory=True)
    (imgs / "one.jpg").symlink_to(other / "01.jpg")
    caplog.clear()
    with caplog.at_level("WARNING", logger="fmrt_sfm"):
        assert list_images(imgs) == ["01.jpg", "02.jpg", "sub/03.jpg"]
    assert "skipped 2 symbolic link(s) that lead outside" in caplog.text and "--follow-links" in caplog.text
    assert list_images(imgs, follow_links=True) == ["01.jpg", "02.jpg", "more/01.jpg", "one.jpg", "sub/03.jpg"]
    # a link that stays inside the root is followed
    (imgs / "again.jpg").symlink_to("01.jpg")
    assert "again.jpg" in list_images(imgs)


# -- damaged outputs and changed inputs are redone -----------------------------------------------
@pytest.fixture()
def matched(tiny_weights, tmp_path):
    imgs = _images(tmp_path, 4)
    out = tmp_path / "out"
    r = run_match_stage(imgs, "exhaustive", fmrt_conf(tiny_weights), out, progress=False)
    return imgs, out, r, {n: (out / n).read_bytes() for n in ("features.h5", "matches.h5")}


def _rerun(imgs, out, weights):
    return run_match_stage(imgs, "exhaustive", fmrt_conf(weights), out, progress=False)


@pytest.mark.parametrize("damage", ["truncate-matches", "garbage-features", "delete-pair", "delete-file"])
def test_damaged_match_files_are_matched_again(matched, tiny_weights, damage, caplog):
    imgs, out, r, ref = matched
    if damage == "truncate-matches":
        data = (out / "matches.h5").read_bytes()
        (out / "matches.h5").write_bytes(data[: len(data) // 2])
    elif damage == "garbage-features":
        (out / "features.h5").write_bytes(os.urandom(4096))
    elif damage == "delete-pair":
        with h5py.File(out / "matches.h5", "a") as f:
            del f[h5io.pair_key("01.jpg", "03.jpg")]
    else:
        (out / "matches.h5").unlink()
    with caplog.at_level("WARNING", logger="fmrt_sfm"):
        r2 = _rerun(imgs, out, tiny_weights)
    assert not r2.stats.get("up_to_date") and "matching again" in caplog.text
    for n, data in ref.items():
        assert (out / n).read_bytes() == data, n
    assert _rerun(imgs, out, tiny_weights).stats.get("up_to_date")


def test_a_changed_image_is_matched_again(matched, tiny_weights, tmp_path):
    imgs, out, r, ref = matched
    time.sleep(0.01)
    shutil.copy(LUND / "07.jpg", imgs / "02.jpg")  # same name, other content
    r2 = _rerun(imgs, out, tiny_weights)
    assert not r2.stats.get("up_to_date")
    fresh = run_match_stage(imgs, "exhaustive", fmrt_conf(tiny_weights), tmp_path / "fresh", progress=False)
    for n in ("features.h5", "matches.h5"):
        assert (out / n).read_bytes() == (tmp_path / "fresh" / n).read_bytes()
    assert (out / "matches.h5").read_bytes() != ref["matches.h5"]


def test_a_truncated_raw_result_after_a_crash_is_redone(tiny_weights, tmp_path):
    from fmrt_sfm.weights import load_model
    from fmrt_sfm.matchers.fmrt import FMRTMatcher

    imgs = _images(tmp_path, 4)
    matcher = FMRTMatcher.from_model(load_model(tiny_weights), {"preprocessing": {"resize_max": 320}})
    calls = []
    real = matcher.match

    def crash_on_the_fourth(f0, f1):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt  # as if killed
        return real(f0, f1)

    matcher.match = crash_on_the_fourth
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        run_match_stage(imgs, "exhaustive", None, out, matcher=matcher, progress=False)
    raws = sorted((out / "raw" / "pairs").glob("*.npz"))
    assert len(raws) == 3 and json.loads((out / "match_state.json").read_text())["status"] == "running"
    raws[0].write_bytes(raws[0].read_bytes()[:100])  # truncated by the crash
    matcher.match = real
    r = run_match_stage(imgs, "exhaustive", None, out, matcher=matcher, progress=False)
    assert r.stats["pairs_done_before"] == 2 and r.stats["pairs_matched"] == 4
    ref = run_match_stage(imgs, "exhaustive", None, tmp_path / "ref", matcher=matcher, progress=False)
    for n in ("features.h5", "matches.h5"):
        assert (out / n).read_bytes() == (ref.features_path.parent / n).read_bytes()


# -- one line instead of a traceback ------------------------------------------------------------
def _one_error_line(capsys, argv, rc=2):
    got = cli_main(argv)
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip() and "INFO" not in ln and "WARNING" not in ln]
    assert got == rc, err
    assert len(err) == 1 and "Traceback" not in err[0], err
    return err[0]


def test_a_1x1_image_is_one_line_in_match_and_reconstruct(tmp_path, capsys):
    imgs = _images(tmp_path, 2)
    cv2.imwrite(str(imgs / "dot.png"), np.zeros((1, 1, 3), np.uint8))
    for cmd in (["match", "--pairs", "exhaustive", "--matcher", "sift-opencv", "--no-progress"],
                ["reconstruct", "--matcher", "sift-opencv", "--no-progress"]):
        line = _one_error_line(capsys, [*cmd, "--images", str(imgs), "--out", str(tmp_path / cmd[0])])
        assert "dot.png: image is 1×1 px" in line
        assert not (tmp_path / cmd[0]).exists()  # nothing left behind


def test_a_1x1_query_does_not_stop_the_localization_batch(tmp_path):
    from fmrt_sfm.localize.run import readable_sizes

    q = _images(tmp_path, 1, name="q")
    cv2.imwrite(str(q / "dot.png"), np.zeros((1, 1, 3), np.uint8))
    sizes, bad = readable_sizes(q, ["01.jpg", "dot.png"], progress=False)
    assert sizes == {"01.jpg": (320, 240)} and "1×1 px" in bad["dot.png"]


@pytest.mark.parametrize("device,msg", [("banana", "not a torch device"), ("cuda", "CUDA is not available"),
                                        ("cuda:7", "CUDA is not available")])
def test_a_bad_device_is_one_line(tmp_path, capsys, device, msg):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    imgs = _images(tmp_path, 2)
    line = _one_error_line(capsys, ["match", "--images", str(imgs), "--pairs", "exhaustive", "--out",
                                    str(tmp_path / "o"), "--device", device, "--no-progress"])
    assert f"--device {device}" in line and msg in line and not (tmp_path / "o").exists()


def test_an_out_that_is_a_file_is_one_line(tmp_path, capsys):
    imgs = _images(tmp_path, 2)
    (tmp_path / "afile").write_text("x")
    line = _one_error_line(capsys, ["match", "--images", str(imgs), "--pairs", "exhaustive", "--matcher",
                                    "sift-opencv", "--out", str(tmp_path / "afile"), "--no-progress"])
    assert "afile: exists and is not a folder" in line and (tmp_path / "afile").read_text() == "x"


def test_a_huge_image_at_full_size_is_refused_with_the_memory_figure(tiny_weights, tmp_path, monkeypatch):
    import fmrt_sfm.memory as memory

    imgs = _images(tmp_path, 2)
    monkeypatch.setattr(memory, "available_memory", lambda: 8 * 2 ** 20)  # an 8 MiB machine
    with pytest.raises(UserError, match=r"01.jpg \(320×240 px\).*needs ≈ \d+ MiB of memory, 8 MiB are available; "
                                        r"pass a smaller --resize"):
        run_match_stage(imgs, "exhaustive", fmrt_conf(tiny_weights), tmp_path / "o", progress=False)
    assert not (tmp_path / "o").exists()


def test_a_garbage_weights_file_is_one_short_line_without_torch_advice(tmp_path, capsys):
    imgs = _images(tmp_path, 2)
    (tmp_path / "bad.pt").write_bytes(b"garbage, not a torch file")
    line = _one_error_line(capsys, ["match", "--images", str(imgs), "--pairs", "exhaustive", "--weights",
                                    str(tmp_path / "bad.pt"), "--out", str(tmp_path / "o"), "--no-progress"])
    assert "bad.pt: not a readable FMRT weights file" in line and "weights_only" not in line
    assert len(line) < 400


@pytest.mark.slow
def test_sigterm_ends_cleanly_and_the_run_resumes(tiny_weights, tmp_path):
    imgs = _images(tmp_path, 8)
    out = tmp_path / "out"
    cmd = _cli("match", "--images", imgs, "--pairs", "exhaustive", "--weights", tiny_weights, "--resize", "320",
               "--out", out, "--no-progress")
    p = subprocess.Popen(cmd, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not list((out / "raw" / "pairs").glob("*.npz")):
        time.sleep(0.01)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 143
    assert "terminated; finished work is kept" in err and "stack trace" not in err and "Aborted" not in err
    assert subprocess.run(cmd, env=ENV, capture_output=True, timeout=300).returncode == 0


@pytest.mark.slow
def test_disk_full_names_the_file_and_the_free_space(tmp_path):
    imgs = _images(tmp_path, 3)
    out = tmp_path / "out"
    script = ("import resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
              "resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000)); "
              "from fmrt_sfm.cli import main; sys.exit(main(sys.argv[1:]))")
    r = subprocess.run([sys.executable, "-c", script, "match", "--images", str(imgs), "--pairs", "exhaustive",
                        "--matcher", "sift-opencv", "--out", str(out), "--no-progress"], env=ENV,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2
    err = [ln for ln in r.stderr.splitlines() if "error" in ln]
    assert len(err) == 1 and "cannot write" in err[0] and "MB free" in err[0] and "Traceback" not in r.stderr


# -- smaller findings ---------------------------------------------------------------------------
def test_a_rejected_reconstruct_leaves_no_state_behind(tmp_path):
    imgs = _images(tmp_path, 8, src=DEMO)
    out = tmp_path / "rec"
    with pytest.raises(UserError, match="pairs file not found"):
        reconstruct(imgs, out, ReconstructOptions(matcher="sift", pairs=f"file:{tmp_path / 'nope.txt'}"),
                    progress=False)
    assert not out.exists()
    s = reconstruct(imgs, out, ReconstructOptions(matcher="sift", pairs="exhaustive"), progress=False)
    assert s["images_registered"] >= 2  # the corrected command is not refused as "other inputs"


def test_a_query_list_may_not_leave_its_folder(tmp_path):
    from fmrt_sfm.localize.run import read_queries

    q = _images(tmp_path, 1, name="q")
    lst = tmp_path / "queries.txt"
    lst.write_text("01.jpg\n../../../../etc/passwd\n")
    with pytest.raises(UserError, match=r"queries.txt:2: query name '../../../../etc/passwd' is not a path relative"):
        read_queries(lst, q)


def test_a_malformed_gt_is_reported_before_localizing(tmp_path, capsys):
    gt = tmp_path / "gt.txt"
    gt.write_text("q.jpg 1 0 0 0 0 0\n")
    line = _one_error_line(capsys, ["localize", "--queries", str(tmp_path), "--reference", str(tmp_path / "nomodel"),
                                    "--images", str(tmp_path), "--out", str(tmp_path / "o"), "--gt", str(gt)])
    assert "gt.txt:1" in line and not (tmp_path / "o").exists()


def test_a_nan_translation_is_blamed_on_the_translation(tmp_path):
    from fmrt_sfm.localize.poses import PosesFileError, read_poses

    p = tmp_path / "poses.txt"
    p.write_text("q.jpg 1 0 0 0 0 nan 0\n")
    with pytest.raises(PosesFileError, match="translation tx ty tz must be finite"):
        read_poses(p)


def test_webp_and_pbm_are_found_by_match_and_reconstruct_alike(tmp_path):
    from fmrt_sfm.sfm.reconstruct import list_reconstruct_images

    imgs = _images(tmp_path, 2)
    im = cv2.imread(str(LUND / "03.jpg"))
    cv2.imwrite(str(imgs / "c.pbm"), cv2.cvtColor(im, cv2.COLOR_BGR2GRAY))
    assert list_images(imgs) == list_reconstruct_images(imgs) == ["01.jpg", "02.jpg", "c.pbm"]
    cv2.imwrite(str(imgs / "d.webp"), im)
    assert "d.webp" in list_images(imgs)
    with pytest.raises(UserError, match=r"d.webp: COLMAP cannot read WebP images"):
        list_reconstruct_images(imgs)


def test_a_killed_reconstruct_leaves_no_orphan_pairs_list(tmp_path):
    from fmrt_sfm.sfm import colmap as C

    imgs = _images(tmp_path, 8, src=DEMO)
    out = tmp_path / "rec"
    reconstruct(imgs, out, ReconstructOptions(matcher="sift", pairs="exhaustive"), progress=False)
    assert not (out / C.VERIFY_PAIRS_FILE).exists()
    assert not [p for p in out.iterdir() if p.suffix == ".txt" and p.name.startswith("tmp")]
    assert C.VERIFY_PAIRS_FILE in json.loads((out / "reconstruct_state.json").read_text())["outputs"]


def test_foreign_outputs_are_never_replaced_without_overwrite(tmp_path):
    imgs = _images(tmp_path, 2)
    out = tmp_path / "out"
    out.mkdir()
    (out / "matches.h5").write_bytes(b"hloc's file")
    with pytest.raises(OutputExistsError, match="already holds matches.h5"):
        run_match_stage(imgs, "exhaustive", SIFT, out, progress=False)
    assert (out / "matches.h5").read_bytes() == b"hloc's file" and sorted(os.listdir(out)) == ["matches.h5"]


# -- issue 38: damaged models and databases, full disks --------------------------------------------
DEMO_OPTS = dict(matcher="sift", pairs="exhaustive", mapping_threads=1)  # one thread: the model is bit-reproducible
AS_LIMIT = 4 << 30  # address-space cap of the processes that read damaged files (pycolmap took 22 GB)


def _limit_memory():
    import resource

    resource.setrlimit(resource.RLIMIT_AS, (AS_LIMIT, AS_LIMIT))


def _limited(argv, timeout=600):
    """Run fmrt-sfm (or python code with ``-c``) with the address space capped at AS_LIMIT."""
    cmd = [sys.executable, *argv] if argv[0] == "-c" else _cli(*argv)
    return subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=timeout, preexec_fn=_limit_memory)


def _errors(stderr: str):
    return [ln for ln in stderr.splitlines() if ": error: " in ln]


def _cut(path: Path, how: str) -> None:
    data = path.read_bytes()
    path.write_bytes({"empty": b"", "header": data[:5], "mid": data[: len(data) // 2], "last-byte": data[:-1]}[how])


def _model_bytes(d: Path):
    return {p.name: p.read_bytes() for p in sorted(d.glob("*.bin"))}


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """A finished reconstruct of five demo photos (SIFT): (images, OUT, summary)."""
    root = tmp_path_factory.mktemp("demo")
    imgs = root / "images"
    imgs.mkdir()
    for i in range(1, 6):
        shutil.copy(DEMO / f"{i:02d}.jpg", imgs / f"{i:02d}.jpg")
    s = reconstruct(imgs, root / "out", ReconstructOptions(**DEMO_OPTS), progress=False)
    assert s["images_registered"] == 5
    return imgs, root / "out", s


def _demo_copy(demo, tmp_path: Path):
    imgs, out, s = demo
    shutil.copytree(out, tmp_path / "out", symlinks=True)  # mtimes kept: the copy resumes like the original
    return imgs, tmp_path / "out", s


def _demo_cli(imgs, out, *extra):
    return ("reconstruct", "--images", imgs, "--matcher", "sift", "--pairs", "exhaustive", "--mapping-threads", "1",
            "--out", out, "--no-progress", *extra)


@pytest.mark.parametrize("name,how", [("points3D.bin", "empty"), ("images.bin", "mid"), ("cameras.bin", "last-byte"),
                                      ("frames.bin", "header"), ("points3D.bin", "last-byte")])
@pytest.mark.slow
def test_a_damaged_model_in_out_is_mapped_again(demo, tmp_path, name, how):
    imgs, out, s = _demo_copy(demo, tmp_path)
    good = _model_bytes(out / "model")
    _cut(out / "model" / name, how)
    r = _limited(_demo_cli(imgs, out))
    assert r.returncode == 0, r.stderr[-2000:]
    redo = [ln for ln in r.stderr.splitlines() if "mapping: cannot reuse the previous model" in ln]
    assert len(redo) == 1 and name in redo[0] and "mapping again" in redo[0]
    assert "database: reusing" in r.stderr and "mapping attempt" in r.stderr
    assert _model_bytes(out / "model") == good  # the same model again, every file whole
    assert json.loads((out / "summary.json").read_text())["images_registered"] == s["images_registered"]


@pytest.mark.slow
@pytest.mark.parametrize("how", ["empty", "mid", "foreign"])
def test_a_damaged_or_foreign_database_in_out_is_built_again(demo, tmp_path, how, caplog):
    from fmrt_sfm.sfm import colmap as C
    from fmrt_sfm.sfm.reconstruct import StageFailed

    imgs, out, s = _demo_copy(demo, tmp_path)
    good = _model_bytes(out / "model")
    db = out / "database.db"
    if how == "foreign":  # another run's database, of other photos under the same names
        other = tmp_path / "other"
        other.mkdir()
        for i in range(1, 6):
            shutil.copy(DEMO / f"{i + 5:02d}.jpg", other / f"{i:02d}.jpg")
        try:
            reconstruct(other, tmp_path / "other-out", ReconstructOptions(**DEMO_OPTS), progress=False)
        except StageFailed:
            pass  # its database is written before mapping
        shutil.copy(tmp_path / "other-out" / "database.db", db)
    else:
        _cut(db, how)
    with caplog.at_level("INFO", logger="fmrt_sfm"):
        s2 = reconstruct(imgs, out, ReconstructOptions(**DEMO_OPTS), progress=False)
    redo = [r.getMessage() for r in caplog.records if "is not the one this stage wrote" in r.getMessage()]
    assert len(redo) == 1 and "building it again" in redo[0] and "database: reusing" not in caplog.text
    assert "mapping attempt" in caplog.text  # a new database is mapped again
    assert s2["images_registered"] == s["images_registered"] and _model_bytes(out / "model") == good
    st = json.loads((out / "reconstruct_state.json").read_text())["stages"]["database"]
    assert C.database_problem(db, st["ids"], lambda n: len(h5io.read_keypoints(out / "matches" / "features.h5", n)),
                              st["verified_pairs"], st["contents"]) is None


READERS = """
import json, sys
from pathlib import Path
m = Path(sys.argv[1])
def reader(name, f):
    try:
        f()
        print(json.dumps([name, "loaded", ""]))
    except BaseException as e:
        print(json.dumps([name, type(e).__name__, str(e)]))
from fmrt_sfm.localize.sfm_model import load_reference
from fmrt_sfm.pairs import pairs_from_covisibility
from fmrt_sfm.datasets.colmap import read_model
from fmrt_sfm.datasets.sfm_labels import model_poses
reader("localize --reference", lambda: load_reference(m))
reader("--pairs covisibility:", lambda: pairs_from_covisibility(m))
reader("datasets.colmap", lambda: read_model(m))
reader("sfm labels", lambda: model_poses(m))
"""


def test_every_reader_of_a_model_refuses_a_damaged_one_in_one_line(demo, tmp_path):
    model = tmp_path / "model"
    shutil.copytree(demo[1] / "model", model)
    _cut(model / "points3D.bin", "empty")  # pycolmap read a 22 GB count from past its end
    r = _limited(["-c", READERS, str(model)], timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    got = [json.loads(ln) for ln in r.stdout.splitlines() if ln.startswith("[")]
    assert len(got) == 4
    for name, kind, msg in got:
        assert kind in ("ReferenceError", "PairsError", "DatasetError", "DamagedModelError"), (name, kind, msg)
        assert f"{model / 'points3D.bin'}: damaged COLMAP model file" in msg and "\n" not in msg, (name, msg)


@pytest.fixture()
def small_disk(tmp_path):
    """mount(size) → a folder on a fresh tmpfs of that size (unmounted after the test). Needs the
    right to mount (root); skipped with the reason elsewhere."""
    mounted = []

    def mount(size: str) -> Path:
        d = tmp_path / f"disk{len(mounted)}"
        d.mkdir()
        if shutil.which("mount") is None:
            pytest.skip("no mount command: the full-disk tests mount a small tmpfs")
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(d)], capture_output=True,
                           text=True)
        if r.returncode:
            pytest.skip(f"cannot mount a small tmpfs here ({r.stderr.strip() or 'mount failed'}); the full-disk "
                        f"tests need the right to mount (root)")
        mounted.append(d)
        return d

    yield mount
    for d in mounted:
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


def _fill(disk: Path, leave: int) -> Path:
    """Fill the file system of ``disk`` until ``leave`` bytes are free."""
    filler = disk / "filler"
    free = shutil.disk_usage(disk).free
    with open(filler, "wb") as f:
        if free > leave:
            os.posix_fallocate(f.fileno(), 0, free - leave)
    return filler


def _free_mb(line: str) -> float:
    import re

    m = re.search(r"([0-9.]+) MB free", line)
    assert m, line
    return float(m.group(1))


@pytest.mark.slow
def test_a_full_disk_before_the_database_stage_is_one_line_not_an_abort(demo, small_disk, tmp_path):
    imgs = demo[0]
    disk = small_disk("320k")  # COLMAP's image import aborted (SIGABRT, nothing printed) on this disk
    r = _limited(_demo_cli(imgs, disk / "o", "--matches", tmp_path / "matches"))
    err = _errors(r.stderr)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert len(err) == 1 and "Traceback" not in r.stderr and "Fatal Python error" not in r.stderr
    assert f"{disk / 'o'}: " in err[0] and "the database stage needs about" in err[0] and _free_mb(err[0]) < 0.35
    assert not (disk / "o" / "database.db").exists()


def test_colmap_aborting_inside_the_log_redirect_still_reports_on_stderr(demo, small_disk):
    """COLMAP aborts the process (it cannot be caught) when SQLite finds the disk full in a worker
    thread; stderr was redirected into colmap.log, on that full disk, and nothing reached the user."""
    imgs = demo[0]
    disk = small_disk("320k")
    code = ("import sys; from pathlib import Path; from fmrt_sfm.sfm import colmap as C; "
            "C.create_database(Path(sys.argv[1]), Path(sys.argv[2]), sorted(p.name for p in Path(sys.argv[2]).iterdir()))")
    r = _limited(["-c", code, str(disk / "database.db"), str(imgs)], timeout=300)
    if r.returncode not in (-signal.SIGABRT, 128 + signal.SIGABRT):
        pytest.skip(f"this pycolmap did not abort on a full disk (exit {r.returncode}); nothing to report")
    assert "Fatal Python error: Aborted" in r.stderr and "create_database" in r.stderr


@pytest.mark.slow
def test_a_full_disk_during_the_model_write_leaves_no_short_file(demo, small_disk, tmp_path):
    imgs = demo[0]
    disk = small_disk("8m")
    out = disk / "o"
    cmd = _demo_cli(imgs, out, "--matches", tmp_path / "matches")
    r = _limited(cmd)
    assert r.returncode == 0, r.stderr[-2000:]
    good = _model_bytes(out / "model")
    shutil.rmtree(out / "model")  # mapping runs again (a missing model is redone) ...
    filler = _fill(disk, 600 << 10)  # ... onto a disk that cannot hold the model's files
    r = _limited(cmd)
    err = _errors(r.stderr)
    assert r.returncode == 2 and len(err) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert f"{out / 'model'}: cannot write the model" in err[0] and f"on the file system of {out}" in err[0]
    assert _free_mb(err[0]) < 8  # this disk's free space, not another file system's
    assert not (out / "model").exists() and not list(out.glob(".model*"))  # nothing short left behind
    filler.unlink()
    r = _limited(cmd)  # with room again, the run finishes
    assert r.returncode == 0 and _model_bytes(out / "model") == good


def test_a_failed_model_write_keeps_the_previous_complete_model(demo, small_disk):
    from fmrt_sfm.io.colmap_model import read_model
    from fmrt_sfm.sfm import colmap as C

    rec = read_model(demo[1] / "model")
    disk = small_disk("4m")
    C.write_model(rec, disk / "model")
    before = {p.relative_to(disk): p.read_bytes() for p in sorted(disk.rglob("*")) if p.is_file()}
    _fill(disk, 300 << 10)
    with pytest.raises(UserError) as e:
        C.write_model(rec, disk / "model")
    msg = str(e.value)
    assert "\n" not in msg and f"{disk / 'model'}: cannot write the model" in msg and _free_mb(msg) < 0.5
    after = {p.relative_to(disk): p.read_bytes() for p in sorted(disk.rglob("*")) if p.is_file() and p.name != "filler"}
    assert after == before and read_model(disk / "model").num_points3D() == rec.num_points3D()


def test_a_full_disk_in_an_atomic_write_names_the_file_written(small_disk):
    from fmrt_sfm.cli import _disk_full_message
    from fmrt_sfm.io.atomic import write_json_atomic

    disk = small_disk("256k")
    _fill(disk, 0)
    target = disk / "state.json"
    with pytest.raises(OSError) as e:
        write_json_atomic(target, {"x": "y" * 100_000})
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(target)
    msg = _disk_full_message(e.value)
    assert msg.startswith(f"{target}: cannot write") and _free_mb(msg) < 1  # this disk's, not the cwd's
    assert sorted(p.name for p in disk.iterdir()) == ["filler"]  # no temporary file left


def test_a_colmap_log_that_is_a_link_is_never_written_through(demo, tmp_path):
    imgs, out, _ = _demo_copy(demo, tmp_path)
    sentinel = tmp_path / "someone-elses.txt"
    sentinel.write_text("keep me\n")
    (out / "colmap.log").unlink()
    (out / "colmap.log").symlink_to(sentinel)
    (out / "database.db").write_bytes(b"")  # the database stage runs again and logs COLMAP's output
    with pytest.raises(UserError, match=r"colmap.log: is a symbolic link, which fmrt-sfm never writes") as e:
        reconstruct(imgs, out, ReconstructOptions(**DEMO_OPTS), progress=False)
    assert "\n" not in str(e.value) and sentinel.read_text() == "keep me\n"
