"""Choose the shipped matcher's inference settings on the validation pairs (issue #14).

    python -m pipelines.inference_sweep --labels LABELS --images ../shared/data/train_multiview \
        [--thresholds 0.1,0.2,0.3] [--resizes 640,840] [--subpixels photometric,none] [--skip N]
        [--weights W.pt] [--json OUT.json]
    python -m pipelines.inference_sweep --labels LABELS --images ... --turn-check [--resizes 840]

Every (ρ = ``match_threshold``, ``resize_max``) cell runs the ``fmrt`` matcher plugin with that
conf on the same validation pairs (fmrt_sfm.training.validation: the 5 validation scenes of the
declared split, never the test sets) and prints pose AUC, epipolar precision against the SfM
labels, matches per pair and seconds per pair (``--subpixels``: with and without the sub-pixel
step; ``--skip 48``: the validation pairs after the 48 that training chooses on). ``--turn-check`` instead measures the
``rotation_search`` choice: image 1 of every validation pair is turned by 0–3 quarter turns and
the share of pairs whose chosen turn undoes it is printed. Settings are chosen here only; the README's test
tables are then re-run with the chosen ones.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch


def fmrt_fn(threshold: float, resize: int, weights=None, rotation_search: bool = False, turn: int = 0,
            scale_search: bool = False, precision: str = "fp32", subpixel="photometric"):
    from fmrt_sfm.inference.search import unturn_points
    from fmrt_sfm.matchers.registry import conf_for, load_matcher

    conf = conf_for("fmrt", weights=weights, resize=resize, precision=precision)
    conf["model"]["match_threshold"] = threshold
    conf["model"]["rotation_search"] = rotation_search
    conf["model"]["scale_search"] = scale_search
    conf["model"]["subpixel"] = subpixel
    m = load_matcher(conf)

    def match(im0, im1):
        import numpy as np

        turned = np.ascontiguousarray(np.rot90(im1, turn)) if turn else im1
        with torch.inference_mode():
            r = m.match(m.extract(m.prepare(im0)), m.extract(m.prepare(turned)))
        k1 = unturn_points(torch.from_numpy(r["keypoints1"]), turn, im1.shape[:2]).numpy()
        return r["keypoints0"], k1

    return match


def turn_check(pairs, resize: int, weights=None, ratios=(1.0, 0.9, 0.8), both_ways: bool = False) -> dict:
    """Trunk match counts (:func:`turn_scores`, for several ratio-test thresholds; 1.0 = plain
    mutual NN; ``both_ways``: the two-sided ratio test of the scale search) of every validation
    pair with image 1 turned by 0–3 quarter turns, and the share of choices that undo the turn for
    each (ratio, upright margin) rule."""
    import numpy as np

    from fmrt_sfm.inference.search import pick_turn, rotation_descriptors, turn_scores
    from fmrt_sfm.matchers.registry import conf_for, load_matcher

    m = load_matcher(conf_for("fmrt", weights=weights, resize=resize))
    counts = []  # pair × turn given × ratio × turn tried
    with torch.inference_mode():
        for p in pairs:
            im0, im1 = p.images(True)
            x0 = m.prepare(im0)
            f0 = rotation_descriptors(m.model, x0.image, x0.mask)
            per = []
            for k in range(4):
                x1 = m.prepare(np.ascontiguousarray(np.rot90(im1, k)))
                f1 = rotation_descriptors(m.model, x1.image, x1.mask)
                per.append([turn_scores(f0, f1, r, both_ways=both_ways) for r in ratios])
            counts.append(per)
    c = np.asarray(counts, dtype=float)
    rules = {}
    for ri, r in enumerate(ratios):
        for margin in (1.0, 1.25, 1.5):
            right = []
            for k in range(4):
                chosen = [pick_turn(sc, margin) for sc in c[:, k, ri]]  # per pair, over the turns tried
                right.append(float(np.mean([t == (4 - k) % 4 for t in chosen])))
            rules[f"ratio {r}, margin {margin}"] = right
    return {"ratios": list(ratios), "both_ways": both_ways, "counts": c.tolist(), "right": rules}


def main(argv=None) -> int:
    from fmrt_sfm.training.validation import validate_real, validation_pairs

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--labels", type=Path, required=True)
    ap.add_argument("--images", type=Path, required=True)
    ap.add_argument("--pairs", type=int, default=48)
    ap.add_argument("--skip", type=int, default=0, help="drop the first N pairs of the choice (--skip 48: "
                    "validation pairs that training never chose on, as pipelines.validation_noise)")
    ap.add_argument("--thresholds", default="0.1,0.2,0.3")
    ap.add_argument("--resizes", default="640,840")
    ap.add_argument("--weights", type=Path, help="weight file (default: the shipped weights)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rotation-search", action="store_true", help="match with the fmrt-rot conf's search")
    ap.add_argument("--scale-search", action="store_true", help="also search scale (the fmrt-rs conf with "
                    "--rotation-search)")
    ap.add_argument("--turn", type=int, default=0, help="turn image 1 of every pair by this many quarter turns "
                    "(counter-clockwise) before matching; scored in the unturned image")
    ap.add_argument("--turn-check", action="store_true", help="measure rotation_search's choice instead")
    ap.add_argument("--both-ways", action="store_true", help="--turn-check with the two-sided ratio test "
                    "(the scale search's count)")
    ap.add_argument("--precisions", default="fp32", help="comma-separated fmrt conf precisions (fp32, bf16)")
    ap.add_argument("--subpixels", default="photometric", help="comma-separated fmrt conf subpixel steps "
                    "(photometric, none)")
    ap.add_argument("--ransac-runs", type=int, default=16, help="pose estimates per pair on permuted matches, "
                    "AUC over all (docs/training.md, 'A smoother validation'; 1: the single-run protocol of "
                    "the logs before it)")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    if a.skip < 0:
        ap.error(f"--skip {a.skip}: must be ≥ 0")
    from fmrt_sfm.inference.subpixel import STEPS

    subpixels = [None if v.strip() == "none" else v.strip() for v in a.subpixels.split(",")]
    bad = [v for v in subpixels if v not in STEPS]
    if bad:
        ap.error(f"--subpixels: unknown step {bad[0]!r} (known: photometric, none)")
    torch.set_num_threads(a.threads)
    pairs = validation_pairs(a.labels, a.images, num_pairs=a.skip + a.pairs)[a.skip:]
    if not pairs:
        ap.error(f"{a.labels}: no validation pairs left after skipping {a.skip}")
    print(f"{len(pairs)} validation pairs from {len({p.labels.scene for p in pairs})} scenes")
    if a.turn_check and a.precisions != "fp32":
        ap.error("--precisions applies to the sweep, not to --turn-check")
    if a.turn_check:
        for resize in [int(r) for r in a.resizes.split(",")]:
            r = turn_check(pairs, resize, a.weights, both_ways=a.both_ways)
            print(f"resize {resize}: share of pairs whose chosen turn undoes image 1's turn of 0/90/180/270°")
            for rule, right in r["right"].items():
                print(f"  {rule:24s} " + " ".join(f"{v:.2f}" for v in right), flush=True)
            if a.json:
                a.json.write_text(json.dumps(r) + "\n")
        return 0
    print(f"{'rho':>5s} {'resize':>6s}  AUC@5  AUC@10 AUC@20  epi@1px epi@3px matches s/pair precision subpixel")
    rows = []
    for resize in [int(r) for r in a.resizes.split(",")]:
        for thr, prec, sub in [(float(t), p.strip(), v) for t in a.thresholds.split(",")
                               for p in a.precisions.split(",") for v in subpixels]:
            t0 = time.perf_counter()
            s, _ = validate_real(fmrt_fn(thr, resize, a.weights, a.rotation_search, a.turn, a.scale_search, prec, sub),
                                 pairs, ransac_runs=a.ransac_runs)
            s.update(match_threshold=thr, resize_max=resize, rotation_search=a.rotation_search, turn=a.turn,
                     scale_search=a.scale_search, precision=prec, subpixel=sub, skip=a.skip,
                     wall_s=time.perf_counter() - t0)
            rows.append(s)
            print(f"{thr:5.2f} {resize:6d}  {s['real_auc@5']:5.1f}  {s['real_auc@10']:5.1f}  {s['real_auc@20']:5.1f}"
                  f"  {s['real_epi@1px']:7.2f} {s['real_epi@3px']:7.2f} {s['real_matches_per_pair']:7.0f}"
                  f" {s['real_s_per_pair']:6.2f} {prec:>9s} {sub or 'none'}", flush=True)
            if a.json:  # rewritten after every cell, so an interrupted sweep keeps what it measured
                a.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
