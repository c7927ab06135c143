"""Match files handed over by someone else (issue 38, items 2 and 3), end to end: a `--matches`
folder whose features.h5 / matches.h5 were altered after matching, its state updated to agree (as
in a folder passed around with tar), or not. `reconstruct` refuses each with one line naming the
file and the dataset or pair; it never reads the sentinel file the altered file points at, and
never hands COLMAP an index it would crash on (2^31-1 segfaulted it)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest

from fmrt_sfm.io import h5 as h5io
from fmrt_sfm.io.stage import file_signature

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "fmrt_sfm" / "demo" / "lund" / "images"  # 640×480
NAMES = ["01.jpg", "02.jpg", "03.jpg", "04.jpg"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}


def _reconstruct(images: Path, out: Path, matches: Path):
    cmd = [sys.executable, "-m", "fmrt_sfm", "reconstruct", "--images", str(images), "--out", str(out),
           "--matcher", "sift", "--pairs", "exhaustive", "--matches", str(matches)]
    return subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=600)


@pytest.fixture(scope="module")
def matched(tmp_path_factory):
    """Four demo photos reconstructed once from their own match files (their keypoints pass the
    image-size check and their indices the bounds), and the match-stage folder that run wrote."""
    root = tmp_path_factory.mktemp("h5e2e")
    images = root / "images"
    images.mkdir()
    for n in NAMES:
        shutil.copy(DEMO / n, images / n)
    r = _reconstruct(images, root / "rec", root / "matches")
    assert r.returncode == 0, r.stderr
    s = json.loads((root / "rec" / "summary.json").read_text())
    assert s["num_pairs"] == 6 and s["images_registered"] >= 2
    return images, root / "matches"


@pytest.fixture()
def sentinel(tmp_path_factory):
    """A folder outside the test's own, holding the files an altered match file points at."""
    return tmp_path_factory.mktemp("someone_elses")


def _keypoints(path, name):
    with h5py.File(path, "r") as f:
        return f[name]["keypoints"][()]


def _replace(path, dataset, **kw):
    with h5py.File(path, "a") as f:
        del f[dataset]
        if "link" in kw:
            f[dataset] = kw["link"]
        else:
            f.create_dataset(dataset, **kw)


def _alter(case, feats, matches, sdir):
    """Alter the copied files as `case` says; returns (what the error names, sentinel keypoints)."""
    kp = _keypoints(feats, "01.jpg")
    fake = (kp[::-1] * 0.9 + 3).astype(np.float32)  # in the image, so only the source is wrong
    if case == "external-storage":
        (sdir / "keypoints.bin").write_bytes(fake.tobytes())
        _replace(feats, "01.jpg/keypoints", shape=kp.shape, dtype="f4",
                 external=[(str(sdir / "keypoints.bin"), 0, fake.nbytes)])
        return "'/01.jpg/keypoints' keeps its data in the external file", fake
    if case in ("external-link", "virtual"):
        with h5py.File(sdir / "other.h5", "w") as f:
            f.create_dataset("kp", data=fake)
        if case == "external-link":
            _replace(feats, "01.jpg/keypoints", link=h5py.ExternalLink(str(sdir / "other.h5"), "/kp"))
            return "'/01.jpg/keypoints' is an external link", fake
        layout = h5py.VirtualLayout(shape=fake.shape, dtype="f4")
        layout[:] = h5py.VirtualSource(str(sdir / "other.h5"), "kp", shape=fake.shape)
        with h5py.File(feats, "a") as f:
            del f["01.jpg/keypoints"]
            f["01.jpg"].create_virtual_dataset("keypoints", layout)
        return "'/01.jpg/keypoints' is a virtual dataset", fake
    key = h5io.pair_key("01.jpg", "02.jpg")
    with h5py.File(matches, "r") as f:
        m0 = f[key]["matches0"][()]
    if case == "index-2^31-1":
        m0[np.nonzero(m0 >= 0)[0][0]] = 2 ** 31 - 1
        _replace(matches, f"{key}/matches0", data=m0)
        return f"pair {key!r}: matches0 holds index 2147483647 but '02.jpg' has", None
    if case == "matches0-longer-than-keypoints":
        with h5py.File(matches, "r") as f:
            s0 = f[key]["matching_scores0"][()]
        _replace(matches, f"{key}/matches0", data=np.concatenate([m0, m0[:50]]))
        _replace(matches, f"{key}/matching_scores0", data=np.concatenate([s0, s0[:50]]))  # consistent with it
        return f"pair {key!r}: 'matches0' has {len(m0) + 50} entries, expected {len(m0)}", None
    if case == "keypoints-cut-to-10":
        with h5py.File(feats, "a") as f:  # the image's group keeps the first 10 of everything
            for k, d in list(f["01.jpg"].items()):
                if k != "image_size":
                    a = d[()]
                    del f["01.jpg"][k]
                    f["01.jpg"].create_dataset(k, data=a[:, :10] if k == "descriptors" else a[:10])
        return f"'matches0' has {len(m0)} entries, expected 10 (one per keypoint of '01.jpg')", None
    if case == "keypoints-far-outside":
        _replace(feats, "02.jpg/keypoints", data=(_keypoints(feats, "02.jpg") * 10).astype(np.float32))
        return "image '02.jpg': keypoint", None
    raise AssertionError(case)


