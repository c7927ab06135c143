"""The matching stage's raw step on a Dask cluster (``pip install "fmrt-sfm[distributed]"``).

The head process (:func:`fmrt_sfm.match.run_match_stage`) stays the single writer of the output
folder: it sends *tasks* — a chunk of pairs that share images, plus the matcher conf — and writes
each returned pair result to ``raw/pairs`` exactly as the one-process path does, so resume after
``kill -9`` of the head, the lock and the final files are unchanged. Workers:

* load each matcher once per process (keyed by the conf; the weight file's sha256 is checked
  against the head's, so every worker runs the same weights);
* compute an image's per-image features once and keep them in a per-process LRU cache, so a
  chunk of pairs sharing images (the head orders pairs by image and cuts them into chunks)
  reuses them — detector-free features never travel; only per-pair matches come back;
* for detector-based matchers (sift, disk+lightglue), extract per image in separate tasks whose
  features the head stores under ``raw/features`` as before, and match from features sent with
  the chunk, so ``features.h5`` is written from the same arrays.

A worker that dies has its tasks rerun elsewhere (``retries``); a pair already written is never
written again, so every pair is in the files exactly once. A worker that cannot read an image
raises one error naming the image and the worker.
"""
from __future__ import annotations

import os
import socket
from collections import OrderedDict
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from .errors import UserError
from .log import logger

Pair = Tuple[str, str]
INSTALL_HINT = 'install the optional extra: pip install "fmrt-sfm[distributed]"'

# -- worker side ---------------------------------------------------------------------------------
_MATCHERS: Dict[str, Any] = {}
_FEATS: "OrderedDict[Tuple[str, str], Tuple[Dict[str, Any], int]]" = OrderedDict()
_FEATS_BYTES = [0]


def _conf_key(conf: Mapping[str, Any]) -> str:
    import json

    return json.dumps(conf, sort_keys=True, default=str)


def _where() -> str:
    try:
        from distributed import get_worker

        return f"worker {get_worker().address}"
    except (ImportError, ValueError):
        return f"process {os.getpid()} on {socket.gethostname()}"


def worker_matcher(conf: Mapping[str, Any], weights_sha256: Optional[str] = None):
    """The matcher of ``conf`` in this worker process, built once."""
    key = _conf_key(conf)
    m = _MATCHERS.get(key)
    if m is None:
        import torch

        from .device import tune_cpu_allocator
        from .matchers.registry import load_matcher

        tune_cpu_allocator()  # as the CLI does in the head process
        torch.set_num_threads(int(os.environ.get("FMRT_WORKER_THREADS", "1")))
        m = load_matcher(dict(conf))
        _MATCHERS[key] = m
    if weights_sha256 is not None and m.fingerprint().get("weights_sha256") != weights_sha256:
        raise UserError(f"{_where()}: its weight file differs from the head's (sha256 "
                        f"{m.fingerprint().get('weights_sha256')} vs {weights_sha256}); give every machine the same "
                        f"file")
    return m


def _nbytes(x: Any) -> int:
    """Bytes held by a feature dict (tensors, arrays, nested dicts)."""
    import torch

    if isinstance(x, torch.Tensor):
        return x.element_size() * x.nelement()
    if isinstance(x, np.ndarray):
        return x.nbytes
    if isinstance(x, Mapping):
        return sum(_nbytes(v) for v in x.values())
    return 64


def _features(m, conf_key: str, image_dir: str, name: str, budget: int) -> Dict[str, Any]:
    from .image import ImageReadError

    key = (conf_key, os.path.join(image_dir, name))
    hit = _FEATS.get(key)
    if hit is not None:
        _FEATS.move_to_end(key)
        return hit[0]
    try:
        f = m.extract(m.load_image(os.path.join(image_dir, name)))
    except ImageReadError as e:
        raise UserError(f"{_where()}: {e}") from None
    size = _nbytes(f)
    while _FEATS and _FEATS_BYTES[0] + size > budget:
        _, (_, s) = _FEATS.popitem(last=False)
        _FEATS_BYTES[0] -= s
    if size <= budget:
        _FEATS[key] = (f, size)
        _FEATS_BYTES[0] += size
    return f


