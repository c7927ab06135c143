"""``fmrt-sfm reconstruct``: photos → COLMAP model (see fmrt_sfm.sfm.reconstruct)."""
from __future__ import annotations

from pathlib import Path

from . import _options as O
from ._cluster import add_cluster_args, cluster_client
from .match import add_adjustment_arg, add_precision_arg


def add_parser(sub):
    p = sub.add_parser(
        "reconstruct", help="build a COLMAP model from a folder of photos",
        description="Pairs → matching (hloc-layout features.h5/matches.h5) → COLMAP database → pycolmap "
                    "verification → incremental (or global) mapping → OUT/model (binary, text, PLY) and "
                    "OUT/summary.json. Re-running on the same --out reuses finished stages.")
    p.add_argument("--images", type=Path, required=True, help="folder of photos (searched recursively)")
    p.add_argument("--out", type=Path, help="output folder (default: <images>/../fmrt-sfm-<matcher>)")
    p.add_argument("--matcher", default="fmrt", help="fmrt (default) | fmrt-fast | fmrt-rot | fmrt-guided | sift | disk+lightglue | a plugin")
    p.add_argument("--pairs", default="auto",
                   help="auto (for fmrt: every pair up to 10 photos, else each photo's neighbours in a numbered "
                        "sequence plus its most similar photos, or its most similar photos alone; for sift: every "
                        "pair up to 40 photos, else retrieval:20; the log says what it chose) | exhaustive | "
                        "sequential:K[:P] | retrieval:K | file:PATH | covisibility:MODEL[:K] | SPEC+SPEC (union)")
    p.add_argument("--mapper", choices=["incremental", "global"], default="incremental")
    p.add_argument("--mapping-threads", type=O.threads, default=-1, metavar="N",
                   help="COLMAP threads for mapping (default -1: all cores; multi-threaded mapping can differ "
                        "from run to run, 1 makes the reconstruction bit-reproducible)")
    p.add_argument("--camera-mode", choices=["auto", "single", "per_image", "per_folder"], default="auto",
                   help="how images share cameras (auto: photos with the same EXIF focal length, size and folder "
                        "share one, others get one each; single: one for all)")
    p.add_argument("--camera-model", help="COLMAP camera model for EXIF-inferred cameras (e.g. SIMPLE_RADIAL, PINHOLE)")
    p.add_argument("--intrinsics", type=Path, help="file with 'name MODEL W H params...' lines (fixed in BA)")
    p.add_argument("--reference", type=Path, help="COLMAP model with known poses: triangulate into them")
    p.add_argument("--matches", type=Path, metavar="DIR",
                   help="match-stage folder to reuse or fill (e.g. written by `fmrt-sfm match` with the same "
                        "--pairs, --matcher and --precision); default OUT/matches. Lets mapping options change "
                        "without matching again")
    p.add_argument("--weights", type=Path, help="FMRT weight file (default: the shipped fmrt_cpu.pt)")
    p.add_argument("--resize", type=O.image_side, help="longer side given to the matcher (default: the conf's)")
    add_precision_arg(p, auto=True)
    add_adjustment_arg(p)
    p.add_argument("--min-inliers", type=O.positive_int, default=15, help="verified matches a pair needs (default 15)")
    p.add_argument("--max-keypoints", type=O.int_at_least(100), metavar="N",
                   help="at most N keypoints per image into the database, those matched in the most pairs "
                        "(a quicker, sparser model; default: all)")
    p.add_argument("--plots", type=O.count, default=0, metavar="N", help="write match plots of N pairs to OUT/plots")
    p.add_argument("--export", choices=["colmap-undistorted", "nerfstudio"],
                   help="at the end, export the model to OUT/export-<format> (see `fmrt-sfm export`)")
    p.add_argument("--device", help="torch device for the matcher (default: cpu)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace a previous run's outputs in --out (only the files this command writes)")
    p.add_argument("--follow-links", action="store_true",
                   help="follow symbolic links in --images that lead outside it (default: skipped, with a warning)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_cluster_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    import json

    from ..sfm.reconstruct import ReconstructOptions, format_summary, reconstruct

    out = args.out or args.images.resolve().parent / f"fmrt-sfm-{args.matcher.replace('+', '-')}"
    opts = ReconstructOptions(matcher=args.matcher, pairs=args.pairs, mapper=args.mapper,
                              camera_mode=args.camera_mode, camera_model=args.camera_model,
                              intrinsics=str(args.intrinsics) if args.intrinsics else None,
                              reference=str(args.reference) if args.reference else None,
                              matches=str(args.matches.resolve()) if args.matches else None,
                              weights=str(args.weights) if args.weights else None, resize=args.resize,
                              precision=args.precision, keypoint_adjustment=args.keypoint_adjustment,
                              min_num_inliers=args.min_inliers, plots=args.plots, device=args.device,
                              mapping_threads=args.mapping_threads, follow_links=args.follow_links,
                              max_keypoints=args.max_keypoints,
                              verbose=args.verbose).validate()  # before a cluster starts
    with cluster_client(args) as client:
        summary = reconstruct(args.images, out, opts, overwrite=args.overwrite, progress=not args.no_progress,
                              client=client)
    print(format_summary(summary))
    if args.export:
        from ..sfm.export import export_model

        e = export_model(summary["model"], args.images, Path(out) / f"export-{args.export}", args.export,
                         overwrite=args.overwrite)
        print(f"export ({args.export}): {e}")
    print(f"summary: {Path(out) / 'summary.json'}")
    return 0
