"""``fmrt-sfm train``: train FMRT (resumable; see fmrt_sfm.training.train)."""
from __future__ import annotations

import json
from pathlib import Path

from ..errors import UserError


def add_parser(sub):
    p = sub.add_parser("train", help="train FMRT (resumable, logs, checkpoints)",
                       description="Train FMRT. Re-running with the same --out resumes from OUT/last.pt. "
                                   "Multi-process: torchrun --nproc_per_node N -m fmrt_sfm train ...")
    p.add_argument("--config", type=Path, help="training config JSON (keys of fmrt_sfm.training.train.TrainConfig)")
    p.add_argument("--out", help="output folder (checkpoints, log.jsonl, exported weights)")
    p.add_argument("--set", nargs="*", action="extend", default=[], metavar="KEY=VALUE",
                   help="override config keys, values parsed as JSON (e.g. max_steps=1000 batch_size=4)")
    p.add_argument("--device", help="torch device: cpu, cuda or cuda:N (default: CUDA where available, else CPU)")
    p.add_argument("--overwrite", action="store_true",
                   help="start over in --out: remove the run's checkpoint, log and exported weights "
                        "(default: resume from OUT/last.pt)")
    p.set_defaults(func=run)


def clear_run(out: Path, export_name: str) -> list:
    """The files ``train`` writes into ``out`` (nothing else there is touched)."""
    names = ["last.pt", "log.jsonl", "train_config.json"]
    for stem in (export_name, f"best_{export_name}"):
        names += [stem, f"{stem}.json"]
    removed = []
    for n in names:
        f = out / n
        if f.is_file():
            f.unlink()
            removed.append(f)
    return removed


def run(args) -> int:
    from ..training.train import TrainConfig, train

    d = {}
    if args.config:
        if not args.config.is_file():
            raise UserError(f"{args.config}: training config not found")
        try:
            d = json.loads(args.config.read_text())
        except json.JSONDecodeError as e:
            raise UserError(f"{args.config}: not valid JSON ({e})") from e
    for kv in args.set:
        if "=" not in kv:
            raise UserError(f"--set {kv!r}: expected KEY=VALUE")
        k, v = kv.split("=", 1)
        try:
            d[k] = json.loads(v)
        except json.JSONDecodeError:
            d[k] = v
    if args.out:
        d["out"] = args.out
    if args.device:
        from ..device import resolve_device

        resolve_device(args.device)  # one clear line before anything is built
        d["device"] = args.device
    try:
        cfg = TrainConfig.from_dict(d)
    except (KeyError, TypeError) as e:
        raise UserError(f"training config: {e}") from e
    if args.overwrite:
        removed = clear_run(Path(cfg.out), cfg.export_name)
        if removed:
            print(f"--overwrite: removed {len(removed)} file(s) of the previous run in {cfg.out}")
    path = train(cfg)
    print(f"weights: {path}")
    return 0
