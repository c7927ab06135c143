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
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="override config keys, values parsed as JSON (e.g. max_steps=1000 batch_size=4)")
    p.set_defaults(func=run)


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
    try:
        cfg = TrainConfig.from_dict(d)
    except (KeyError, TypeError) as e:
        raise UserError(f"training config: {e}") from e
    path = train(cfg)
    print(f"weights: {path}")
    return 0
