"""Train the `paper` preset on one GPU for a fixed wall-clock budget and write the checkpoint.

The paper's recipe (AdamW wd 0.1, lr 8e-3 at batch 64 scaled linearly, 3 warm-up "epochs",
×0.5 every 4, clip 0.5, β = 0.2) on the data sources available without downloads: homographic
pairs of real photos and rendered scenes with exact depth (add a MegaDepth root with --megadepth
to train on the paper's data). bf16 autocast, several data workers.

    python -m pipelines.train_paper_gpu --out runs/paper_gpu [--minutes 10] [--megadepth ROOT]
    python -m pipelines.train_paper_gpu --out /tmp/smoke --smoke      # CPU check: tiny model, 2 steps

Real multi-view pairs (the `sfm_labels` source, docs/training.md) join the mix with ``--real
LABELS=IMAGES`` (repeatable; e.g. ``--real data/labels/train_multiview=../shared/data/train_multiview
--real data/labels/photo_pool=data/photo_pool_multiview``), and ``--val-real LABELS=IMAGES`` chooses
the exported best checkpoint on the declared validation scenes, as the CPU runs do (48 pairs,
840 px, 16 RANSAC runs; written as OUT/best_fmrt_paper.pt). On a lent device the images must
travel with the tree: copy them into an ignored folder of the repository and name it in the run's
``carry`` (64 MiB in all: train_multiview is 38 MB, the photo pool's scenes 9 MB and
../shared/data/photos 35 MB, so downscale the photos or pass a subset with --photos).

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
    ap.add_argument("--real", action="append", default=[], metavar="LABELS=IMAGES",
                    help="a label set (fmrt-sfm datasets label) and its photo root: real pairs join the mix")
    ap.add_argument("--real-weight", type=float, default=0.5,
                    help="share of the batch drawn from the --real sets together, in (0, 1) (default 0.5); "
                         "the synthetic sources and --megadepth share the rest")
    ap.add_argument("--val-real", metavar="LABELS=IMAGES",
                    help="validate on the label set's declared validation scenes and export the best checkpoint")
    ap.add_argument("--smoke", action="store_true", help="tiny model, 2 steps, CPU: checks the script runs")
    a = ap.parse_args(argv)

    import torch

    from fmrt_sfm.training.train import TrainConfig, train

    sources = {"homographic": {"root": str(a.photos), "weight": 0.5},
               "rendered": {"photos": str(a.photos), "weight": 0.5}}
    if a.megadepth:
        sources["megadepth"] = {"root": str(a.megadepth), "weight": 1.0}
    if a.real:
        if not 0.0 < a.real_weight < 1.0:
            raise SystemExit(f"--real-weight {a.real_weight}: expected a share in (0, 1)")
        rest = 1.0 - a.real_weight  # the other sources keep their ratio inside the rest of the batch
        total = sum(v["weight"] for v in sources.values())
        for v in sources.values():
            v["weight"] *= rest / total
    for k, spec in enumerate(a.real):
        labels, images = _labels_and_images(spec, "--real")
        sources["sfm_labels" if k == 0 else f"sfm_labels:{k}"] = {
            "labels": labels, "images": images, "split": "train", "weight": a.real_weight / len(a.real)}
    val_real = None
    if a.val_real:
        labels, images = _labels_and_images(a.val_real, "--val-real")
        from fmrt_sfm.datasets.sfm_labels import VALIDATION_SCENES, read_index, split_scenes

        if not split_scenes(read_index(Path(labels)), "val"):
            raise SystemExit(f"--val-real {a.val_real!r}: {labels} holds none of the declared validation scenes "
                             f"({', '.join(VALIDATION_SCENES)}); name the label set of ../shared/data/train_multiview")
        val_real = {"labels": labels, "images": images, "pairs": 48, "resize": 840, "ransac_runs": 16}
    cfg = TrainConfig(out=str(a.out), preset="paper", batch_size=a.batch, size=list(a.size), epoch_steps=200,
                      max_steps=6000, max_minutes=a.minutes, amp=True, workers=a.workers, log_every=10,
                      val_every=200, val_pairs=32, ckpt_every=100, sources=sources, export_name="fmrt_paper.pt",
                      val_real=val_real or {})
    if a.smoke:
        cfg.preset, cfg.batch_size, cfg.size, cfg.max_steps, cfg.workers = "tiny", 2, [128, 96], 2, 0
        cfg.epoch_steps, cfg.val_every, cfg.val_pairs, cfg.ckpt_every, cfg.log_every = 2, 2, 2, 2, 1
    elif not torch.cuda.is_available():
        raise SystemExit("no CUDA device: this recipe is for a GPU (use --smoke to check it on CPU)")
    path = train(cfg)
    print(f"weights: {path}")
    best = Path(cfg.out) / f"best_{cfg.export_name}"
    if val_real and best.is_file():
        print(f"best on the validation scenes ({cfg.select_on}): {best}")


def _labels_and_images(spec: str, flag: str):
    labels, sep, images = spec.partition("=")
    if not sep or not labels or not images:
        raise SystemExit(f"{flag} {spec!r}: expected LABELS=IMAGES (a label folder and the photo root it was made from)")
    for p in (labels, images):
        if not Path(p).is_dir():
            raise SystemExit(f"{flag} {spec!r}: {p} is not a folder")
    return labels, images


if __name__ == "__main__":
    main()
