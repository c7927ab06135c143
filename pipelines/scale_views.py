"""Which scale view should the `fmrt` matcher keep? (#14: scale robustness; validation only)

    python -m pipelines.scale_views [--weights W.pt] [--resize 840] [--pairs 48] \\
        [--ransac-runs 16] [--json F] [--npz F]
    python -m pipelines.scale_views --from-json F [--npz F] [--json OUT]   # re-score, no network

On every real validation pair (fmrt_sfm.training.validation: the 5 validation scenes of the
declared split, never the test sets) the network runs on all five scale views of the scale
search — the pair as given, image 0 shrunk by 1/√2 or 1/2, image 0 enlarged by √2 or 2 (image 1
shrunk, docs/design.md "Scale search") — and each view's matches are scored: pose error over
--ransac-runs RANSAC runs against the SfM labels, the share of coarse cells matched (the shipped
judge), the trunk's score (the shipped proposal) and the inliers of a fundamental matrix fitted
to the matches without intrinsics (a judge that needs no labels, as at inference). Then every
selection rule below is applied to the same per-view results, and a table of pose AUCs and
network runs per pair is printed:

- ``as given``: no scale search;
- ``shipped``: the trunk proposes one rescaled view (margin 1.3), the larger share decides;
- ``… + ½ toward trunk``: the shipped candidates plus the ½-scale view (image 0 shrunk by 1/2 or
  enlarged by 2) whose trunk score is the higher of the two;
- ``share, all 5``: every view, the larger share decides;
- ``F inliers @t px``: the shipped candidates, those plus the ½-scale view in the direction
  the trunk prefers, or every view: the most F inliers decide (or the most per coarse cell);
- ``oracle``: the view with the lowest median pose error over the RANSAC runs, which no judge
  can know (close to, not exactly, the best any per-pair choice could score).

The per-view matches go to --npz, so that new rules can be scored without the network.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

VIEWS = [(0, 0, 0), (0, 1, 0), (0, 2, 0), (0, 0, 1), (0, 0, 2)]
F_THRESHOLDS = (1.0, 2.0)  # px at the stored images' resolution (≤ 1024 px)


def f_inliers(k0: np.ndarray, k1: np.ndarray, thresh: float) -> int:
    """Inliers of a fundamental matrix fitted by pycolmap's LO-RANSAC (seed 0; no intrinsics)."""
    import pycolmap

    if len(k0) < 8:
        return 0
    opts = pycolmap.RANSACOptions()
    opts.max_error, opts.random_seed = float(thresh), 0
    r = pycolmap.estimate_fundamental_matrix(k0.astype(np.float64), k1.astype(np.float64), opts)
    return 0 if r is None else int(r["num_inliers"])


def run_views(matcher, pair, ransac_runs: int) -> list:
    """Per view: matches in stored-image pixels and their scores (see the module's docstring)."""
    import torch

    from fmrt_sfm.inference import match_views
    from fmrt_sfm.inference.search import SEARCH_SCALES, view_scores
    from fmrt_sfm.training.validation import evaluate_pair

    im0, im1 = pair.images(True)
    f0, f1 = matcher.extract(matcher.prepare(im0)), matcher.extract(matcher.prepare(im1))
    trunk = view_scores(f0, f1)
    h0, w0 = int(f0["mask"][0].any(1).sum()), int(f0["mask"][0].any(0).sum())  # valid 1/8 cells of image 0
    out = []
    for v in VIEWS:
        with torch.inference_mode():
            res, fac = match_views(matcher.model, f0, f1, (f0["image"], f0["mask"]), (f1["image"], f1["mask"]),
                                   [v], matcher.conf["max_num_matches"])
        f = SEARCH_SCALES[v[1]] if v[1] else 1.0 / SEARCH_SCALES[v[2]] if v[2] else 1.0
        # image 0's valid cells in this view, as search.rescaled sizes it (sides rounded to whole cells)
        n0 = max(1, round(h0 * f)) * max(1, round(w0 * f)) if f != 1.0 else int(f0["mask_c"].sum())
        cells = min(n0, int(f1["mask_c"].sum()))
        r = matcher.inference.finish(res, fac, f0, f1)
        k0, k1 = (np.zeros((0, 2), np.float32),) * 2 if r is None else (r["keypoints0"].numpy(), r["keypoints1"].numpy())
        raw = 0 if res is None else int(res["keypoints0"].shape[0])
        rec = evaluate_pair(k0, k1, pair, ransac_runs=ransac_runs)
        out.append({"view": list(v), "matches": len(k0), "cells": cells, "share": raw / max(cells, 1), "trunk": trunk[v],
                    "errs": rec["errs"], **{f"F@{t:g}": f_inliers(k0, k1, t) for t in F_THRESHOLDS},
                    "k0": k0, "k1": k1})
    return out


