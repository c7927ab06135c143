"""Localization benchmark: both reference kinds, every available matcher, one run.

1. **InLoc mode, rendered DUC1/DUC2** (``fmrt-sfm datasets generate inloc``, seed 1, the default
   photo pool, 640×480 cutouts and queries, 2 scans × 12 cutouts per floor, 6 queries + 1
   deliberately unmatchable query per floor, exact GT): ``localize --inloc`` with the shipped
   ranked co-visibility retrieval (top ≤ 20 cutouts, the stand-in for NetVLAD), pooled PnP at
   48 px per 4032 px of query longer side, InLoc's query camera. Accuracy per floor at (0.25 m, 10°),
   (0.5 m, 10°), (1.0 m, 10°).
2. **SfM-model mode, Sceaux leave-out** (pipelines/localize_sceaux.py): a model from 9 real views
   built with the same matcher, the 2 left-out views localized, errors after similarity alignment
   to the reference poses.
3. **7-Scenes stairs** (pipelines/localize_7scenes.py): the 6 query frames against the 6 mapping
   frames, A. SfM model triangulated into the GT poses, B. RGB-D database; metric thresholds.

Matchers: sift, fmrt (when the shipped weights or --weights exist; at --fmrt-resize, default 640 —
the images are 640 px) and disk+lightglue (when its package and weights are installed).

    python -m pipelines.localize_benchmark [--matchers sift fmrt disk+lightglue] [--out outputs/localize_benchmark]

Prints the tables per matcher and a summary; writes OUT/benchmark.json.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

from pipelines import localize_7scenes, localize_sceaux

REPO = Path(__file__).resolve().parents[1]
INLOC_SEED = 1


def available_matchers(weights: Optional[str]) -> List[str]:
    from fmrt_sfm import logger
    from fmrt_sfm.errors import UserError
    from fmrt_sfm.matchers.registry import load_matcher
    from fmrt_sfm.weights import DEFAULT_WEIGHTS

    out = ["sift"]
    if weights or DEFAULT_WEIGHTS.is_file():
        out.append("fmrt")
    else:
        logger.warning("fmrt skipped: no weights at %s (pass --weights)", DEFAULT_WEIGHTS)
    try:
        load_matcher("disk+lightglue")
        out.append("disk+lightglue")
    except UserError as e:
        logger.warning("disk+lightglue skipped: %s", e)
    return out


def run_inloc(matcher: str, out: Path, resize: Optional[int], weights: Optional[str]) -> Dict[str, Any]:
    from fmrt_sfm.localize import LocalizeOptions, evaluate_files, format_accuracy_table, localize_inloc
    from fmrt_sfm.synthetic.generate import generate_inloc

    root = out / "inloc_rendered"
    if not (root / "synthetic.json").is_file():
        generate_inloc(root, seed=INLOC_SEED, queries=6, unmatchable=1, xyz_dtype="single")
    tag = matcher.replace("+", "-")
    res = localize_inloc(root, out / f"inloc-{tag}", LocalizeOptions(matcher=matcher, resize=resize, weights=weights,
                                                                    pairs=str(root / "pairs-query-covis20.txt")),
                         overwrite=True)
    rep = evaluate_files(res.poses_path, root / "query" / "gt_poses.txt") if res.poses else None
    unm = set((root / "query" / "unmatchable.txt").read_text().split())
    return {"summary": res.summary, "accuracy": rep.to_dict() if rep else None,
            "table": format_accuracy_table(rep) if rep else "no query localized",
            "unmatchable_reported_failed": sum(res.log["queries"][q]["status"] != "ok" for q in unm),
            "unmatchable": len(unm), "seconds": res.log["seconds"]}


def _acc(acc: Optional[Dict], split: str) -> str:
    if not acc or split not in acc["splits"]:
        return "-"
    return "/".join(f"{v:.0f}" for v in acc["splits"][split]["accuracy"])


def summary_table(results: Dict[str, Dict[str, Any]]) -> str:
    heads = ["matcher", "InLoc DUC1", "InLoc DUC2", "Sceaux pos. % / rot.", "7Sc A (SfM)", "7Sc B (RGB-D)"]
    rows = []
    for m, r in results.items():
        sc = r["sceaux"]
        if "error" in sc:
            scs = "failed"
        else:
            vals = [v for v in sc["per_query"].values() if "position_error" in v]
            scs = ", ".join(f"{v['position_error_pct_extent']:.2f}/{v['rotation_error']:.1f}°"
                            for v in vals) or "failed"
            scs += f" ({len(vals)}/{len(sc['per_query'])})"
        s7 = r["7scenes"]
        a = s7["sfm_model"].get("accuracy") if "error" not in s7["sfm_model"] else None
        rows.append([m, _acc(r["inloc"]["accuracy"], "DUC1"), _acc(r["inloc"]["accuracy"], "DUC2"), scs,
                     _acc(a, "all") if a else "no model", _acc(s7["rgbd"]["accuracy"], "all")])
    w = [max(len(h), *(len(x[i]) for x in rows)) for i, h in enumerate(heads)]
    lines = ["  ".join(h.ljust(w[i]) for i, h in enumerate(heads)), "  ".join("-" * x for x in w)]
    lines += ["  ".join(c.ljust(w[i]) for i, c in enumerate(r)) for r in rows]
    lines.append("InLoc / 7-Scenes: % of queries within (0.25 m, 10°) / (0.5 m, 10°) / (1.0 m, 10°); "
                 "Sceaux: position "
                 "error in % of the camera spread / rotation error (floor ≈ 1.1°: the reference's own offset)")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--matchers", nargs="+", help="default: every available one of sift, fmrt, disk+lightglue")
    p.add_argument("--out", type=Path, default=REPO / "outputs" / "localize_benchmark")
    p.add_argument("--fmrt-resize", type=int, default=640)
    p.add_argument("--weights", help="FMRT weight file (default: the shipped one)")
    a = p.parse_args(argv)
    from fmrt_sfm.localize import LocalizeOptions
    from fmrt_sfm.localize.run import matcher_conf
    from fmrt_sfm.sfm.reconstruct import ReconstructOptions
    from fmrt_sfm.sfm.reconstruct import matcher_conf as reconstruct_conf

    matchers = a.matchers or available_matchers(a.weights)
    a.out.mkdir(parents=True, exist_ok=True)
    results: Dict[str, Dict[str, Any]] = {}
    for m in matchers:
        fm = m.startswith("fmrt")
        resize, weights = (a.fmrt_resize, a.weights) if fm else (None, None)
        t = time.time()
        r = {"inloc": run_inloc(m, a.out, resize, weights),
             "sceaux": localize_sceaux.run(m, a.out / "sceaux", resize=resize, weights=weights),
             "7scenes": localize_7scenes.run(m, a.out / "7scenes", resize=resize, weights=weights)}
        r["seconds"] = round(time.time() - t, 1)
        # the matcher confs: queries are matched as `localize` does (no keypoint adjustment); the
        # Sceaux model and the 7-Scenes SfM model are built by `reconstruct` (its default adjustment)
        r["conf"] = {"localize": matcher_conf(LocalizeOptions(matcher=m, resize=resize, weights=weights)),
                     "reconstruct": reconstruct_conf(ReconstructOptions(matcher=m, resize=resize, weights=weights))}
        results[m] = r
        print(f"\n=== {m} ({r['seconds']} s) ===")
        print(f"InLoc rendered (unmatchable reported failed: {r['inloc']['unmatchable_reported_failed']}/"
              f"{r['inloc']['unmatchable']})\n{r['inloc']['table']}\n")
        print(localize_sceaux.format_result(r["sceaux"]) + "\n")
        print(localize_7scenes.format_result(r["7scenes"]))
        (a.out / "benchmark.json").write_text(json.dumps(results, indent=1, default=str) + "\n")
    print("\n=== summary ===")
    print(summary_table(results))


if __name__ == "__main__":
    main()
