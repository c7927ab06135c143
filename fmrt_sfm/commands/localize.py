"""``fmrt-sfm localize``: query photos → 6-DoF poses against an SfM model or an InLoc dataset
(see fmrt_sfm.localize)."""
from __future__ import annotations

import argparse
from pathlib import Path

from . import _options as O
from ._cluster import add_cluster_args, cluster_client
from .match import add_precision_arg

DESCRIPTION = """Estimate each query's camera pose (cam_from_world) with matches and PnP (pycolmap).

  SfM model:  fmrt-sfm localize --queries DIR|LIST --reference MODEL_DIR --images DB_DIR --out OUT
  InLoc:      fmrt-sfm localize --inloc ROOT [--queries DIR|LIST] [--pairs PAIRS] --out OUT

Writes OUT/poses.txt ('name qw qx qy qz tx ty tz', the online benchmark's format; failed queries
have no line and count as misses), OUT/localize_log.json (per query: status ok / too few matches /
PnP failed / error, retrieved images, matches, inliers) and OUT/matches/ (resumable: re-running the
same command reuses finished pairs). With --gt, prints the accuracy table (see evaluate-poses).

Query cameras: per-query intrinsics from a query list ('name MODEL W H params...') or
--intrinsics, else --camera, else EXIF (SfM model) / InLoc's SIMPLE_PINHOLE f = W*28/36 (InLoc)."""


def add_parser(sub):
    p = sub.add_parser("localize", help="localize query photos against an SfM model or an InLoc dataset",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    ref = p.add_argument_group("reference (one of)")
    ref.add_argument("--reference", type=Path, metavar="MODEL_DIR",
                     help="COLMAP model folder (or a fmrt-sfm reconstruct output folder); needs --images")
    ref.add_argument("--inloc", type=Path, metavar="ROOT", help="InLoc-layout dataset root")
    p.add_argument("--images", type=Path, metavar="DB_DIR", help="folder the model's image names are relative to")
    p.add_argument("--queries", type=Path, metavar="DIR|LIST",
                   help="folder of query images, or a list of 'name [MODEL W H params...]' lines "
                        "(InLoc default: ROOT/query/iphone7)")
    p.add_argument("--query-images", type=Path, metavar="DIR",
                   help="folder the names of a query list are relative to (default: --images, or ROOT for InLoc)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--matcher", default="fmrt", help="fmrt (default) | fmrt-fast | fmrt-rot | fmrt-guided | sift | disk+lightglue | a plugin")
    p.add_argument("--weights", type=Path, help="FMRT weight file (default: the shipped fmrt_cpu.pt)")
    p.add_argument("--resize", type=O.image_side, metavar="PX", help="longer image side given to the matcher")
    add_precision_arg(p)
    p.add_argument("--pairs", metavar="FILE", help="query -> database retrieval pairs file (hloc format); "
                                                   "default: computed retrieval (VLAD of RootSIFT)")
    p.add_argument("--num-retrieved", type=O.positive_int, metavar="K",
                   help="database images per query for computed retrieval (default 10; InLoc 40)")
    p.add_argument("--camera", metavar="'MODEL W H params...'", help="one camera for every query")
    p.add_argument("--intrinsics", type=Path, help="file of 'name MODEL W H params...' lines")
    p.add_argument("--ransac-thresh", type=O.positive_float, metavar="PX",
                   help="PnP inlier threshold in query pixels (default 12; InLoc: 48 px at a 4032 px longer "
                        "side, scaled to the query's)")
    p.add_argument("--min-inliers", type=O.int_at_least(3), default=12, help="PnP inliers a pose needs (default 12)")
    p.add_argument("--min-inlier-ratio", type=O.fraction, default=0.0, metavar="R",
                   help="share of a query's 2D-3D matches that must be PnP inliers (default 0: off, as hloc); "
                        "0.15 rejects chance poses of detector-free matchers on unrelated images")
    p.add_argument("--covisibility-clustering", action="store_true",
                   help="SfM model: try each covisibility cluster of the retrieved images, keep the best")
    p.add_argument("--lift-radius", type=O.positive_float, default=2.0, metavar="PX",
                   help="SfM model: max distance from a match to the model keypoint it is lifted through (default 2)")
    p.add_argument("--min-cutout-matches", type=O.count, default=20,
                   help="InLoc: skip cutouts with fewer matches (default 20, as hloc)")
    p.add_argument("--gt", type=Path, help="ground-truth poses file: print the accuracy table at the end")
    p.add_argument("--thresholds", nargs="+", metavar="M,DEG",
                   help="accuracy thresholds (default 0.25,10 0.5,10 1.0,10)")
    p.add_argument("--split", default="auto", help="accuracy rows: auto (GT label column) | none | dir | FILE")
    p.add_argument("--device", help="torch device for the matcher (default: cpu)")
    p.add_argument("--overwrite", action="store_true", help="replace another localization's outputs in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_cluster_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..errors import UserError
    from ..localize import LocalizeOptions, localize_inloc, localize_sfm_model
    from ..localize.poses import evaluate_files, format_accuracy_table, parse_thresholds
    from ..localize.run import write_json_atomic

    if (args.reference is None) == (args.inloc is None):
        raise UserError("give exactly one reference: --reference MODEL_DIR (with --images) or --inloc ROOT")
    if args.camera and args.intrinsics:
        raise UserError("--camera and --intrinsics exclude each other; put per-query cameras in the intrinsics file")
    thresholds = parse_thresholds(args.thresholds)
    opts = LocalizeOptions(
        matcher=args.matcher, weights=str(args.weights) if args.weights else None, resize=args.resize,
        precision=args.precision,
        device=args.device, pairs=args.pairs, num_retrieved=args.num_retrieved, camera=args.camera,
        intrinsics=str(args.intrinsics) if args.intrinsics else None, ransac_thresh=args.ransac_thresh,
        min_inliers=args.min_inliers, min_inlier_ratio=args.min_inlier_ratio,
        covisibility_clustering=args.covisibility_clustering,
        lift_radius=args.lift_radius, min_cutout_matches=args.min_cutout_matches).validate()
    progress = not args.no_progress
    if args.gt is not None:  # a malformed --gt is reported before any query is localized
        from ..localize.poses import read_poses

        read_poses(args.gt)
    if args.reference is not None:
        if args.images is None:
            raise UserError("--reference needs --images DB_DIR (the folder the model's image names are relative to)")
        if args.queries is None:
            raise UserError("--reference needs --queries DIR|LIST")
        with cluster_client(args) as client:
            res = localize_sfm_model(args.queries, args.reference, args.images, args.out, opts,
                                     query_images=args.query_images, overwrite=args.overwrite, progress=progress,
                                     client=client)
    else:
        with cluster_client(args) as client:
            res = localize_inloc(args.inloc, args.out, opts, queries=args.queries, query_images=args.query_images,
                                 overwrite=args.overwrite, progress=progress, client=client)
    s = res.summary
    print(f"localized {s['ok']} / {s['queries']} queries"
          + "".join(f", {k}: {s[k]}" for k in ("too few matches", "PnP failed", "error") if s[k]))
    print(f"poses: {res.poses_path}\nlog:   {res.log_path}")
    if args.gt is not None:
        rep = evaluate_files(res.poses_path, args.gt, thresholds, args.split)
        write_json_atomic(res.out / "accuracy.json", rep.to_dict())
        print()
        print(format_accuracy_table(rep, title=f"accuracy of {args.matcher} (% of queries)"))
    return 0
