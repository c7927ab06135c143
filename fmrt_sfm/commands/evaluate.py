"""``fmrt-sfm evaluate {pose,homography}``: every matcher on the same pairs, one table.

Examples (DATA: the shared data folder, e.g. ``$FMRT_SHARED_DATA``)::

    fmrt-sfm evaluate pose --dataset scannet:DATA/eval/scannet \\
        --matchers fmrt,sift,disk+lightglue --resize 640 --out outputs/eval
    fmrt-sfm evaluate homography --dataset oxford:DATA/eval/homography/graffiti \\
        --dataset evd:DATA/eval/homography/evd --dataset hpatches-synth:DATA

Per dataset it prints one table (rows = matchers) and writes ``OUT/<task>-<format>.json`` (config,
environment, summaries, per-pair records), ``OUT/<task>-<format>.png`` (curves + match
visualizations) and ``OUT/<task>-<format>.records.jsonl`` (per-pair records as they are
computed: an interrupted run resumes from it when re-run with the same arguments; a finished
one is not recomputed). The work is fmrt_sfm.eval.run.evaluate_datasets.
"""
from __future__ import annotations

from pathlib import Path
from typing import List

from . import _options as O

DEFAULT_MATCHERS = "fmrt,sift,disk+lightglue"
SYNTH, SYNTH_RS = "hpatches-synth", "hpatches-rs"  # as fmrt_sfm.eval.run (not imported for the parser)


def add_parser(sub):
    p = sub.add_parser(
        "evaluate", help="benchmark matchers: relative-pose AUC or homography accuracy / MMA, runtime, memory",
        description="Run every matcher on the same pairs at the same resolution and report relative-pose "
                    "AUC@5/10/20 + epipolar precision (pose) or HPatches corner accuracy at 1/3/5 px + MMA "
                    "(homography), with runtime per pair and peak memory, as a table, JSON and PNG.")
    p.add_argument("task", choices=["pose", "homography"])
    p.add_argument("--dataset", action="append", required=True, metavar="FORMAT:ROOT",
                   help="dataset reader and root, e.g. scannet:ROOT, megadepth:ROOT, hpatches:ROOT, oxford:ROOT, "
                        f"evd:ROOT, or {SYNTH}:DATA (DATA: the shared data folder; the fixed-seed warped set built "
                        f"from its eval/ photos) or {SYNTH_RS}:DATA (its rotation-scale variant: up to ±90°, "
                        "0.5–2×); repeat to evaluate several datasets, each reported separately")
    p.add_argument("--reader-opt", action="append", default=[], metavar="KEY=VALUE",
                   help="option for the dataset reader(s), value parsed as JSON when it can be; KEY=VALUE applies "
                        "to every --dataset, FORMAT.KEY=VALUE only to that format (e.g. multiview.pairs=sequential); "
                        "see datasets_spec/<format>.json; hpatches-synth / hpatches-rs take sources=validation "
                        "(built from the declared validation scenes' photos instead of eval/)")
    p.add_argument("--matchers", default=DEFAULT_MATCHERS,
                   help=f"comma-separated matcher confs (default {DEFAULT_MATCHERS}); see fmrt_sfm.matchers")
    p.add_argument("--resize", type=O.image_side, default=840,
                   help="evaluation resolution: longer image side for every matcher (default 840; 0 = native)")
    p.add_argument("--weights", type=Path, help="FMRT weights file (default: the shipped weights)")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:0; default cpu)")
    p.add_argument("--out", type=Path, default=Path("outputs/evaluate"), help="output folder (default outputs/evaluate)")
    p.add_argument("--max-pairs", type=O.positive_int, help="evaluate only the first N pairs of each dataset")
    p.add_argument("--overwrite", action="store_true", help="replace existing results in --out")
    p.add_argument("--pose-frame", choices=["original", "resized"], default="original",
                   help="pixel frame of the 0.5 px pose RANSAC threshold: the stored images' (LoFTR, default) "
                        "or the evaluation resolution's (SuperGlue --resize)")
    p.add_argument("--warmup", type=int, default=1, choices=[0, 1],
                   help="match the first pair once untimed before timing (default 1)")
    p.add_argument("--synth-seed", type=int, default=0, help=f"{SYNTH}: generator seed (default 0)")
    p.add_argument("--synth-sequences", type=O.positive_int,
                   help=f"{SYNTH}: number of sequences (5 pairs each; default all)")
    p.add_argument("--markdown", action="store_true", help="print the tables as Markdown")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..eval import report
    from ..eval.run import evaluate_datasets, parse_dataset  # the logic lives there (its Python API)

    datasets = [parse_dataset(s) for s in args.dataset]
    out = evaluate_datasets(args.task, datasets, args.matchers.split(","), args.out, resize=args.resize,
                            weights=args.weights, device=args.device, max_pairs=args.max_pairs,
                            pose_frame=args.pose_frame, warmup=args.warmup, synth_seed=args.synth_seed,
                            synth_sequences=args.synth_sequences, reader_opts=args.reader_opt,
                            overwrite=args.overwrite, progress=not args.no_progress,
                            command="fmrt-sfm evaluate " + " ".join(_argv(args)))
    for d in out:
        report.print_table(args.task, d.results, title=d.title + ("  [up to date]" if d.up_to_date else ""),
                           markdown=args.markdown)
        for line in d.notes:
            print(line)
        print(f"results: {d.json_path}\nfigure:  {d.png_path}\n")
    return 0


def _argv(args) -> List[str]:
    out = [args.task]
    for d in args.dataset:
        out += ["--dataset", d]
    for o in args.reader_opt:
        out += ["--reader-opt", o]
    out += ["--matchers", args.matchers, "--resize", str(args.resize)]
    if args.weights:
        out += ["--weights", str(args.weights)]
    if args.device != "cpu":
        out += ["--device", args.device]
    if args.max_pairs:
        out += ["--max-pairs", str(args.max_pairs)]
    if args.pose_frame != "original":
        out += ["--pose-frame", args.pose_frame]
    if args.synth_sequences:
        out += ["--synth-sequences", str(args.synth_sequences)]
    if args.synth_seed:
        out += ["--synth-seed", str(args.synth_seed)]
    return out
