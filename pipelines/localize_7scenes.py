"""7-Scenes stairs: the query sequences localized against the mapping sequences, metric thresholds.

Data: eval/rgbd/7scenes_stairs under $FMRT_SHARED_DATA or ../shared/data next to the clone (or
--data) — 3 consecutive frames of each of the 4 sequences (640×480, depth, metric camera-to-world
poses); TestSplit = sequences 1 and 4 (6 queries), TrainSplit = 2 and 3 (6 mapping frames). Twelve
frames are far too few for accuracy claims: these tables show that the pipeline runs on real metric
data, nothing more.

Two references, both with the known mapping poses and the colour camera (fx = fy = 525,
c = (320, 240)) for every frame:

A. **SfM model triangulated into the GT poses.** A COLMAP model of the 6 mapping frames with their
   GT poses (``reference_model_from_poses``); matches are triangulated into it (``reconstruct`` with
   ``ReconstructOptions(reference=...)``, exhaustive pairs) and the queries localized with
   ``localize_sfm_model`` (PnP at 12 px). Within a sequence the 3 frames are millimetres apart, so
   only the pairs across sequences 2–3 (1.4 m apart) can triangulate.
B. **RGB-D database.** Each mapping frame becomes an InLoc cutout whose XYZcut is its depth
   back-projected (registered to the colour camera) and whose alignment is its world_from_cam
   (``write_rgbd_database``); ``localize_inloc`` lifts matches through depth and runs pooled PnP
   (InLoc's 48 px at 4032 px, i.e. 7.6 px here).

Accuracy: the share of queries within (0.25 m, 10°), (0.5 m, 10°), (1.0 m, 10°) per query sequence;
a query with no pose is a miss.

    python -m pipelines.localize_7scenes [--matchers sift fmrt] [--out outputs/localize_7scenes]
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any, Dict, Optional

import pycolmap

from fmrt_sfm.datasets import rgbd7scenes as S
from fmrt_sfm.errors import UserError
from fmrt_sfm.localize import (LocalizeOptions, evaluate_poses, format_accuracy_table, localize_inloc,
                               localize_sfm_model, read_poses, reference_model_from_poses, write_poses,
                               write_rgbd_database)
from fmrt_sfm.localize.pnp import camera_to_string
from fmrt_sfm.sfm.reconstruct import ReconstructOptions, reconstruct

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("FMRT_SHARED_DATA", REPO.parent / "shared" / "data")) / "eval" / "rgbd" / "7scenes_stairs"


def prepare(data: Path, out: Path) -> Dict[str, Any]:
    """GT poses, the query list, the reference model (A) and the RGB-D database (B), written once."""
    out.mkdir(parents=True, exist_ok=True)
    mapping, queries = S.list_frames(data, "train"), S.list_frames(data, "test")
    K = S.COLOR_K  # pixel-centre convention (top-left pixel centre = 0); COLMAP's is +0.5
    cam = pycolmap.Camera(model="PINHOLE", width=640, height=480,
                          params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])
    gt_path, qlist = out / "gt_poses.txt", out / "queries.txt"
    if not gt_path.is_file():
        gt = {f.name: S.load_frame(data, f, depth="none")["cam_from_world"] for f in queries}
        write_poses(gt_path, gt, labels={n: n.split("/")[0] for n in gt})  # split = the sequence
        qlist.write_text("".join(f"{f.name}\n" for f in queries))
    ref_model = out / "reference_gt_poses"
    if not (ref_model / "images.bin").is_file():
        reference_model_from_poses(ref_model, {f.name: (cam, S.load_frame(data, f, depth="none")["cam_from_world"])
                                               for f in mapping})
    rgbd = out / "rgbd_database"
    if not (rgbd / "database").is_dir():
        frames = []
        for f in mapping:
            d = S.load_frame(data, f)
            frames.append((f.name, f.color, d["depth"], d["K"], d["world_from_cam"]))
        write_rgbd_database(rgbd, frames, floor="stairs")
    return {"gt": gt_path, "queries": qlist, "reference": ref_model, "rgbd": rgbd, "camera": camera_to_string(cam)}


def evaluate(res, gt: Path) -> Dict[str, Any]:
    truth, labels = read_poses(gt, with_labels=True)
    rep = evaluate_poses(res.poses, truth, labels=labels)  # no pose at all is a valid (all-miss) result
    return {"summary": res.summary, "accuracy": rep.to_dict(), "table": format_accuracy_table(rep)}


def run(matcher: str, out: Path, data: Path = DATA, resize: Optional[int] = None, weights: Optional[str] = None
        ) -> Dict[str, Any]:
    p = prepare(data, out)
    tag = matcher.replace("+", "-")
    opts = LocalizeOptions(matcher=matcher, camera=p["camera"], resize=resize, weights=weights)
    result: Dict[str, Any] = {"matcher": matcher}
    # A. SfM model triangulated into the GT poses
    try:
        s = reconstruct(data, out / f"triangulated-{tag}",
                        ReconstructOptions(matcher=matcher, pairs="exhaustive", reference=str(p["reference"]),
                                           resize=resize, weights=weights, precision="fp32"))
        result["sfm_model"] = {"points3D": s["points3D"], "verified_pairs": s["verified_pairs"]}
        res = localize_sfm_model(p["queries"], out / f"triangulated-{tag}", data, out / f"localize-sfm-{tag}", opts,
                                 overwrite=True)
        result["sfm_model"].update(evaluate(res, p["gt"]))
    except UserError as e:  # nothing triangulated: no model to localize against
        result["sfm_model"] = {"error": str(e)}
    # B. RGB-D database through the InLoc mode
    res = localize_inloc(p["rgbd"], out / f"localize-rgbd-{tag}", opts, queries=p["queries"], query_images=data,
                         overwrite=True)
    result["rgbd"] = evaluate(res, p["gt"])
    return result


def format_result(r: Dict[str, Any]) -> str:
    def statuses(s: Dict[str, int]) -> str:
        return ", ".join(f"{k}: {v}" for k, v in s.items() if v and k != "queries")

    a, b = r["sfm_model"], r["rgbd"]
    title = f"7-Scenes stairs, {r['matcher']}"
    if "error" in a:
        out = [f"{title}, A. SfM model triangulated into the GT poses: {a['error']}"]
    else:
        out = [f"{title}, A. SfM model triangulated into the GT poses ({a['points3D']} 3D points; "
               f"{statuses(a['summary'])})\n{a['table']}"]
    out.append(f"{title}, B. RGB-D database ({statuses(b['summary'])})\n{b['table']}")
    return "\n\n".join(out)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--matchers", nargs="+", default=["sift"])
    p.add_argument("--data", type=Path, default=DATA, help="the 7scenes_stairs folder (default: %(default)s)")
    p.add_argument("--out", type=Path, default=REPO / "outputs" / "localize_7scenes")
    p.add_argument("--fmrt-resize", type=int, default=640)
    p.add_argument("--weights", help="FMRT weight file (default: the shipped one)")
    a = p.parse_args(argv)
    if not a.data.is_dir():
        p.error(f"{a.data}: 7-Scenes folder not found (set FMRT_SHARED_DATA or pass --data)")
    results = []
    for m in a.matchers:
        fm = m.startswith("fmrt")
        r = run(m, a.out, a.data, resize=a.fmrt_resize if fm else None, weights=a.weights if fm else None)
        results.append(r)
        print(format_result(r) + "\n")
    (a.out / "results.json").write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
