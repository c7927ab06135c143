"""Does a reconstruction agree with reference cameras? (#14: "registered" is not "right")

    python -m pipelines.model_agreement --model OUT/model --reference REF/model \\
        [--database OUT/database.db] [--json F]

Prints the pose AUC@5/10/20 of the model's relative poses over all pairs of reference images
(sign-free max(rotation, translation) error, an unregistered image's pairs count as failures), each
image's median error to the others, and with --database every verified pair's own two-view
error against the reference — the pairs whose wrong geometry reached the mapper. The reference
is ground truth where a scene has it; for the demo, which has none, the model another matcher
built (README: SIFT's and DISK+LightGlue's demo models agree at AUC@10 97).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    from fmrt_sfm.eval.model_agreement import camera_agreement, verified_pair_errors

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, required=True, help="COLMAP model folder to score")
    ap.add_argument("--reference", type=Path, required=True, help="COLMAP model folder with the reference cameras")
    ap.add_argument("--database", type=Path, help="the model's database.db: also check each verified pair")
    ap.add_argument("--bad", type=float, default=10.0, help="error (deg) above which a pair counts as wrong")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    for p in (a.model, a.reference):
        if not (p / "images.bin").is_file() and not (p / "images.txt").is_file():
            print(f"error: {p} is not a COLMAP model folder (no images.bin / images.txt)", file=sys.stderr)
            return 2
    res = camera_agreement(a.model, a.reference)
    print(f"{a.model}: {res['registered']}/{res['images']} reference images registered; "
          f"AUC@5/10/20 {res['auc@5']:.1f} / {res['auc@10']:.1f} / {res['auc@20']:.1f} against {a.reference}")
    print("median error to the other images (deg): " +
          "  ".join(f"{n}:{e:.1f}" if e != float("inf") else f"{n}:unreg." for n, e in res["per_image"].items()))
    if a.database:
        pairs = verified_pair_errors(a.database, a.reference)
        bad = [p for p in pairs if p["error"] > a.bad]
        print(f"verified pairs: {len(pairs)}, wrong (> {a.bad:g}°): {len(bad)} "
              f"holding {sum(p['inliers'] for p in bad)} of {sum(p['inliers'] for p in pairs)} inliers")
        for p in bad:
            print(f"  {p['pair'][0]} – {p['pair'][1]}: {p['inliers']} inliers, {p['error']:.1f}°")
        res["verified_pairs"] = [{**p, "pair": list(p["pair"])} for p in pairs]
    if a.json:
        a.json.write_text(json.dumps(res, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
