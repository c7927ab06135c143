"""``fmrt-sfm benchmark <name>``: reproducible speed / memory measurements.

Benchmarks are registered in :data:`BENCHMARKS` (name → (add_arguments, run)); each becomes a
sub-command ``fmrt-sfm benchmark <name>``. ``model`` compares the FMRT presets with kornia's LoFTR.

Every (model, size) is measured in a fresh subprocess (``python -m fmrt_sfm.commands.benchmark
--worker SPEC``) so that its peak RSS (VmHWM) belongs to that model alone.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple

from ..errors import UserError
from ..io.paths import DATA_ENV, data_dir
from . import _options as O

DEFAULT_PAIR = ("eval/scannet/images/scene0711_00_frame-001680.jpg", "eval/scannet/images/scene0711_00_frame-001995.jpg")
LOFTR = "loftr"

MODEL_HELP = """\
Time per pair and peak memory of FMRT presets and kornia's LoFTR, side by side, on this CPU.

All models use random (untrained) weights (kornia: LoFTR(pretrained=None)), seeded, eval mode,
torch.inference_mode. Each (model, size) runs in a fresh subprocess: one warm-up forward, then
--repeats timed forwards; the median is reported. Input: a real photo pair (ScanNet, from
$FMRT_SHARED_DATA; --images to choose another), converted to gray and resized to exactly W×H, so all
models see the same pixels at the same resolution (sides must be multiples of 8).

