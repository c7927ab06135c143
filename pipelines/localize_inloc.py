"""InLoc localization (DUC1, DUC2): query photos against RGB-D scans, accuracy per floor.

Method, as hloc runs InLoc (Taira et al., CVPR 2018): each query is matched with its retrieved
database cutouts, the matches are lifted to 3D through the cutouts' XYZcut scans, and the pose is
solved per floor by PnP on the pooled 2D–3D matches (pycolmap LO-RANSAC at 48 px per 4032 px of
query longer side; a pose needs ≥ 12 inliers, as hloc accepts any; query camera: InLoc's
SIMPLE_PINHOLE f = W·28/36). A query with no pose is a miss. Accuracy: the share of queries within
(0.25 m, 10°), (0.5 m, 10°) and (1.0 m, 10°), per floor.

Data: ``--root`` is an InLoc layout (``database/cutouts/DUC{1,2}/`` with XYZcut,
``database/alignments/``, ``query/iphone7/``; datasets_spec/inloc.json) with ``--pairs`` (e.g.
hloc's ``pairs-query-netvlad40.txt``) and, where there is ground truth, ``--gt``; OUT/inloc-MATCHER/
poses.txt is in the online benchmark's format. Without ``--root`` the recipe renders an InLoc-style
set (``fmrt-sfm datasets generate inloc``, seed 1: per floor 2 scans × 12 cutouts, 6 queries and 1
deliberately unmatchable one, 640×480, exact ground truth) whose ground-truth co-visibility ranking
(top 20 cutouts) stands in for NetVLAD; 86 % is its ceiling.

    python -m pipelines.localize_inloc [--matchers sift fmrt] [--out outputs/localize_inloc]
    python -m pipelines.localize_inloc --root datasets/inloc --pairs pairs-query-netvlad40.txt --matchers fmrt
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Dict, Optional

from fmrt_sfm.localize import LocalizeOptions, evaluate_files, format_accuracy_table, localize_inloc
from fmrt_sfm.synthetic.generate import generate_inloc

REPO = Path(__file__).resolve().parents[1]
SEED = 1


def rendered(out: Path) -> Path:
    """The rendered InLoc-style set (written once) in ``out/inloc_rendered``."""
    root = out / "inloc_rendered"
    if not (root / "synthetic.json").is_file():
        generate_inloc(root, seed=SEED, queries=6, unmatchable=1, xyz_dtype="single")
    return root


def run(matcher: str, out: Path, root: Optional[Path] = None, pairs: Optional[str] = None, gt: Optional[Path] = None,
        resize: Optional[int] = None, weights: Optional[str] = None) -> Dict[str, Any]:
    if root is None:
        root = rendered(out)
        pairs, gt = str(root / "pairs-query-covis20.txt"), root / "query" / "gt_poses.txt"
    res = localize_inloc(root, out / f"inloc-{matcher.replace('+', '-')}",
                         LocalizeOptions(matcher=matcher, resize=resize, weights=weights, pairs=pairs), overwrite=True)
    report = evaluate_files(res.poses_path, gt) if gt and res.poses else None
    r = {"summary": res.summary, "accuracy": report.to_dict() if report else None, "seconds": res.log["seconds"],
         "table": format_accuracy_table(report) if report else ("no query localized" if gt else "no ground truth")}
    unmatchable = root / "query" / "unmatchable.txt"
    if unmatchable.is_file():  # the rendered set's textureless queries: a localizer should fail on them
        names = set(unmatchable.read_text().split())
        r["unmatchable"] = len(names)
        r["unmatchable_reported_failed"] = sum(res.log["queries"][q]["status"] != "ok" for q in names)
    return r


def format_result(matcher: str, r: Dict[str, Any]) -> str:
    head = f"InLoc, {matcher}: {r['summary']['ok']} of {r['summary']['queries']} queries localized"
    if "unmatchable" in r:
        head += f" (unmatchable reported failed: {r['unmatchable_reported_failed']}/{r['unmatchable']})"
    return f"{head}\n{r['table']}"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--matchers", nargs="+", default=["sift"])
    p.add_argument("--root", type=Path, help="an InLoc layout (default: render the InLoc-style set into --out)")
    p.add_argument("--pairs", help="query → cutout retrieval pairs, hloc format (with --root)")
    p.add_argument("--gt", type=Path, help="ground-truth poses 'name qw qx qy qz tx ty tz floor' (with --root)")
    p.add_argument("--out", type=Path, default=REPO / "outputs" / "localize_inloc")
    p.add_argument("--fmrt-resize", type=int, default=640, help="longer side for fmrt* (default 640: the images')")
    p.add_argument("--weights", help="FMRT weight file (default: the shipped one)")
    a = p.parse_args(argv)
    if a.root is None and (a.pairs or a.gt):
        p.error("--pairs and --gt go with --root (the rendered set brings its own)")
    results = {}
    for m in a.matchers:
        fm = m.startswith("fmrt")
        results[m] = run(m, a.out, a.root, a.pairs, a.gt, resize=a.fmrt_resize if fm else None,
                         weights=a.weights if fm else None)
        print(format_result(m, results[m]) + "\n")
    (a.out / "results.json").write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
