"""``fmrt-sfm datasets``: dataset formats — ``check`` a root against its spec, ``formats``, ``spec``.

Sub-sub-commands live in :data:`SUBCOMMANDS` (name → function adding its parser to the nested
sub-parsers and setting ``func``); add one (e.g. ``generate``) by writing ``_add_NAME(dsub)`` and
listing it there.

Exit status of ``check``: 0 when the root is valid, 1 when problems were found (each printed as
``PATH: what is wrong``), 2 for usage errors (unknown format, bad option).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List

from ..errors import UserError
from ._options import count


def _parse_opts(kvs: List[str]) -> Dict[str, Any]:
    out: Dict[str, Any] = {}
    for kv in kvs:
        if "=" not in kv:
            raise UserError(f"--option {kv!r}: expected KEY=VALUE (VALUE parsed as JSON when possible)")
        k, v = kv.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def _add_check(dsub) -> None:
    p = dsub.add_parser("check", help="validate a dataset root against its format spec",
                        description="Validate ROOT against datasets_spec/FORMAT.json: layout, every file's content "
                                    "(images, depth, .mat decoded up to --max-decode per kind unless --full) and "
                                    "cross-file rules. Lists exactly what is missing or malformed; exit 1 if any.")
    p.add_argument("format", metavar="FORMAT", help="dataset format (see `fmrt-sfm datasets formats`)")
    p.add_argument("root", metavar="ROOT", type=Path, help="dataset root folder")
    p.add_argument("--full", action="store_true", help="decode every heavy file and load every pair")
    p.add_argument("--max-decode", type=count, default=None,
                   help="decode at most N heavy files per kind and N pairs (default 50)")
    p.add_argument("-o", "--option", action="append", default=[], metavar="KEY=VALUE",
                   help="reader option (see the spec's 'options'), e.g. -o pairs=pairs.txt -o resize_max=640")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=_run_check)


def _run_check(args) -> int:
    from ..datasets.common import DatasetError
    from ..datasets.spec import DEFAULT_MAX_DECODE, check_report, list_formats

    if args.format not in list_formats():
        raise UserError(f"unknown dataset format {args.format!r}; known: {', '.join(list_formats())}")
    max_decode = None if args.full else (args.max_decode if args.max_decode is not None else DEFAULT_MAX_DECODE)
    try:
        rep = check_report(args.format, args.root, max_decode=max_decode, **_parse_opts(args.option))
    except DatasetError as e:
        raise UserError(str(e)) from e
    if args.json:
        print(json.dumps({"format": rep.format, "root": rep.root, "layout": rep.layout, "ok": rep.ok,
                          "pairs": rep.pairs, "counts": rep.counts, "decoded": rep.decoded,
                          "problems": [{"path": p.path, "message": p.message} for p in rep.problems]}, indent=1))
    else:
        print(rep.summary())
        for p in rep.problems:
            print(f"  {p}")
    return 0 if rep.ok else 1


def _add_formats(dsub) -> None:
    p = dsub.add_parser("formats", help="list the dataset formats fmrt-sfm reads")
    p.set_defaults(func=_run_formats)


def _run_formats(args) -> int:
    from ..datasets.spec import list_formats, load_spec

    for f in list_formats():
        print(f"{f:10s} {load_spec(f)['title']}")
    return 0


def _add_spec(dsub) -> None:
    p = dsub.add_parser("spec", help="print a format's machine-readable spec (JSON)")
    p.add_argument("format", metavar="FORMAT")
    p.set_defaults(func=_run_spec)


def _run_spec(args) -> int:
    from ..datasets.common import DatasetError
    from ..datasets.spec import load_spec

    try:
        print(json.dumps(load_spec(args.format), indent=1, ensure_ascii=False))
    except DatasetError as e:
        raise UserError(str(e)) from e
    return 0


def _add_generate(dsub) -> None:
    from ..synthetic.cli import add_generate_parser  # rendered datasets (fmrt_sfm.synthetic)

    add_generate_parser(dsub)


def _add_label(dsub) -> None:
    p = dsub.add_parser("label", help="label real multi-view photos with SfM correspondences (for training)",
                        description="Reconstruct every scene of a multi-view folder (<scene>/images/, "
                                    "datasets_spec/train_multiview.json) with `reconstruct` and the teacher matcher, "
                                    "then write OUT/<scene>.h5 (cameras, 3D points, observations, co-visible pairs "
                                    "with overlap and correspondences) and OUT/index.json (each scene's teacher, versions, and "
                                    "the check against ground-truth cameras where a scene has them). Resumable.")
    p.add_argument("--root", type=Path, required=True, help="multi-view folder (e.g. DATA/train_multiview)")
    p.add_argument("--out", type=Path, required=True, help="label set folder")
    p.add_argument("--work", type=Path, help="teacher matches and models (default OUT/work)")
    p.add_argument("--matcher", default="disk+lightglue", help="teacher matcher (default disk+lightglue)")
    p.add_argument("--scenes", help="comma-separated scene names (default: all)")
    p.add_argument("--overwrite", action="store_true", help="label scenes again that are labelled already")
    p.add_argument("--device", help="torch device for the teacher matcher (default: cpu)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_run_label)


def _run_label(args) -> int:
    from ..sfm.labels import label_scenes

    scenes = [s.strip() for s in args.scenes.split(",") if s.strip()] if args.scenes else None
    index = label_scenes(args.root, args.out, args.work, args.matcher, scenes, overwrite=args.overwrite,
                         progress=not args.no_progress, device=args.device)
    for s, v in sorted(index["scenes"].items()):
        if "error" in v:
            print(f"{s:32s} no model: {v['error']}")
            continue
        gt = v.get("gt_check", {})
        vs = (f"  vs GT: centres {gt['centre_err_median_pct']:.2f} % median, rel. pose AUC@5 {gt['rel_pose_auc'][0]:.1f}"
              if "rel_pose_auc" in gt else "")
        print(f"{s:32s} {v['images']:3d}/{v['images_given']:<3d} images  {v['points3D']:6d} points  "
              f"{v['pairs']:4d} pairs{vs}")
    print(f"labels: {args.out}")
    return 0


def _add_compact_labels(dsub) -> None:
    p = dsub.add_parser("compact-labels", help="rewrite label sets compactly (what `label` now writes)",
                        description="Rewrite every label file of each label set as `fmrt-sfm datasets label` now "
                                    "writes them (a shuffled gzip-9 chunk per dataset, HDF5's latest format, 3D "
                                    "points in float32, the reprojections computed on reading instead of stored) "
                                    "and update index.json's sha256 scene by scene. What readers and training see "
                                    "is unchanged; files whose sha256 already differs from the index are refused.")
    p.add_argument("labels", nargs="+", type=Path, metavar="LABELS", help="label set folder(s) (with index.json)")
    p.set_defaults(func=_run_compact_labels)


def _run_compact_labels(args) -> int:
    from ..datasets.sfm_labels import compact_label_set

    for d in args.labels:
        sizes = compact_label_set(d)
        before, after = sum(a for a, _ in sizes.values()), sum(b for _, b in sizes.values())
        print(f"{d}: {len(sizes)} label files, {before / 2 ** 20:.1f} MiB -> {after / 2 ** 20:.1f} MiB")
    return 0


SUBCOMMANDS = {"check": _add_check, "formats": _add_formats, "spec": _add_spec, "generate": _add_generate,
               "label": _add_label, "compact-labels": _add_compact_labels}


def add_parser(sub) -> None:
    p = sub.add_parser("datasets", help="dataset formats: check a root, list formats, print a spec",
                       description="Dataset formats fmrt-sfm reads (specs in datasets_spec/).")
    dsub = p.add_subparsers(dest="datasets_command", metavar="SUBCOMMAND")
    for add in SUBCOMMANDS.values():
        add(dsub)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
