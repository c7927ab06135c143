"""Localization against an SfM model (a COLMAP model, e.g. from ``fmrt-sfm reconstruct``).

For each query (hloc's ``localize_sfm``, with matches from our match stage):

1. **Retrieval.** The k most similar registered model images (VLAD of RootSIFT, fmrt_sfm.pairs),
   or the query's pairs from an hloc pairs file.
2. **Matching.** Query ↔ retrieved images through :func:`fmrt_sfm.match.run_match_stage`, the
   query's keypoints left unquantized (resumable per pair).
3. **Lifting.** A match's database keypoint is lifted to the 3D point of the model keypoint
   (``points2D[i].point3D_id``) it coincides with: the nearest model keypoint that has a 3D point,
   within ``lift_radius`` pixels. For a detector-based matcher run with the model's settings the
   two keypoints are the same (distance 0); a detector-free matcher re-places keypoints per run,
   hence the radius (hloc reassigns dense matches to the reference keypoints the same way).
4. **Pose.** Pooled 2D–3D correspondences → :func:`pycolmap.estimate_and_refine_absolute_pose`
   (LO-RANSAC, 12 px by default as in hloc, then refinement). With covisibility clustering the
   retrieved images are split into clusters of images sharing 3D points; each cluster is tried
   and the pose with the most inliers kept (hloc's ``covisibility_clustering``).

:func:`reference_model_from_poses` writes a COLMAP model from known poses (no 3D points), to
triangulate into with ``reconstruct(..., ReconstructOptions(reference=...))``.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import cv2
import numpy as np
import pycolmap

from ..log import logger
from ..errors import UserError
from ..io import h5 as h5io
from ..io.colmap_model import read_model
from ..io.stage import file_signature
from . import run as R
from .pnp import absolute_pose, camera_from_exif, camera_to_dict

MODEL_FILES = ("cameras", "images", "points3D")
DEFAULT_NUM_RETRIEVED = 10
DEFAULT_RANSAC_THRESH = 12.0


class ReferenceError(UserError):
    """The reference model is missing, unreadable, or does not fit the database images."""


def model_dir_of(path: Path) -> Path:
    """The model folder: ``path`` itself, or ``path/model`` for a ``fmrt-sfm reconstruct`` output."""
    path = Path(path)

    def has_model(p: Path) -> bool:
        return all((p / f"{f}.bin").is_file() or (p / f"{f}.txt").is_file() for f in MODEL_FILES)

    if has_model(path):
        return path
    if has_model(path / "model"):
        return path / "model"
    if not path.exists():
        raise ReferenceError(f"{path}: reference model folder not found; pass the COLMAP model folder "
                             f"(e.g. OUT/model of fmrt-sfm reconstruct)")
    raise ReferenceError(f"{path}: no COLMAP model (cameras, images, points3D as .bin or .txt) in it or in "
                         f"{path / 'model'}; pass the model folder written by fmrt-sfm reconstruct")


def load_reference(path: Path) -> Tuple[pycolmap.Reconstruction, Path]:
    d = model_dir_of(path)
    rec = read_model(d, ReferenceError)  # every file checked before pycolmap trusts its counts
    if rec.num_reg_images() == 0:
        raise ReferenceError(f"{d}: the model has no registered images")
    if rec.num_points3D() == 0:
        raise ReferenceError(f"{d}: the model has no 3D points; a model of known poses must be triangulated first "
                             f"(fmrt-sfm reconstruct --reference MODEL), and if it was, its images share no "
                             f"verified matches (see that run's colmap.log)")
    return rec, d


class ModelIndex:
    """Per registered model image: its keypoints that have a 3D point (hloc pixel convention)."""

    def __init__(self, rec: pycolmap.Reconstruction):
        self.rec = rec
        self.image_id = {im.name: iid for iid, im in rec.images.items() if im.has_pose}
        self._obs: Dict[str, Tuple[np.ndarray, np.ndarray]] = {}

    @property
    def names(self) -> List[str]:
        return sorted(self.image_id)

    def observations(self, name: str) -> Tuple[np.ndarray, np.ndarray]:
        if name not in self._obs:
            im = self.rec.images[self.image_id[name]]
            xy, ids = [], []
            for p in im.points2D:
                if p.has_point3D():
                    xy.append(p.xy)
                    ids.append(p.point3D_id)
            xy = np.asarray(xy, np.float32).reshape(-1, 2) - 0.5  # COLMAP → hloc pixel convention
            self._obs[name] = (xy, np.asarray(ids, np.int64))
        return self._obs[name]

    def lift(self, name: str, kps: np.ndarray, radius: float) -> Tuple[np.ndarray, np.ndarray]:
        """(valid mask, point3D ids) of keypoints of image ``name``: the nearest model keypoint
        with a 3D point within ``radius`` px."""
        xy, ids = self.observations(name)
        kps = np.asarray(kps, np.float32).reshape(-1, 2)
        valid = np.zeros(len(kps), bool)
        out = np.full(len(kps), -1, np.int64)
        if not len(xy) or not len(kps):
            return valid, out
        nn = cv2.BFMatcher(cv2.NORM_L2).match(kps, xy)
        for m in nn:
            if m.distance <= radius:
                valid[m.queryIdx] = True
                out[m.queryIdx] = ids[m.trainIdx]
        return valid, out

    def xyz(self, point_ids: np.ndarray) -> np.ndarray:
        return np.array([self.rec.points3D[int(i)].xyz for i in point_ids], np.float64).reshape(-1, 3)


def covisibility_clusters(rec: pycolmap.Reconstruction, image_ids: Sequence[int]) -> List[List[int]]:
    """Split ``image_ids`` into groups connected through shared 3D points (hloc's
    ``do_covisibility_clustering``), largest first; order inside a group follows the input."""
    wanted = list(image_ids)
    wanted_set = set(wanted)
    visited, clusters = set(), []
    for start in wanted:
        if start in visited:
            continue
        cluster, queue = [], [start]
        while queue:
            iid = queue.pop()
            if iid in visited:
                continue
            visited.add(iid)
            cluster.append(iid)
            connected = set()
            for p in rec.images[iid].points2D:
                if p.has_point3D():
                    connected.update(el.image_id for el in rec.points3D[p.point3D_id].track.elements)
            queue.extend(sorted((connected & wanted_set) - visited))
        order = {iid: k for k, iid in enumerate(wanted)}
        clusters.append(sorted(cluster, key=order.get))
    return sorted(clusters, key=len, reverse=True)


def reference_model_from_poses(out_dir: Path, images: Mapping[str, Tuple[pycolmap.Camera, np.ndarray]]
                               ) -> pycolmap.Reconstruction:
    """Write a COLMAP model (binary) of known cameras and poses, without 3D points.

    ``images``: name → (camera, 4×4 cam_from_world). Identical cameras are shared. The result is
    what ``ReconstructOptions(reference=out_dir)`` triangulates into.
    """
    rec = pycolmap.Reconstruction()
    cam_ids: Dict[Tuple, int] = {}
    for iid, (name, (cam, T)) in enumerate(sorted(images.items()), 1):
        key = (cam.model.name, int(cam.width), int(cam.height), tuple(np.round(cam.params, 9)))
        if key not in cam_ids:
            cid = len(cam_ids) + 1
            rec.add_camera_with_trivial_rig(pycolmap.Camera(model=cam.model.name, width=cam.width, height=cam.height,
                                                            params=cam.params, camera_id=cid))
            cam_ids[key] = cid
        T = np.asarray(T, np.float64)
        img = pycolmap.Image(name=name, camera_id=cam_ids[key], image_id=iid)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(T[:3, :4]))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(out_dir))
    return rec


def _same_file_exclusions(space: R.ImageSpace, queries: Sequence[str], db: Sequence[str]) -> Dict[str, str]:
    by_path = {}
    for d in db:
        by_path[(space.db_dir / d).resolve()] = d
    out = {}
    for q in queries:
        d = by_path.get((space.query_dir / q).resolve())
        if d is not None:
            out[q] = d
    if out:
        logger.warning("%d queries are also images of the reference model (e.g. %s); they are never matched "
                       "against themselves", len(out), next(iter(out)))
    return out


def localize_sfm_model(queries: R.PathLike, reference: R.PathLike, images: R.PathLike, out: R.PathLike,
                       opts: Optional[R.LocalizeOptions] = None, query_images: Optional[R.PathLike] = None,
                       overwrite: bool = False, progress: bool = True, client=None) -> R.LocalizeResult:
    """Localize query images against a COLMAP model.

    Args:
        queries: folder of query images, or a query list (``name [MODEL W H params...]`` lines,
            names relative to ``query_images``, default ``images``).
        reference: COLMAP model folder (or a ``fmrt-sfm reconstruct`` output folder).
        images: the folder the model's image names are relative to.
        out: output folder (see :mod:`fmrt_sfm.localize.run`).
        opts: :class:`~fmrt_sfm.localize.run.LocalizeOptions`.
    """
    t0 = time.time()
    opts = (opts or R.LocalizeOptions()).validate()
    out, images = Path(out), Path(images)
    rec, model_dir = load_reference(Path(reference))
    if not images.is_dir():
        raise UserError(f"{images}: database image folder not found; pass the folder the model was built from")
    index = ModelIndex(rec)
    db = index.names
    missing = [n for n in db if not (images / n).is_file()]
    if missing:
        raise ReferenceError(f"{model_dir}: {len(missing)} of its {len(db)} image names are not in {images}, e.g. "
                             f"{missing[0]!r}; --images must be the folder the model was built from")
    qs = R.read_queries(queries, query_images if query_images is not None else images)
    k = opts.num_retrieved or DEFAULT_NUM_RETRIEVED
    thresh = opts.ransac_thresh if opts.ransac_thresh is not None else DEFAULT_RANSAC_THRESH
    conf = R.matcher_conf(opts)
    fingerprint = {
        "mode": "sfm-model",
        "reference": [[str(p.resolve()), *file_signature(p)] for p in sorted(model_dir.iterdir()) if p.stem in MODEL_FILES],
        "images": str(images.resolve()), "query_root": str(qs.root.resolve()), "queries": qs.names,
        "query_cameras": {n: camera_to_dict(c) for n, c in qs.cameras.items()},
        "options": R.options_fingerprint(opts), "matcher_conf": dict(conf),
        "pairs_file": [str(Path(opts.pairs).resolve()), *file_signature(opts.pairs)] if opts.pairs else None,
    }
    # every check that reads only the inputs runs before anything is written
    sizes, unreadable = R.readable_sizes(qs.root, qs.names, progress)
    cams = R.query_cameras(qs, sizes, opts, lambda q, s: camera_from_exif(qs.root / q))
    ok_queries = [q for q in qs.names if q in sizes]
    space = R.ImageSpace(images, qs.root, out)
    retrieved = R.retrieval_from_file(opts.pairs, ok_queries, space, db) if opts.pairs else None
    with R.open_output(out, fingerprint, overwrite, inputs=[images, qs.root, model_dir]) as run:
        run.begin()
        logger.info("localizing %d queries from %s against %s (%d images, %d points) with %s", len(qs.names), qs.source,
                    model_dir, len(db), rec.num_points3D(), opts.matcher)
        if retrieved is not None:
            retrieval = f"file:{opts.pairs}"
        else:
            space.link()
            excl = _same_file_exclusions(space, ok_queries, db)
            retrieved = (R.computed_retrieval(space, ok_queries, db, min(k, len(db)), excl, progress)
                         if ok_queries else {})
            retrieval = f"retrieval:{k} (VLAD of RootSIFT)"
        to_match = {q: ds for q, ds in retrieved.items() if ds}
        features = matches = None
        if to_match:
            mres = R.run_matching(space, to_match, opts, out, run, progress, client)
            features, matches = mres.features_path, mres.matches_path
            _check_db_sizes(rec, index, features, space, sorted({d for ds in to_match.values() for d in ds}), images)

        def localize_one(q: str) -> Dict[str, Any]:
            if q in unreadable:
                return {"status": R.ERROR, "message": unreadable[q]}
            cam, src = cams[q]
            e: Dict[str, Any] = {"camera": R.camera_log(cam, src), "retrieved": list(retrieved.get(q, []))}
            if not e["retrieved"]:
                return {**e, "status": R.TOO_FEW, "message": "no database image retrieved (pairs file has none)",
                        "num_matches": 0, "num_2d3d": 0, "inliers": 0}
            qn = space.query(q)
            kq = h5io.read_keypoints(features, qn)
            per_image, corr = {}, {}
            for d in e["retrieved"]:
                kd = h5io.read_keypoints(features, space.db(d))
                m, _ = h5io.read_matches(matches, qn, space.db(d), len(kq), len(kd))  # indices fit both
                kd = kd[m[:, 1]]
                valid, pids = index.lift(d, kd, opts.lift_radius)
                qi, pi = m[valid, 0], pids[valid]
                corr[d] = (qi, pi)
                per_image[d] = {"matches": int(len(m)), "points3D": int(valid.sum())}
            e["per_image"] = per_image
            e["num_matches"] = int(sum(v["matches"] for v in per_image.values()))
            if opts.covisibility_clustering:
                ids = [index.image_id[d] for d in e["retrieved"]]
                names = {index.image_id[d]: d for d in e["retrieved"]}
                clusters = [[names[i] for i in c] for c in covisibility_clusters(rec, ids)]
            else:
                clusters = [e["retrieved"]]
            e["clusters"] = clusters if opts.covisibility_clustering else None
            best, tried = None, []
            total = 0
            for ci, cl in enumerate(clusters):
                qi = np.concatenate([corr[d][0] for d in cl])
                pi = np.concatenate([corr[d][1] for d in cl])
                pairs = np.unique(np.stack([qi, pi], 1), axis=0) if len(qi) else np.zeros((0, 2), np.int64)
                total = max(total, len(pairs))
                if len(pairs) < max(4, opts.min_inliers):
                    tried.append({"cluster": ci, "num_2d3d": int(len(pairs)), "inliers": 0})
                    continue
                r = absolute_pose(kq[pairs[:, 0]], index.xyz(pairs[:, 1]), cam, thresh, opts.min_inliers, opts.seed,
                                  min_inlier_ratio=opts.min_inlier_ratio)
                tried.append({"cluster": ci, "num_2d3d": int(len(pairs)), "inliers": r.num_inliers,
                              "success": r.success, "reason": r.reason})
                if best is None or r.num_inliers > best[1].num_inliers:
                    best = (ci, r, len(pairs))
            e["attempts"] = tried
            if best is None:
                return {**e, "status": R.TOO_FEW, "num_2d3d": int(total), "inliers": 0,
                        "message": f"{total} 2D-3D correspondences (< {max(4, opts.min_inliers)})"}
            ci, r, n = best
            e.update(num_2d3d=int(n), inliers=int(r.num_inliers), best_cluster=ci)
            if not r.success:
                return {**e, "status": R.PNP_FAILED, "message": r.reason}
            return {**e, "status": R.OK, "pose": R.pose_entry(r.cam_from_world)}

        entries = R.run_batch(qs.names, localize_one, progress)
        info = {"reference": str(model_dir), "images": str(images), "queries_from": qs.source, "retrieval": retrieval,
                "ransac_thresh_px": thresh, "matcher_conf": conf}
        return R.finish(run, "sfm-model", entries, lambda q: q, opts, info, t0)


def _check_db_sizes(rec, index: ModelIndex, features: Path, space: R.ImageSpace, names: Sequence[str],
                    images: Path) -> None:
    """The model's cameras must have the size of the database images the matcher saw."""
    for d in names:
        W, H = (int(v) for v in h5io.read_features(features, space.db(d))["image_size"])
        cam = rec.cameras[rec.images[index.image_id[d]].camera_id]
        if (int(cam.width), int(cam.height)) != (W, H):
            raise ReferenceError(f"{images / d}: image is {W}x{H} but its model camera is {cam.width}x{cam.height}; "
                                 f"--images must hold the images the model was built from (not resized copies)")
