"""The evaluation driver: every matcher on the same pairs, at the same resolution, in one run.

:func:`evaluate` takes matcher *factories* (so loading is timed separately), a dataset *factory*
(re-opened once per matcher so that only one model is in memory at a time) and a task:

``pose``        needs K0, K1, T_0to1 per pair: relative pose (LoFTR's estimator), AUC@5/10/20,
                epipolar precision at 5e-4 / 1e-4, match counts;
``homography``  needs H_0to1: corner accuracy at 1/3/5 px (overall / illumination / viewpoint,
                taken from ``meta["split"]``), MMA at 1..10 px, match counts.

A matcher is any callable ``matcher(image0, image1) -> {"keypoints0": M×2, "keypoints1": M×2,
"scores": M}`` taking uint8 RGB/gray arrays and returning keypoints in the original pixels of each
image (pixel-centre convention), i.e. the unified output of fmrt_sfm.matchers. The resize to the
evaluation resolution happens inside the matcher, so it is part of the measured time.

What is measured per pair, around the matcher call only (dataset I/O and metrics excluded):

* ``time_s`` — wall clock (``time.perf_counter``; CUDA is synchronized before and after);
* ``peak_rss_mb`` — the process's peak resident set size *during the call* (Linux: the peak
  counter VmHWM is reset through ``/proc/self/clear_refs`` before the call and read after);
  ``peak_delta_mb`` = that peak minus the RSS just before the call, i.e. the extra memory the
  call needed beyond the loaded model and data. Before every timed call (outside the timing) the
  garbage collector runs and glibc's ``malloc_trim`` returns freed heap to the OS, so memory left
  resident by an earlier pair or matcher is not reused unseen. Where the reset is not permitted, a 2 ms VmRSS
  sampling thread gives the same quantities (may miss very short spikes). This is CPU RAM of the
  whole process (torch CPU tensors, OpenCV buffers, Python objects); on CUDA the peak of
  ``torch.cuda.max_memory_allocated`` is recorded as ``peak_cuda_mb`` as well.
* ``footprint_mb`` per matcher — the highest per-pair peak RSS minus the RSS just before the
  matcher was built: weights, buffers and the working memory of its most demanding pair (resumed
  records keep the peaks of the run that measured them).
* ``load_s`` per matcher — building the matcher (weights read, model construction), once.
* the first pair is matched once untimed as warm-up (lazy initialisation, allocator growth)
  unless ``warmup=0``; its time is reported as ``first_call_s``.
"""
from __future__ import annotations

import gc
import json
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Sequence

import numpy as np

from ..log import logger
from ..errors import UserError
from . import metrics as M

TASKS = ("pose", "homography")
Matcher = Callable[[np.ndarray, np.ndarray], Dict[str, np.ndarray]]


# ---------------------------------------------------------------------------------------------
# memory
# ---------------------------------------------------------------------------------------------
def _status_kb(key: str) -> Optional[int]:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _can_reset_hwm() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return _status_kb("VmHWM") is not None
    except OSError:
        return False


_LIBC = None


def release_memory() -> None:
    """Collect garbage and hand freed heap pages back to the OS (glibc ``malloc_trim``), so that
    memory freed by an earlier pair or matcher, still resident, is not silently reused by the next
    one — which would hide its allocations from an RSS-based peak."""
    global _LIBC
    gc.collect()
    if _LIBC is None:
        try:
            import ctypes

            _LIBC = ctypes.CDLL("libc.so.6")
            _LIBC.malloc_trim.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            _LIBC = False
    if _LIBC:
        _LIBC.malloc_trim(0)


class PeakMemory:
    """Context manager measuring the peak RSS (MB) of this process during its body."""

    _reset_ok: Optional[bool] = None

    def __init__(self, cuda: bool = False):
        self.cuda = cuda
        self.peak_rss_mb = self.peak_delta_mb = float("nan")
        self.peak_cuda_mb: Optional[float] = None
        self.method = ""

    def __enter__(self):
        if PeakMemory._reset_ok is None:
            PeakMemory._reset_ok = _can_reset_hwm()
        if self.cuda:
            import torch

            torch.cuda.reset_peak_memory_stats()
        from ..device import release_free_memory

        release_free_memory()  # memory freed earlier but kept by the allocator would hide this call's peak
        self.before = _status_kb("VmRSS") or 0
        if PeakMemory._reset_ok:
            self.method = "VmHWM"
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
        else:
            self.method = "VmRSS-sampling"
            self._stop = threading.Event()
            self._max = self.before
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()
        return self

    def _sample(self):
        while not self._stop.is_set():
            self._max = max(self._max, _status_kb("VmRSS") or 0)
            self._stop.wait(0.002)

    def __exit__(self, *exc):
        if PeakMemory._reset_ok:
            peak = _status_kb("VmHWM") or 0
        else:
            self._stop.set()
            self._thread.join()
            peak = max(self._max, _status_kb("VmRSS") or 0)
        self.peak_rss_mb = peak / 1024.0
        self.peak_delta_mb = max(0, peak - self.before) / 1024.0
        if self.cuda:
            import torch

            self.peak_cuda_mb = torch.cuda.max_memory_allocated() / 2 ** 20
        return False


