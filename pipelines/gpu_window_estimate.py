"""What one GPU window can train: FLOPs per training pair of each preset and the data loader's pairs/s.

    python -m pipelines.gpu_window_estimate --pack pack [--pairs 100] [--json F]

For each preset at its training crop (``cpu``: the pack's config, 320×240, v8's fine sampling;
``paper``: 640×480, the paper's) it counts the forward FLOPs of one training forward pass
(torch.utils.flop_counter, batch 2 of homographic pairs) and times one forward + backward on one
CPU thread. Forward + backward is taken as 3× the forward count (the counter's formula for the
backward of grouped convolutions ignores the groups, so its own backward count is far too high for
the depth-wise blocks; the frozen trunk needs no backward at all, so 3× is an upper bound for
``cpu``). Each of the pack's sources is timed on one thread for --pairs pairs (the rendered
source over its first scenes, building them included) at both crops, and the config's mix gives
the loader's pairs/s per core. docs/training.md, "The GPU window", has the numbers and what they decide.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def flops_and_time(preset: str, size, overrides, init_weights=None, photos=None):
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from fmrt_sfm.config import get_config
    from fmrt_sfm.model import FMRT
    from fmrt_sfm.training.collate import collate
    from fmrt_sfm.training.homographic import HomographicPairs, list_images
    from fmrt_sfm.training.losses import fmrt_loss
    from fmrt_sfm.training.supervision import coarse_supervision

    cfg = get_config(preset, **overrides)
    model = FMRT(cfg).train()
    if init_weights:
        from fmrt_sfm.weights import as_float32, read_weights

        model.load_state_dict(as_float32(read_weights(init_weights)[1]))
    ds = HomographicPairs(list_images(photos)[:8], size=tuple(size), length=2, seed=0)
    batch = collate([ds[0], ds[1]])
    batch.update(coarse_supervision(batch))
    with torch.no_grad(), FlopCounterMode(display=False, depth=2) as fc:
        model(dict(batch))
    per_module = {k: sum(v.values()) / 2 for k, v in fc.get_flop_counts().items() if k.count(".") == 1}
    fwd = fc.get_total_flops() / 2
    t = time.perf_counter()
    out = model(dict(batch))
    fmrt_loss(out, batch, cfg, model.fmb.radius_px)["loss"].backward()
    seconds = (time.perf_counter() - t) / 2
    return {"params_M": sum(p.numel() for p in model.parameters()) / 1e6,
            "trainable_M": sum(p.numel() for p in model.parameters() if p.requires_grad) / 1e6,
            "fwd_gflop": fwd / 1e9, "fwd_bwd_gflop": 3 * fwd / 1e9,
            "by_module_gflop": {k: v / 1e9 for k, v in per_module.items()}, "cpu_s_per_pair_fwd_bwd": seconds}


def loader(cfg_dict, size, pairs: int):
    from fmrt_sfm.training.sources import SOURCES, source_kind
    from fmrt_sfm.training.train import TrainConfig

    cfg = TrainConfig.from_dict({**cfg_dict, "size": list(size), "batch_size": 1, "stop_at": 1e12})
    out = {}
    for name, spec in cfg.sources.items():
        ds = SOURCES[source_kind(name)](spec, cfg, 0)
        ds[0]
        t = time.perf_counter()
        for i in range(1, pairs + 1):
            ds[i]
        out[name] = {"s_per_pair": (time.perf_counter() - t) / pairs, "weight": float(spec.get("weight", 1.0))}
    w = sum(v["weight"] for v in out.values())
    mix = sum(v["weight"] / w * v["s_per_pair"] for v in out.values())
    return {"sources": out, "mix_s_per_pair": mix, "pairs_per_s_per_core": 1 / mix}


def main(argv=None) -> int:
    import cv2
    import torch

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pack", type=Path, default=Path("pack"))
    ap.add_argument("--pairs", type=int, default=100, help="pairs timed per source and crop (default 100)")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    cfg = json.loads((a.pack / "config.json").read_text())
    photos = cfg["sources"]["homographic"]["root"]
    res = {"cpu": flops_and_time("cpu", cfg["size"], cfg["model_overrides"], cfg["init_weights"], photos),
           "paper": flops_and_time("paper", [640, 480], {}, None, photos)}
    res["loader"] = {f"{w}x{h}": loader(cfg, (w, h), a.pairs) for w, h in (cfg["size"], [640, 480])}
    print(json.dumps(res, indent=1))
    if a.json:
        a.json.write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