def shipped_candidates(rec: list, margin: float = 1.3) -> list:
    """Indices of the views the shipped rule runs (search.candidate_views, no turns), from the
    trunk scores stored per view."""
    from fmrt_sfm.inference.search import candidates_from_scores

    views = [tuple(r["view"]) for r in rec]
    return [views.index(v) for v in candidates_from_scores({v: r["trunk"] for v, r in zip(views, rec)}, 1, margin)]


def toward_trunk(rec: list) -> int:
    """Index of the ½-scale view in the direction the trunk prefers (image 0 shrunk or enlarged)."""
    return 2 if rec[2]["trunk"] >= rec[4]["trunk"] else 4


def rules(rec: list) -> dict:
    """{rule: index of the kept view} for one pair's per-view records."""
    first = lambda cands, key: max(cands, key=lambda i: (key(rec[i]), -i))  # noqa: E731  ties: the earlier view
    cand = shipped_candidates(rec)
    plus = sorted(set(cand) | {toward_trunk(rec)})
    every = list(range(len(rec)))
    out = {"as given": 0, "shipped": first(cand, lambda r: r["share"]),
           "share, shipped + ½ toward trunk": first(plus, lambda r: r["share"]),
           "share, all 5": first(every, lambda r: r["share"])}
    for t in F_THRESHOLDS:
        key = lambda r, t=t: r[f"F@{t:g}"]  # noqa: E731
        out[f"F inliers @{t:g} px, shipped candidates"] = first(cand, key)
        out[f"F inliers @{t:g} px, shipped + ½ toward trunk"] = first(plus, key)
        out[f"F inliers @{t:g} px, all 5"] = first(every, key)
        out[f"F inliers / cells @{t:g} px, all 5"] = first(every, lambda r, t=t: r[f"F@{t:g}"] / max(r["cells"], 1))
    out["oracle: lowest median error"] = min(every, key=lambda i: (np.median(rec[i]["errs"]), i))
    return out


def views_run(name: str, rec: list) -> int:
    """Network runs per pair that a rule needs."""
    if name == "as given":
        return 1
    if "toward trunk" in name:
        return len(set(shipped_candidates(rec)) | {toward_trunk(rec)})
    return len(shipped_candidates(rec)) if "shipped" in name else len(rec)


def table(per_pair: list) -> dict:
    """{rule: AUCs over every RANSAC run of the kept views, views run per pair, pairs rescaled}."""
    from fmrt_sfm.eval.metrics import pose_auc

    kept = [rules(r) for r in per_pair]
    out = {}
    for name in kept[0]:
        auc = pose_auc([e for r, k in zip(per_pair, kept) for e in r[k[name]]["errs"]], (5, 10, 20))
        out[name] = {"auc@5": 100 * auc["auc@5"], "auc@10": 100 * auc["auc@10"], "auc@20": 100 * auc["auc@20"],
                     "views_per_pair": float(np.mean([views_run(name, r) for r in per_pair])),
                     "pairs_rescaled": int(sum(k[name] != 0 for k in kept))}
    return out


