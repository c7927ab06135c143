"""The matching stage: images + pairs + matcher → hloc-layout ``features.h5`` and ``matches.h5``.

Python API (used by the reconstruct / localize pipelines)::

    from fmrt_sfm.match import match_images_dir
    features_h5, matches_h5 = match_images_dir(
        "images/", "sequential:5", "fmrt", "out/matches-fmrt",   # or a list of (name0, name1)
        unquantized=["query/q1.jpg"])                            # queries keep exact keypoints

How it runs (hloc's two steps, each resumable):

1. **Raw matches, per pair.** Each pair's result is written to ``OUT/raw/pairs/<hash>.npz``
   through a temporary file and ``os.replace``, so a pair is either complete or absent; a re-run
   skips the pairs already there. The per-image stage runs once per image: for FMRT,
   :meth:`FMRT.extract` (backbone + positional encoding) is cached in memory within
   ``cache_mb`` and, when evicted, spilled to ``OUT/raw/cache`` (also atomically), so only the
   transformer and matching blocks run per pair. Detector-based matchers write their per-image
   features once to ``OUT/raw/features``.
2. **Files.** The raw results are turned into ``features.h5`` / ``matches.h5`` (detector-free
   results are quantized, fmrt_sfm.quantize), written to temporary files and moved into place
   with ``os.replace``; then ``pairs.txt`` and the state file are written and ``raw/`` removed.

``OUT/match_state.json`` records what the outputs depend on (matcher conf, weights hash,
quantization, unquantized names, the pair list). A re-run with the same inputs resumes (or does
nothing if finished); different inputs, or hloc files not written by this stage, are refused
unless ``overwrite=True`` (``--overwrite``), which removes this stage's outputs first.

All user errors (missing/corrupt images, bad pairs, bad output folder) are raised as
:class:`fmrt_sfm.errors.UserError` before anything is written.
"""
from __future__ import annotations

import hashlib
import shutil
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Collection, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import h5py
import numpy as np
import torch
from tqdm import tqdm

from .log import logger
from .device import resolve_device
from .errors import UserError
from .io import h5 as h5io
from .io.atomic import atomic_path
from .io.stage import OutputExistsError, file_signature, open_stage  # noqa: F401 (re-exported)
from .matchers.base import BaseMatcher, canonical_json
from .matchers.registry import get_conf, load_matcher
from .pairs import Pair, check_pairs, kind_of, list_images, pairs_from_spec, unique_pairs, write_pairs_file
from .image import read_image
from .keypoint_adjustment import adjust_keypoints, check_method
from .quantize import aggregate_pairs

STATE_FORMAT = "fmrt-sfm-match/2"
STATE_FILE = "match_state.json"
FEATURES_FILE = "features.h5"
MATCHES_FILE = "matches.h5"
PAIRS_FILE = "pairs.txt"
RAW_DIR = "raw"
DEFAULT_CACHE_MB = 2048
OUTPUTS = (FEATURES_FILE, MATCHES_FILE, PAIRS_FILE, RAW_DIR, STATE_FILE)

PathLike = Union[str, Path]


@dataclass
class MatchResult:
    features_path: Path
    matches_path: Path
    pairs_path: Path
    num_images: int
    num_pairs: int
    stats: Dict[str, Any] = field(default_factory=dict)


# -- small atomic-file helpers -----------------------------------------------------------------
def _save_npz_atomic(path: Path, arrays: Mapping[str, Any]) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)


def _hash_name(*names: str) -> str:
    return hashlib.sha1("\n".join(names).encode()).hexdigest()


def _npz(path: Path) -> Dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


PAIR_KEYS = ("keypoints0", "keypoints1", "scores", "image_size0", "image_size1")


