"""Localization against an InLoc-layout dataset (docs/conventions.md §6; hloc's ``localize_inloc``).

For each query:

1. **Retrieval.** The query's cutouts from an hloc pairs file (``query/iphone7/X.JPG
   database/cutouts/DUC1/…/…jpg`` lines), or the k (default 40) most similar cutouts by the
   VLAD-of-RootSIFT descriptor of fmrt_sfm.pairs.
2. **Matching.** Query ↔ cutouts through the match stage (queries unquantized; resumable).
3. **3D points.** Each match's cutout keypoint is looked up in the cutout's XYZcut (scan frame):
   bilinear interpolation of the four neighbouring pixels, falling back to the nearest pixel when a
   neighbour with non-zero weight is NaN (hloc's ``interpolate_scan``); points still NaN are
   dropped. They are mapped to the floor frame by the scan's ``P_after_GICP``
   (X_floor = P·[X_scan; 1]). Cutouts with fewer than ``min_cutout_matches`` (20) matches are
   skipped (hloc's ``skip_matches``).
4. **Pose.** The 2D–3D correspondences of all kept cutouts of a floor are pooled and given to
   :func:`pycolmap.estimate_and_refine_absolute_pose` with InLoc's query camera (SIMPLE_PINHOLE,
   f = W·28/36) and a threshold of 48 px at InLoc's full query size (4032 px longer side), scaled
   to the query's longer side. The floors (DUC1, DUC2) have separate world frames, so a query whose cutouts
   span both is solved per floor and the pose with most inliers is kept (with one floor this is
   hloc's pooled PnP). The pose is cam_from_world in that floor's frame.

Poses are written under the query's basename (``IMG_0731.JPG``), as hloc and the online
benchmark expect — or under the query names when two queries share a basename.
"""
from __future__ import annotations

import time
from collections import OrderedDict
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..log import logger
from ..datasets import inloc as D
from ..errors import UserError
from ..io import h5 as h5io
from ..io.stage import file_signature
from . import run as R
from .pnp import absolute_pose, camera_from_dict, camera_to_dict

DEFAULT_NUM_RETRIEVED = 40
RANSAC_THRESH_FULL_RES = 48.0  # px at the full InLoc query size (longer side D.QUERY_FULL_WIDTH = 4032)


class MissingScanError(UserError):
    """Retrieved cutouts lack their XYZcut (.jpg.mat) or their scan's alignment file."""


