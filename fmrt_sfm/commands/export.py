"""``fmrt-sfm export``: a COLMAP model → undistorted images and cameras for Gaussian splatting,
NeRF (nerfstudio) and MVS (fmrt_sfm.sfm.export)."""
from __future__ import annotations

from pathlib import Path


def add_parser(sub):
    p = sub.add_parser("export", help="undistorted images + cameras for Gaussian splatting / nerfstudio / MVS",
                       description="colmap-undistorted: OUT/images (undistorted by pycolmap), OUT/sparse/0 (PINHOLE "
                                   "cameras), OUT/stereo — the layout gaussian-splatting and gsplat read. nerfstudio: "
                                   "the same plus OUT/transforms.json (camera-to-world, OpenGL camera axes, the "
                                   "model's world frame).")
    p.add_argument("model", type=Path, metavar="MODEL", help="COLMAP model folder (e.g. a reconstruct OUT/model)")
    p.add_argument("--format", choices=["colmap-undistorted", "nerfstudio"], default="colmap-undistorted")
    p.add_argument("--images", type=Path, required=True, help="the folder the model's image names are relative to")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier export's files in --out")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..sfm.export import export_model

    out = export_model(args.model, args.images, args.out, args.format, overwrite=args.overwrite)
    print(f"exported {args.model} as {args.format}: {out}")
    return 0