def pair_arrays(r: Mapping[str, Any], f0: Mapping[str, Any], f1: Mapping[str, Any], a: str, b: str,
                detector_free: bool) -> Dict[str, np.ndarray]:
    """The arrays of one raw pair result (``raw/pairs/<hash>.npz``), as the one-process path writes them."""
    arrays = {"names": np.array([a, b]), "keypoints0": r["keypoints0"], "keypoints1": r["keypoints1"],
              "scores": r["scores"], "image_size0": np.asarray(f0["image_size"], np.int64),
              "image_size1": np.asarray(f1["image_size"], np.int64)}
    if not detector_free:
        arrays.update(matches0=r["matches0"], matching_scores0=r["matching_scores0"])
    return arrays


def match_chunk(conf: Mapping[str, Any], image_dir: str, pairs: Sequence[Pair], weights_sha256: Optional[str] = None,
                features: Optional[Mapping[str, Mapping[str, np.ndarray]]] = None,
                cache_mb: float = 2048) -> List[Tuple[Pair, Dict[str, np.ndarray]]]:
    """Worker task: match ``pairs``; detector-based matchers get their per-image ``features``."""
    import torch

    m = worker_matcher(conf, weights_sha256)
    key = _conf_key(conf)
    out = []
    with torch.inference_mode():
        for a, b in pairs:
            if features is not None:
                f0, f1 = features[a], features[b]
            else:
                f0 = _features(m, key, image_dir, a, int(cache_mb * 2 ** 20))
                f1 = _features(m, key, image_dir, b, int(cache_mb * 2 ** 20))
            r = m.match(f0, f1)
            out.append(((a, b), pair_arrays(r, f0, f1, a, b, m.detector_free)))
    return out


def extract_image(conf: Mapping[str, Any], image_dir: str, name: str,
                  weights_sha256: Optional[str] = None) -> Tuple[str, Dict[str, np.ndarray]]:
    """Worker task (detector-based matchers): one image's features as numpy arrays."""
    from .image import ImageReadError

    m = worker_matcher(conf, weights_sha256)
    try:
        f = m.extract(m.load_image(os.path.join(image_dir, name)))
    except ImageReadError as e:
        raise UserError(f"{_where()}: {e}") from None
    return name, {k: np.asarray(v) for k, v in f.items()}


# -- head side -----------------------------------------------------------------------------------
def require_distributed():
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise UserError(f"--workers / --cluster need Dask distributed; {INSTALL_HINT}") from None


def make_client(workers: Optional[int] = None, cluster: Optional[str] = None):
    """A ``distributed.Client``: a local cluster of ``workers`` processes (one thread each), or the
    running scheduler at ``cluster`` (tcp://host:8786)."""
    require_distributed()
    from distributed import Client, LocalCluster

    if cluster:
        try:
            return Client(cluster, timeout="30s")
        except (OSError, TimeoutError) as e:
            raise UserError(f"--cluster {cluster}: no Dask scheduler reachable ({e}); start one with "
                            f"`dask scheduler` and workers with `dask worker {cluster}`") from None
    if not workers or workers < 1:
        raise UserError(f"--workers {workers}: give a number of worker processes ≥ 1")
    lc = LocalCluster(n_workers=local_workers(int(workers)), threads_per_worker=1, processes=True,
                      dashboard_address=None)
    return Client(lc)


# A worker process's memory: Python, torch and a matcher's weights plus one pair at ~840 px
# (FMRT's fine windows dominate; fmrt_sfm.matchers.fmrt.FMRTMatcher.memory_estimate).
WORKER_MEMORY = 2 * 2 ** 30


