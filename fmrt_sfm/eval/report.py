"""Reports of an evaluation run: one text table (rows = matchers), a JSON file, a PNG figure.

The figure is drawn with OpenCV only (no matplotlib dependency): the MMA / corner-accuracy curves
(homography) or the pose-recall curve whose normalised area up to 5/10/20° is the AUC (pose),
then a few match visualizations per matcher (green = correct: reprojection < 3 px or symmetric
epipolar distance < 5e-4; red = wrong).
"""
from __future__ import annotations

import math
import os
import platform
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import cv2
import numpy as np

from ..plots import _text, match_panel  # noqa: F401 (one plotting module: fmrt_sfm.plots)
from ..log import __version__
from ..io.atomic import write_json_atomic
from . import metrics as M
from .runner import EvalConfig, MatcherResult

FORMAT = "fmrt-sfm-eval/1"
# distinct, colour-blind friendly BGR colours
COLORS = [(178, 114, 0), (0, 94, 213), (115, 158, 0), (167, 121, 204), (66, 228, 240), (233, 180, 86)]


# ---------------------------------------------------------------------------------------------
# table
# ---------------------------------------------------------------------------------------------
def _f(x: Any, fmt: str) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return format(x, fmt)


def table_rows(task: str, results: Sequence[MatcherResult]) -> List[List[str]]:
    """Header + one row per matcher (AUC and precision in %, accuracies and MMA as fractions,
    matching the paper's tables). ``s/pair`` is the median matcher time per pair; ``mem MB`` the
    matcher's footprint (peak RSS during its pairs minus the RSS before it was built); ``+MB/pair``
    the largest extra RSS one pair needed on top of the loaded matcher."""
    if task == "pose":
        head = ["matcher", "AUC@5", "AUC@10", "AUC@20", "P@5e-4", "P@1e-4", "matches", "fail",
                "s/pair", "mem MB", "+MB/pair", "load s"]
        rows = [head]
        for r in results:
            s = r.summary
            rows.append([r.name, _f(100 * s.get("auc@5", 0), ".2f"), _f(100 * s.get("auc@10", 0), ".2f"),
                         _f(100 * s.get("auc@20", 0), ".2f"), _f(100 * s.get("epi_prec@5e-04", 0), ".1f"),
                         _f(100 * s.get("epi_prec@1e-04", 0), ".1f"), _f(s.get("mean_matches"), ".0f"),
                         f"{s.get('failures', 0)}/{s['num_pairs']}", _f(s.get("time_median_s"), ".3f"),
                         _f(s.get("footprint_mb"), ".0f"), _f(s.get("peak_delta_mb"), ".0f"),
                         _f(r.load_s, ".2f")])
        return rows
    head = ["matcher", "overall 1/3/5px", "illum. 1/3/5px", "viewp. 1/3/5px", "MMA@1/3/5", "matches",
            "fail", "s/pair", "mem MB", "+MB/pair", "load s"]
    rows = [head]
    for r in results:
        s = r.summary

        def acc(g):
            d = s.get(g)
            if not d:
                return "-"
            return "/".join(f"{d[f'acc@{t}px']:.2f}" for t in M.CORNER_THRESHOLDS) + f" (n={d['num_pairs']})"

        ov = s.get("overall", {})
        mma = ov.get("mma")
        mma_s = "/".join(f"{mma[t - 1]:.2f}" for t in (1, 3, 5)) if mma else "-"
        rows.append([r.name, acc("overall"), acc("illumination"), acc("viewpoint"), mma_s,
                     _f(ov.get("mean_matches"), ".0f"), f"{ov.get('failures', 0)}/{s['num_pairs']}",
                     _f(s.get("time_median_s"), ".3f"), _f(s.get("footprint_mb"), ".0f"),
                     _f(s.get("peak_delta_mb"), ".0f"), _f(r.load_s, ".2f")])
    return rows


def format_table(task: str, results: Sequence[MatcherResult], markdown: bool = False) -> str:
    rows = table_rows(task, results)
    if markdown:
        lines = ["| " + " | ".join(rows[0]) + " |", "|" + "|".join("---" for _ in rows[0]) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in rows[1:]]
        return "\n".join(lines)
    w = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    fmt = lambda r: "  ".join(c.ljust(w[i]) if i == 0 else c.rjust(w[i]) for i, c in enumerate(r))  # noqa: E731
    return "\n".join([fmt(rows[0]), "  ".join("-" * x for x in w)] + [fmt(r) for r in rows[1:]])


def print_table(task: str, results: Sequence[MatcherResult], title: str = "", markdown: bool = False) -> None:
    """Print the table to stdout (the one place the evaluation prints)."""
    if title:
        print(title)
    print(format_table(task, results, markdown=markdown))


