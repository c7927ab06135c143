"""Sceaux castle leave-out: two real photos localized against an SfM model of the nine others.

Data: the 11 views of eval/multiview/sceaux (2832×2128, openMVG reference poses) under
$FMRT_SHARED_DATA or ../shared/data next to the clone (or --data), downscaled to a 640 px longer
side.

Method:
1. a COLMAP model of 9 views with ``reconstruct`` (exhaustive pairs, one shared camera);
2. the 2 left-out views (100_7103, 100_7107) localized against it with ``localize_sfm_model``
   (retrieval k = 10, i.e. all 9 views; PnP at 12 px; the query camera is the model's refined
   camera: the same device took every view);
3. the model similarity-aligned to the reference frame by its 9 camera centres (pycolmap LO-RANSAC
   Sim3), the query poses mapped with the same similarity, and their errors reported in % of the
   camera spread (max distance of the reference centres from their centroid, ~4.9 units) and
   degrees. The mapped views themselves are ~1° from the reference (it was computed on undistorted
   images with another principal point): that is the rotation floor.

    python -m pipelines.localize_sceaux [--matchers sift fmrt] [--out outputs/localize_sceaux]
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any, Dict, Optional

import cv2
import numpy as np
import pycolmap

from fmrt_sfm.datasets.multiview import MultiViewDataset
from fmrt_sfm.errors import UserError
from fmrt_sfm.localize import LocalizeOptions, apply_similarity, localize_sfm_model, pose_errors
from fmrt_sfm.localize.pnp import camera_to_string
from fmrt_sfm.sfm.colmap import align_to_reference_centres
from fmrt_sfm.sfm.reconstruct import ReconstructOptions, reconstruct

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("FMRT_SHARED_DATA", REPO.parent / "shared" / "data")) / "eval" / "multiview" / "sceaux"
LEFT_OUT = ("100_7103.JPG", "100_7107.JPG")


def prepare(data: Path, out: Path, side: int = 640):
    """The 9 database views and the 2 left-out ones, downscaled (written once)."""
    db, qd = out / "images" / "db", out / "images" / "queries"
    if not (db.is_dir() and qd.is_dir()):
        db.mkdir(parents=True, exist_ok=True)
        qd.mkdir(parents=True, exist_ok=True)
        for f in sorted(data.glob("100_71*.JPG")):
            im = cv2.imread(str(f))
            s = side / max(im.shape[:2])
            cv2.imwrite(str((qd if f.name in LEFT_OUT else db) / f.name),
                        cv2.resize(im, None, fx=s, fy=s, interpolation=cv2.INTER_AREA), [cv2.IMWRITE_JPEG_QUALITY, 92])
    return db, qd


def align_to_reference(rec, ref: Dict[str, Any], exclude=LEFT_OUT):
    """Sim(3) taking the model ``rec`` into the reference frame, fitted on the camera centres of
    the reference views not in ``exclude``; returns (4×4 matrix, extent of the reference centres =
    max distance from their centroid, rotation errors of the mapped views after the alignment —
    the floor for localized queries), or None when fewer than 3 views are shared."""
    centres = {n: -c["cam_from_world"][:3, :3].T @ c["cam_from_world"][:3, 3] for n, c in ref.items()}
    sim, _ = align_to_reference_centres(rec, {n: centres[n] for n in centres if n not in exclude})
    if sim is None:
        return None
    M = np.asarray(sim.matrix())
    c = np.stack(list(centres.values()))
    extent = float(np.linalg.norm(c - c.mean(0), axis=1).max())
    db_rot = []
    for im in rec.images.values():
        T = np.eye(4)
        T[:3] = np.asarray(im.cam_from_world().matrix())
        db_rot.append(pose_errors(apply_similarity(T, M), ref[im.name]["cam_from_world"])[1])
    return M, extent, db_rot


def run(matcher: str, out: Path, data: Path = DATA, resize: Optional[int] = None, weights: Optional[str] = None
        ) -> Dict[str, Any]:
    tag = matcher.replace("+", "-")
    db, qd = prepare(data, out)
    result: Dict[str, Any] = {"matcher": matcher, "queries": list(LEFT_OUT)}
    # 1. the model of the 9 views
    try:
        s = reconstruct(db, out / f"model-{tag}", ReconstructOptions(matcher=matcher, pairs="exhaustive",
                                                                     camera_mode="single", resize=resize,
                                                                     weights=weights, precision="fp32"))
    except UserError as e:
        return {**result, "error": f"reconstruction failed: {e}"}
    result["model"] = {"registered": s["images_registered"], "of": s["images_given"], "points3D": s["points3D"]}
    rec = pycolmap.Reconstruction(str(out / f"model-{tag}" / "model"))
    # 2. the 2 left-out views, with the model's camera
    camera = camera_to_string(next(iter(rec.cameras.values())))
    res = localize_sfm_model(qd, out / f"model-{tag}", db, out / f"localize-{tag}",
                             LocalizeOptions(matcher=matcher, camera=camera, resize=resize, weights=weights),
                             overwrite=True)
    # 3. errors in the reference frame
    ref = MultiViewDataset(data).cameras()
    aligned = align_to_reference(rec, ref)
    if aligned is None:
        return {**result, "error": "model could not be aligned to the reference (< 3 common views)"}
    M, extent, db_rot = aligned
    per = {}
    for q in LEFT_OUT:
        e = res.log["queries"][q]
        if q in res.poses:
            dp, dr = pose_errors(apply_similarity(res.poses[q], M), ref[q]["cam_from_world"])
            per[q] = {"status": e["status"], "inliers": e["inliers"], "position_error": dp,
                      "position_error_pct_extent": 100 * dp / extent, "rotation_error": dr}
        else:
            per[q] = {"status": e["status"], "message": e.get("message")}
    result.update(per_query=per, extent=extent, mapped_views_median_rotation_error=float(np.median(db_rot)))
    return result


def format_result(r: Dict[str, Any]) -> str:
    lines = [f"Sceaux leave-out, {r['matcher']}"]
    if "error" in r:
        return lines[0] + f": {r['error']}"
    m = r["model"]
    lines.append(f"  model: {m['registered']}/{m['of']} views, {m['points3D']} points; reference camera spread "
                 f"{r['extent']:.2f} units; mapped views vs reference: median "
                 f"{r['mapped_views_median_rotation_error']:.2f}°")
    for q, v in r["per_query"].items():
        if "position_error" in v:
            lines.append(f"  {q}: {v['status']}, {v['inliers']} inliers, position {v['position_error']:.4f} "
                         f"({v['position_error_pct_extent']:.2f} % of the spread), "
                         f"rotation {v['rotation_error']:.2f}°")
        else:
            lines.append(f"  {q}: {v['status']} ({v.get('message')})")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--matchers", nargs="+", default=["sift"])
    p.add_argument("--data", type=Path, default=DATA, help="the Sceaux folder (default: %(default)s)")
    p.add_argument("--out", type=Path, default=REPO / "outputs" / "localize_sceaux")
    p.add_argument("--fmrt-resize", type=int, default=640, help="longer side for fmrt* (default 640)")
    p.add_argument("--weights", help="FMRT weight file (default: the shipped one)")
    a = p.parse_args(argv)
    if not a.data.is_dir():
        p.error(f"{a.data}: Sceaux folder not found (set FMRT_SHARED_DATA or pass --data)")
    results = []
    for m in a.matchers:
        fm = m.startswith("fmrt")
        r = run(m, a.out, a.data, resize=a.fmrt_resize if fm else None, weights=a.weights if fm else None)
        results.append(r)
        print(format_result(r))
    (a.out / "results.json").write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
