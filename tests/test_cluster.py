"""The match stage on a Dask cluster (issue #16): a LocalCluster of processes gives the same files as
one process (identical for SIFT, within float tolerance for FMRT), a worker killed mid-run still
ends with every pair exactly once, a killed head resumes, and a worker's image error is one line."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

pytest.importorskip("distributed")

from fmrt_sfm import FMRT, get_config, save_weights  # noqa: E402
from fmrt_sfm.cluster import chunks_by_image, make_client  # noqa: E402
from fmrt_sfm.errors import UserError  # noqa: E402
from fmrt_sfm.io import h5 as h5io  # noqa: E402
from fmrt_sfm.match import run_match_stage  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
LUND = REPO / "tests" / "data" / "lund_320"
SIFT = {"model": {"name": "sift", "backend": "opencv", "max_num_features": 800}, "preprocessing": {"resize_max": 320}}
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def client():
    c = make_client(workers=2)
    yield c
    cluster = c.cluster
    c.close()
    cluster.close()


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    torch.manual_seed(0)
    return save_weights(FMRT(get_config("tiny", match_threshold=0.0)), tmp_path_factory.mktemp("w") / "tiny.pt")


def _files(out: Path):
    return {n: (out / n).read_bytes() for n in ("features.h5", "matches.h5", "pairs.txt")}


def test_chunks_keep_pairs_of_an_image_together():
    pairs = [("a", "b"), ("b", "c"), ("a", "c"), ("a", "d"), ("c", "d")]
    chunks = chunks_by_image(pairs, 2)
    assert sorted(p for c in chunks for p in c) == sorted(pairs)
    assert chunks[0] == [("a", "b"), ("a", "c")]


@pytest.mark.slow
def test_sift_on_a_local_cluster_writes_the_same_files(client, tmp_path):
    one = run_match_stage(LUND, "exhaustive", SIFT, tmp_path / "one", progress=False)
    two = run_match_stage(LUND, "exhaustive", SIFT, tmp_path / "two", progress=False, client=client)
    assert _files(tmp_path / "one") == _files(tmp_path / "two")
    assert two.stats["cluster_workers"] == 2 and two.stats["cluster_tasks"] >= 2
    assert one.num_pairs == two.num_pairs == 28


@pytest.mark.slow
def test_fmrt_on_a_local_cluster_matches_within_float_tolerance(client, tiny_weights, tmp_path):
    conf = {"model": {"name": "fmrt", "weights": str(tiny_weights)}, "preprocessing": {"resize_max": 320}}
    run_match_stage(LUND, "sequential:2", conf, tmp_path / "one", progress=False)
    run_match_stage(LUND, "sequential:2", conf, tmp_path / "two", progress=False, client=client)
    for a, b in h5io.list_pairs(tmp_path / "one" / "matches.h5"):
        m1, s1 = h5io.read_matches(tmp_path / "one" / "matches.h5", a, b)
        m2, s2 = h5io.read_matches(tmp_path / "two" / "matches.h5", a, b)
        k1 = h5io.read_keypoints(tmp_path / "one" / "features.h5", a)[m1[:, 0]]
        k2 = h5io.read_keypoints(tmp_path / "two" / "features.h5", a)[m2[:, 0]]
        assert len(m1) == len(m2) and np.allclose(k1, k2, atol=1e-3) and np.allclose(s1, s2, atol=1e-4)


def test_a_worker_image_error_names_the_image_and_the_worker(client, tmp_path):
    imgs = tmp_path / "imgs"
    shutil.copytree(LUND, imgs)
    conf = {"model": {"name": "sift", "backend": "opencv"}, "preprocessing": {"resize_max": 320}}
    from fmrt_sfm.cluster import extract_image

    (imgs / "01.jpg").write_bytes(b"\xff\xd8 broken after the check")
    fut = client.submit(extract_image, conf, str(imgs), "01.jpg", pure=False)
    with pytest.raises(UserError, match=r"worker tcp://.*01.jpg: cannot decode image"):
        fut.result()


def _cli(*args):
    return [sys.executable, "-m", "fmrt_sfm", "match", *map(str, args)]


@pytest.mark.slow
def test_killing_a_worker_mid_run_still_writes_every_pair_once(tmp_path):
    """A worker process killed while it holds tasks: the scheduler reruns them elsewhere."""
    import threading

    from distributed import Client, LocalCluster

    from fmrt_sfm.sfm.demo import DEMO_DIR

    imgs = tmp_path / "imgs"
    shutil.copytree(DEMO_DIR / "images", imgs)  # 12 frames at 640 px: 66 pairs, a few seconds of work
    conf = {"model": {"name": "sift", "backend": "opencv", "max_num_features": 4000},
            "preprocessing": {"resize_max": 640}}
    ref = run_match_stage(imgs, "exhaustive", conf, tmp_path / "ref", progress=False)
    lc = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
    c = Client(lc)
    done = {}
    try:
        pids = list(c.run(os.getpid).values())
        t = threading.Thread(target=lambda: done.setdefault(
            "r", run_match_stage(imgs, "exhaustive", conf, tmp_path / "out", progress=False, client=c)))
        t.start()
        raw = tmp_path / "out" / "raw" / "pairs"
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and len(list(raw.glob("*.npz"))) < 4:
            time.sleep(0.005)
        written = len(list(raw.glob("*.npz")))
        os.kill(pids[0], signal.SIGKILL)
        t.join(timeout=600)
    finally:
        c.close()
        lc.close()
    assert 4 <= written < 66, f"the worker was not killed mid-run ({written} of 66 pairs written)"
    assert done["r"].num_pairs == ref.num_pairs == 66
    assert _files(tmp_path / "out") == _files(tmp_path / "ref")
    with h5py.File(tmp_path / "out" / "matches.h5") as f:
        keys = []
        f.visititems(lambda n, o: keys.append(n) if isinstance(o, h5py.Group) and "matches0" in o else None)
    assert len(keys) == len(set(keys)) == 66


@pytest.mark.slow
def test_a_killed_head_resumes_with_the_same_files(tiny_weights, tmp_path):
    imgs = tmp_path / "imgs"
    shutil.copytree(LUND, imgs)
    common = ["--images", imgs, "--pairs", "exhaustive", "--weights", tiny_weights, "--resize", "320", "--no-progress"]
    assert subprocess.run(_cli(*common, "--out", tmp_path / "ref"), env=ENV, capture_output=True,
                          timeout=600).returncode == 0
    out = tmp_path / "out"
    p = subprocess.Popen(_cli(*common, "--out", out, "--workers", "2"), env=ENV, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 300
    raw = out / "raw" / "pairs"
    while time.monotonic() < deadline and p.poll() is None and len(list(raw.glob("*.npz"))) < 3:
        time.sleep(0.01)
    os.killpg(p.pid, signal.SIGKILL)  # the head and its local workers
    p.wait()
    assert json.loads((out / "match_state.json").read_text())["status"] == "running"
    r = subprocess.run(_cli(*common, "--out", out, "--workers", "2"), env=ENV, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    one, two = _files(tmp_path / "ref"), _files(out)
    assert one["pairs.txt"] == two["pairs.txt"]
    for a, b in h5io.list_pairs(out / "matches.h5"):
        m1, _ = h5io.read_matches(tmp_path / "ref" / "matches.h5", a, b)
        m2, _ = h5io.read_matches(out / "matches.h5", a, b)
        assert len(m1) == len(m2)


def test_a_prebuilt_matcher_is_not_sent_to_a_cluster(client, tmp_path):
    from fmrt_sfm.matchers.registry import load_matcher

    with pytest.raises(UserError, match="cannot be sent to a cluster"):
        run_match_stage(LUND, "sequential:1", None, tmp_path / "o", matcher=load_matcher(SIFT), client=client,
                        progress=False)
