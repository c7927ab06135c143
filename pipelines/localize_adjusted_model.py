"""Localization against a model whose keypoints the keypoint adjustment moved (validation, #14).

    python -m pipelines.localize_adjusted_model [--scene strecha_herz_jesus_p8]
        [--images ../shared/data/train_multiview] [--out outputs/localize_adjusted_model] [--json F]

`fmrt-sfm localize` lifts a query match to the model's 3D point by the position of its database
keypoint (within --lift-radius, 2 px), and it matches with the adjustment off; `reconstruct`'s
`fmrt` conf moves model keypoints by up to 2 px. This builds the model of a validation scene
without two of its views, twice (`--keypoint-adjustment photometric` and `none`; exhaustive pairs,
one shared camera, one mapping thread), localizes the two views against each and prints per query
the matches, the lifted 2D–3D correspondences, PnP inliers and the pose error against the scene's
ground-truth cameras (the model Sim(3)-aligned by its camera centres; position in % of the camera
spread). Never run on the test sets.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path


def main(argv=None) -> int:
    from fmrt_sfm.io.atomic import write_json_atomic
    import pycolmap

    from fmrt_sfm.datasets.sfm_labels import gt_cameras
    from fmrt_sfm.localize import LocalizeOptions, localize_sfm_model
    from fmrt_sfm.localize.pnp import camera_to_string
    from fmrt_sfm.sfm.reconstruct import ReconstructOptions, reconstruct
    from pipelines.localize_sceaux import align_to_reference, query_errors

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="strecha_herz_jesus_p8")
    ap.add_argument("--images", type=Path, default=Path("../shared/data/train_multiview"))
    ap.add_argument("--out", type=Path, default=Path("outputs/localize_adjusted_model"))
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    scene = a.images / a.scene
    gt, _ = gt_cameras(scene)
    if not gt:
        print(f"error: {scene}: no ground-truth cameras (pick a scene with them, e.g. strecha_herz_jesus_p8)",
              file=sys.stderr)
        return 2
    names = sorted(p.name for p in (scene / "images").iterdir() if p.name in gt)
    queries = (names[len(names) // 3], names[2 * len(names) // 3])
    db, qd = a.out / "db", a.out / "queries"
    if not db.is_dir():
        db.mkdir(parents=True)
        qd.mkdir(parents=True, exist_ok=True)
        for n in names:
            shutil.copy(scene / "images" / n, (qd if n in queries else db) / n)
    ref = {n: {"cam_from_world": T} for n, T in gt.items()}
    rows = {}
    for ka in ("photometric", "none"):
        s = reconstruct(db, a.out / f"model-{ka}", ReconstructOptions(
            matcher="fmrt", pairs="exhaustive", camera_mode="single", keypoint_adjustment=ka, mapping_threads=1),
            progress=False)
        rec = pycolmap.Reconstruction(str(a.out / f"model-{ka}" / "model"))
        cam = next(iter(rec.cameras.values()))
        camera = camera_to_string(cam)
        r = localize_sfm_model(qd, a.out / f"model-{ka}", db, a.out / f"localize-{ka}",
                               LocalizeOptions(matcher="fmrt", camera=camera), overwrite=True, progress=False)
        M, extent, _ = align_to_reference(rec, ref, exclude=queries)
        row = {"registered": s["images_registered"], "points3D": s["points3D"],
               **query_errors(r, queries, M, extent, gt)}
        rows[ka] = row
        print(f"adjustment {ka:11s} {json.dumps(row)}", flush=True)
    if a.json:
        write_json_atomic(a.json, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