# ---------------------------------------------------------------------------------------------
# per-pair evaluation
# ---------------------------------------------------------------------------------------------
def _check_output(out: Mapping[str, Any], name: str) -> tuple:
    try:
        k0 = np.asarray(out["keypoints0"], np.float64).reshape(-1, 2)
        k1 = np.asarray(out["keypoints1"], np.float64).reshape(-1, 2)
    except KeyError as e:
        raise TypeError(f"matcher {name!r} output lacks {e}; expected keypoints0/keypoints1/scores") from None
    s = out.get("scores", out.get("confidence"))
    s = np.ones(len(k0)) if s is None else np.asarray(s, np.float64).reshape(-1)
    if not (len(k0) == len(k1) == len(s)):
        raise ValueError(f"matcher {name!r}: keypoints0/keypoints1/scores lengths differ "
                         f"({len(k0)}, {len(k1)}, {len(s)})")
    return k0, k1, s


def _scale_points(k: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Pixel-centre scaling p' = (p + 0.5)·s − 0.5 (s = (sx, sy))."""
    return (k + 0.5) * s[None] - 0.5


def _scale_K(K: np.ndarray, s: np.ndarray) -> np.ndarray:
    S = np.array([[s[0], 0, 0.5 * s[0] - 0.5], [0, s[1], 0.5 * s[1] - 0.5], [0, 0, 1]])
    return S @ K


def resized_hw(shape, resize: Optional[int]) -> tuple:
    """(W, H) of an image of ``shape`` at the evaluation resolution (longer side = resize, /8)."""
    from ..image import resized_size

    h, w = shape[:2]
    return resized_size(w, h, resize)


def pose_record(sample: Mapping[str, Any], k0, k1, scores, ransac_px: float = 0.5,
                conf: float = 0.99999, frame: str = "original", resize: Optional[int] = None
                ) -> Dict[str, Any]:
    """Metrics of one pose pair. ``frame="resized"`` evaluates in the evaluation-resolution pixel
    frame (keypoints and K scaled to it, so the 0.5 px threshold is at that resolution, as in
    SuperGlue's ``--resize`` evaluation); ``"original"`` uses the stored resolution (LoFTR)."""
    K0, K1, T = (np.asarray(sample[k], np.float64) for k in ("K0", "K1", "T_0to1"))
    if frame == "resized" and resize:  # native resolution: the two frames coincide
        for i, (k, K) in enumerate(((k0, K0), (k1, K1))):
            h, w = sample[f"image{i}"].shape[:2]
            nw, nh = resized_hw(sample[f"image{i}"].shape, resize)
            s = np.array([nw / w, nh / h])
            if i == 0:
                k0, K0 = _scale_points(k, s), _scale_K(K, s)
            else:
                k1, K1 = _scale_points(k, s), _scale_K(K, s)
    epi = M.symmetric_epipolar_distance(k0, k1, T, K0, K1)
    ret = M.estimate_pose(k0, k1, K0, K1, thresh=ransac_px, conf=conf)
    if ret is None:
        t_err = R_err = float("inf")
        n_inl = 0
    else:
        R, t, inl = ret
        t_err, R_err = M.relative_pose_error(T, R, t)
        n_inl = int(inl.sum())
    rec = {"num_matches": int(len(k0)), "num_inliers": n_inl, "R_err": R_err, "t_err": t_err,
           "pose_err": max(R_err, t_err)}
    for thr in M.EPI_THRESHOLDS:
        rec[f"epi_prec@{thr:.0e}"] = float(np.mean(epi < thr)) if len(epi) else 0.0
    return rec


def homography_record(sample: Mapping[str, Any], k0, k1, scores, ransac_px: float = 3.0,
                      max_matches: int = 1024) -> Dict[str, Any]:
    H_gt = np.asarray(sample["H_0to1"], np.float64)
    h, w = sample["image0"].shape[:2]
    ret = M.estimate_homography(k0, k1, scores, thresh=ransac_px, max_matches=max_matches)
    H = None if ret is None else ret[0]
    err = M.reprojection_errors(k0, k1, H_gt)
    rec = {"num_matches": int(len(k0)), "num_inliers": 0 if ret is None else int(ret[1].sum()),
           "corner_err": M.homography_corner_error(H, H_gt, (w, h)),
           "mma": [float(np.mean(err < t)) if len(err) else 0.0 for t in M.MMA_THRESHOLDS]}
    return rec


def _split_of(sample: Mapping[str, Any]) -> str:
    meta = sample.get("meta") or {}
    s = str(meta.get("split", "")).lower()
    if s.startswith("i"):
        return "illumination"
    if s.startswith("v"):
        return "viewpoint"
    name = Path(str(sample.get("name0", ""))).parts
    if name and name[0][:2] in ("i_", "v_"):
        return "illumination" if name[0].startswith("i_") else "viewpoint"
    return s or "other"


# ---------------------------------------------------------------------------------------------
# summaries
# ---------------------------------------------------------------------------------------------
def _finite_mean(xs) -> float:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return float(np.mean(xs)) if xs else float("nan")


def summarize(task: str, records: Sequence[Mapping[str, Any]]) -> Dict[str, Any]:
    """Dataset-level metrics of one matcher from its per-pair records (fractions in [0, 1])."""
    out: Dict[str, Any] = {"num_pairs": len(records)}
    if not records:
        return out
    out["mean_matches"] = float(np.mean([r["num_matches"] for r in records]))
    times = [r["time_s"] for r in records if "time_s" in r]
    if times:
        out["time_mean_s"] = float(np.mean(times))
        out["time_median_s"] = float(np.median(times))
    mem = [r.get("peak_rss_mb") for r in records]
    if any(m is not None for m in mem):
        out["peak_rss_mb"] = float(np.nanmax([m for m in mem if m is not None]))
        out["peak_delta_mb"] = float(np.nanmax([r.get("peak_delta_mb", np.nan) for r in records]))
    cuda = [r["peak_cuda_mb"] for r in records if r.get("peak_cuda_mb") is not None]
    if cuda:
        out["peak_cuda_mb"] = float(max(cuda))
    if task == "pose":
        errs = [r["pose_err"] for r in records]
        out.update(M.pose_auc(errs))
        for thr in M.EPI_THRESHOLDS:
            k = f"epi_prec@{thr:.0e}"
            out[k] = float(np.mean([r[k] for r in records]))
        out["failures"] = int(sum(not math.isfinite(e) for e in errs))
        out["median_R_err"] = float(np.median([r["R_err"] for r in records]))
        out["median_t_err"] = float(np.median([r["t_err"] for r in records]))
    else:
        groups = {"overall": list(records)}
        for r in records:
            groups.setdefault(r.get("split", "other"), []).append(r)
        for g, rs in groups.items():
            acc = M.corner_accuracy([r["corner_err"] for r in rs])
            d = {"num_pairs": len(rs), **acc,
                 "mma": [float(x) for x in np.mean([r["mma"] for r in rs], axis=0)],
                 "mean_matches": float(np.mean([r["num_matches"] for r in rs])),
                 "failures": int(sum(not math.isfinite(r["corner_err"]) for r in rs))}
            out[g] = d
    return out


# ---------------------------------------------------------------------------------------------
# driver
# ---------------------------------------------------------------------------------------------
@dataclass
class EvalConfig:
    task: str
    resize: Optional[int] = 840
    warmup: int = 1
    pose_ransac_px: float = 0.5
    pose_conf: float = 0.99999
    pose_frame: str = "original"  # "original" (stored K, LoFTR) | "resized" (eval-resolution K)
    homography_ransac_px: float = 3.0
    homography_max_matches: int = 1024
    keep_matches: int = 2  # pairs whose matches are kept for the figure, spread evenly over the set
    cuda: bool = False

    def to_dict(self) -> Dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class MatcherResult:
    name: str
    load_s: float
    first_call_s: Optional[float]
    records: List[Dict[str, Any]]
    summary: Dict[str, Any]
    matches: List[Dict[str, Any]] = field(default_factory=list)  # first pairs: kpts + correctness


def _correct_mask(task: str, sample, k0, k1) -> np.ndarray:
    """Per-match correctness used in visualizations: epipolar < 5e-4 or reprojection < 3 px."""
    if task == "pose":
        return M.symmetric_epipolar_distance(k0, k1, sample["T_0to1"], sample["K0"], sample["K1"]) < 5e-4
    return M.reprojection_errors(k0, k1, sample["H_0to1"]) < 3.0


def _required(task: str):
    return ("K0", "K1", "T_0to1") if task == "pose" else ("H_0to1",)


def evaluate(matchers: Mapping[str, Callable[[], Matcher]], dataset: Callable[[], Iterable[Mapping]],
             config: EvalConfig, num_pairs: Optional[int] = None,
             done: Optional[Mapping[str, Sequence[Dict[str, Any]]]] = None,
             on_record: Optional[Callable[[str, Dict[str, Any]], None]] = None,
             progress: bool = True) -> List[MatcherResult]:
    """Run every matcher over the same pairs and return one :class:`MatcherResult` each.

    ``matchers``: name → zero-argument factory returning a matcher callable (timed as ``load_s``).
    ``dataset``: zero-argument factory returning an iterable of pair samples; called once per
    matcher so that each pass sees the same pairs in the same order. ``done``: records already
    computed (resume) per matcher name; pairs whose (name0, name1) appear there are not re-run.
    ``on_record(matcher, record)`` is called after every new pair (e.g. to append to a file).
    """
    from tqdm import tqdm

    if config.task not in TASKS:
        raise UserError(f"unknown task {config.task!r}; choose one of {', '.join(TASKS)}")
    if config.pose_frame not in ("original", "resized"):
        raise UserError(f"pose_frame must be 'original' or 'resized', got {config.pose_frame!r}")
    need = _required(config.task)
    results = []
    for name, factory in matchers.items():
        prev = list((done or {}).get(name, []))
        seen = {(r["name0"], r["name1"]) for r in prev}
        release_memory()
        rss_before_load = (_status_kb("VmRSS") or 0) / 1024.0
        t0 = time.perf_counter()
        matcher = factory()
        load_s = time.perf_counter() - t0
        logger.info("%s: loaded in %.2f s", name, load_s)
        records: List[Dict[str, Any]] = []
        kept: List[Dict[str, Any]] = []
        first_call = None
        k = config.keep_matches
        keep_idx = ({int((j + 0.5) * num_pairs / k) for j in range(k)} if num_pairs else set(range(k))) if k else set()
        bar = tqdm(total=num_pairs, desc=f"{config.task} {name}", unit="pair", disable=not progress,
                   dynamic_ncols=True)
        prev_by_key = {(r["name0"], r["name1"]): r for r in prev}
        for i, sample in enumerate(dataset()):
            missing = [k for k in need if sample.get(k) is None]
            if missing:
                raise UserError(f"pair {sample.get('name0')} {sample.get('name1')}: lacks {missing} "
                                f"needed for the {config.task} task; choose a dataset with that ground truth")
            key = (str(sample["name0"]), str(sample["name1"]))
            if key in seen and i not in keep_idx:  # resumed: already evaluated
                records.append(prev_by_key[key])
                bar.update(1)
                continue
            im0, im1 = sample["image0"], sample["image1"]
            if config.warmup and first_call is None:
                tw = time.perf_counter()
                matcher(im0, im1)
                first_call = time.perf_counter() - tw
            release_memory()
            if config.cuda:
                import torch

                torch.cuda.synchronize()
            with PeakMemory(cuda=config.cuda) as mem:
                tc = time.perf_counter()
                out = matcher(im0, im1)
                if config.cuda:
                    torch.cuda.synchronize()
                dt = time.perf_counter() - tc
            k0, k1, sc = _check_output(out, name)
            if key in seen:  # re-matched only for the figure: keep the earlier record
                rec = prev_by_key[key]
            else:
                if config.task == "pose":
                    rec = pose_record(sample, k0, k1, sc, config.pose_ransac_px, config.pose_conf,
                                      config.pose_frame, config.resize)
                else:
                    rec = homography_record(sample, k0, k1, sc, config.homography_ransac_px,
                                            config.homography_max_matches)
                    rec["split"] = _split_of(sample)
                rec = {"name0": key[0], "name1": key[1], **rec, "time_s": dt,
                       "peak_rss_mb": mem.peak_rss_mb, "peak_delta_mb": mem.peak_delta_mb,
                       "memory_method": mem.method}
                if mem.peak_cuda_mb is not None:
                    rec["peak_cuda_mb"] = mem.peak_cuda_mb
                if on_record:
                    on_record(name, rec)
            records.append(rec)
            if i in keep_idx:
                kept.append({"name0": key[0], "name1": key[1], "image0": im0, "image1": im1,
                             "keypoints0": k0, "keypoints1": k1,
                             "correct": _correct_mask(config.task, sample, k0, k1)})
            bar.update(1)
            logger.debug("%s pair %d: %s", name, i, json.dumps(rec, default=float))
        bar.close()
        summary = summarize(config.task, records)
        summary["load_s"] = load_s
        summary["rss_before_load_mb"] = rss_before_load
        if "peak_rss_mb" in summary and rss_before_load > 0:
            # the matcher's whole footprint: weights, buffers and the working memory of its worst pair
            summary["footprint_mb"] = max(0.0, summary["peak_rss_mb"] - rss_before_load)
        if first_call is not None:
            summary["first_call_s"] = first_call
        results.append(MatcherResult(name, load_s, first_call, records, summary, kept))
        matcher = out = sample = None  # drop the model (and the last outputs) before the next matcher
        release_memory()
    return results