STORAGE = ["external-storage", "external-link", "virtual"]
BOUNDS = ["index-2^31-1", "matches0-longer-than-keypoints", "keypoints-cut-to-10", "keypoints-far-outside"]


# "agrees": the folder's state records the altered files (a folder copied as a whole, mtimes
# kept); "stale": they changed since the state was written, so the match stage re-reads them in full
@pytest.mark.slow
@pytest.mark.parametrize("case, state", [(c, "agrees") for c in STORAGE + BOUNDS] + [(c, "stale") for c in STORAGE])
def test_an_altered_matches_folder_is_refused_in_one_line(matched, sentinel, tmp_path, case, state):
    images, src = matched
    mdir = tmp_path / "handed_over"
    shutil.copytree(src, mdir)
    feats, matches = mdir / "features.h5", mdir / "matches.h5"
    says, fake = _alter(case, feats, matches, sentinel)
    named = feats if case in ("external-storage", "external-link", "virtual", "keypoints-far-outside") else matches
    if state == "agrees":
        sp = mdir / "match_state.json"
        st = json.loads(sp.read_text())
        st["files"] = {p.name: file_signature(p) for p in (feats, matches)}
        sp.write_text(json.dumps(st))
    before = {p: p.read_bytes() for p in sentinel.iterdir()}
    out = tmp_path / "rec"
    r = _reconstruct(images, out, mdir)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])  # a UserError; -11 was the segfault
    lines = r.stderr.strip().splitlines()  # log lines, then the error: one line, last, no traceback
    err = lines[-1]
    assert err.startswith("fmrt-sfm reconstruct: error: ") and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert sum("error" in ln.lower() for ln in lines) == 1, r.stderr[-2000:]
    assert str(named) in err and says in err, err
    assert {p: p.read_bytes() for p in sentinel.iterdir()} == before
    assert not (out / "database.db").exists()  # nothing half-built stays behind
    if fake is not None:  # the other file's keypoints reached no output
        blob = fake.tobytes(), (fake + 0.5).astype(np.float32).tobytes()
        for p in out.rglob("*"):
            if p.is_file():
                data = p.read_bytes()
                assert not any(b in data for b in blob), p
        if (out / "database.db").is_file():
            with pycolmap.Database.open(out / "database.db") as db:
                ids = {im.name: im.image_id for im in db.read_all_images()}
                if "01.jpg" in ids and db.exists_keypoints(ids["01.jpg"]):
                    kp = np.asarray(db.read_keypoints(ids["01.jpg"]))[:, :2]
                    assert not np.allclose(kp, fake + 0.5)
