"""``fmrt-sfm match``: match image pairs into hloc-layout features.h5 / matches.h5 (fmrt_sfm.match)."""
from __future__ import annotations

import fnmatch
from pathlib import Path

from ..errors import UserError
from . import _options as O
from ._cluster import add_cluster_args, cluster_client

DESCRIPTION = """Match image pairs and write OUT/features.h5 and OUT/matches.h5 in hloc's layout
(readable by hloc unchanged), plus OUT/pairs.txt. Resumable: re-running the same command skips
finished pairs (an interrupted run, even killed, resumes to the same files); results of a
different run in OUT are only replaced with --overwrite.

Pair specs (--pairs):
  exhaustive                every pair of images
  sequential:K[:P]          each image with the next K (sorted names); with P, also loop-closure
                            pairs among every P-th image
  retrieval:K               each image with its K most similar images (VLAD of RootSIFT,
                            vocabulary learnt on the images; no download)
  file:PATH                 an hloc/COLMAP pairs file, "name0 name1" per line
  covisibility:MODEL[:K]    the K (default 20) most covisible images in a COLMAP model folder
"""


def add_precision_arg(p, auto: bool = False) -> None:
    """``--precision`` of the commands that run a matcher (match, localize: default fp32;
    reconstruct, demo: ``auto``, their default)."""
    from ..matchers.registry import PRECISIONS

    if auto:
        p.add_argument("--precision", choices=[*PRECISIONS, "auto"], default="auto",
                       help="FMRT compute precision (default auto: bf16 on a CPU with AMX / AVX512-BF16, matching "
                            "1.3-2x faster, else fp32): bf16 runs the backbone and transformer layers in bfloat16, "
                            "its matches close to fp32's; fp32 gives matches that do not depend on the CPU")
        return
    p.add_argument("--precision", choices=list(PRECISIONS),
                   help="FMRT compute precision (default fp32): bf16 runs the backbone and transformer "
                        "layers in bfloat16, faster on CPUs with AMX / AVX512-BF16, matches close to fp32's")


def add_adjustment_arg(p) -> None:
    """``--keypoint-adjustment`` of the commands that write multi-view tracks (match, reconstruct)."""
    from ..matchers.registry import ADJUSTMENTS

    p.add_argument("--keypoint-adjustment", choices=list(ADJUSTMENTS),
                   help="after the quantization, refine each track's keypoints photometrically against one "
                        "anchor observation (fmrt confs: photometric; none keeps the cell positions)")


def add_parser(sub):
    p = sub.add_parser("match", help="match image pairs into hloc-layout features.h5 / matches.h5",
                       description=DESCRIPTION, formatter_class=_formatter())
    p.add_argument("--images", required=True, type=Path, help="image root folder (names are relative to it)")
    p.add_argument("--pairs", required=True, metavar="SPEC",
                   help="exhaustive | sequential:K[:P] | retrieval:K | file:PATH | covisibility:MODEL[:K]")
    p.add_argument("--matcher", default="fmrt", metavar="NAME",
                   help="fmrt (default), fmrt-fast (640 px), fmrt-rot (any in-plane turn), fmrt-guided (an "
                        "epipolar-guided second pass), sift, sift-opencv, disk+lightglue, or a plugin's name "
                        "(entry-point group fmrt_sfm.matchers)")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--weights", type=Path, help="FMRT weight file (default: the shipped fmrt_cpu.pt)")
    p.add_argument("--resize", type=O.image_side, metavar="PX",
                   help="longer image side for matching (fmrt: 840; 0 keeps the original size)")
    add_precision_arg(p)
    add_adjustment_arg(p)
    p.add_argument("--cell-size", type=O.positive_float, metavar="PX",
                   help="quantization cell size for detector-free matches (default 4)")
    p.add_argument("--max-error", type=O.nonneg_float, metavar="PX",
                   help="drop matches farther than this from their cell's keypoint (default 2)")
    p.add_argument("--unquantized", action="append", default=[], metavar="GLOB",
                   help="images (glob on names, e.g. 'query/*') whose keypoints are not quantized; repeatable")
    p.add_argument("--overwrite", action="store_true", help="replace existing results in --out")
    p.add_argument("--device", default=None, help="torch device (default cpu)")
    p.add_argument("--cache-mb", type=O.nonneg_float, default=None,
                   help="memory for cached per-image features before spilling to disk (default 2048)")
    p.add_argument("--keep-raw", action="store_true", help="keep OUT/raw (per-pair raw matches) after success")
    p.add_argument("--follow-links", action="store_true",
                   help="follow symbolic links in --images that lead outside it (default: skipped, with a warning)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_cluster_args(p)
    p.set_defaults(func=run)


def _formatter():
    import argparse

    return argparse.RawDescriptionHelpFormatter


def run(args) -> int:
    from ..match import DEFAULT_CACHE_MB, run_match_stage
    from ..matchers.registry import conf_for
    from ..pairs import list_images

    conf = conf_for(args.matcher, args.weights, args.resize, precision=args.precision,
                    keypoint_adjustment=args.keypoint_adjustment)
    unquantized = []
    if args.unquantized:
        names = list_images(args.images, args.follow_links)
        for pat in args.unquantized:
            hits = [n for n in names if fnmatch.fnmatchcase(n, pat)]
            if not hits:
                raise UserError(f"--unquantized {pat!r}: matches no image under {args.images}")
            unquantized += hits
    with cluster_client(args) as client:
        r = run_match_stage(args.images, args.pairs, conf, args.out, cell_size=args.cell_size,
                            max_error=args.max_error, unquantized=unquantized, overwrite=args.overwrite,
                            device=args.device, cache_mb=DEFAULT_CACHE_MB if args.cache_mb is None else args.cache_mb,
                            keep_raw=args.keep_raw, progress=not args.no_progress, client=client,
                            follow_links=args.follow_links)
    print(f"features: {r.features_path}")
    print(f"matches:  {r.matches_path}")
    print(f"pairs:    {r.pairs_path} ({r.num_pairs} pairs, {r.num_images} images)")
    s = r.stats
    if s.get("up_to_date"):
        print("already up to date: nothing matched")
    elif "cluster_tasks" in s:
        print(f"matched {s['pairs_matched']} pairs ({s['pairs_done_before']} done before) on {s['cluster_workers']} "
              f"workers in {s['cluster_tasks']} tasks, {s['pair_match_s']:.1f} s; "
              f"{s['cluster_bytes_received'] / 2 ** 20:.1f} MB of results received")
    elif "extract_s" in s:
        n_img = s.get("images_computed", s.get("images_extracted", 0))
        print(f"matched {s['pairs_matched']} pairs ({s['pairs_done_before']} done before): per-image stage "
              f"{s['extract_s']:.1f} s for {n_img} images ({2 * s['pairs_matched']} runs without the per-image "
              f"cache), pair stage {s['pair_match_s']:.1f} s")
    return 0
