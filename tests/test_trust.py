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


def _images(tmp_path: Path, n: int = 4, name: str = "images") -> Path:
    d = tmp_path / name
    d.mkdir(parents=True)
    for i in range(1, n + 1):
        shutil.copy(LUND / f"{i:02d}.jpg", d / f"{i:02d}.jpg")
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
    imgs = _images(tmp_path, 8)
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
