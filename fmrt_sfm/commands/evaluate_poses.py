"""``fmrt-sfm evaluate-poses``: accuracy of a poses file against ground truth (fmrt_sfm.localize.poses)."""
from __future__ import annotations

import argparse
from pathlib import Path

DESCRIPTION = """Compare predicted poses with ground truth, both 'name qw qx qy qz tx ty tz [label]'
(cam_from_world). Position error = |c - c_gt| with c = -R^T t; rotation error = angle of R_gt^T R.
Prints, per split, the share of ground-truth queries within each (metres, degrees) threshold and
the median errors; a query missing from --pred is a miss (error inf). Names match exactly, or by
basename when unique (InLoc poses use basenames).

Splits (--split): auto = the GT's 9th column (e.g. DUC1/DUC2) when present, else one row;
none = one row; dir = the first folder of each name (e.g. seq-01); FILE = 'name split' lines."""


def add_parser(sub):
    p = sub.add_parser("evaluate-poses", help="localization accuracy of a poses file (DUC1/DUC2-style table)",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pred", type=Path, required=True, help="predicted poses file")
    p.add_argument("--gt", type=Path, required=True, help="ground-truth poses file")
    p.add_argument("--thresholds", nargs="+", metavar="M,DEG", help="default: 0.25,10 0.5,10 1.0,10")
    p.add_argument("--split", default="auto", help="auto | none | dir | FILE (default auto)")
    p.add_argument("--json", type=Path, help="also write the per-query errors and the table as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..io.atomic import check_writable_file
    from ..localize.poses import evaluate_files, format_accuracy_table, parse_thresholds
    from ..localize.run import write_json_atomic

    if args.json:
        check_writable_file(args.json, "--json report")
    rep = evaluate_files(args.pred, args.gt, parse_thresholds(args.thresholds), args.split)
    print(format_accuracy_table(rep, title=f"{args.pred} vs {args.gt} (% of queries)"))
    if args.json:
        write_json_atomic(args.json, rep.to_dict())
    return 0