# ---------------------------------------------------------------------------------------------
# JSON
# ---------------------------------------------------------------------------------------------
def _clean(x: Any) -> Any:
    """JSON-safe: ∞ → "inf" (strict JSON has no Infinity), numpy → python."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.floating, float)):
        x = float(x)
        if math.isnan(x):
            return None
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        return x
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    return x


def restore_inf(x: Any) -> Any:
    """Inverse of the ∞ encoding in results JSON ("inf" strings → float inf)."""
    if isinstance(x, dict):
        return {k: restore_inf(v) for k, v in x.items()}
    if isinstance(x, list):
        return [restore_inf(v) for v in x]
    if x == "inf":
        return float("inf")
    if x == "-inf":
        return float("-inf")
    return x


def environment() -> Dict[str, Any]:
    import torch

    env = {"fmrt_sfm": __version__, "python": platform.python_version(), "torch": torch.__version__,
           "opencv": cv2.__version__, "numpy": np.__version__, "machine": platform.machine(),
           "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
           "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
           "date": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    try:
        env["load_average"] = os.getloadavg()
    except OSError:
        pass
    return env


def results_dict(task: str, dataset: str, config: EvalConfig, results: Sequence[MatcherResult],
                 fingerprints: Optional[Dict[str, Any]] = None, extra: Optional[Dict[str, Any]] = None
                 ) -> Dict[str, Any]:
    d = {"format": FORMAT, "task": task, "dataset": dataset, "config": config.to_dict(),
         "environment": environment(), "matchers": {}}
    for r in results:
        d["matchers"][r.name] = {"summary": r.summary, "load_s": r.load_s, "first_call_s": r.first_call_s,
                                 "fingerprint": (fingerprints or {}).get(r.name), "records": r.records}
    if extra:
        d.update(extra)
    return _clean(d)


def write_json(path: Path, data: Dict[str, Any]) -> Path:
    """Atomic JSON write (strict JSON: no NaN/Infinity)."""
    return write_json_atomic(path, data, allow_nan=False)


# ---------------------------------------------------------------------------------------------
# figure (OpenCV)
# ---------------------------------------------------------------------------------------------
def line_plot(curves: Dict[str, Sequence[tuple]], title: str, xlabel: str, ylabel: str,
              xlim: tuple, ylim: tuple = (0.0, 1.0), size: tuple = (420, 320),
              xticks: Optional[Sequence[float]] = None, legend: str = "br") -> np.ndarray:
    """A small line chart: ``curves`` = label → [(x, y), ...]; legend top-left ("tl") or
    bottom-right ("br") inside the axes. Returns a BGR image."""
    W, H = size
    img = np.full((H, W, 3), 255, np.uint8)
    l, r, t, b = 48, 12, 26, 40
    pw, ph = W - l - r, H - t - b
    X = lambda x: l + (x - xlim[0]) / (xlim[1] - xlim[0]) * pw  # noqa: E731
    Y = lambda y: t + ph - (y - ylim[0]) / (ylim[1] - ylim[0]) * ph  # noqa: E731
    for k in range(6):
        yv = ylim[0] + k * (ylim[1] - ylim[0]) / 5
        cv2.line(img, (l, int(Y(yv))), (l + pw, int(Y(yv))), (225, 225, 225), 1)
        _text(img, f"{yv:.1f}", (4, Y(yv) + 4), 0.38)
    xticks = xticks if xticks is not None else np.linspace(xlim[0], xlim[1], 6)
    for xv in xticks:
        cv2.line(img, (int(X(xv)), t), (int(X(xv)), t + ph), (235, 235, 235), 1)
        _text(img, f"{xv:g}", (X(xv) - 6, t + ph + 14), 0.38)
    cv2.rectangle(img, (l, t), (l + pw, t + ph), (0, 0, 0), 1)
    _text(img, title, (l, 17), 0.48, thick=1)
    _text(img, xlabel, (l + pw / 2 - 4 * len(xlabel), H - 6), 0.4)
    if ylabel:
        _text(img, ylabel[:7], (2, 12), 0.36, (90, 90, 90))
    for i, (label, pts) in enumerate(curves.items()):
        c = COLORS[i % len(COLORS)]
        p = np.array([[X(x), Y(min(max(y, ylim[0]), ylim[1]))] for x, y in pts], np.float64)
        if len(p) > 1:
            cv2.polylines(img, [np.round(p).astype(np.int32)], False, c, 2, cv2.LINE_AA)
        for q in p[:: max(1, len(p) // 12)]:
            cv2.circle(img, (int(q[0]), int(q[1])), 2, c, -1, cv2.LINE_AA)
    n = len(curves)
    tw = max([cv2.getTextSize(lab, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)[0][0] for lab in curves] + [10])
    x0 = l + 6 if legend == "tl" else l + pw - tw - 12
    y0 = t + 6 if legend == "tl" else t + ph - 15 * n - 8
    if n:
        cv2.rectangle(img, (x0, y0), (x0 + tw + 6, y0 + 15 * n + 4), (255, 255, 255), -1)
        cv2.rectangle(img, (x0, y0), (x0 + tw + 6, y0 + 15 * n + 4), (200, 200, 200), 1)
    for i, label in enumerate(curves):
        _text(img, label, (x0 + 3, y0 + 14 + 15 * i), 0.4, COLORS[i % len(COLORS)], 1)
    return img


def pose_recall_curve(errors: Sequence[float], max_deg: float = 20.0, n: int = 201) -> List[tuple]:
    """Recall (share of pairs with pose error ≤ x) for x in [0, max_deg]; failures never recalled."""
    e = np.asarray(errors, np.float64)
    xs = np.linspace(0, max_deg, n)
    return [(float(x), float(np.mean(e <= x)) if len(e) else 0.0) for x in xs]


def _stack(rows: List[np.ndarray], pad: int = 6) -> np.ndarray:
    W = max(r.shape[1] for r in rows)
    out = []
    for r in rows:
        if r.shape[1] < W:
            r = np.concatenate([r, np.full((r.shape[0], W - r.shape[1], 3), 255, np.uint8)], 1)
        out += [r, np.full((pad, W, 3), 255, np.uint8)]
    return np.concatenate(out[:-1], 0)


def figure(task: str, results: Sequence[MatcherResult], title: str = "", max_pairs: int = 2) -> np.ndarray:
    """The whole PNG as a BGR array: curves on top, match visualizations below."""
    plots = []
    if task == "pose":
        curves = {}
        for r in results:
            s = r.summary
            lab = f"{r.name} AUC {100 * s.get('auc@5', 0):.1f}/{100 * s.get('auc@10', 0):.1f}/{100 * s.get('auc@20', 0):.1f}"
            curves[lab] = pose_recall_curve([x["pose_err"] for x in r.records])
        plots.append(line_plot(curves, "pose recall (AUC = area up to 5/10/20 deg)", "max(R, t) error [deg]",
                               "recall", (0, 20), size=(560, 320), xticks=[0, 5, 10, 15, 20], legend="tl"))
    else:
        for g in ("overall", "illumination", "viewpoint"):
            if not any(g in r.summary for r in results):
                continue
            curves = {r.name: list(zip(M.MMA_THRESHOLDS, r.summary[g]["mma"])) for r in results if g in r.summary}
            n = next(r.summary[g]["num_pairs"] for r in results if g in r.summary)
            plots.append(line_plot(curves, f"MMA {g} (n={n})", "threshold [px]", "MMA", (1, 10),
                                   xticks=list(range(1, 11))))
        curves = {}
        for r in results:
            e = np.asarray([x["corner_err"] for x in r.records], np.float64)
            curves[r.name] = [(t, float(np.mean(e < t))) for t in np.linspace(0.5, 10, 39)]
        plots.append(line_plot(curves, "homography: share of pairs with corner error < x", "x [px]", "", (0, 10),
                               xticks=list(range(0, 11, 2))))
    top = np.concatenate(plots, 1) if plots else np.full((10, 10, 3), 255, np.uint8)
    rows = []
    if title:
        hdr = np.full((28, top.shape[1], 3), 255, np.uint8)
        _text(hdr, title, (6, 20), 0.55, thick=1)
        rows.append(hdr)
    rows.append(top)
    rule = "epipolar < 5e-4" if task == "pose" else "reprojection < 3 px"
    for r in results:
        panels = [match_panel(item, r.name, correct_rule=rule) for item in r.matches[:max_pairs]]
        if panels:
            rows.append(_hstack(panels))
    return _stack(rows)


def _hstack(panels: List[np.ndarray], pad: int = 10) -> np.ndarray:
    H = max(p.shape[0] for p in panels)
    out = []
    for p in panels:
        if p.shape[0] < H:
            p = np.concatenate([p, np.full((H - p.shape[0], p.shape[1], 3), 255, np.uint8)], 0)
        out += [p, np.full((H, pad, 3), 255, np.uint8)]
    return np.concatenate(out[:-1], 1)


def write_png(path: Path, task: str, results: Sequence[MatcherResult], title: str = "") -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img = figure(task, results, title)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"{path}: could not write PNG")
    return path
