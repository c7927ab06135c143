"""``fmrt-sfm compare``: does a reconstruction agree with reference cameras? (fmrt_sfm.eval.model_agreement)"""
from __future__ import annotations

import argparse
from pathlib import Path

from . import _options as O

DESCRIPTION = """Score MODEL's cameras against the cameras of a reference model of the same photos:
ground truth where the scene has it, else the model another matcher built ("registered" is not
"right": docs/results.md). Prints the pose AUC@5/10/20 of MODEL's relative poses over all pairs of
reference images (max(rotation, translation direction) error, sign-free; an unregistered image's
pairs count as failures) and each image's median error to the others, which points at misplaced
cameras. With --database, also each verified pair's own two-view error against the reference: the
pairs that reached the mapper with a wrong geometry.

  fmrt-sfm reconstruct --images my_photos --out my_scene_sift --matcher sift
  fmrt-sfm compare my_scene --reference my_scene_sift --database my_scene/database.db

MODEL and REFERENCE: a COLMAP model folder, or a fmrt-sfm reconstruct output folder (its model/)."""


def add_parser(sub):
    p = sub.add_parser("compare", help="a reconstruction's cameras against a reference model (pose AUC, wrong pairs)",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", type=Path, metavar="MODEL", help="the model to score")
    p.add_argument("--reference", type=Path, required=True, metavar="MODEL",
                   help="the model with the reference cameras")
    p.add_argument("--database", type=Path, help="MODEL's database.db: also check each verified pair")
    p.add_argument("--bad", type=O.positive_float, default=10.0, metavar="DEG",
                   help="error above which a verified pair counts as wrong (default 10)")
    p.add_argument("--json", type=Path, help="also write the scores (per image, per verified pair) as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..eval.model_agreement import agreement_json, compare_models, format_agreement
    from ..io.atomic import check_writable_file, write_json_atomic

    if args.json:
        check_writable_file(args.json, "--json report")
    res = compare_models(args.model, args.reference, database=args.database, bad=args.bad)
    print(format_agreement(res))
    if args.json:
        write_json_atomic(args.json, agreement_json(res))
    return 0
