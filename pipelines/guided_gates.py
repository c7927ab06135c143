"""Can a per-pair rule tell where the epipolar-guided second pass helps? (#14, validation only)

    python -m pipelines.guided_gates [--skip 0] [--pairs 48] [--min-overlap 0.1 --max-overlap 0.7]
        [--weights fmrt_sfm/weights/fmrt_cpu.pt] [--json F]

For each validation pair (fmrt_sfm.training.validation: the same choice as
pipelines.validation_noise; --min/--max-overlap 0.7 1.0 gives close pairs instead) this matches
with `fmrt` (one pass) and `fmrt-guided` (840 px, scale search, sub-pixel step) from the same
per-image features, records what the first pass gives the guide (matches, F inliers at the pass's
1 px, homography inliers at 1 px, the second pass's matches and F inliers), scores both with 16
RANSAC runs, and prints AUC@5/10/20 of one pass, of the second pass everywhere, and of gates that
keep the first pass where a statistic says it is already good. Gated AUCs are exact: a pair the
gate would not guide gets the one-pass result, which the guided matcher returns bit-identically
when it skips the pass.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def gate_table(recs):
    """[(rule, pairs guided, [AUC@5, @10, @20])] for the recorded pairs."""
    from fmrt_sfm.eval.metrics import pose_auc

    def auc(errs):
        a = pose_auc([e for pe in errs for e in pe], (5, 10, 20))
        return [round(100 * a[f"auc@{t}"], 1) for t in (5, 10, 20)]

    ratio = lambda r: r["inl"] / max(r["n"], 1)  # noqa: E731
    rules = [("one pass everywhere", lambda r: False), ("second pass everywhere", lambda r: True)]
    rules += [(f"second pass where F inlier share < {q}", lambda r, q=q: ratio(r) < q) for q in (0.3, 0.5, 0.7)]
    rules += [(f"second pass where F inliers < {q}", lambda r, q=q: r["inl"] < q) for q in (100, 200, 400)]
    if all("inlH" in r for r in recs):  # (logs written before it was recorded lack it)
        rules += [(f"second pass where H/F inliers < {q}", lambda r, q=q: r["inlH"] < q * max(r["inl"], 1))
                  for q in (0.5, 0.6, 0.8)]
    rules += [("keep the second pass where its F inlier share ≥ the first's",
               lambda r: r.get("inl2", 0) / max(r.get("n2", 1), 1) >= ratio(r)),
              ("keep the second pass where its F inliers ≥ 1.5× the first's", lambda r: r.get("inl2", 0) >= 1.5 * r["inl"])]
    return [(name, sum(map(f, recs)), auc([r["errs2"] if f(r) else r["errs1"] for r in recs])) for name, f in rules]


def main(argv=None) -> int:
    import numpy as np
    import pycolmap
    import torch

    import fmrt_sfm.inference.core as search  # match_views calls its epipolar_guided_pass
    from fmrt_sfm.device import tune_cpu_allocator
    from fmrt_sfm.geometry import fundamental_matrix
    from fmrt_sfm.io.atomic import write_json_atomic
    from fmrt_sfm.matchers.fmrt import FMRTMatcher
    from fmrt_sfm.training.validation import evaluate_pair, validation_pairs
    from fmrt_sfm.weights import load_model

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", type=Path, default=Path("fmrt_sfm/weights/fmrt_cpu.pt"))
    ap.add_argument("--labels", type=Path, default=Path("data/labels/train_multiview"))
    ap.add_argument("--images", type=Path, default=Path("../shared/data/train_multiview"))
    ap.add_argument("--skip", type=int, default=0)
    ap.add_argument("--pairs", type=int, default=48)
    ap.add_argument("--min-overlap", type=float, default=0.1)
    ap.add_argument("--max-overlap", type=float, default=0.7)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    if not a.weights.is_file():
        print(f"error: {a.weights}: no such weight file", file=sys.stderr)
        return 2
    tune_cpu_allocator()
    torch.set_num_threads(a.threads)
    pairs = validation_pairs(a.labels, a.images, num_pairs=a.skip + a.pairs, min_overlap=a.min_overlap,
                             max_overlap=a.max_overlap)[a.skip:]
    if not pairs:
        print(f"error: {a.labels}: no validation pairs with these options", file=sys.stderr)
        return 2
    model = load_model(a.weights).eval()
    base = {"preprocessing": {"resize_max": 840}, "scale_search": True, "subpixel": "photometric"}
    one = FMRTMatcher.from_model(model, dict(base, guided_matching=None))
    guided = FMRTMatcher.from_model(model, dict(base, guided_matching="epipolar"))
    stats = {}
    second_pass = search.epipolar_guided_pass

    def recording(model, xa, xb, coarse, first, band=12.0, max_error=1.0, min_inliers=15):
        k0, k1 = first["keypoints0"].double().cpu().numpy(), first["keypoints1"].double().cpu().numpy()
        est = fundamental_matrix(k0, k1, max_error)
        o = pycolmap.RANSACOptions()
        o.max_error, o.random_seed, o.confidence, o.max_num_trials = max_error, 0, 0.9999, 10000
        h = pycolmap.estimate_homography_matrix(k0, k1, o) if len(k0) >= 4 else None
        stats.update(n=len(k0), inl=est[1] if est else 0, inlH=int(h["num_inliers"]) if h else 0)
        r = second_pass(model, xa, xb, coarse, first, band, max_error, min_inliers)
        if r is not None:
            e2 = fundamental_matrix(r["keypoints0"].double().cpu().numpy(), r["keypoints1"].double().cpu().numpy(),
                                    max_error)
            stats.update(n2=int(r["keypoints0"].shape[0]), inl2=e2[1] if e2 else 0)
        return r

    search.epipolar_guided_pass = recording
    recs, t = [], time.perf_counter()
    try:
        with torch.inference_mode():
            for i, p in enumerate(pairs):
                im0, im1 = p.images(False)
                f0, f1 = one.extract(one.prepare(im0)), one.extract(one.prepare(im1))
                r1 = one.match(f0, f1)
                stats.clear()
                stats.update(n=len(r1["keypoints0"]), inl=0, inlH=0)  # a pair with no first-pass match
                r2 = guided.match(f0, f1)
                e1 = evaluate_pair(r1["keypoints0"], r1["keypoints1"], p, ransac_runs=16)
                e2 = evaluate_pair(r2["keypoints0"], r2["keypoints1"], p, ransac_runs=16)
                recs.append({"pair": p.name, **stats, "errs1": [round(e, 3) for e in e1["errs"]],
                             "errs2": [round(e, 3) for e in e2["errs"]]})
                print(f"{i + 1}/{len(pairs)} {p.name[:48]:48s} {stats}  median error {np.median(e1['errs']):.2f}° → "
                      f"{np.median(e2['errs']):.2f}°  {time.perf_counter() - t:.0f} s", flush=True)
                if a.json:
                    write_json_atomic(a.json, {"pairs": recs})
    finally:
        search.epipolar_guided_pass = second_pass
    rows = gate_table(recs)
    print(f"\n{len(recs)} pairs, 16 RANSAC runs each: AUC@5 / 10 / 20")
    for name, n, auc in rows:
        print(f"{name:62s} {n:3d} guided  {auc[0]:5.1f} / {auc[1]:5.1f} / {auc[2]:5.1f}")
    if a.json:
        write_json_atomic(a.json, {"pairs": recs, "gates": [{"rule": r, "guided": n, "auc@5/10/20": v} for r, n, v in rows]})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
