"""``fmrt-sfm train``: train FMRT (resumable; see fmrt_sfm.training.train)."""
from __future__ import annotations

import json
from pathlib import Path

from ..errors import UserError


def add_parser(sub):
    p = sub.add_parser("train", help="train FMRT (resumable, logs, checkpoints)",
                       description="Train FMRT. Re-running with the same --out resumes from OUT/last.pt. "
                                   "Multi-process: torchrun --nproc_per_node N -m fmrt_sfm train ... "
                                   "Score trained weights (e.g. returned from a GPU window, fmrt-sfm train-pack) "
                                   "against the shipped ones, and ship them only if they win: "
                                   "fmrt-sfm train score WEIGHTS [--ship].")
    p.add_argument("--config", type=Path, help="training config JSON (keys of fmrt_sfm.training.train.TrainConfig)")
    p.add_argument("--out", help="output folder (checkpoints, log.jsonl, exported weights)")
    p.add_argument("--set", nargs="*", action="extend", default=[], metavar="KEY=VALUE",
                   help="override config keys, values parsed as JSON (e.g. max_steps=1000 batch_size=4)")
    p.add_argument("--device", help="torch device: cpu, cuda or cuda:N (default: CUDA where available, else CPU)")
    p.add_argument("--overwrite", action="store_true",
                   help="start over in --out: remove the run's checkpoint, log and exported weights "
                        "(default: resume from OUT/last.pt)")
    p.add_argument("--data", type=Path, default=None, metavar="DATA",
                   help="the shared data folder: a homographic source without a root trains on DATA/photos "
                        "(default $FMRT_SHARED_DATA)")
    p.set_defaults(func=run)
    tsub = p.add_subparsers(dest="train_command", metavar="SUBCOMMAND")
    s = tsub.add_parser("score", help="score trained weights against the shipped ones on the validation split",
                        description="Score weight files (e.g. a GPU window's returned fmrt_cpu_gpu.pt) and the "
                                    "shipped weights on the declared validation split with the 16-run protocol "
                                    "(840 px, the network alone, 16 RANSAC runs per pair): the 48 pairs every "
                                    "checkpoint since v8 was chosen on, then the 96 fresh ones after them. A file "
                                    "wins when its AUC@10 is at least 1.0 above the shipped weights' on the 48 "
                                    "and not below on the 96; --ship then copies it over the shipped weights "
                                    "with the scores in its card. docs/training.md, 'The GPU window'.")
    s.add_argument("weights", nargs="+", type=Path, help="weight files to score")
    s.add_argument("--against", type=Path, default=None, help="the weights to beat (default: the shipped fmrt_cpu.pt)")
    s.add_argument("--labels", type=Path, default=Path("data/labels/train_multiview"),
                   help="label set holding the validation scenes (default data/labels/train_multiview)")
    s.add_argument("--images", type=Path, default=None,
                   help="their photos at full size (default DATA/train_multiview)")
    s.add_argument("--data", type=Path, default=None, metavar="DATA",
                   help="the shared data folder holding train_multiview/ (default $FMRT_SHARED_DATA)")
    s.add_argument("--no-fresh", action="store_true", help="score the 48 pairs only (half the time; cannot --ship)")
    s.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    s.add_argument("--json", type=Path, help="also write the scores to this JSON file")
    s.add_argument("--ship", action="store_true",
                   help="with one weight file: copy it over the shipped weights if it wins (exit 1 if not)")
    s.set_defaults(func=run_score)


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
    h = cfg.sources.get("homographic")
    if isinstance(h, dict) and h.get("root") is None:  # the shared photos, written into the run's config
        from ..training.sources import photo_root

        h["root"] = str(photo_root(h, args.data))
    if args.overwrite:
        removed = clear_run(Path(cfg.out), cfg.export_name)
        if removed:
            print(f"--overwrite: removed {len(removed)} file(s) of the previous run in {cfg.out}")
    path = train(cfg)
    print(f"weights: {path}")
    return 0


def run_score(args) -> int:
    import torch

    from ..io.atomic import file_sha256, write_json_atomic
    from ..io.paths import require_data_dir
    from ..training.validation import score_weights, wins
    from ..weights import DEFAULT_WEIGHTS, load_model, save_weights

    against = args.against or DEFAULT_WEIGHTS
    images = args.images or require_data_dir(args.data, "train score without --images") / "train_multiview"
    for w in [against, *args.weights]:
        if not Path(w).is_file():
            raise UserError(f"{w}: no such weight file")
    if not images.is_dir():
        raise UserError(f"{images}: the validation photos at full size are needed (pass --images ROOT)")
    if args.ship and (len(args.weights) != 1 or args.no_fresh):
        raise UserError("--ship takes one weight file, scored on the fresh pairs too (no --no-fresh)")
    torch.set_num_threads(max(1, args.threads))
    scores = score_weights([against, *args.weights], args.labels, images, fresh=not args.no_fresh,
                           progress=lambda msg: print(f"scoring {msg}", flush=True))
    base = scores[str(against)]
    print(f"{'weights':48s} {'set':8s} AUC@5  AUC@10 AUC@20 epi<=1px matches/pair")
    for w, sets in scores.items():
        for name, r in sets.items():
            print(f"{str(w)[-48:]:48s} {name:8s} {r['real_auc@5']:5.1f}  {r['real_auc@10']:5.1f}  "
                  f"{r['real_auc@20']:5.1f}  {r['real_epi@1px']:.3f}    {r['real_matches_per_pair']:.0f}")
    verdicts = {}
    for w in args.weights:
        ok, why = wins(scores[str(w)], base)
        verdicts[str(w)] = {"wins": ok, "why": why}
        print(f"{w}: {'WINS' if ok else 'does not win'}: {why}")
    if args.json:
        write_json_atomic(args.json, {"against": str(against), "scores": scores, "verdicts": verdicts}, indent=1)
    if not args.ship:
        return 0
    w = args.weights[0]
    if not verdicts[str(w)]["wins"]:
        print(f"not shipped: {DEFAULT_WEIGHTS} stays")
        return 1
    model = load_model(w)
    card = dict(model.card or {})
    card["shipped_on"] = {"protocol": "declared validation split, 840 px, network alone, 16 RANSAC runs per pair",
                          "scores": scores[str(w)], "replaced": {"sha256": file_sha256(Path(against)),
                                                                 "scores": base},
                          "rule": verdicts[str(w)]["why"]}
    save_weights(model, DEFAULT_WEIGHTS, card=card)
    print(f"shipped: {w} -> {DEFAULT_WEIGHTS} (card: {DEFAULT_WEIGHTS}.json); record the scores in docs/training.md")
    return 0
