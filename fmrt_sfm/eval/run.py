"""``evaluate_datasets``: every matcher on the same pairs of each dataset — the Python API behind
``fmrt-sfm evaluate`` (commands/evaluate.py only parses arguments and prints).

Per dataset (tag ``<task>-<format>``) the output folder receives ``<tag>.json`` (config,
environment, summaries, per-pair records), ``<tag>.png`` (curves and match panels),
``<tag>.records.jsonl`` (per-pair records appended as they are computed) and
``<tag>.state.json``. Each dataset is one stage under fmrt_sfm.io.stage's protocol: its folder
lock, a fingerprint of what the results depend on (task, dataset and pair list, evaluation
config, matcher confs, reader options), resume after an interruption from the records, the same
inputs finished → nothing is recomputed, other inputs → refused unless ``overwrite`` (which
removes only that dataset's files). Matcher fingerprints (weight hashes) are checked against the
records when a matcher is built.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from ..errors import UserError
from ..io.stage import open_stage
from ..log import logger
from . import report
from .runner import EvalConfig, MatcherResult, evaluate

STATE_FORMAT = "fmrt-sfm-evaluate/2"
SYNTH = "hpatches-synth"
SYNTH_RS = "hpatches-rs"  # the rotation-scale variant (rotations up to ±90°, scale 0.5–2×)
SYNTHS = {SYNTH: "hpatches", SYNTH_RS: "rotation-scale"}


def parse_dataset(spec: str) -> Tuple[str, Path]:
    """``FORMAT:ROOT`` → (format, root), the root checked."""
    if ":" not in spec:
        raise UserError(f"--dataset {spec!r}: expected FORMAT:ROOT, e.g. scannet:DATA/eval/scannet")
    fmt, root = spec.split(":", 1)
    fmt, root = fmt.strip().lower(), Path(root).expanduser()
    if not fmt or not str(root):
        raise UserError(f"--dataset {spec!r}: expected FORMAT:ROOT")
    if not root.exists():
        raise UserError(f"{root}: dataset root not found (from --dataset {spec}); check the path")
    return fmt, root


def parse_options(items: Sequence[str], fmt: str) -> Dict[str, Any]:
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
        from .hpatches_synth import HPatchesSynthDataset

        unknown = sorted(set(options or {}) - {"sources"})
        if unknown:
            raise UserError(f"--reader-opt {unknown}: {fmt} takes only sources=eval|validation "
                            "(and --synth-seed / --synth-sequences)")
        return HPatchesSynthDataset(root, seed=synth_seed, max_sequences=synth_sequences, variant=SYNTHS[fmt],
                                    sources=(options or {}).get("sources", "eval"))
    from ..datasets.registry import READERS, open_dataset as _open

    known = list(READERS) + list(SYNTHS)
    if fmt not in known:
        raise UserError(f"--dataset {fmt}:{root}: unknown format {fmt!r}; known: {', '.join(sorted(known))}")
    return _open(fmt, root, **(options or {}))


def matcher_conf(name: str, resize: Optional[int], weights: Optional[Path]) -> Dict[str, Any]:
    """Every matcher at the same resize (0: original size); ``weights`` only where it applies."""
    from ..matchers.registry import conf_for

    # two-view evaluation never runs the match stage's keypoint adjustment
    return conf_for(name, weights, resize or 0, weights_only_where_used=True, keypoint_adjustment="none")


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


def _read_records(path: Path) -> Tuple[Dict[str, Any], Dict[str, List[Dict[str, Any]]]]:
    fps, done = {}, {}
    if not path.is_file():
        return fps, done
    with open(path) as f:
        for n, line in enumerate(f, 1):
            line = line.strip()
            if not line:
                continue
            try:
                d = report.restore_inf(json.loads(line))
            except json.JSONDecodeError:
                logger.warning("%s:%d: truncated record ignored (interrupted write)", path, n)
                continue
            if "fingerprint" in d:
                fps[d["matcher"]] = d["fingerprint"]
            elif "record" in d:
                done.setdefault(d["matcher"], []).append(d["record"])
    return fps, done


def _append(path: Path, obj: Dict[str, Any]) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(report._clean(obj), allow_nan=False) + "\n")
        f.flush()


def _stored_results(path: Path) -> Tuple[List[MatcherResult], Dict[str, Any]]:
    data = report.restore_inf(json.loads(path.read_text()))
    return [MatcherResult(name, m.get("load_s", 0.0), m.get("first_call_s"), m["records"], m["summary"])
            for name, m in data["matchers"].items()], data


@dataclass
class DatasetResult:
    tag: str
    title: str
    results: List[MatcherResult]
    json_path: Path
    png_path: Path
    notes: List[str] = field(default_factory=list)
    up_to_date: bool = False


def evaluate_datasets(task: str, datasets: Sequence[Tuple[str, Path]], matchers: Sequence[str], out: Path, *,
                      resize: Optional[int] = 840, weights: Optional[Path] = None, device: str = "cpu",
                      max_pairs: Optional[int] = None, pose_frame: str = "original", warmup: int = 1,
                      synth_seed: int = 0, synth_sequences: Optional[int] = None,
                      reader_opts: Sequence[str] = (), overwrite: bool = False, progress: bool = True,
                      command: str = "") -> List[DatasetResult]:
    """Evaluate ``matchers`` on each (format, root) of ``datasets`` (see the module doc).

    ``task``: "pose" or "homography"; ``resize``: longer side for every matcher (0/None: the
    stored size); ``reader_opts``: KEY=VALUE or FORMAT.KEY=VALUE strings for the readers.
    """
    from ..device import resolve_device

    names = [m.strip() for m in matchers if m.strip()]
    if not names:
        raise UserError("--matchers: give at least one matcher, e.g. --matchers fmrt,sift")
    if len(set(names)) != len(names):
        raise UserError(f"--matchers {','.join(matchers)!r}: a matcher is listed twice")
    if resize is not None and resize < 0:
        raise UserError("--resize must be ≥ 0")
    if max_pairs is not None and max_pairs < 1:
        raise UserError("--max-pairs must be ≥ 1")
    for fmt, _ in datasets:
        parse_options(reader_opts, fmt)  # syntax errors before any work
    confs = {n: matcher_conf(n, resize, weights) for n in names}
    dev = resolve_device(device)
    cuda = dev is not None and dev.type == "cuda"
    out = Path(out)
    tags: List[str] = []
    for fmt, root in datasets:
        tag = f"{task}-{fmt}"
        if tag in tags:
            tag = f"{tag}-{Path(root).name}"
        tags.append(tag)

    done_all: List[DatasetResult] = []
    for (fmt, root), tag in zip(datasets, tags):
        opts = parse_options(reader_opts, fmt)
        ds = open_dataset(fmt, Path(root), synth_seed, synth_sequences, opts)
        n = len(ds) if max_pairs is None else min(len(ds), max_pairs)
        if n == 0:
            raise UserError(f"{root}: the {fmt} reader found no pairs")
        pair_names = [tuple(map(str, x)) for x in ds.names()[:n]] if hasattr(ds, "names") else []
        config = EvalConfig(task=task, resize=resize or None, warmup=warmup, pose_frame=pose_frame, cuda=cuda)
        fingerprint = {"task": task, "dataset": f"{fmt}:{Path(root).resolve()}", "pairs": len(pair_names),
                       "pairs_sha": hashlib.sha256(json.dumps(pair_names).encode()).hexdigest()[:16],
                       "config": {k: v for k, v in config.to_dict().items() if k not in ("keep_matches",)},
                       "confs": confs, "reader_options": opts}
        if fmt in SYNTHS:
            from .hpatches_synth import GENERATOR_VERSION

            fingerprint["synth"] = {"seed": synth_seed, "sequences": synth_sequences, "version": GENERATOR_VERSION,
                                    "variant": SYNTHS[fmt]}
        json_path, png_path, rec_path = out / f"{tag}.json", out / f"{tag}.png", out / f"{tag}.records.jsonl"
        title = f"{task} on {fmt}:{root} ({n} pairs, resize {resize or 'native'}, {device})"
        with open_stage(out, f"evaluate-{tag}", STATE_FORMAT, fingerprint,
                        outputs=[json_path.name, png_path.name, rec_path.name], overwrite=overwrite,
                        state_file=f"{tag}.state.json") as run:
            if run.previously_done and json_path.is_file():
                logger.info("%s: up to date (%d pairs); nothing to do", json_path, n)
                results, data = _stored_results(json_path)
                done_all.append(DatasetResult(tag, title, results, json_path, png_path, data.get("notes", []), True))
                continue
            old_fps, done = _read_records(rec_path) if run.resumed else ({}, {})
            if done:
                logger.info("%s: resuming (%s)", rec_path, ", ".join(f"{k} {len(v)}/{n}" for k, v in done.items()))
            run.begin()
            fingerprints: Dict[str, Any] = {}
            notes: Dict[str, str] = {}
            factories = {}
            for name in names:
                build = _factory(confs[name], device, fingerprints, name, notes)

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
            logger.info("evaluate %s on %s:%s — %d pairs, matchers %s, resize %s, device %s", task, fmt, root, n,
                        ",".join(names), resize or "native", device)
            results = evaluate(factories, lambda: (ds[i] for i in range(n)), config, num_pairs=n, done=done,
                               on_record=lambda m, r: _append(rec_path, {"matcher": m, "record": r}),
                               progress=progress)
            extra = {"dataset_format": fmt, "dataset_root": str(root), "num_pairs": n, "reader_options": opts,
                     "notes": list(notes.values()), "confs": confs, "command": command}
            if "synth" in fingerprint:
                extra["synth"] = fingerprint["synth"]
            report.write_json(json_path, report.results_dict(task, f"{fmt}:{root}", config, results, fingerprints,
                                                             extra))
            report.write_png(png_path, task, results, title)
            run.finish()
            done_all.append(DatasetResult(tag, title, results, json_path, png_path, list(notes.values())))
    return done_all


__all__ = ["evaluate_datasets", "DatasetResult", "parse_dataset", "parse_options", "open_dataset", "matcher_conf",
           "SYNTH", "SYNTH_RS", "SYNTHS"]
