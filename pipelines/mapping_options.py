"""How `reconstruct` turns matches into cameras, per option set, on the validation scenes (#14).

    python -m pipelines.mapping_options --labels LABELS --images ../shared/data/train_multiview \\
        [--matcher fmrt] [--out outputs/mapping_options] [--scenes a,b]

Each validation scene is matched once (exhaustive pairs, the match folder reused by every
variant through `reconstruct --matches`), then reconstructed with each option set (into
OUT/SCENE/MATCHER/VARIANT); the cameras are scored by the pairwise relative-pose error against
the reference — the scene's ground-truth cameras where it has them, else the label set's SfM
cameras — as AUC@5/10/20 over all pairs of reference images (an unregistered image makes its
pairs failures). Never run on the test sets.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Dict

import numpy as np

VARIANTS = {
    "colmap-verification": {"verify_min_inlier_ratio": 0.25, "verify_max_num_trials": 10000},
    "hloc-verification": {"verify_min_inlier_ratio": 0.1, "verify_max_num_trials": 20000},
}


def reference_poses(labels: Path, images: Path, scene: str) -> Dict[str, np.ndarray]:
    from fmrt_sfm.datasets.sfm_labels import SceneLabels, gt_cameras

    gt, _ = gt_cameras(images / scene)
    if gt:
        return gt
    lab = SceneLabels(labels / f"{scene}.h5")
    return {im.name: im.cam_from_world for im in lab.images}


def score(model, ref: Dict[str, np.ndarray]) -> Dict[str, float]:
    """Registered reference images and pose AUC@5/10/20 of ``model`` (folder or Reconstruction)."""
    from fmrt_sfm.eval.model_agreement import camera_agreement

    res = camera_agreement(model, ref)
    res.pop("per_image")
    return res


def main(argv=None) -> int:
    from fmrt_sfm.datasets.sfm_labels import read_index
    from fmrt_sfm.sfm.reconstruct import ReconstructOptions, StageFailed, reconstruct
    from fmrt_sfm.training.real_pairs import split_scenes

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--labels", type=Path, required=True)
    ap.add_argument("--images", type=Path, required=True)
    ap.add_argument("--matcher", default="fmrt")
    ap.add_argument("--resize", type=int)
    ap.add_argument("--out", type=Path, default=Path("outputs/mapping_options"))
    ap.add_argument("--scenes")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    scenes = a.scenes.split(",") if a.scenes else split_scenes(read_index(a.labels), "val")
    rows = {}
    for s in scenes:
        ref = reference_poses(a.labels, a.images, s)
        match_dir = (a.out / s / f"matches-{a.matcher}").resolve()
        for v in a.variants.split(","):
            t = time.time()
            opts = ReconstructOptions(matcher=a.matcher, pairs="exhaustive", resize=a.resize, matches=str(match_dir),
                                      **VARIANTS[v])
            try:
                # one folder per matcher and variant: a second matcher's run into the same --out is
                # its own reconstruction, not a refused overwrite of the first one's
                summ = reconstruct(a.images / s / "images", a.out / s / a.matcher / v, opts, progress=False)
                r = {**score(Path(summ["model"]), ref), "attempts": [x["registered"] for x in summ["mapping_attempts"]],
                     "verified_pairs": summ["verified_pairs"]}
            except StageFailed as e:
                r = {"error": str(e)}
            r["s"] = round(time.time() - t, 1)
            rows[f"{s}/{v}"] = r
            print(f"{s:24s} {v:22s} {json.dumps(r)}", flush=True)
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
