"""``fmrt-sfm datasets generate KIND --out DIR``: write a rendered dataset in a standard format.

Registered by fmrt_sfm.commands.datasets (``SUBCOMMANDS["generate"]``). KIND is one of
megadepth | hpatches | inloc | colmap, each with its own options (``--help`` after KIND).
The output folder is written atomically; an existing one is replaced only with --overwrite.
"""
from __future__ import annotations

import json
from pathlib import Path

from ..errors import UserError

KINDS = {
    "megadepth": "MegaDepth-style scenes: images, depth h5, scene_info with overlap-scored pairs",
    "hpatches": "HPatches-style i_* (illumination) and v_* (viewpoint, planar) sequences with H_1_k",
    "inloc": "InLoc-style DUC1/DUC2 cutouts with XYZcut + alignments, queries with GT poses",
    "colmap": "images + the ground-truth COLMAP model (cameras, poses, 3D points with tracks)",
}


def _common(p, default_size=(640, 480)):
    p.add_argument("--out", required=True, type=Path, help="output dataset folder (must not exist unless --overwrite)")
    p.add_argument("--seed", type=int, default=0, help="random seed; the same seed gives the same dataset (default 0)")
    p.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), default=list(default_size),
                   help=f"image size (default {default_size[0]} {default_size[1]})")
    p.add_argument("--photos", default=None,
                   help="folder of real photos to cut textures from (default $FMRT_SHARED_DATA/photos when set; "
                        "'none' for procedural textures only); evaluation folders are refused")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out folder")
    p.add_argument("--check", action="store_true", help="run `fmrt-sfm datasets check` on the result")


def add_generate_parser(dsub) -> None:
    """Add ``generate`` with one sub-parser per KIND to the ``datasets`` sub-parsers."""
    g = dsub.add_parser("generate", help="render a synthetic dataset with exact geometry in a standard format",
                        description="Render a synthetic dataset (textured planar scenes: rooms, streets, planes; "
                                    "exact depth, 3D points, poses, homographies) and write it in a standard "
                                    "format. Deterministic from --seed.")
    ksub = g.add_subparsers(dest="generate_kind", metavar="KIND")
    p = ksub.add_parser("megadepth", help=KINDS["megadepth"], description=KINDS["megadepth"])
    _common(p)
    p.add_argument("--scene", default="room", choices=["room", "street", "mixed"], help="scene kind (default room)")
    p.add_argument("--scenes", type=int, default=1, help="number of scenes (default 1)")
    p.add_argument("--views", type=int, default=36, help="views per scene (default 36)")
    p.add_argument("--photometric", type=float, default=1.0, help="photometric change strength, 0 = none (default 1)")
    p.add_argument("--min-overlap", type=float, default=0.1, help="list pairs with overlap > this (default 0.1)")
    p.add_argument("--max-overlap", type=float, default=1.0, help="... and ≤ this (default 1.0)")
    p.set_defaults(func=run_generate)
    p = ksub.add_parser("hpatches", help=KINDS["hpatches"], description=KINDS["hpatches"])
    _common(p)
    p.add_argument("--illumination", type=int, default=3, help="number of i_* sequences (default 3)")
    p.add_argument("--viewpoint", type=int, default=3, help="number of v_* sequences (default 3)")
    p.add_argument("--images", type=int, default=6, help="images per sequence (default 6)")
    p.add_argument("--ext", default=".ppm", choices=[".ppm", ".png", ".jpg"], help="image format (default .ppm)")
    p.set_defaults(func=run_generate)
    p = ksub.add_parser("inloc", help=KINDS["inloc"], description=KINDS["inloc"])
    _common(p)
    p.add_argument("--query-size", type=int, nargs=2, metavar=("W", "H"), default=[640, 480],
                   help="query image size (default 640 480; f = W·28/36)")
    p.add_argument("--scans", type=int, default=2, help="scans per floor (default 2)")
    p.add_argument("--yaw-step", type=int, default=60, help="cutout yaw step in degrees (default 60)")
    p.add_argument("--pitches", type=int, nargs="+", default=[0, 30], help="cutout pitches in degrees (default 0 30)")
    p.add_argument("--queries", type=int, default=4, help="localizable queries per floor (default 4)")
    p.add_argument("--unmatchable", type=int, default=1, help="textureless (unmatchable) queries per floor (default 1)")
    p.add_argument("--xyz-dtype", default="double", choices=["double", "single"], help="XYZcut MATLAB class")
    p.add_argument("--topk", type=int, default=20, help="retrieval pairs per query by GT co-visibility (default 20)")
    p.set_defaults(func=run_generate)
    p = ksub.add_parser("colmap", help=KINDS["colmap"], description=KINDS["colmap"])
    _common(p)
    p.add_argument("--scene", default="room", choices=["room", "street"], help="scene kind (default room)")
    p.add_argument("--trajectory", default="collection", choices=["collection", "walk"],
                   help="collection: photos around a few focus points (default); walk: a video along a street "
                        "(--scene street)")
    p.add_argument("--views", type=int, default=24, help="number of images (default 24)")
    p.add_argument("--points", type=int, default=5000, help="3D points in the model (default 5000)")
    p.add_argument("--photometric", type=float, default=0.5, help="photometric change strength (default 0.5)")
    p.set_defaults(func=run_generate)
    g.set_defaults(func=lambda args: (g.print_help(), 2)[1])


def run_generate(args) -> int:
    from .generate import GENERATORS

    kind = args.generate_kind
    common = dict(seed=args.seed, size=tuple(args.size), photos=args.photos, overwrite=args.overwrite)
    if kind == "megadepth":
        kw = dict(scene=args.scene, n_scenes=args.scenes, n_views=args.views, photometric=args.photometric,
                  min_overlap=args.min_overlap, max_overlap=args.max_overlap)
    elif kind == "hpatches":
        kw = dict(n_illumination=args.illumination, n_viewpoint=args.viewpoint, n_images=args.images, ext=args.ext)
    elif kind == "inloc":
        common["cutout_size"] = common.pop("size")
        kw = dict(query_size=tuple(args.query_size), scans=args.scans, yaw_step=args.yaw_step,
                  pitches=tuple(args.pitches), queries=args.queries, unmatchable=args.unmatchable,
                  xyz_dtype=args.xyz_dtype, topk=args.topk)
    elif kind == "colmap":
        kw = dict(scene=args.scene, n_views=args.views, n_points=args.points, photometric=args.photometric,
                  trajectory=args.trajectory)
    else:  # pragma: no cover - argparse restricts KIND
        raise UserError(f"unknown KIND {kind!r}; choose one of {', '.join(KINDS)}")
    info = GENERATORS[kind](args.out, **common, **kw)
    print(f"{kind} dataset written to {args.out}")
    print(json.dumps({k: v for k, v in info.items() if k != "queries"}, indent=1))
    if args.check:
        from ..datasets.spec import check_report

        opts = {"pairs": f"pairs-query-covis{args.topk}.txt"} if kind == "inloc" else {}
        rep = check_report(kind, args.out, **opts)
        print(rep.summary())
        for p in rep.problems:
            print(f"  {p}")
        return 0 if rep.ok else 1
    return 0
