"""How much of a real-validation score is noise? (#14: choosing checkpoints on 48 pairs)

    python -m pipelines.validation_noise --weights fmrt_sfm/weights/fmrt_cpu.pt runs/X/best_fmrt_cpu.pt \\
        [--perturb 3] [--ransac-runs 16] [--resize 840] [--json F]

Scores each weight file on the real validation pairs (fmrt_sfm.training.validation; 840 px and
no scale search by default, as configs/train_cpu_real_pool.json validates) with --ransac-runs pose estimates per pair on
permuted matches, and prints AUC@10 from the first run alone (the single-run protocol), from
runs 1–8 and 9–16 (two independent 8-run estimates) and from all runs. --perturb N also scores
N copies of the first file with every weight multiplied by 1 + N(0, 10⁻³) (about fp16's
rounding): a score that moves under such a change cannot rank two checkpoints. --skip N drops
the first N pairs of the choice: with --skip 48 (the pairs training validates on) the rest are
validation pairs no checkpoint choice has looked at, a second opinion on a small lead. They
come mostly from the scene with most pairs (Herz-Jesu P25), so the check is fresh, not balanced.
--subpixel photometric, --scale-search and --guided epipolar score through those steps of the
shipped `fmrt` conf.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    from fmrt_sfm.io.atomic import write_json_atomic
    import torch

    from fmrt_sfm.device import tune_cpu_allocator
    from fmrt_sfm.eval.metrics import pose_auc
    from fmrt_sfm.training.validation import fmrt_match_fn, validate_real, validation_pairs
    from fmrt_sfm.weights import load_model

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", type=Path, nargs="+", required=True)
    ap.add_argument("--labels", type=Path, default=Path("data/labels/train_multiview"))
    ap.add_argument("--images", type=Path, default=Path("../shared/data/train_multiview"))
    ap.add_argument("--pairs", type=int, default=48)
    ap.add_argument("--skip", type=int, default=0,
                    help="drop the first N pairs of the choice (48: those that chose checkpoints)")
    ap.add_argument("--split", choices=["val", "train"], default="val",
                    help="train: pairs of the training scenes, to tell memorising them from a worse fit")
    ap.add_argument("--resize", type=int, default=840)
    ap.add_argument("--ransac-runs", type=int, default=16)
    ap.add_argument("--perturb", type=int, default=0, help="perturbed copies of the first weight file")
    ap.add_argument("--subpixel", choices=["photometric"], default=None,
                    help="score through the shipped conf's sub-pixel step (default: the network alone)")
    ap.add_argument("--scale-search", action="store_true", help="score with the shipped conf's scale search")
    ap.add_argument("--guided", default=None, metavar="JSON",
                    help="score with the epipolar-guided second pass: 'epipolar' (the shipped conf's) or a JSON "
                         "dict of band / max_error / min_inliers")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    if a.skip < 0:
        print(f"error: --skip {a.skip}: must be ≥ 0", file=sys.stderr)
        return 2
    for w in a.weights:
        if not w.is_file():
            print(f"error: {w}: no such weight file", file=sys.stderr)
            return 2
    from fmrt_sfm.inference.guided import guide_options

    guided = a.guided
    try:
        if guided is not None and guided != "epipolar":
            guided = json.loads(guided)
        guide_options(guided)
    except ValueError as e:  # json.JSONDecodeError is a ValueError
        print(f"error: --guided {a.guided!r}: {e}", file=sys.stderr)
        return 2
    tune_cpu_allocator()
    torch.set_num_threads(a.threads)
    pairs = validation_pairs(a.labels, a.images, num_pairs=a.skip + a.pairs, split=a.split)[a.skip:]
    if not pairs:
        print(f"error: {a.labels}: no {a.split} pairs left after skipping {a.skip}", file=sys.stderr)
        return 2
    cands = [(str(w), w, 0) for w in a.weights] + [(f"{a.weights[0]} perturbed {s}", a.weights[0], s)
                                                     for s in range(1, a.perturb + 1)]
    n = a.ransac_runs
    print(f"{len(pairs)} pairs, {n} RANSAC runs each; AUC@10 from run 1 | runs 1-8 | runs 9-16 | all")
    rows = []
    for name, path, seed in cands:
        model = load_model(path).eval()
        if seed:
            g = torch.Generator().manual_seed(seed)
            with torch.no_grad():
                for p in model.parameters():
                    p.mul_(1 + 1e-3 * torch.randn(p.shape, generator=g))
        t = time.perf_counter()
        with torch.inference_mode():
            s, recs = validate_real(fmrt_match_fn(model, a.resize, a.scale_search, a.subpixel, guided), pairs,
                                    ransac_runs=n)
        errs = [[round(e, 4) for e in r["errs"]] for r in recs]

        def auc(sl):
            v = [e for pe in errs for e in pe[sl]]
            return 100 * pose_auc(v, (10,))["auc@10"] if v else float("nan")

        row = {"weights": name, "seed": seed, "auc@10_run1": auc(slice(0, 1)), "auc@10_runs1-8": auc(slice(0, 8)),
               "auc@10_runs9-16": auc(slice(8, 16)), "auc@10_all": s["real_auc@10"], "auc@5_all": s["real_auc@5"],
               "epi@1px": s["real_epi@1px"], "ransac_runs": n, "subpixel": a.subpixel,
               "scale_search": a.scale_search, "guided_matching": guided, "seconds": time.perf_counter() - t,
               "pairs": [r["pair"] for r in recs], "errs": errs}
        rows.append(row)
        print(f"{name:48s} {row['auc@10_run1']:5.1f} | {row['auc@10_runs1-8']:5.1f} | {row['auc@10_runs9-16']:5.1f}"
              f" | {row['auc@10_all']:5.1f}   epi@1px {row['epi@1px']:.3f}  {row['seconds']:.0f} s", flush=True)
        if a.json:
            write_json_atomic(a.json, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
