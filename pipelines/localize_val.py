"""Localization on the validation scenes, per matcher (#14).

    python -m pipelines.localize_val [--scenes strecha_herz_jesus_p8,strecha_herz_jesus_p25]
        [--matchers fmrt,fmrt-guided] [--images ../shared/data/train_multiview]
        [--out outputs/localize_val] [--json F]

Every third image of a scene (sorted names, from the second on) is a query; the others are
reconstructed once with `reconstruct` (`fmrt`, exhaustive pairs, one mapping thread), and each
matcher localizes the queries against that model with `fmrt-sfm localize`'s SfM-model mode
(computed retrieval). Scenes with ground-truth cameras share one camera (the model's serves every
query); scenes without them (the British Museum's photo collection) get cameras per image, and
the label set's SfM (the teacher's, --labels) gives the reference poses and the queries'
intrinsics. Prints per query the pose error against the reference (the model Sim(3)-aligned on
the database cameras' centres; position in % of the camera spread, rotation in degrees; the
database cameras' own median rotation error after the alignment is the floor) and per matcher
the share of queries within (1 %, 1°), (2 %, 2°) and (5 %, 5°). Never run on the test sets.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

THRESHOLDS = ((1.0, 1.0), (2.0, 2.0), (5.0, 5.0))  # (position % of the camera spread, rotation °)


def main(argv=None) -> int:
    import numpy as np
    import pycolmap

    from fmrt_sfm.datasets.sfm_labels import VALIDATION_SCENES, SceneLabels, gt_cameras
    from fmrt_sfm.io.atomic import write_json_atomic
    from fmrt_sfm.localize import LocalizeOptions, localize_sfm_model
    from fmrt_sfm.localize.pnp import camera_to_string
    from fmrt_sfm.sfm.reconstruct import ReconstructOptions, reconstruct
    from pipelines.localize_sceaux import align_to_reference, query_errors

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="strecha_herz_jesus_p8,strecha_herz_jesus_p25")
    ap.add_argument("--matchers", default="fmrt,fmrt-guided")
    ap.add_argument("--images", type=Path, default=Path("../shared/data/train_multiview"))
    ap.add_argument("--labels", type=Path, default=Path("data/labels/train_multiview"))
    ap.add_argument("--out", type=Path, default=Path("outputs/localize_val"))
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)

    rows, per_matcher = {}, {m: [] for m in a.matchers.split(",")}
    for s in a.scenes.split(","):
        if s not in VALIDATION_SCENES:
            print(f"error: {s}: not a validation scene ({', '.join(sorted(VALIDATION_SCENES))})", file=sys.stderr)
            return 2
        scene = a.images / s
        gt, _ = gt_cameras(scene)
        intrinsics = None
        if not gt:  # the teacher's SfM of the scene: poses, and the queries' cameras
            lab = {im.name: im for im in SceneLabels(a.labels / f"{s}.h5").images}
            gt = {n: im.cam_from_world for n, im in lab.items()}
            intrinsics = {n: camera_to_string(im.camera) for n, im in lab.items()}
        names = sorted(p.name for p in (scene / "images").iterdir() if p.name in gt)
        queries = names[1::3]
        out = a.out / s
        db, qd = out / "db", out / "queries"
        if not db.is_dir():
            qd.mkdir(parents=True, exist_ok=True)
            db.mkdir(parents=True)
            for n in names:
                shutil.copy(scene / "images" / n, (qd if n in queries else db) / n)
        summ = reconstruct(db, out / "model", ReconstructOptions(
            matcher="fmrt", pairs="exhaustive", camera_mode="auto" if intrinsics else "single", mapping_threads=1),
            progress=False)
        rec = pycolmap.Reconstruction(str(out / "model" / "model"))
        cam = next(iter(rec.cameras.values()))
        camera = camera_to_string(cam)
        cams = {"camera": camera}
        if intrinsics:
            f = out / "query_intrinsics.txt"
            f.write_text("".join(f"{q} {intrinsics[q]}\n" for q in queries))
            cams = {"intrinsics": str(f)}
        ref = {n: {"cam_from_world": T} for n, T in gt.items()}
        aligned = align_to_reference(rec, ref, exclude=queries)
        if aligned is None:
            print(f"error: {out / 'model'}: fewer than 3 database views registered, nothing to align", file=sys.stderr)
            return 1
        M, extent, db_rot = aligned
        for m in per_matcher:
            r = localize_sfm_model(qd, out / "model", db, out / f"localize-{m}", LocalizeOptions(matcher=m, **cams),
                                   overwrite=True, progress=False)
            # the floor: how far the aligned model's own database cameras are from the reference
            row = {"registered": summ["images_registered"], "database": len(names) - len(queries),
                   "database_rotation_deg_median": round(float(np.median(db_rot)), 3) if len(db_rot) else None}
            row.update(query_errors(r, queries, M, extent, gt))
            per_matcher[m] += [(row[q].get("position_pct", np.inf), row[q].get("rotation_deg", np.inf)) for q in queries]
            rows[f"{s}/{m}"] = row
            print(f"{s:24s} {m:12s} {json.dumps(row)}", flush=True)
    print("\nshare of queries within (position % of the camera spread, rotation °):")
    print(f"{'matcher':14s} " + " ".join(f"({p:g} %, {r:g}°)" for p, r in THRESHOLDS) + "  queries  median pos % / rot °")
    for m, errs in per_matcher.items():
        e = np.asarray(errs, float).reshape(-1, 2)
        shares = [float(np.mean((e[:, 0] <= p) & (e[:, 1] <= r))) for p, r in THRESHOLDS]
        rows[f"summary/{m}"] = {"within": dict(zip([f"{p:g}%,{r:g}deg" for p, r in THRESHOLDS], shares)),
                                "queries": len(e), "median_position_pct": float(np.median(e[:, 0])),
                                "median_rotation_deg": float(np.median(e[:, 1]))}
        print(f"{m:14s} " + " ".join(f"{v:11.2f}" for v in shares) +
              f"  {len(e):7d}  {np.median(e[:, 0]):.3f} / {np.median(e[:, 1]):.3f}")
    if a.json:
        write_json_atomic(a.json, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