def _npz_ok(path: Path, keys: Sequence[str], names: Optional[Tuple[str, str]] = None) -> bool:
    """Whether a raw result file is complete: it loads, holds ``keys`` and (when it records them)
    the expected image names. A damaged one (a truncated file after a crash) is removed."""
    if not path.is_file():
        return False
    try:
        with np.load(path, allow_pickle=False) as z:
            ok = all(k in z.files for k in keys) and all(z[k] is not None for k in keys)
            if ok and names is not None and "names" in z.files:
                ok = tuple(str(x) for x in z["names"]) == tuple(names)
    except Exception:  # noqa: BLE001 - BadZipFile, EOFError, ValueError, OSError: not done
        ok = False
    if not ok:
        logger.warning("%s: damaged raw result; computing it again", path)
        path.unlink()
    return ok


# -- per-image feature cache -------------------------------------------------------------------
from .cluster import _nbytes  # noqa: E402 (one definition, shared with the cluster workers)


class FeatureCache:
    """LRU cache of per-image features within a byte budget.

    Entries evicted from memory are spilled to ``spill_dir`` (torch.save through a temporary file)
    and read back on the next use, so an image's per-image stage runs once however the pairs are
    ordered. ``budget_bytes = 0`` with ``spill_dir = None`` disables caching (every use recomputes).
    """

    def __init__(self, compute: Callable[[str], Dict[str, Any]], budget_bytes: int,
                 spill_dir: Optional[Path] = None):
        self.compute = compute
        self.budget = int(budget_bytes)
        self.spill_dir = spill_dir
        self._mem: "OrderedDict[str, Tuple[Dict[str, Any], int]]" = OrderedDict()
        self._used = 0
        self.stats = {"computed": 0, "memory_hits": 0, "disk_hits": 0, "spilled": 0}

    def _spill_path(self, name: str) -> Path:
        return self.spill_dir / f"{_hash_name(name)}.pt"

    def get(self, name: str) -> Dict[str, Any]:
        if name in self._mem:
            self._mem.move_to_end(name)
            self.stats["memory_hits"] += 1
            return self._mem[name][0]
        feats = None
        if self.spill_dir is not None and self._spill_path(name).is_file():
            try:
                feats = torch.load(self._spill_path(name), map_location="cpu", weights_only=True)
                feats = {k: tuple(v) if k == "image_size" and isinstance(v, list) else v for k, v in feats.items()}
                self.stats["disk_hits"] += 1
            except Exception:  # noqa: BLE001 - a damaged cache entry is just recomputed
                feats = None
        if feats is None:
            feats = self.compute(name)
            self.stats["computed"] += 1
        self._put(name, feats)
        return feats

    def _put(self, name: str, feats: Dict[str, Any]) -> None:
        size = _nbytes(feats)
        while self._mem and self._used + size > self.budget:
            old, (of, osz) = self._mem.popitem(last=False)
            self._used -= osz
            self._spill(old, of)
        if size <= self.budget:
            self._mem[name] = (feats, size)
            self._used += size
        else:
            self._spill(name, feats)

    def _spill(self, name: str, feats: Dict[str, Any]) -> None:
        if self.spill_dir is None or self._spill_path(name).is_file():
            return
        self.spill_dir.mkdir(parents=True, exist_ok=True)
        cpu = {k: (v.cpu() if isinstance(v, torch.Tensor) else (list(v) if isinstance(v, tuple) else v))
               for k, v in feats.items()}
        with atomic_path(self._spill_path(name)) as tmp:
            torch.save(cpu, tmp)
        self.stats["spilled"] += 1


# -- input checks --------------------------------------------------------------------------------
def check_images_readable(image_dir: Path, names: Iterable[str], progress: bool = True) -> tuple:
    """Decode every image (at 1/8 size where the codec allows) so that a corrupt, unreadable or
    too small file is reported before anything is written; returns (W, H, name) of the largest."""
    from .image import check_image_size, decoded_size

    largest = (0, 0)
    for n in tqdm(list(names), desc="checking images", disable=not progress, leave=False):
        w, h = decoded_size(image_dir / n)
        check_image_size(image_dir / n, w, h)
        if w * h > largest[0] * largest[1]:
            largest = (w, h, n)
    return largest


