"""Measurement script (not collected by pytest): how precise are FMRT's refined matches on real
photos with reference poses, and does the precision follow the model's own uncertainty?

For every pair of a multi-view scene (default ../shared/data/eval/multiview/sceaux, the
``sequential`` pairs), the fmrt matcher runs at ``--resize`` and each match's error is its
distance to the true epipolar line in image 1 (px at the evaluation resolution; the pose-free
component of the error, so a lower bound of the 2-D error). Printed:

* read-outs of the same fine heatmaps: eq. 12's expectation (what the model uses), the heatmap
  squared and renormalised, the expectation over the argmax's 3×3 neighbourhood, the argmax,
  and no refinement at all (the coarse cell centre);
* the error per fifth of the matches ranked by the expectation's standard deviation and by the
  coarse confidence.

Run: ``python -m pipelines.fine_precision [--weights W] [--scene DIR] [--pairs all] [--json F]``
(≈ 1 min for 10 pairs on one core). Numbers for the shipped weights: docs/training.md.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Dict, List

import numpy as np
import torch

from fmrt_sfm.matchers.registry import conf_for
from fmrt_sfm.datasets.multiview import MultiViewDataset
from fmrt_sfm.eval import metrics as M
from fmrt_sfm.eval.runner import resized_hw
from fmrt_sfm.io.atomic import write_json_atomic
from fmrt_sfm.io.paths import SHARED_DATA
from fmrt_sfm.matchers.registry import load_matcher
from fmrt_sfm.model.fmrt import to_original

DATA = SHARED_DATA


def readouts(heat: torch.Tensor, grid: torch.Tensor, win: int) -> Dict[str, torch.Tensor]:
    """Offsets in window units (K×2) from K×win² heatmaps, four ways, and no offset."""
    out = {"expectation (eq. 12)": heat @ grid}
    h2 = heat ** 2
    out["squared, renormalised"] = (h2 / h2.sum(1, keepdim=True)) @ grid
    am = heat.argmax(1)
    idx = torch.arange(win * win, device=heat.device)
    near = ((idx[None] // win - (am // win)[:, None]).abs() <= 1) & ((idx[None] % win - (am % win)[:, None]).abs() <= 1)
    hl = heat * near
    out["3x3 around argmax"] = (hl / hl.sum(1, keepdim=True)) @ grid
    out["argmax"] = grid[am]
    out["none (coarse cell centre)"] = torch.zeros_like(out["argmax"])
    return out


def epipolar_px(k0, k1, sample, resize) -> np.ndarray:
    """Distance (px at the evaluation resolution) of each k1 to the true epipolar line of k0."""
    K0, K1, T = (np.asarray(sample[k], np.float64) for k in ("K0", "K1", "T_0to1"))
    h1, w1 = sample["image1"].shape[:2]
    s = resized_hw(sample["image1"].shape, resize)[0] / w1 if resize else 1.0
    # symmetric_epipolar_distance is the squared normalized distance summed over both images
    return np.sqrt(M.symmetric_epipolar_distance(k0, k1, T, K0, K1) / 2) * 0.5 * (K1[0, 0] + K1[1, 1]) * s


def measure(scene: Path, pairs: str, weights, resize: int) -> Dict[str, object]:
    torch.set_num_threads(1)
    ds = MultiViewDataset(scene, pairs=pairs)
    m = load_matcher(conf_for("fmrt", weights, resize or 0))
    fmb = m.model.fmb
    errs: Dict[str, List[np.ndarray]] = {}
    std, conf = [], []
    for i in range(len(ds)):
        s = ds[i]
        with torch.inference_mode():
            f0, f1 = m.extract(m.prepare(s["image0"])), m.extract(m.prepare(s["image1"]))
            out = m.model.match_extracted(f0, f1, return_heatmaps=True)
        k0 = to_original(out["keypoints0"], f0["scale"]).numpy()
        base1 = out["keypoints1_coarse"]
        for name, ex in readouts(out["heatmap"], fmb.grid, fmb.win).items():
            k1 = to_original(base1 + ex * fmb.radius_px, f1["scale"]).numpy()
            errs.setdefault(name, []).append(epipolar_px(k0, k1, s, resize))
        std.append(out["std"].numpy())
        conf.append(out["confidence"].numpy())
        print(f"pair {i + 1}/{len(ds)}: {len(k0)} matches", flush=True)
    e = {k: np.concatenate(v) for k, v in errs.items()}
    std, conf = np.concatenate(std), np.concatenate(conf)
    res: Dict[str, object] = {"scene": str(scene), "pairs": pairs, "resize": resize, "matches": int(len(std)),
                              "readouts": {}, "by_std": [], "by_confidence": []}
    for k, v in e.items():
        res["readouts"][k] = {"median_px": float(np.median(v)), "within_0.5px": float(np.mean(v < 0.5)),
                              "within_1px": float(np.mean(v < 1)), "within_2px": float(np.mean(v < 2))}
    ref = e["expectation (eq. 12)"]
    for key, a in (("by_std", std), ("by_confidence", -conf)):  # fifths from most to least certain
        order = np.argsort(a, kind="stable")
        for q, part in enumerate(np.array_split(order, 5)):
            res[key].append({"fifth": q + 1, "median_px": float(np.median(ref[part])),
                             "within_1px": float(np.mean(ref[part] < 1))})
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", type=Path, default=DATA / "eval" / "multiview" / "sceaux")
    ap.add_argument("--pairs", default="sequential", help="all | sequential | a pairs file (multiview reader)")
    ap.add_argument("--weights", type=Path, default=None, help="FMRT weights (default: the shipped ones)")
    ap.add_argument("--resize", type=int, default=640)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    if not a.scene.is_dir():
        raise SystemExit(f"{a.scene}: scene folder not found (set FMRT_SHARED_DATA or pass --scene)")
    res = measure(a.scene, a.pairs, a.weights, a.resize)
    print(f"\n{res['matches']} matches, {a.scene.name} ({a.pairs}), {a.resize} px; error to the true epipolar line")
    print("| read-out | median px | ≤ 0.5 px | ≤ 1 px | ≤ 2 px |\n|---|---|---|---|---|")
    for k, v in res["readouts"].items():
        print(f"| {k} | {v['median_px']:.2f} | {v['within_0.5px']:.2f} | {v['within_1px']:.2f} | {v['within_2px']:.2f} |")
    print("\n| fifth (most → least certain) | by std: median px | ≤ 1 px | by confidence: median px | ≤ 1 px |")
    print("|---|---|---|---|---|")
    for s, c in zip(res["by_std"], res["by_confidence"]):
        print(f"| {s['fifth']} | {s['median_px']:.2f} | {s['within_1px']:.2f} | {c['median_px']:.2f} | {c['within_1px']:.2f} |")
    if a.json:
        write_json_atomic(a.json, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
