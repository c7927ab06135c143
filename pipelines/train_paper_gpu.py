"""Train the `paper` preset on one GPU for a fixed wall-clock budget and write the checkpoint.

The paper's recipe (AdamW wd 0.1, lr 8e-3 at batch 64 scaled linearly, 3 warm-up "epochs",
×0.5 every 4, clip 0.5, β = 0.2) on the data sources available without downloads: homographic
pairs of real photos and rendered scenes with exact depth (add a MegaDepth root with --megadepth
to train on the paper's data). bf16 autocast, several data workers.

    python -m pipelines.train_paper_gpu --out runs/paper_gpu [--minutes 10] [--megadepth ROOT]
    python -m pipelines.train_paper_gpu --out /tmp/smoke --smoke      # CPU check: tiny model, 2 steps

Re-running with the same --out resumes. The fp16 weights land in OUT/fmrt_paper.pt.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--minutes", type=float, default=10.0, help="training wall-clock budget (default 10)")
    ap.add_argument("--photos", type=Path, default=REPO.parent / "shared" / "data" / "photos")
    ap.add_argument("--megadepth", type=Path, help="MegaDepth root (scene_info/ + images + depth) to mix in")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--size", type=int, nargs=2, default=[640, 480], metavar=("W", "H"))
    ap.add_argument("--workers", type=int, default=min(12, os.cpu_count() or 1))
    ap.add_argument("--smoke", action="store_true", help="tiny model, 2 steps, CPU: checks the script runs")
    a = ap.parse_args(argv)

    import torch

    from fmrt_sfm.training.train import TrainConfig, train

    sources = {"homographic": {"root": str(a.photos), "weight": 0.5},
               "rendered": {"photos": str(a.photos), "weight": 0.5}}
    if a.megadepth:
        sources["megadepth"] = {"root": str(a.megadepth), "weight": 1.0}
    cfg = TrainConfig(out=str(a.out), preset="paper", batch_size=a.batch, size=list(a.size), epoch_steps=200,
                      max_steps=6000, max_minutes=a.minutes, amp=True, workers=a.workers, log_every=10,
                      val_every=200, val_pairs=32, ckpt_every=100, sources=sources, export_name="fmrt_paper.pt")
    if a.smoke:
        cfg.preset, cfg.batch_size, cfg.size, cfg.max_steps, cfg.workers = "tiny", 2, [128, 96], 2, 0
        cfg.epoch_steps, cfg.val_every, cfg.val_pairs, cfg.ckpt_every, cfg.log_every = 2, 2, 2, 2, 1
    elif not torch.cuda.is_available():
        raise SystemExit("no CUDA device: this recipe is for a GPU (use --smoke to check it on CPU)")
    path = train(cfg)
    print(f"weights: {path}")


if __name__ == "__main__":
    main()
