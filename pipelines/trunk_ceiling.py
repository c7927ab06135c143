"""What each frozen trunk gives before any training (issue #14, item 6), on the validation pairs.

    python -m pipelines.trunk_ceiling --labels LABELS --images ../shared/data/train_multiview [--json OUT.json]

Rows, all on the same validation pairs (fmrt_sfm.training.validation; never the test sets):
``xfeat-mnn`` (XFeat's fused 1/8 descriptors, mutual NN over the 1/8 grid, cell centres),
``disk-mnn`` (DISK's dense 128-d descriptors sampled at the same cell centres, mutual NN),
the shipped ``fmrt`` (the trained layers on top of XFeat) and, for reference, ``sift`` and
``disk+lightglue``. Time per image of each trunk is printed too.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch


def disk_mnn(resize: int):
    from fmrt_sfm.image import preprocess
    from fmrt_sfm.matchers.registry import load_matcher
    from fmrt_sfm.model.fmb import coarse_grid
    from fmrt_sfm.model.fmrt import to_original

    disk = load_matcher("disk+lightglue").disk
    times = []

    @torch.inference_mode()
    def feats(im):
        p = preprocess(im, resize)
        x = p.image.repeat(1, 3, 1, 1)
        ph, pw = (-x.shape[-2]) % 16, (-x.shape[-1]) % 16  # DISK's U-Net needs multiples of 16
        x = torch.nn.functional.pad(x, (0, pw, 0, ph))
        t = time.perf_counter()
        _, dense = disk.heatmap_and_dense_descriptors(x)  # 1×128×H×W
        times.append(time.perf_counter() - t)
        h, w = p.image.shape[-2] // 8, p.image.shape[-1] // 8
        g = coarse_grid(h, w).round().long().clamp(max=max(p.image.shape[-2:]) - 1)
        d = dense[0][:, g[:, 1].clamp(max=p.image.shape[-2] - 1), g[:, 0].clamp(max=p.image.shape[-1] - 1)]
        return torch.nn.functional.normalize(d, dim=0), p.mask[0].flatten(), coarse_grid(h, w), p.scale

    def match(im0, im1):
        d0, m0, g0, s0 = feats(im0)
        d1, m1, g1, s1 = feats(im1)
        sim = d0.T @ d1
        sim[~m0] = -2
        sim[:, ~m1] = -2
        j = sim.argmax(1)
        i = torch.arange(len(j))
        ok = (sim.argmax(0)[j] == i) & m0
        return to_original(g0[i[ok]], s0).numpy(), to_original(g1[j[ok]], s1).numpy()

    match.times = times
    return match


def matcher_fn(name: str, resize: int):
    from fmrt_sfm.matchers.registry import conf_for, load_matcher

    m = load_matcher(conf_for(name, resize=resize))
    times = []

    def match(im0, im1):
        with torch.inference_mode():
            t = time.perf_counter()
            f0 = m.extract(m.prepare(im0))
            times.append(time.perf_counter() - t)
            f1 = m.extract(m.prepare(im1))
            r = m.match(f0, f1)
        return r["keypoints0"], r["keypoints1"]

    match.times = times
    return match


def main(argv=None) -> int:
    from fmrt_sfm.training.validation import validate_real, validation_pairs

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--labels", type=Path, required=True)
    ap.add_argument("--images", type=Path, required=True)
    ap.add_argument("--pairs", type=int, default=48)
    ap.add_argument("--resize", type=int, default=640)
    ap.add_argument("--rows", default="xfeat-mnn,disk-mnn,fmrt,sift,disk+lightglue")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--ransac-runs", type=int, default=16, help="pose estimates per pair (docs/training.md, "
                    "'A smoother validation'; 1: the protocol of the committed trunk-ceiling log)")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    pairs = validation_pairs(a.labels, a.images, num_pairs=a.pairs)
    print(f"{len(pairs)} validation pairs from {len({p.labels.scene for p in pairs})} scenes, resize {a.resize}")
    rows = {}
    for name in a.rows.split(","):
        fn = disk_mnn(a.resize) if name == "disk-mnn" else matcher_fn("trunk-mnn" if name == "xfeat-mnn" else name,
                                                                       a.resize)
        s, recs = validate_real(fn, pairs, ransac_runs=a.ransac_runs)
        s["s_per_image_trunk"] = float(np.median(fn.times)) if fn.times else float("nan")
        rows[name] = s
        print(f"{name:16s} AUC@5/10/20 {s['real_auc@5']:5.1f} {s['real_auc@10']:5.1f} {s['real_auc@20']:5.1f}  "
              f"epi@1px {s['real_epi@1px']:.2f}  epi@3px {s['real_epi@3px']:.2f}  matches {s['real_matches_per_pair']:6.0f}"
              f"  s/pair {s['real_s_per_pair']:.2f}  s/image (extract) {s['s_per_image_trunk']:.2f}", flush=True)
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