# -- the stage -----------------------------------------------------------------------------------
def _resolve_pairs(pairs: Union[str, Sequence[Pair]], image_dir: Path, progress: bool, follow_links: bool = False
                   ) -> Tuple[List[Pair], str]:
    if isinstance(pairs, str):
        names = list_images(image_dir, follow_links) if kind_of(pairs) not in ("file", "covisibility") else None
        prog = (lambda it, **kw: tqdm(it, **kw)) if progress else None
        return pairs_from_spec(pairs, image_dir, names, progress=prog), f"--pairs {pairs}"
    out = []
    for p in pairs:
        if len(p) != 2:
            raise UserError(f"pairs: expected (name0, name1) tuples, got {p!r}")
        out.append((str(p[0]), str(p[1])))
    return unique_pairs(out), "pairs"


# exhaustive pairs above this count get a warning with the time they would take
MANY_PAIRS = 2000


def warn_many_pairs(pairs: Sequence[Pair], names: Sequence[str], matcher: BaseMatcher, source: str) -> None:
    """One warning when an exhaustive pair list is large for a per-pair matcher: how many pairs,
    about how long, and what ``--pairs auto`` would match instead."""
    if "exhaustive" not in source or len(pairs) <= MANY_PAIRS or matcher.cost_model != "per-pair":
        return
    from .pairs import auto_spec

    auto = auto_spec(names, per_pair=True)
    k = sum(int(t.split(":")[1]) for t in auto.split("+") if ":" in t)
    est = f"; ≈ {len(pairs) * matcher.seconds_per_pair / 3600:.1f} h at ≈ {matcher.seconds_per_pair:g} s per pair " \
          f"on 2 CPU cores" if matcher.seconds_per_pair else ""
    logger.warning("%s: %d pairs for %d images%s. `--pairs %s` (what reconstruct's `auto` picks for this matcher) "
                   "would match at most %d", source, len(pairs), len(names), est, auto, len(names) * k)