def local_workers(requested: int) -> int:
    """``requested`` capped at the cores (a worker runs one thread: more workers than cores only
    add memory) and at the memory available for :data:`WORKER_MEMORY` each; says so when capped."""
    from .memory import available_memory

    cores = os.cpu_count() or 1
    mem = available_memory()
    by_mem = max(1, int(mem // WORKER_MEMORY)) if mem else requested
    n = max(1, min(requested, cores, by_mem))
    if n < requested:
        logger.warning("--workers %d: starting %d worker process(es) (%d core(s); ≈ %.1f GiB each, %s available)",
                       requested, n, cores, WORKER_MEMORY / 2 ** 30,
                       f"{mem / 2 ** 30:.1f} GiB" if mem else "unknown memory")
    return n


CLUSTER_SCHEMES = ("tcp", "tls", "inproc", "ucx", "ws", "wss")


def check_cluster_address(address: str) -> str:
    """``scheme://host:port`` with a scheme Dask speaks and a port in 1-65535, else one line."""
    scheme, sep, rest = address.partition("://")
    host, _, port = rest.rpartition(":")
    ok = bool(sep) and scheme in CLUSTER_SCHEMES and bool(host) and port.isdigit() and 0 < int(port) < 65536
    if scheme == "inproc" and sep and rest:
        ok = True
    if not ok:
        raise UserError(f"--cluster {address!r}: expected a Dask scheduler address SCHEME://HOST:PORT with SCHEME "
                        f"one of {', '.join(CLUSTER_SCHEMES)} and a port 1-65535, e.g. tcp://host:8786")
    return address


def chunks_by_image(pairs: Sequence[Pair], size: int) -> List[List[Pair]]:
    """Pairs ordered so that consecutive pairs share an image (grouped by their first image, in
    order of appearance), cut into chunks of ``size``: a chunk's images are extracted once."""
    order: Dict[str, List[Pair]] = OrderedDict()
    for a, b in pairs:
        order.setdefault(a, []).append((a, b))
    flat = [p for group in order.values() for p in group]
    return [flat[i:i + size] for i in range(0, len(flat), size)]


def run_raw_pairs(client, conf: Mapping[str, Any], image_dir: str, todo: Sequence[Pair],
                  on_result: Callable[[Pair, Dict[str, np.ndarray]], None], *, detector_free: bool,
                  weights_sha256: Optional[str] = None, features_of: Optional[Callable[[str], Dict]] = None,
                  chunk: int = 8, cache_mb: float = 2048, retries: int = 3, progress=None) -> Dict[str, Any]:
    """Send ``todo`` to the cluster in chunks; ``on_result(pair, arrays)`` runs on the head (the
    single writer) as results arrive. Returns statistics (tasks, bytes received)."""
    from distributed import as_completed

    chunks = chunks_by_image(todo, chunk)
    futures = []
    sent = 0
    for c in chunks:
        feats = None
        if not detector_free:
            # a detector's features travel inside the task (not scattered: scattered data dies with
            # its worker, and the retried task could not run elsewhere)
            names = sorted({n for p in c for n in p})
            feats = {n: features_of(n) for n in names}
            sent += int(sum(np.asarray(v).nbytes for f in feats.values() for v in f.values()))
        futures.append(client.submit(match_chunk, dict(conf), image_dir, c, weights_sha256, feats, cache_mb,
                                     pure=False, retries=retries))
    stats = {"tasks": len(futures), "bytes_received": 0, "bytes_sent": sent,
             "workers": len(client.scheduler_info()["workers"])}
    bar = progress(total=len(todo)) if progress else None
    try:
        for fut in as_completed(futures):
            for pair, arrays in _result(fut):
                stats["bytes_received"] += int(sum(v.nbytes for v in arrays.values()))
                on_result(pair, arrays)
                if bar:
                    bar.update(1)
    finally:
        if bar:
            bar.close()
        for f in futures:
            f.cancel()
    return stats


def run_extract(client, conf: Mapping[str, Any], image_dir: str, names: Sequence[str],
                on_result: Callable[[str, Dict[str, np.ndarray]], None], weights_sha256: Optional[str] = None,
                retries: int = 3, progress=None) -> None:
    from distributed import as_completed

    futures = [client.submit(extract_image, dict(conf), image_dir, n, weights_sha256, pure=False, retries=retries)
               for n in names]
    bar = progress(total=len(names)) if progress else None
    try:
        for fut in as_completed(futures):
            name, f = _result(fut)
            on_result(name, f)
            if bar:
                bar.update(1)
    finally:
        if bar:
            bar.close()


def _result(fut):
    try:
        return fut.result()
    except UserError:
        raise
    except Exception as e:  # noqa: BLE001 - a worker-side error becomes one line naming where it happened
        if type(e).__name__ == "KilledWorker":
            raise UserError(f"cluster: a task failed on every worker it was given to ({e}); see the workers' logs")
        raise UserError(f"cluster task failed: {type(e).__name__}: {e}") from None