def print_table(tab: dict, head: str) -> None:
    print(head)
    print(f"{'rule':46s} {'AUC@5':>6s} {'AUC@10':>6s} {'AUC@20':>6s} {'views run':>9s} {'pairs rescaled':>14s}")
    for name, r in tab.items():
        print(f"{name:46s} {r['auc@5']:6.1f} {r['auc@10']:6.1f} {r['auc@20']:6.1f} "
              f"{r['views_per_pair']:9.2f} {r['pairs_rescaled']:14d}")


def main(argv=None) -> int:
    import torch

    from fmrt_sfm.device import tune_cpu_allocator
    from fmrt_sfm.matchers.fmrt import FMRTMatcher
    from fmrt_sfm.training.validation import validation_pairs
    from fmrt_sfm.weights import load_model

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", type=Path, default=None, help="weight file (default: the shipped weights)")
    ap.add_argument("--labels", type=Path, default=Path("data/labels/train_multiview"))
    ap.add_argument("--images", type=Path, default=Path("../shared/data/train_multiview"))
    ap.add_argument("--pairs", type=int, default=48)
    ap.add_argument("--resize", type=int, default=840)
    ap.add_argument("--ransac-runs", type=int, default=16)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--npz", type=Path, help="also write every view's matches here (with --from-json: read "
                    "them, and count the F inliers again)")
    ap.add_argument("--from-json", type=Path, help="re-score the rules on a --json file of an earlier run (no network)")
    a = ap.parse_args(argv)
    if a.from_json is not None:
        d = json.loads(a.from_json.read_text())
        if a.npz is not None:  # the F inliers again, from the stored matches, with this f_inliers
            z = np.load(a.npz)
            for i, r in enumerate(d["per_pair"]):
                for j, view in enumerate(r):
                    view.update({f"F@{t:g}": f_inliers(z[f"{i}_{j}_k0"], z[f"{i}_{j}_k1"], t) for t in F_THRESHOLDS})
        d["table"], d["kept"] = table(d["per_pair"]), [rules(r) for r in d["per_pair"]]
        print_table(d["table"], f"{a.from_json}: {len(d['pairs'])} validation pairs, {d['resize']} px, "
                    f"{d['ransac_runs']} RANSAC runs per pair and view")
        if a.json:
            a.json.write_text(json.dumps(d, indent=1))
        return 0
    if a.weights is not None and not a.weights.is_file():
        print(f"error: {a.weights}: no such weight file", file=sys.stderr)
        return 2
    tune_cpu_allocator()
    torch.set_num_threads(a.threads)
    conf = {"preprocessing": {"resize_max": a.resize}, "scale_search": True}
    if a.weights is None:
        matcher = FMRTMatcher(conf)
    else:
        matcher = FMRTMatcher.from_model(load_model(a.weights).eval(), conf)
    pairs = validation_pairs(a.labels, a.images, num_pairs=a.pairs)
    t0 = time.perf_counter()
    per_pair = []
    for i, p in enumerate(pairs):
        per_pair.append(run_views(matcher, p, a.ransac_runs))
        print(f"\r{i + 1}/{len(pairs)} pairs, {time.perf_counter() - t0:.0f} s", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    tab = table(per_pair)
    print_table(tab, f"{len(pairs)} validation pairs, {a.resize} px, {a.ransac_runs} RANSAC runs per pair and view")
    if a.json:
        strip = [[{k: v for k, v in view.items() if k not in ("k0", "k1")} for view in r] for r in per_pair]
        a.json.write_text(json.dumps({"weights": str(a.weights or "shipped"), "resize": a.resize,
                                      "ransac_runs": a.ransac_runs, "views": VIEWS, "table": tab,
                                      "pairs": [p.name for p in pairs], "per_pair": strip,
                                      "kept": [rules(r) for r in per_pair]}, indent=1))
    if a.npz:
        np.savez_compressed(a.npz, **{f"{i}_{j}_{k}": view[k] for i, r in enumerate(per_pair)
                                      for j, view in enumerate(r) for k in ("k0", "k1")})
    return 0


if __name__ == "__main__":
    sys.exit(main())
