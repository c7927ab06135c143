"""``fmrt-sfm demo``: reconstruct the bundled demo scene with FMRT and print the summary."""
from __future__ import annotations

from pathlib import Path

from ..sfm.demo import DEMO_CAMERA_MODE, DEMO_DIR, DEMO_PAIRS
from .match import add_precision_arg


def add_parser(sub):
    p = sub.add_parser("demo", help="reconstruct the bundled demo scene (Lund street, OpenSfM sample data)",
                       description="Runs `fmrt-sfm reconstruct` on fmrt_sfm/demo/lund/images with the shipped "
                                   f"FMRT weights ({DEMO_PAIRS} pairs) and prints the summary table.")
    p.add_argument("--out", type=Path, default=Path("fmrt-sfm-demo"), help="output folder (default ./fmrt-sfm-demo)")
    p.add_argument("--matcher", default="fmrt", help="matcher to use (default fmrt)")
    p.add_argument("--overwrite", action="store_true", help="start over instead of reusing a previous demo run")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--device", help="torch device for the matcher (default: cpu)")
    add_precision_arg(p, auto=True)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..sfm.reconstruct import ReconstructOptions, format_summary, reconstruct

    opts = ReconstructOptions(matcher=args.matcher, pairs=DEMO_PAIRS, camera_mode=DEMO_CAMERA_MODE, plots=2,
                              device=args.device, precision=args.precision)
    s = reconstruct(DEMO_DIR / "images", args.out, opts, overwrite=args.overwrite, progress=not args.no_progress)
    print(format_summary(s))
    print(f"COLMAP model: {args.out / 'model'} (open it in the COLMAP GUI: File > Import model), "
          f"point cloud: {args.out / 'model' / 'points3D.ply'}")
    return 0