Why two timings. With random weights the number of coarse matches that reach the fine stage is
arbitrary and differs between models (often none at ρ = 0.2), and the fine stage costs time per match.
So besides the plain forward ("natural": the model's own threshold, match count reported), the
coarse matches are replaced, right after the real coarse matching ran, by --fine-matches K fixed
random cell pairs (same K for every model) and the forward is timed again ("@K"). The @K time is
the fair comparison: every stage does the work a trained model does on a well-matching pair.
Stage times (backbone incl. positional encoding, coarse transformer, coarse matching, fine stage)
are taken with forward hooks in the @K runs; "matching" is the remainder (CMB plus glue).

Peak memory: VmHWM of the worker process (includes ~0.3 GB of torch itself; "work" subtracts the
RSS after the model was built and the inputs loaded).

On a loaded machine use --threads 1: with 2 OpenMP threads on 2 busy cores each op waits for the
descheduled thread (observed 100x slowdowns). Timings are wall clock and only comparable within one
run. --profile adds the top operators (torch.profiler, one @K forward) of each model to the JSON.
"""


# ---------------------------------------------------------------------------------------------
# worker: runs inside a fresh interpreter
# ---------------------------------------------------------------------------------------------
def _rss_mb(field: str = "VmRSS") -> float:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


def _load_pair(paths: List[str], w: int, h: int):
    import cv2
    import numpy as np
    import torch

    imgs = []
    if paths:
        from ..image import read_image

        for p in paths:
            g = read_image(p, grayscale=True)
            imgs.append(cv2.resize(g, (w, h), interpolation=cv2.INTER_AREA if g.shape[1] > w else cv2.INTER_LINEAR))
    else:  # synthetic fallback: smooth random texture, the second view shifted
        rng = np.random.default_rng(0)
        big = cv2.resize(rng.random((h // 6 + 8, w // 6 + 8)).astype(np.float32), (w + 48, h + 48),
                         interpolation=cv2.INTER_CUBIC)
        big = (big.clip(0, 1) * 255).astype(np.uint8)
        imgs = [big[:h, :w], big[24:24 + h, 32:32 + w]]
    return [torch.from_numpy(np.ascontiguousarray(g)).float()[None, None] / 255.0 for g in imgs]


class _StageTimer:
    """Wall time spent inside given sub-modules (forward pre/post hooks); a stage's module that
    runs inside another of the same stage is not counted twice."""

    def __init__(self, stages: Dict[str, List[Any]]):
        self.stages = stages
        self.acc: Dict[str, float] = {k: 0.0 for k in stages}
        self._t0: Dict[str, float] = {}
        self._depth: Dict[str, int] = {k: 0 for k in stages}
        self._handles = []
        for name, mods in stages.items():
            for m in mods:
                self._handles.append(m.register_forward_pre_hook(self._make_pre(name)))
                self._handles.append(m.register_forward_hook(self._make_post(name)))

    def _make_pre(self, name):
        def pre(mod, args):
            if self._depth[name] == 0:
                self._t0[name] = time.perf_counter()
            self._depth[name] += 1
        return pre

    def _make_post(self, name):
        def post(mod, args, out):
            self._depth[name] -= 1
            if self._depth[name] == 0:
                self.acc[name] += time.perf_counter() - self._t0.pop(name)
        return post

    def reset(self):
        self.acc = {k: 0.0 for k in self.stages}

    def remove(self):
        for h in self._handles:
            h.remove()


def _sample_pairs(k: int, n0: int, n1: int, sel0=None, sel1=None):
    import torch

    g = torch.Generator().manual_seed(0)
    c0 = sel0.nonzero()[:, 0] if sel0 is not None else torch.arange(n0)
    c1 = sel1.nonzero()[:, 0] if sel1 is not None else torch.arange(n1)
    i = c0[torch.randint(len(c0), (k,), generator=g)]
    j = c1[torch.randint(len(c1), (k,), generator=g)]
    return i, j


class _ForceFMRT:
    """K fixed coarse pairs for FMRT's fine stage: a forward hook on its CMB replaces the coarse
    matches after the real coarse matching ran (and was timed), as :class:`_ForceLoFTR` does."""

    def __init__(self, model, k: int, size: Tuple[int, int]):
        import torch

        from ..model.cmb import border_mask

        w, h = size
        mask = torch.ones(1, h // 8, w // 8, dtype=torch.bool)
        sel = border_mask(mask, model.config.border_rm)[0]
        i, j = _sample_pairs(k, sel.numel(), sel.numel(), sel, sel)
        self.model = model
        self.forced = {"b_ids": torch.zeros(k, dtype=torch.long), "i_ids": i, "j_ids": j, "mconf": torch.ones(k)}

    def __enter__(self):
        self._h = self.model.cmb.register_forward_hook(lambda mod, args, out: dict(self.forced))
        return self

    def __exit__(self, *exc):
        self._h.remove()


class _ForceLoFTR:
    """Same for kornia's LoFTR: rewrite the coarse matches in its data dict (forward hook)."""

    def __init__(self, model, k: int):
        self.model, self.k = model, k

    def __enter__(self):
        import torch

        k = self.k

        def hook(mod, args, out):
            data = args[2]
            h0, w0 = data["hw0_c"]
            h1, w1 = data["hw1_c"]
            b = mod.border_rm
            sel0 = torch.zeros(h0, w0, dtype=torch.bool)
            sel0[b:h0 - b, b:w0 - b] = True
            sel1 = torch.zeros(h1, w1, dtype=torch.bool)
            sel1[b:h1 - b, b:w1 - b] = True
            i, j = _sample_pairs(k, h0 * w0, h1 * w1, sel0.flatten(), sel1.flatten())
            s = data["stride_c"]
            b_ids = torch.zeros(k, dtype=torch.long)
            data.update({
                "b_ids": b_ids, "i_ids": i, "j_ids": j, "gt_mask": torch.zeros(k, dtype=torch.bool),
                "m_bids": b_ids, "mconf": torch.ones(k),
                "mkpts0_c": torch.stack([i % w0, i // w0], 1).float() * s,
                "mkpts1_c": torch.stack([j % w1, j // w1], 1).float() * s,
            })

        self._h = self.model.coarse_matching.register_forward_hook(hook)
        return self

    def __exit__(self, *exc):
        self._h.remove()


def _build(name: str):
    import torch

    torch.manual_seed(0)
    if name == LOFTR:
        from kornia.feature import LoFTR

        model = LoFTR(pretrained=None).eval()
        stages = {"backbone": [model.backbone, model.pos_encoding], "coarse_tf": [model.loftr_coarse],
                  "fine": [model.fine_preprocess, model.loftr_fine, model.fine_matching]}
        return model, stages, lambda k, size=None: _ForceLoFTR(model, k)
    from ..config import get_config
    from ..model import FMRT

    model = FMRT(get_config(name)).eval()
    # the RTB's first self-attention step runs in FMRT.extract (once per image), the rest per pair
    stages = {"backbone": [model.backbone, model.pos_encoding],
              "coarse_tf": [model.coarse_transformer.self_layers[0], model.coarse_transformer]}
    if model.fmb is not None:
        stages["fine"] = [model.fmb]
    return model, stages, lambda k, size=None: _ForceFMRT(model, k, size)


def _worker(spec: Dict[str, Any]) -> Dict[str, Any]:
    import torch

    from ..device import tune_cpu_allocator

    res_alloc = tune_cpu_allocator()  # as the CLI does, for every model alike (FMRT_DEFAULT_MALLOC=1: off)
    torch.set_num_threads(spec["threads"])
    w, h = spec["size"]
    i0, i1 = _load_pair(spec["images"], w, h)
    model, stages, force = _build(spec["model"])
    n_params = sum(p.numel() for p in model.parameters())
    data = {"image0": i0, "image1": i1}
    rss_ready = _rss_mb("VmRSS")
    res: Dict[str, Any] = {"model": spec["model"], "size": [w, h], "params": n_params, "tuned_malloc": res_alloc}

    def timed(n):
        ts, counts = [], []
        for _ in range(n):
            t = time.perf_counter()
            out = model(data)
            ts.append(time.perf_counter() - t)
            counts.append(int(out["keypoints0"].shape[0]))
        return ts, counts

    with torch.inference_mode():
        timed(1)  # warm-up
        ts, counts = timed(spec["repeats"])
        res["natural"] = {"seconds": ts, "median_s": statistics.median(ts), "matches": counts[-1]}
        res["peak_natural_mb"] = _rss_mb("VmHWM")
        timer = _StageTimer(stages)
        with force(spec["fine_matches"], (w, h)):
            timed(1)
            timer.reset()
            ts, counts = timed(spec["repeats"])
            n = spec["repeats"]
            st = {k: v / n for k, v in timer.acc.items()}
            st["matching"] = statistics.mean(ts) - sum(st.values())
            res["forced"] = {"seconds": ts, "median_s": statistics.median(ts), "matches": counts[-1], "stages_s": st}
            timer.remove()
            if spec.get("profile"):
                from torch.profiler import ProfilerActivity, profile

                with profile(activities=[ProfilerActivity.CPU]) as prof:
                    model(data)
                rows = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
                total = sum(e.self_cpu_time_total for e in rows) or 1
                res["profile_top_ops"] = [
                    {"op": e.key, "self_s": e.self_cpu_time_total / 1e6, "share": e.self_cpu_time_total / total,
                     "calls": e.count} for e in rows[:15]]
    res["peak_mb"] = _rss_mb("VmHWM")
    res["work_mb"] = res["peak_mb"] - rss_ready
    return res


# ---------------------------------------------------------------------------------------------
# parent: the `fmrt-sfm benchmark model` command
# ---------------------------------------------------------------------------------------------
def _parse_sizes(text: str) -> List[Tuple[int, int]]:
    sizes = []
    for item in text.split(","):
        try:
            w, h = (int(v) for v in item.lower().split("x"))
        except ValueError:
            raise UserError(f"--sizes {item!r}: expected WxH, e.g. 640x480") from None
        if w <= 0 or h <= 0 or w % 8 or h % 8:
            raise UserError(f"--sizes {item!r}: width and height must be positive multiples of 8")
        sizes.append((w, h))
    return sizes


def _add_model_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sizes", default="640x480,840x840", help="comma-separated WxH network sizes (default: %(default)s)")
    p.add_argument("--models", default=f"paper,cpu,{LOFTR}",
                   help=f"comma-separated FMRT presets and/or '{LOFTR}' (kornia) (default: %(default)s)")
    p.add_argument("--repeats", type=O.positive_int, default=3, help="timed forwards per model and mode (default: %(default)s)")
    p.add_argument("--fine-matches", type=O.positive_int, default=2000, metavar="K",
                   help="coarse matches forced into the fine stage for the @K timing (default: %(default)s)")
    p.add_argument("--threads", type=O.positive_int, default=None,
                   help="torch threads per worker (default: all cores; use 1 on a busy machine)")
    p.add_argument("--images", nargs=2, type=Path, metavar=("IMAGE0", "IMAGE1"),
                   help="image pair to use (default: a ScanNet pair from $FMRT_SHARED_DATA, else a synthetic texture)")
    p.add_argument("--json", type=Path, metavar="OUT", help="also write all measurements to this JSON file")
    p.add_argument("--profile", action="store_true", help="record the top operators of each model (torch.profiler)")
    p.add_argument("--timeout", type=O.positive_int, default=1800, help="seconds allowed per worker (default: %(default)s)")


def _run_worker(spec: Dict[str, Any], timeout: int) -> Dict[str, Any]:
    env = dict(os.environ, OMP_NUM_THREADS=str(spec["threads"]), MKL_NUM_THREADS=str(spec["threads"]))
    cmd = [sys.executable, "-m", "fmrt_sfm.commands.benchmark", "--worker", json.dumps(spec)]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise UserError(f"benchmark worker {spec['model']} {spec['size']} exceeded --timeout {timeout} s") from None
    if res.returncode != 0:
        raise UserError(f"benchmark worker {spec['model']} {spec['size']} failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _fmt_table(results: List[Dict[str, Any]], k: int) -> str:
    head = ["model", "size", "params", "natural s", "matches", f"@K={k} s", "×LoFTR", "backbone", "coarse tf",
            "matching", "fine", "peak MB", "work MB"]
    rows = [head]
    ref = {tuple(r["size"]): r["forced"]["median_s"] for r in results if r["model"] == LOFTR}
    for r in results:
        st = r["forced"]["stages_s"]
        base = ref.get(tuple(r["size"]))
        rows.append([
            r["model"], "%dx%d" % tuple(r["size"]), "%.2f M" % (r["params"] / 1e6),
            "%.2f" % r["natural"]["median_s"], str(r["natural"]["matches"]), "%.2f" % r["forced"]["median_s"],
            "%.2f" % (r["forced"]["median_s"] / base) if base else "-",
            "%.2f" % st.get("backbone", 0.0), "%.2f" % st.get("coarse_tf", 0.0), "%.2f" % st.get("matching", 0.0),
            "%.2f" % st.get("fine", 0.0), "%.0f" % r["peak_mb"], "%.0f" % r["work_mb"],
        ])
    widths = [max(len(row[c]) for row in rows) for c in range(len(head))]
    lines = ["  ".join(cell.rjust(widths[c]) if c else cell.ljust(widths[c]) for c, cell in enumerate(row))
             for row in rows]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def _run_model(args) -> int:
    from ..log import logger

    sizes = _parse_sizes(args.sizes)
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    from ..config import PRESETS

    for m in models:
        if m != LOFTR and m not in PRESETS:
            raise UserError(f"--models {m!r}: not an FMRT preset ({sorted(PRESETS)}) nor {LOFTR!r}")
    if args.repeats < 1 or args.fine_matches < 1:
        raise UserError("--repeats and --fine-matches must be at least 1")
    if args.images:
        images = [str(p) for p in args.images]
        for p in args.images:
            if not p.is_file():
                raise UserError(f"{p}: image not found")
    elif (data := data_dir()) is not None and all((data / p).is_file() for p in DEFAULT_PAIR):
        images = [str(data / p) for p in DEFAULT_PAIR]
    else:
        images = []
        logger.warning("no ScanNet pair in the shared data (%s): using a synthetic texture pair (pass --images)",
                       data or f"{DATA_ENV} unset")
    threads = args.threads or (os.cpu_count() or 1)
    import torch

    meta = {"torch": torch.__version__, "python": platform.python_version(), "cpu": _cpu_name(), "cores": os.cpu_count(), "threads": threads, "repeats": args.repeats,
            "fine_matches": args.fine_matches, "images": images, "started": time.strftime("%Y-%m-%d %H:%M:%S"),
            "loadavg_start": os.getloadavg()}
    results = []
    for size in sizes:  # sizes outermost: the models of one size run back to back, under the same load
        for m in models:
            logger.info("benchmark %s at %dx%d ...", m, *size)
            spec = {"model": m, "size": list(size), "repeats": args.repeats, "fine_matches": args.fine_matches,
                    "threads": threads, "images": images, "profile": bool(args.profile)}
            r = _run_worker(spec, args.timeout)
            results.append(r)
            logger.info("  %s %dx%d: %.2f s/pair natural (%d matches), %.2f s @K, peak %.0f MB",
                        m, *size, r["natural"]["median_s"], r["natural"]["matches"], r["forced"]["median_s"],
                        r["peak_mb"])
    meta["loadavg_end"] = os.getloadavg()
    print(_fmt_table(results, args.fine_matches))
    print(f"(median of {args.repeats}; {threads} thread(s); load average {meta['loadavg_start'][0]:.1f} → "
          f"{meta['loadavg_end'][0]:.1f}; images: {', '.join(Path(p).name for p in images) or 'synthetic'})")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"meta": meta, "results": results}, indent=2) + "\n")
        print(f"json: {args.json}")
    return 0


# name → (add_arguments(parser), run(args) -> int, help, description)
MATCH_HELP = """\
Pairs per second of the match stage in one process and on local Dask clusters of 1 and 2 worker
processes (one thread each), for each matcher, on the bundled demo (12 frames, sequential:4) and
on a 40+-image set ($FMRT_SHARED_DATA/photos, sequential:2; --images-dir for another). Every run
starts from an empty output folder. Reports pairs/s, the scaling efficiency of 2 workers
(pairs/s(2) / (2 · pairs/s(1))), the per-task overhead of the cluster path ((t(1 worker) −
t(one process)) / tasks) and the result bytes received. Wall-clock: only comparable within a run.
"""


def _add_match_args(p) -> None:
    p.add_argument("--matchers", default="sift,fmrt", help="comma-separated matcher confs (default sift,fmrt)")
    p.add_argument("--images-dir", type=Path, help="the 40+-image set (default $FMRT_SHARED_DATA/photos, 48 images; left out when absent)")
    p.add_argument("--max-images", type=O.positive_int, default=48)
    p.add_argument("--resize", type=O.image_side, default=640, help="longer side for every matcher (default 640)")
    p.add_argument("--json", type=Path, help="also write the table as JSON")


def _run_match(args) -> int:
    import shutil
    import tempfile

    import torch

    from ..cluster import make_client
    from ..match import run_match_stage
    from ..matchers.registry import conf_for
    from ..pairs import list_images
    from ..sfm.demo import DEMO_DIR, DEMO_PAIRS

    big = args.images_dir or (data_dir() / "photos" if data_dir() is not None else None)
    sets = [("demo", DEMO_DIR / "images", DEMO_PAIRS, None)]
    if big is not None and big.is_dir():
        sets.append((f"{big.name} ({args.max_images} images)", big, "sequential:2", args.max_images))
    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="fmrt-bench-match-"))
    try:
        for label, root, spec, limit in sets:
            if limit:
                sub = tmp / "imgs"
                shutil.rmtree(sub, ignore_errors=True)
                sub.mkdir()
                for n in list_images(root)[:limit]:
                    (sub / Path(n).name).symlink_to((root / n).resolve())
                root = sub
            for name in [m.strip() for m in args.matchers.split(",") if m.strip()]:
                conf = conf_for(name, resize=args.resize)
                times = {}
                for mode in ("one process", "1 worker", "2 workers"):
                    out = tmp / f"{label[:4]}-{name}-{mode.replace(' ', '')}"
                    client = None if mode == "one process" else make_client(workers=int(mode[0]))
                    torch.set_num_threads(1)  # every mode: one thread per process, as the workers
                    try:
                        t = time.perf_counter()
                        r = run_match_stage(root, spec, conf, out, progress=False, client=client)
                        times[mode] = (time.perf_counter() - t, r)
                    finally:
                        if client is not None:
                            cl = client.cluster
                            client.close()
                            cl.close()
                    shutil.rmtree(out, ignore_errors=True)
                n = times["one process"][1].num_pairs
                pps = {k: n / v[0] for k, v in times.items()}
                tasks = times["1 worker"][1].stats.get("cluster_tasks", 1)
                mb = times["2 workers"][1].stats.get("cluster_bytes_received", 0) / 2 ** 20
                mb_out = times["2 workers"][1].stats.get("cluster_bytes_sent", 0) / 2 ** 20
                rows.append({"set": label, "matcher": name, "pairs": n,
                             **{f"pairs/s {k}": round(v, 3) for k, v in pps.items()},
                             "efficiency 2 workers": round(pps["2 workers"] / (2 * pps["1 worker"]), 2),
                             "overhead s/task": round((times["1 worker"][0] - times["one process"][0]) / tasks, 3),
                             "MB received": round(mb, 2), "MB sent": round(mb_out, 2)})
                print(" | ".join(f"{k}: {v}" for k, v in rows[-1].items()), flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    keys = list(rows[0]) if rows else []
    print("\n| " + " | ".join(keys) + " |\n|" + "---|" * len(keys))
    for r in rows:
        print("| " + " | ".join(str(r[k]) for k in keys) + " |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


def _add_reconstruct_args(p) -> None:
    from ..sfm.benchmark import SCENES

    p.add_argument("--out", type=Path, default=Path("outputs/benchmark_reconstruct"),
                   help="work folder: the reconstructions, runs/*.json, benchmark.json and benchmark.md")
    p.add_argument("--scenes", default=",".join(SCENES), help=f"comma-separated, of {', '.join(SCENES)} (default all)")
    p.add_argument("--matchers", default="fmrt,sift", help="comma-separated matcher confs (default fmrt,sift)")
    p.add_argument("--data", type=Path, help="the data folder (scenes/, train_multiview/, photos/; default "
                                             "$FMRT_SHARED_DATA); only the demo runs without it")
    p.add_argument("--rerun", action="store_true", help="measure runs again that OUT/runs already holds")
    p.add_argument("--tag", default="", help="suffix of the run files, to keep a variant beside the default runs")
    p.add_argument("--baseline", type=Path, metavar="DIR",
                   help="another benchmark's --out (e.g. an earlier release's): its runs of the same scenes "
                        "and matchers are shown under each row, labelled --baseline-label")
    p.add_argument("--baseline-label", default="before", help="label of the baseline rows (default before)")
    p.add_argument("reconstruct_args", nargs="*", metavar="-- ARGS",
                   help="after --: extra `fmrt-sfm reconstruct` options for every run (e.g. -- --pairs exhaustive)")


def _run_reconstruct(args) -> int:
    from ..io.paths import data_dir, require_data_dir
    from ..sfm.benchmark import run_benchmark

    scenes = [s.strip() for s in args.scenes.split(",") if s.strip()]
    needs = [s for s in scenes if s != "demo" and not s.startswith("walk")]
    data = require_data_dir(args.data, f"--scenes {','.join(needs)}") if needs else data_dir(args.data)
    rows = run_benchmark(args.out, scenes, [m.strip() for m in args.matchers.split(",") if m.strip()], data,
                         rerun=args.rerun, extra=args.reconstruct_args, tag=args.tag, baseline=args.baseline,
                         baseline_label=args.baseline_label)
    print((args.out / f"benchmark{args.tag}.md").read_text())
    return 0 if all(r.get("status") == "ok" for r in rows if not r.get("baseline")) else 1


RECONSTRUCT_HELP = importlib.import_module("fmrt_sfm.sfm.benchmark").__doc__ or ""  # light: no pycolmap


BENCHMARKS: Dict[str, Tuple[Callable, Callable, str, str]] = {
    "model": (_add_model_args, _run_model, "FMRT presets vs kornia LoFTR: time per pair and peak memory", MODEL_HELP),
    "match": (_add_match_args, _run_match, "the match stage: one process vs local Dask clusters", MATCH_HELP),
    "reconstruct": (_add_reconstruct_args, _run_reconstruct,
                    "whole reconstructions, fmrt and sift side by side: stage times, memory, registered, accuracy",
                    RECONSTRUCT_HELP),
}


def add_parser(sub) -> None:
    p = sub.add_parser("benchmark", help="speed / memory benchmarks (fmrt-sfm benchmark <name> --help)",
                       description="Speed and memory benchmarks. Available: " + ", ".join(BENCHMARKS))
    bsub = p.add_subparsers(dest="benchmark", metavar="BENCHMARK")
    for name, (add_args, run, help_, desc) in BENCHMARKS.items():
        sp = bsub.add_parser(name, help=help_, description=desc, formatter_class=argparse.RawDescriptionHelpFormatter)
        add_args(sp)
        sp.set_defaults(func=run)

    def no_benchmark(args) -> int:
        p.print_help()
        return 2

    p.set_defaults(func=no_benchmark)


def run(args) -> int:  # the CLI contract (module-level run); dispatch happens through set_defaults
    return args.func(args)


def _main(argv: Optional[List[str]] = None) -> int:
    """The measuring subprocess (``--worker SPEC``); users run ``fmrt-sfm benchmark``."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) == 2 and argv[0] == "--worker":
        print(json.dumps(_worker(json.loads(argv[1]))))
        return 0
    print("usage: fmrt-sfm benchmark ... (this module's entry point only runs measuring workers)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(_main())
