"""``fmrt-sfm evaluate {pose,homography}``: every matcher on the same pairs, one table.

Examples::

    fmrt-sfm evaluate pose --dataset scannet:../shared/data/eval/scannet \\
        --matchers fmrt,sift,disk+lightglue --resize 640 --out outputs/eval
    fmrt-sfm evaluate homography --dataset oxford:../shared/data/eval/homography/graffiti \\
        --dataset evd:../shared/data/eval/homography/evd --dataset hpatches-synth:../shared/data

Per dataset it prints one table (rows = matchers) and writes ``OUT/<task>-<format>.json`` (config,
environment, summaries, per-pair records), ``OUT/<task>-<format>.png`` (curves + match
visualizations) and ``OUT/<task>-<format>.records.jsonl`` (per-pair records as they are
computed: an interrupted run resumes from it when re-run with the same arguments).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

from ..log import logger
from ..errors import UserError

DEFAULT_MATCHERS = "fmrt,sift,disk+lightglue"
SYNTH = "hpatches-synth"
SYNTH_RS = "hpatches-rs"  # the rotation-scale variant (rotations up to ±90°, scale 0.5–2×)
SYNTHS = {SYNTH: "hpatches", SYNTH_RS: "rotation-scale"}


def add_parser(sub):
    p = sub.add_parser(
        "evaluate", help="benchmark matchers: relative-pose AUC or homography accuracy / MMA, runtime, memory",
        description="Run every matcher on the same pairs at the same resolution and report relative-pose "
                    "AUC@5/10/20 + epipolar precision (pose) or HPatches corner accuracy at 1/3/5 px + MMA "
                    "(homography), with runtime per pair and peak memory, as a table, JSON and PNG.")
    p.add_argument("task", choices=["pose", "homography"])
    p.add_argument("--dataset", action="append", required=True, metavar="FORMAT:ROOT",
                   help="dataset reader and root, e.g. scannet:ROOT, megadepth:ROOT, hpatches:ROOT, oxford:ROOT, "
                        f"evd:ROOT, or {SYNTH}:SHARED_DATA_ROOT (the fixed-seed warped set built from eval/ "
                        f"photos) or {SYNTH_RS}:SHARED_DATA_ROOT (its rotation-scale variant: up to ±90°, "
                        "0.5–2×); repeat to evaluate several datasets, each reported separately")
    p.add_argument("--reader-opt", action="append", default=[], metavar="KEY=VALUE",
                   help="option for the dataset reader(s), value parsed as JSON when it can be; KEY=VALUE applies "
                        "to every --dataset, FORMAT.KEY=VALUE only to that format (e.g. multiview.pairs=sequential); "
                        "see datasets_spec/<format>.json")
    p.add_argument("--matchers", default=DEFAULT_MATCHERS,
                   help=f"comma-separated matcher confs (default {DEFAULT_MATCHERS}); see fmrt_sfm.matchers")
    p.add_argument("--resize", type=int, default=840,
                   help="evaluation resolution: longer image side for every matcher (default 840; 0 = native)")
    p.add_argument("--weights", type=Path, help="FMRT weights file (default: the shipped weights)")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:0; default cpu)")
    p.add_argument("--out", type=Path, default=Path("outputs/evaluate"), help="output folder (default outputs/evaluate)")
    p.add_argument("--max-pairs", type=int, help="evaluate only the first N pairs of each dataset")
    p.add_argument("--overwrite", action="store_true", help="replace existing results in --out")
    p.add_argument("--pose-frame", choices=["original", "resized"], default="original",
                   help="pixel frame of the 0.5 px pose RANSAC threshold: the stored images' (LoFTR, default) "
                        "or the evaluation resolution's (SuperGlue --resize)")
    p.add_argument("--warmup", type=int, default=1, choices=[0, 1],
                   help="match the first pair once untimed before timing (default 1)")
    p.add_argument("--synth-seed", type=int, default=0, help=f"{SYNTH}: generator seed (default 0)")
    p.add_argument("--synth-sequences", type=int,
                   help=f"{SYNTH}: number of sequences (5 pairs each; default all)")
    p.add_argument("--markdown", action="store_true", help="print the tables as Markdown")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


# ---------------------------------------------------------------------------------------------
def parse_dataset(spec: str) -> Tuple[str, Path]:
    if ":" not in spec:
        raise UserError(f"--dataset {spec!r}: expected FORMAT:ROOT, e.g. scannet:../shared/data/eval/scannet")
    fmt, root = spec.split(":", 1)
    fmt, root = fmt.strip().lower(), Path(root).expanduser()
    if not fmt or not str(root):
        raise UserError(f"--dataset {spec!r}: expected FORMAT:ROOT")
    if not root.exists():
        raise UserError(f"{root}: dataset root not found (from --dataset {spec}); check the path")
    return fmt, root


def parse_options(items: List[str], fmt: str) -> Dict[str, Any]:
    """Reader options for format ``fmt`` from KEY=VALUE (all formats) / FORMAT.KEY=VALUE items."""
    out: Dict[str, Any] = {}
    for kv in items:
        if "=" not in kv:
            raise UserError(f"--reader-opt {kv!r}: expected KEY=VALUE or FORMAT.KEY=VALUE")
        k, v = kv.split("=", 1)
        k = k.strip()
        if "." in k:
            f, k = k.split(".", 1)
            if f.lower() != fmt:
                continue
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def open_dataset(fmt: str, root: Path, synth_seed: int = 0, synth_sequences: Optional[int] = None,
                 options: Optional[Dict[str, Any]] = None):
    """A random-access reader (len, [i]) for FORMAT:ROOT."""
    if fmt in SYNTHS:
        from ..eval.hpatches_synth import HPatchesSynthDataset

        if options:
            raise UserError(f"--reader-opt {sorted(options)}: {fmt} takes no reader options "
                            "(use --synth-seed / --synth-sequences)")
        return HPatchesSynthDataset(root, seed=synth_seed, max_sequences=synth_sequences, variant=SYNTHS[fmt])
    try:
        from ..datasets.registry import READERS, open_dataset as _open
    except ImportError as e:  # pragma: no cover - the readers ship with the package
        raise UserError(f"dataset readers unavailable ({e})") from e
    known = list(READERS) + list(SYNTHS)
    if fmt not in known:
        raise UserError(f"--dataset {fmt}:{root}: unknown format {fmt!r}; known: {', '.join(sorted(known))}")
    return _open(fmt, root, **(options or {}))


def matcher_conf(name: str, resize: Optional[int], weights: Optional[Path]) -> Dict[str, Any]:
    """Every matcher at the same --resize (0: original size); --weights only where it applies."""
    from ..matchers.registry import conf_for

    return conf_for(name, weights, resize or 0, weights_only_where_used=True)


def _factory(conf: Dict[str, Any], device: str, fingerprints: Dict[str, Any], name: str,
             notes: Optional[Dict[str, str]] = None):
    def build():
        import torch

        from ..matchers.registry import load_matcher

        m = load_matcher(conf, device=device)
        fingerprints[name] = m.fingerprint()
        model = getattr(m, "model", None)
        if notes is not None and getattr(model, "weights_path", None):
            card = getattr(model, "card", None) or {}
            sha = fingerprints[name].get("weights_sha256", "")
            notes[name] = (f"{name} weights: {model.weights_path} (sha256 {sha[:12]}, "
                           f"{card.get('total', card).get('steps', '?')} training steps, preset {card.get('preset', '?')})")

        def call(image0, image1):
            with torch.inference_mode():
                return m({"image0": image0, "image1": image1})

        call.matcher = m
        return call

    return build


# ---------------------------------------------------------------------------------------------
def _signature(task: str, fmt: str, root: Path, names: List[Tuple[str, str]], config, confs) -> Dict[str, Any]:
    import hashlib

    h = hashlib.sha256(json.dumps(names).encode()).hexdigest()[:16]
    return {"task": task, "dataset": f"{fmt}:{root.resolve()}", "pairs": len(names), "pairs_sha": h,
            "config": {k: v for k, v in config.to_dict().items() if k not in ("keep_matches",)}, "confs": confs}


def _read_records(path: Path) -> Tuple[Optional[Dict[str, Any]], Dict[str, Any], Dict[str, List[Dict[str, Any]]]]:
    from ..eval.report import restore_inf

    header, fps, done = None, {}, {}
    with open(path) as f:
        for n, line in enumerate(f, 1):
            line = line.strip()
            if not line:
                continue
            try:
                d = restore_inf(json.loads(line))
            except json.JSONDecodeError:
                logger.warning("%s:%d: truncated record ignored (interrupted write)", path, n)
                continue
            if "signature" in d:
                header = d["signature"]
            elif "fingerprint" in d:
                fps[d["matcher"]] = d["fingerprint"]
            elif "record" in d:
                done.setdefault(d["matcher"], []).append(d["record"])
    return header, fps, done


def _append(path: Path, obj: Dict[str, Any]) -> None:
    from ..eval.report import _clean

    with open(path, "a") as f:
        f.write(json.dumps(_clean(obj), allow_nan=False) + "\n")
        f.flush()


def run(args) -> int:
    from ..eval import report
    from ..eval.runner import EvalConfig, evaluate

    names = [m.strip() for m in args.matchers.split(",") if m.strip()]
    if not names:
        raise UserError("--matchers: give at least one matcher, e.g. --matchers fmrt,sift")
    if len(set(names)) != len(names):
        raise UserError(f"--matchers {args.matchers!r}: a matcher is listed twice")
    if args.resize is not None and args.resize < 0:
        raise UserError("--resize must be ≥ 0")
    if args.max_pairs is not None and args.max_pairs < 1:
        raise UserError("--max-pairs must be ≥ 1")
    datasets = [parse_dataset(s) for s in args.dataset]
    for fmt, _ in datasets:
        parse_options(args.reader_opt, fmt)  # syntax errors before any work
    confs = {n: matcher_conf(n, args.resize, args.weights) for n in names}
    from ..device import resolve_device

    dev = resolve_device(args.device)
    cuda = dev is not None and dev.type == "cuda"
    args.out.mkdir(parents=True, exist_ok=True)

    tags = []
    for fmt, root in datasets:
        tag = f"{args.task}-{fmt}"
        if tag in tags:
            tag = f"{tag}-{root.name}"
        tags.append(tag)
    # refuse to overwrite before any work is done
    for tag in tags:
        for ext in (".json", ".png"):
            p = args.out / (tag + ext)
            if p.exists() and not args.overwrite:
                raise UserError(f"{p}: results exist; pass --overwrite to replace them or choose another --out")

    for (fmt, root), tag in zip(datasets, tags):
        reader_opts = parse_options(args.reader_opt, fmt)
        ds = open_dataset(fmt, root, args.synth_seed, args.synth_sequences, reader_opts)
        n = len(ds) if args.max_pairs is None else min(len(ds), args.max_pairs)
        if n == 0:
            raise UserError(f"{root}: the {fmt} reader found no pairs")
        pair_names = [tuple(map(str, x)) for x in ds.names()[:n]] if hasattr(ds, "names") else []
        config = EvalConfig(task=args.task, resize=args.resize or None, warmup=args.warmup,
                            pose_frame=args.pose_frame, cuda=cuda)
        sig = _signature(args.task, fmt, root, pair_names, config, confs)
        sig["reader_options"] = reader_opts
        rec_path = args.out / f"{tag}.records.jsonl"
        done: Dict[str, List[Dict[str, Any]]] = {}
        old_fps: Dict[str, Any] = {}
        if rec_path.exists() and not args.overwrite:
            header, old_fps, done = _read_records(rec_path)
            if header != json.loads(json.dumps(sig)):
                raise UserError(f"{rec_path}: partial results of a run with different arguments; pass --overwrite "
                                "to discard them or choose another --out")
            logger.info("%s: resuming (%s)", rec_path, ", ".join(f"{k} {len(v)}/{n}" for k, v in done.items()) or "none done")
        else:
            rec_path.write_text("")
            _append(rec_path, {"signature": sig})

        fingerprints: Dict[str, Any] = {}
        notes: Dict[str, str] = {}
        factories = {}
        for name in names:
            build = _factory(confs[name], args.device, fingerprints, name, notes)

            def checked(build=build, name=name):
                fn = build()
                fp = json.loads(json.dumps(report._clean(fingerprints[name])))
                if name in old_fps and old_fps[name] != fp:
                    raise UserError(f"{rec_path}: earlier {name} results came from a different matcher state "
                                    "(weights or conf changed); pass --overwrite to start again")
                if name not in old_fps:
                    _append(rec_path, {"matcher": name, "fingerprint": fp})
                return fn

            factories[name] = checked

        logger.info("evaluate %s on %s:%s — %d pairs, matchers %s, resize %s, device %s", args.task, fmt, root, n,
                    ",".join(names), args.resize or "native", args.device)
        results = evaluate(factories, lambda: (ds[i] for i in range(n)), config, num_pairs=n, done=done,
                           on_record=lambda m, r: _append(rec_path, {"matcher": m, "record": r}),
                           progress=not args.no_progress)
        title = f"{args.task} on {fmt}:{root} ({n} pairs, resize {args.resize or 'native'}, {args.device})"
        extra = {"dataset_format": fmt, "dataset_root": str(root), "num_pairs": n, "reader_options": reader_opts,
                 "notes": list(notes.values()),
                 "confs": confs, "command": "fmrt-sfm evaluate " + " ".join(_argv(args))}
        if fmt in SYNTHS:
            from ..eval.hpatches_synth import GENERATOR_VERSION

            extra["synth"] = {"seed": args.synth_seed, "sequences": args.synth_sequences, "version": GENERATOR_VERSION,
                              "variant": SYNTHS[fmt]}
        js = report.write_json(args.out / f"{tag}.json",
                               report.results_dict(args.task, f"{fmt}:{root}", config, results, fingerprints, extra))
        png = report.write_png(args.out / f"{tag}.png", args.task, results, title)
        report.print_table(args.task, results, title=title, markdown=args.markdown)
        for line in notes.values():
            print(line)
        print(f"results: {js}\nfigure:  {png}\n")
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