def run_match_stage(image_dir: PathLike, pairs: Union[str, Sequence[Pair]], conf: Union[str, Mapping, None],
                    out_dir: PathLike, *, matcher: Optional[BaseMatcher] = None,
                    cell_size: Optional[float] = None, max_error: Optional[float] = None,
                    unquantized: Collection[str] = (), overwrite: bool = False,
                    device: Union[str, torch.device, None] = None, cache_mb: float = DEFAULT_CACHE_MB,
                    keep_raw: bool = False, progress: bool = True, client=None, follow_links: bool = False,
                    link_roots: Sequence[PathLike] = (), pairs_source: Optional[str] = None) -> MatchResult:
    """Match image pairs into hloc-layout files. See :func:`match_images_dir` for the arguments;
    returns a :class:`MatchResult` with paths and timing/caching statistics. Images reached
    through a symbolic link that leads outside ``image_dir`` (and ``link_roots``) are refused
    unless ``follow_links``. ``pairs_source`` names where a pair list came from in messages
    (e.g. ``--pairs exhaustive``)."""
    image_dir, out = Path(image_dir), Path(out_dir)
    if not image_dir.is_dir():
        raise UserError(f"{image_dir}: image folder not found; pass the folder that holds the images")
    pairs, source = _resolve_pairs(pairs, image_dir, progress, follow_links)
    source = pairs_source or source
    if not pairs:
        raise UserError(f"{source}: no pairs to match (need at least two images)")
    check_pairs(pairs, image_dir, source=source, follow_links=follow_links, link_roots=link_roots)
    names = sorted({n for p in pairs for n in p})
    unquantized = sorted(set(unquantized))
    stray = [n for n in unquantized if n not in names]
    if stray:
        logger.warning("%d unquantized name(s) are in no pair, e.g. %s", len(stray), stray[0])

    # matcher and conf (may raise UserError: missing weights, optional package absent)
    if client is not None and matcher is not None:
        raise UserError("a matcher built in this process cannot be sent to a cluster; pass its conf instead")
    if matcher is None:
        conf = get_conf(conf if conf is not None else "fmrt")
        matcher = load_matcher(conf, device=device)
    else:
        conf = get_conf(conf if conf is not None else {"model": {"name": matcher.conf["name"]}})
        device = resolve_device(device)
        if device is not None:
            matcher = matcher.to(device)
    warn_many_pairs(pairs, names, matcher, source)
    cell_size = float(conf["cell_size"] if cell_size is None else cell_size)
    max_error = float(conf["max_error"] if max_error is None else max_error)
    if matcher.detector_free and (cell_size <= 0 or max_error < 0):
        raise UserError(f"quantization: cell size must be > 0 and max error ≥ 0 (got {cell_size}, {max_error})")
    adjustment = conf.get("keypoint_adjustment") if matcher.detector_free else None
    if not matcher.detector_free and conf.get("keypoint_adjustment"):
        logger.warning("detector-based matcher %s: its keypoints are never adjusted, 'keypoint_adjustment' "
                       "has no effect", conf["model"]["name"])
    try:
        check_method(adjustment)
    except ValueError as e:
        raise UserError(f"matcher conf: {e}") from None
    quantization = {"cell_size": cell_size, "max_error": max_error, "unquantized": unquantized,
                    "keypoint_adjustment": adjustment}
    fingerprint = {
        "state_format": STATE_FORMAT, "h5_format": h5io.FORMAT_VERSION,
        "matcher": matcher.fingerprint(), "detector_free": matcher.detector_free,
        "quantization": quantization if matcher.detector_free else None,
        "pairs_sha256": hashlib.sha256(canonical_json(pairs).encode()).hexdigest(), "num_pairs": len(pairs),
    }
    fp_sha = hashlib.sha256(canonical_json(fingerprint).encode()).hexdigest()

    features_path, matches_path, pairs_path = out / FEATURES_FILE, out / MATCHES_FILE, out / PAIRS_FILE
    raw = out / RAW_DIR
    result = MatchResult(features_path, matches_path, pairs_path, len(names), len(pairs))
    if matcher.detector_free is False and unquantized:
        logger.info("detector-based matcher: keypoints are never quantized, 'unquantized' has no effect")

    # lock, then decide on the folder under it (fmrt_sfm.io.stage), then check the images
    with open_stage(out, "match", STATE_FORMAT, fingerprint, outputs=OUTPUTS, inputs=[image_dir],
                    overwrite=overwrite, state_file=STATE_FILE) as run:
        big = check_images_readable(image_dir, names, progress)
        need = matcher.memory_estimate(big[:2]) if len(big) == 3 else None
        if need:
            from .memory import check_memory

            check_memory(need, f"{big[2]} ({big[0]}×{big[1]} px) with {conf.get('output') or conf['model']['name']}",
                         "pass a smaller --resize (e.g. 1600), or match on a machine with more memory")
            logger.info("memory estimate: ≈ %.1f GiB per pair for the largest image, %s (%d×%d px)",
                        need / 2 ** 30, big[2], big[0], big[1])
        images = {n: file_signature(image_dir / n) for n in names}
        before = (run.previous or {}).get("images") or {}
        changed = sorted(n for n in names if n in before and list(before[n]) != images[n])
        if changed:
            logger.warning("%s: %d image(s) changed since they were matched (e.g. %s); matching their pairs again",
                           out, len(changed), changed[0])
        if run.previously_done:
            damage = _check_outputs(features_path, matches_path, names, pairs, run.previous.get("files") or {})
            if damage is None and not changed:
                if not keep_raw:  # kept raw pairs stay kept when an up-to-date run is repeated
                    shutil.rmtree(raw, ignore_errors=True)
                elif not (raw / "pairs").is_dir():
                    logger.warning("%s: up to date, but its raw pairs were not kept by the run that wrote it; "
                                   "--keep-raw keeps nothing here (pass --overwrite to match again)", out)
                logger.info("%s: up to date (%d pairs); nothing to do", out, len(pairs))
                result.stats["up_to_date"] = True
                return result
            if damage is not None:
                logger.warning("%s: %s; matching again", out, damage)
            for p in (features_path, matches_path, pairs_path):  # raw/ is gone: every pair is matched again
                if p.exists():
                    p.unlink()
        _forget_changed(raw, changed)
        for stale in list(out.glob(f".{FEATURES_FILE}.*.tmp")) + list(out.glob(f".{MATCHES_FILE}.*.tmp")):
            stale.unlink()
        run.begin(images=images, files={})
        logger.info("matching %d pairs of %d images from %s with %s -> %s", len(pairs), len(names), image_dir,
                    conf.get("output") or conf["model"]["name"], out)
        logger.info("matcher conf: %s; quantization: %s", canonical_json(matcher.conf),
                    canonical_json(fingerprint["quantization"]))
        (raw / "pairs").mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        stats = _raw_stage(matcher, image_dir, pairs, raw, cache_mb, progress, client, conf)
        stats["raw_stage_s"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        _final_stage(matcher, image_dir, pairs, raw, features_path, matches_path, cell_size, max_error, unquantized,
                     adjustment, progress, stats)
        stats["file_stage_s"] = time.perf_counter() - t1
        write_pairs_file(pairs_path, pairs)
        run.finish(files={FEATURES_FILE: file_signature(features_path), MATCHES_FILE: file_signature(matches_path)})
        if not keep_raw:
            shutil.rmtree(raw, ignore_errors=True)
        else:
            shutil.rmtree(raw / "cache", ignore_errors=True)
    result.stats = stats
    logger.info("wrote %s and %s (%d pairs, %d images; raw stage %.1f s: %s)", features_path, matches_path,
                len(pairs), len(names), stats["raw_stage_s"],
                ", ".join(f"{k} {v}" for k, v in stats.items() if isinstance(v, int)))
    return result


def _check_outputs(features_path: Path, matches_path: Path, names: Sequence[str], pairs: Sequence[Pair],
                   signatures: Mapping[str, Any]) -> Optional[str]:
    """None when a finished run's files hold every image and pair, else what is wrong. Files whose
    size or time changed since the run finished are read in full."""
    deep = False
    for p in (features_path, matches_path):
        if not p.is_file():
            return f"{p.name} is missing"
        if list(signatures.get(p.name) or []) != file_signature(p):
            deep = True
    try:  # through h5io's checked accessors: the files may have been replaced by anyone's
        with h5io.open_file(features_path) as f:
            for n in names:
                g = h5io.safe_get(f, n, features_path)
                if not isinstance(g, h5py.Group) or not isinstance(h5io.safe_get(g, "keypoints", features_path),
                                                                   h5py.Dataset):
                    return f"{features_path.name} has no keypoints for {n!r}"
                if deep:
                    for k in list(g.keys()):
                        d = h5io.safe_get(g, k, features_path)
                        if isinstance(d, h5py.Dataset):
                            h5io.read_dataset(d, features_path, f"image {n!r}")
        with h5io.open_file(matches_path) as f:
            for a, b in pairs:
                g = h5io.safe_get(f, h5io.pair_key(a, b), matches_path)
                m0 = h5io.safe_get(g, "matches0", matches_path) if isinstance(g, h5py.Group) else None
                if not isinstance(m0, h5py.Dataset):
                    return f"{matches_path.name} has no matches for ({a}, {b})"
                if deep:
                    h5io.read_dataset(m0, matches_path, f"pair ({a}, {b})")
                    s0 = h5io.safe_get(g, "matching_scores0", matches_path)
                    if isinstance(s0, h5py.Dataset):
                        h5io.read_dataset(s0, matches_path, f"pair ({a}, {b})")
    except h5io.H5UnsafeError as e:  # not damage to redo: someone's file, refused
        raise h5io.H5UnsafeError(f"{e}; delete it to match again") from None
    except (OSError, KeyError, ValueError, TypeError, RuntimeError) as e:
        return f"the written files are damaged ({type(e).__name__}: {e})"
    return None


def _forget_changed(raw: Path, changed: Sequence[str]) -> None:
    """Remove the raw results that depend on images whose content changed."""
    if not changed or not raw.is_dir():
        return
    ch = set(changed)
    for n in ch:
        for sub in ("cache", "features"):
            for p in (raw / sub).glob(f"{_hash_name(n)}.*"):
                p.unlink()
    for p in (raw / "pairs").glob("*.npz"):
        pair = _raw_pair_names(p)
        if pair is None or ch & set(pair):
            p.unlink()


def _raw_pair_names(path: Path) -> Optional[Tuple[str, str]]:
    try:
        with np.load(path, allow_pickle=False) as z:
            return tuple(str(x) for x in z["names"]) if "names" in z.files else None
    except Exception:  # noqa: BLE001 - damaged: the raw stage redoes it
        return None


def _raw_stage(matcher: BaseMatcher, image_dir: Path, pairs: List[Pair], raw: Path, cache_mb: float,
               progress: bool, client=None, conf: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
    pair_file = [raw / "pairs" / f"{_hash_name(a, b)}.npz" for a, b in pairs]
    need = PAIR_KEYS if matcher.detector_free else PAIR_KEYS + ("matches0", "matching_scores0")
    todo = [i for i, p in enumerate(pair_file) if not _npz_ok(p, need, pairs[i])]
    stats: Dict[str, Any] = {"pairs_done_before": len(pairs) - len(todo), "pairs_matched": len(todo)}
    if len(todo) < len(pairs):
        logger.info("resuming: %d of %d pairs already matched", len(pairs) - len(todo), len(pairs))
    if not todo:
        return stats
    budget = int(cache_mb * 2 ** 20)
    t_extract = [0.0]
    if client is not None:
        return _raw_stage_cluster(client, conf, matcher, image_dir, pairs, todo, pair_file, raw, cache_mb, progress,
                                  stats)

    if matcher.detector_free:
        def compute(name: str):
            t = time.perf_counter()
            f = matcher.extract(matcher.load_image(image_dir / name))
            t_extract[0] += time.perf_counter() - t
            return f

        cache = FeatureCache(compute, budget, raw / "cache" if budget > 0 else None)
    else:
        feat_dir = raw / "features"
        feat_dir.mkdir(parents=True, exist_ok=True)
        needed = sorted({n for i in todo for n in pairs[i]})

        def feat_path(n):
            return feat_dir / f"{_hash_name(n)}.npz"

        missing = [n for n in needed if not _npz_ok(feat_path(n), ("keypoints",))]
        for n in tqdm(missing, desc="extracting features", disable=not progress):
            t = time.perf_counter()
            f = matcher.extract(matcher.load_image(image_dir / n))
            t_extract[0] += time.perf_counter() - t
            _save_npz_atomic(feat_path(n), {k: np.asarray(v) for k, v in f.items()})
        cache = FeatureCache(lambda n: _npz(feat_path(n)), budget, None)
        stats["images_extracted"] = len(missing)

    t_match = 0.0
    for i in tqdm(todo, desc="matching pairs", disable=not progress):
        a, b = pairs[i]
        f0, f1 = cache.get(a), cache.get(b)
        t = time.perf_counter()
        r = matcher.match(f0, f1)
        t_match += time.perf_counter() - t
        arrays = {"names": np.array([a, b]), "keypoints0": r["keypoints0"], "keypoints1": r["keypoints1"],
                  "scores": r["scores"],
                  "image_size0": np.asarray(f0["image_size"], np.int64),
                  "image_size1": np.asarray(f1["image_size"], np.int64)}
        if not matcher.detector_free:
            arrays.update(matches0=r["matches0"], matching_scores0=r["matching_scores0"])
        _save_npz_atomic(pair_file[i], arrays)
    if matcher.detector_free:
        stats.update({f"images_{k}": v for k, v in cache.stats.items()})
    stats.update(extract_s=round(t_extract[0], 3), pair_match_s=round(t_match, 3))
    return stats


def _raw_stage_cluster(client, conf, matcher: BaseMatcher, image_dir: Path, pairs: List[Pair], todo: List[int],
                       pair_file: List[Path], raw: Path, cache_mb: float, progress: bool,
                       stats: Dict[str, Any]) -> Dict[str, Any]:
    """The raw step on a Dask cluster (fmrt_sfm.cluster): the workers compute, this process writes."""
    from . import cluster

    sha = matcher.fingerprint().get("weights_sha256")
    image_root = str(image_dir.resolve())
    bar = (lambda desc: (lambda total: tqdm(total=total, desc=desc))) if progress else (lambda desc: None)
    t0 = time.perf_counter()
    features_of = None
    if not matcher.detector_free:
        feat_dir = raw / "features"
        feat_dir.mkdir(parents=True, exist_ok=True)
        needed = sorted({n for i in todo for n in pairs[i]})
        missing = [n for n in needed if not _npz_ok(feat_dir / f"{_hash_name(n)}.npz", ("keypoints",))]
        cluster.run_extract(client, conf, image_root, missing,
                            lambda n, f: _save_npz_atomic(feat_dir / f"{_hash_name(n)}.npz", f), sha,
                            progress=bar("extracting features"))
        stats["images_extracted"] = len(missing)

        def features_of(n):
            return _npz(feat_dir / f"{_hash_name(n)}.npz")
    index = {p: i for i, p in enumerate(pairs)}
    cstats = cluster.run_raw_pairs(client, conf, image_root, [pairs[i] for i in todo],
                                   lambda p, arrays: _save_npz_atomic(pair_file[index[p]], arrays),
                                   detector_free=matcher.detector_free, weights_sha256=sha, features_of=features_of,
                                   cache_mb=cache_mb, progress=bar("matching pairs"))
    stats.update({f"cluster_{k}": v for k, v in cstats.items()})
    stats.update(extract_s=0.0, pair_match_s=round(time.perf_counter() - t0, 3))
    return stats


def _final_stage(matcher: BaseMatcher, image_dir: Path, pairs: List[Pair], raw: Path, features_path: Path,
                 matches_path: Path, cell_size: float, max_error: float, unquantized: Sequence[str],
                 adjustment: Optional[str], progress: bool, stats: Dict[str, Any]) -> None:
    prog = (lambda it, **kw: tqdm(it, disable=not progress, leave=False, **kw))
    pair_file = [raw / "pairs" / f"{_hash_name(a, b)}.npz" for a, b in pairs]
    sizes: Dict[str, np.ndarray] = {}
    if matcher.detector_free:
        def load(i):
            r = _npz(pair_file[i])
            sizes[pairs[i][0]], sizes[pairs[i][1]] = r["image_size0"], r["image_size1"]
            return r

        feats, pair_matches = aggregate_pairs(pairs, load, cell_size, max_error, unquantized, progress=prog)
        if adjustment == "photometric":
            t = time.perf_counter()
            adjusted, ka = adjust_keypoints(
                feats, pairs, pair_matches, lambda n: read_image(image_dir / n, grayscale=True),
                load_pair=lambda i: _npz(pair_file[i]), fixed=unquantized, max_move=max_error, progress=prog)
            for n, k in adjusted.items():
                feats[n]["keypoints"] = k
            stats.update(keypoints_in_tracks=ka["in_tracks"], keypoints_moved=ka["moved"],
                         track_links_set_aside=ka["links_set_aside"],
                         keypoint_adjustment_s=round(time.perf_counter() - t, 3))
        images = {n: {"keypoints": f["keypoints"], "scores": f["scores"], "image_size": sizes[n]}
                  for n, f in feats.items()}
    else:
        names = sorted({n for p in pairs for n in p})
        images = {}
        for n in names:
            f = _npz(raw / "features" / f"{_hash_name(n)}.npz")
            images[n] = {k: f[k] for k in ("keypoints", "scores", "descriptors", "scales", "orientations",
                                           "image_size") if k in f}
        pair_matches = None
    # both files move into place only when both are complete
    with atomic_path(features_path) as ftmp, atomic_path(matches_path) as mtmp:
        with h5py.File(ftmp, "w", track_order=True) as f:
            h5io._stamp(f, "features")
            for n in prog(sorted(images), desc="writing features.h5"):
                d = dict(images[n])
                h5io.write_image_features(f, n, d.pop("keypoints"), d.pop("image_size"), d.pop("scores", None),
                                          d.pop("descriptors", None), **d)
        with h5py.File(mtmp, "w", track_order=True) as f:
            h5io._stamp(f, "matches")
            for i, (a, b) in enumerate(prog(pairs, desc="writing matches.h5")):
                if pair_matches is not None:
                    m0, s0 = pair_matches[i]
                else:
                    r = _npz(pair_file[i])
                    m0, s0 = r["matches0"], r["matching_scores0"]
                h5io.write_pair_matches(f, a, b, m0, s0)


def match_images_dir(image_dir: PathLike, pairs: Union[str, Sequence[Pair]], conf: Union[str, Mapping, None],
                     out_dir: PathLike, *, matcher: Optional[BaseMatcher] = None,
                     cell_size: Optional[float] = None, max_error: Optional[float] = None,
                     unquantized: Collection[str] = (), overwrite: bool = False,
                     device: Union[str, torch.device, None] = None, cache_mb: float = DEFAULT_CACHE_MB,
                     keep_raw: bool = False, progress: bool = True, client=None,
                     follow_links: bool = False) -> Tuple[Path, Path]:
    """Match image pairs and write hloc-layout ``OUT/features.h5`` and ``OUT/matches.h5``.

    Args:
        image_dir: image root; names are paths relative to it ("/"-separated).
        pairs: a list of (name0, name1), or a pair spec string (fmrt_sfm.pairs: ``exhaustive``,
            ``sequential:K[:P]``, ``retrieval:K``, ``file:PATH``, ``covisibility:MODEL[:K]``).
        conf: matcher conf name (``fmrt``, ``fmrt-fast``, ``fmrt-rot``, ``sift``, ``sift-opencv``,
            ``disk+lightglue``, or a plugin's) or conf dict (fmrt_sfm.matchers.registry); None →
            ``fmrt`` (or the given ``matcher``'s plain conf).
        out_dir: output folder (created). Also receives ``pairs.txt`` and ``match_state.json``.
        matcher: an already-built matcher to use instead of building one from ``conf``.
        cell_size, max_error: quantization of detector-free matches (pixels); None → the conf's.
        unquantized: image names whose keypoints keep their exact positions (e.g. queries).
        overwrite: replace existing outputs of this stage in ``out_dir``.
        device: torch device for the matcher (default CPU).
        cache_mb: memory budget of the per-image feature cache (beyond it, entries spill to
            disk); 0 disables caching (each pair recomputes both images — for benchmarking only).
        keep_raw: keep ``OUT/raw`` (per-pair raw matches) after success.
        progress: show tqdm progress bars.
        client: a ``dask.distributed.Client``: the pairs are matched on its workers (fmrt_sfm.cluster;
            the files are identical for detector-based matchers, equal within float tolerance for
            FMRT); this process stays the only writer of ``out_dir``.
        follow_links: follow symbolic links that lead outside ``image_dir`` (default: such
            images are skipped in listings and refused in pairs).

    Returns:
        ``(features_path, matches_path)``.
    """
    r = run_match_stage(image_dir, pairs, conf, out_dir, matcher=matcher, cell_size=cell_size, max_error=max_error,
                        unquantized=unquantized, overwrite=overwrite, device=device, cache_mb=cache_mb,
                        keep_raw=keep_raw, progress=progress, client=client, follow_links=follow_links)
    return r.features_path, r.matches_path