def interpolate_xyz(xyz: np.ndarray, kps: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Sample an H×W×3 point map at keypoints (N×2, pixel-centre convention: pixel (i, j) has its
    centre at x = j, y = i). Returns (N×3 points, valid mask).

    Bilinear over the four neighbouring pixels; neighbours with zero weight are ignored, so a point
    exactly on a pixel centre takes that pixel's value even next to unknown (NaN) pixels. Where a
    neighbour with non-zero weight is NaN, the nearest pixel is used instead; a point that is
    still NaN, or lies outside the image, is invalid.
    """
    xyz = np.asarray(xyz)
    H, W = xyz.shape[:2]
    kps = np.asarray(kps, np.float64).reshape(-1, 2)
    inside = (kps[:, 0] >= -0.5) & (kps[:, 0] <= W - 0.5) & (kps[:, 1] >= -0.5) & (kps[:, 1] <= H - 0.5)
    x = np.clip(kps[:, 0], 0, W - 1)
    y = np.clip(kps[:, 1], 0, H - 1)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    wx, wy = x - x0, y - y0
    lin = np.zeros((len(kps), 3), np.float64)
    for xi, yi, w in ((x0, y0, (1 - wx) * (1 - wy)), (x1, y0, wx * (1 - wy)),
                      (x0, y1, (1 - wx) * wy), (x1, y1, wx * wy)):
        v = xyz[yi, xi].astype(np.float64)
        lin += np.where((w > 0)[:, None], w[:, None] * v, 0.0)
    near = xyz[np.clip(np.rint(y), 0, H - 1).astype(np.int64), np.clip(np.rint(x), 0, W - 1).astype(np.int64)]
    bad = np.isnan(lin).any(1)
    out = np.where(bad[:, None], near.astype(np.float64), lin)
    valid = inside & np.isfinite(out).all(1)
    return out, valid


class _XYZCache:
    """A few recently used XYZcut arrays (queries retrieved in turn share cutouts)."""

    def __init__(self, root: Path, size: int = 8):
        self.root, self.size = root, size
        self._d: "OrderedDict[str, np.ndarray]" = OrderedDict()

    def get(self, c: D.Cutout) -> np.ndarray:
        if c.name in self._d:
            self._d.move_to_end(c.name)
            return self._d[c.name]
        xyz = D.load_xyzcut(self.root, c, np.float32)
        self._d[c.name] = xyz
        while len(self._d) > self.size:
            self._d.popitem(last=False)
        return xyz


def check_scans(root: Path, cutouts: Sequence[D.Cutout]) -> None:
    """Every cutout needs its XYZcut file and its scan's alignment; one error naming the first gap."""
    no_mat = [c for c in cutouts if not (root / (c.name + ".mat")).is_file()]
    if no_mat:
        raise MissingScanError(f"{root / (no_mat[0].name + '.mat')}: XYZcut file missing ({len(no_mat)} of "
                               f"{len(cutouts)} retrieved cutouts have none); the InLoc layout needs a .jpg.mat "
                               f"next to each cutout — get the scans or drop those cutouts from the pairs")
    seen = set()
    for c in cutouts:
        key = (c.floor, c.scan, c.building)
        if key in seen:
            continue
        seen.add(key)
        p = D.alignment_path(root, *key)
        if not p.is_file():
            raise MissingScanError(f"{p}: alignment of scan {c.scan} ({c.floor}) missing; the InLoc layout needs "
                                   f"database/alignments/<floor>/transformations/<building>_trans_<scan>.txt")


def _cutout_alias(name: str) -> Optional[str]:
    try:
        return D.parse_cutout(name).name
    except UserError:
        return None


def localize_inloc(root: R.PathLike, out: R.PathLike, opts: Optional[R.LocalizeOptions] = None,
                   queries: Optional[R.PathLike] = None, query_images: Optional[R.PathLike] = None,
                   overwrite: bool = False, progress: bool = True, client=None) -> R.LocalizeResult:
    """Localize queries against an InLoc-layout dataset at ``root``.

    Args:
        root: dataset root (``database/cutouts``, ``database/alignments``, ``query/iphone7``).
        out: output folder (see :mod:`fmrt_sfm.localize.run`).
        opts: :class:`~fmrt_sfm.localize.run.LocalizeOptions` (``pairs``: an hloc retrieval pairs
            file, relative paths resolved against ``root`` if not found as given).
        queries: folder of query images or a query list (default: ``root/query/iphone7``); list
            names are relative to ``query_images`` (default ``root``).
    """
    t0 = time.time()
    opts = (opts or R.LocalizeOptions()).validate()
    root, out = Path(root), Path(out)
    if not root.is_dir():
        raise UserError(f"{root}: InLoc dataset folder not found")
    all_cutouts = {c.name: c for c in D.list_cutouts(root)}
    if not all_cutouts:
        raise UserError(f"{root / D.CUTOUT_DIR}: no cutouts "
                        f"(<floor>/<scan>/<building>_cutout_<scan>_<yaw>_<pitch>.jpg)")
    if queries is None:
        D.list_queries(root)  # clear error when the folder is missing or empty
        queries = root / D.QUERY_DIR
    qs = R.read_queries(queries, query_images if query_images is not None else root)
    pairs_path = None
    if opts.pairs:
        pairs_path = Path(opts.pairs)
        if not pairs_path.is_file() and not pairs_path.is_absolute() and (root / pairs_path).is_file():
            pairs_path = root / pairs_path
    conf = R.matcher_conf(opts)
    fingerprint = {
        "mode": "inloc", "root": str(root.resolve()), "query_root": str(qs.root.resolve()), "queries": qs.names,
        "query_cameras": {n: camera_to_dict(c) for n, c in qs.cameras.items()},
        "options": R.options_fingerprint(opts), "matcher_conf": dict(conf),
        "pairs_file": [str(pairs_path.resolve()), *file_signature(pairs_path)] if pairs_path else None,
    }
    # every check that reads only the inputs runs before anything is written
    sizes, unreadable = R.readable_sizes(qs.root, qs.names, progress)
    cams = R.query_cameras(qs, sizes, opts, lambda q, s: camera_from_dict(D.query_camera(*s)))
    ok_queries = [q for q in qs.names if q in sizes]
    space = R.ImageSpace(root, qs.root, out)
    db = sorted(all_cutouts)
    retrieved = None
    if pairs_path is not None:
        retrieved = R.retrieval_from_file(pairs_path, ok_queries, space, db, _cutout_alias)
        check_scans(root, [all_cutouts[d] for d in sorted({d for ds in retrieved.values() for d in ds})])
    with R.open_output(out, fingerprint, overwrite, inputs=[root / "database", qs.root]) as run:
        run.begin()
        logger.info("localizing %d queries from %s against %s (%d cutouts) with %s", len(qs.names), qs.source, root,
                    len(all_cutouts), opts.matcher)
        if retrieved is not None:
            retrieval = f"file:{pairs_path}"
        else:
            space.link()
            k = opts.num_retrieved or DEFAULT_NUM_RETRIEVED
            if len(db) > 2000:
                logger.warning("computing retrieval over %d cutouts (slow); pass --pairs with a NetVLAD pairs file",
                               len(db))
            retrieved = (R.computed_retrieval(space, ok_queries, db, min(k, len(db)), None, progress)
                         if ok_queries else {})
            retrieval = f"retrieval:{k} (VLAD of RootSIFT)"
        used = sorted({d for ds in retrieved.values() for d in ds})
        check_scans(root, [all_cutouts[d] for d in used])
        to_match = {q: ds for q, ds in retrieved.items() if ds}
        features = matches = None
        if to_match:
            mres = R.run_matching(space, to_match, opts, out, run, progress, client)
            features, matches = mres.features_path, mres.matches_path
        xyz_cache = _XYZCache(root)

        def localize_one(q: str) -> Dict[str, Any]:
            if q in unreadable:
                return {"status": R.ERROR, "message": unreadable[q]}
            cam, src = cams[q]
            side = max(sizes[q])  # InLoc queries are 4032×3024: scale by the longer side
            thresh = (opts.ransac_thresh if opts.ransac_thresh is not None
                      else RANSAC_THRESH_FULL_RES * side / D.QUERY_FULL_WIDTH)
            e: Dict[str, Any] = {"camera": R.camera_log(cam, src), "retrieved": list(retrieved.get(q, [])),
                                 "ransac_thresh_px": thresh}
            if not e["retrieved"]:
                return {**e, "status": R.TOO_FEW, "message": "no cutout retrieved (pairs file has none)",
                        "num_matches": 0, "num_2d3d": 0, "inliers": 0}
            qn = space.query(q)
            kq = h5io.read_keypoints(features, qn)
            per_cutout: Dict[str, Dict[str, Any]] = {}
            by_floor: Dict[str, List[Tuple[np.ndarray, np.ndarray]]] = {}
            for d in e["retrieved"]:
                c = all_cutouts[d]
                kd = h5io.read_keypoints(features, space.db(d))
                m, _ = h5io.read_matches(matches, qn, space.db(d), len(kq), len(kd))  # indices fit both
                info = {"matches": int(len(m)), "points3D": 0, "skipped": len(m) < opts.min_cutout_matches}
                per_cutout[d] = info
                if info["skipped"]:
                    continue
                fc = h5io.read_features(features, space.db(d))
                xyz = xyz_cache.get(c)
                W_c, H_c = (int(v) for v in fc["image_size"])
                if xyz.shape[:2] != (H_c, W_c):
                    raise UserError(f"{root / (c.name + '.mat')}: XYZcut is {xyz.shape[1]}x{xyz.shape[0]} but the "
                                    f"cutout image is {W_c}x{H_c}; XYZcut must have one point per cutout pixel")
                X, valid = interpolate_xyz(xyz, kd[m[:, 1]])
                P = D.load_alignment(root, c.floor, c.scan, c.building)
                Xf = X[valid] @ P[:3, :3].T + P[:3, 3]
                info["points3D"] = int(valid.sum())
                by_floor.setdefault(c.floor, []).append((kq[m[valid, 0]], Xf))
            e["per_cutout"] = per_cutout
            e["num_matches"] = int(sum(v["matches"] for v in per_cutout.values()))
            e["skipped_cutouts"] = int(sum(v["skipped"] for v in per_cutout.values()))
            attempts, best = {}, None
            for floor, parts in sorted(by_floor.items()):
                p2 = np.concatenate([p for p, _ in parts])
                p3 = np.concatenate([x for _, x in parts])
                if len(p2) < max(4, opts.min_inliers):
                    attempts[floor] = {"num_2d3d": int(len(p2)), "inliers": 0}
                    continue
                r = absolute_pose(p2, p3, cam, thresh, opts.min_inliers, opts.seed,
                                  min_inlier_ratio=opts.min_inlier_ratio)
                attempts[floor] = {"num_2d3d": int(len(p2)), "inliers": r.num_inliers, "success": r.success,
                                   "reason": r.reason}
                if best is None or r.num_inliers > best[1].num_inliers:
                    best = (floor, r, len(p2))
            e["floors"] = attempts
            total = max((a["num_2d3d"] for a in attempts.values()), default=0)
            if best is None:
                kept = len(per_cutout) - e["skipped_cutouts"]
                return {**e, "status": R.TOO_FEW, "num_2d3d": int(total), "inliers": 0,
                        "message": f"{kept} of {len(per_cutout)} cutouts with ≥ {opts.min_cutout_matches} matches, "
                                   f"{total} 2D-3D correspondences (< {max(4, opts.min_inliers)})"}
            floor, r, n = best
            e.update(floor=floor, num_2d3d=int(n), inliers=int(r.num_inliers))
            if not r.success:
                return {**e, "status": R.PNP_FAILED, "message": r.reason}
            return {**e, "status": R.OK, "pose": R.pose_entry(r.cam_from_world)}

        entries = R.run_batch(qs.names, localize_one, progress)
        info = {"root": str(root), "queries_from": qs.source, "retrieval": retrieval, "matcher_conf": conf}
        unique_base = len({Path(q).name for q in qs.names}) == len(qs.names)
        return R.finish(run, "inloc", entries, (lambda q: Path(q).name) if unique_base else (lambda q: q), opts,
                        info, t0)
