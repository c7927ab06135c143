"""How far a reconstruction's cameras are from reference cameras, and which verified pairs lie.

"All images registered" does not say a model is right: on the bundled demo FMRT's model
registers 12/12 while half of its cameras are misplaced (README, "Reconstruction"). These
functions score a model against reference cameras — ground truth, or, for a scene without it, the
model another matcher built — the way the pose benchmarks do:

* :func:`camera_agreement` — the relative pose of every pair of reference images, as
  max(rotation, translation-direction) error in degrees (sign-free, LoFTR's metric), summarised as
  pose AUC@5/10/20; a pair with an unregistered image counts as a failure. ``per_image`` gives each
  image's median error to the others, which points at the misplaced cameras.
* :func:`verified_pair_errors` — for every pair that passed geometric verification in a COLMAP
  database, the relative pose its own inliers give (essential matrix, with the reference model's
  cameras) against the reference's: the pairs that reach the mapper with a wrong geometry.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Sequence, Union

import numpy as np

from ..datasets.sfm_labels import model_poses, relative_pose_errors
from .metrics import POSE_THRESHOLDS, pose_auc

PosesLike = Union[str, Path, Any, Dict[str, np.ndarray]]  # see model_poses

__all__ = ["camera_agreement", "model_poses", "verified_pair_errors"]


def camera_agreement(model: PosesLike, reference: PosesLike,
                     thresholds: Sequence[float] = POSE_THRESHOLDS) -> Dict[str, Any]:
    """Pose AUC of the model's relative poses over all pairs of reference images (see module doc)."""
    poses, ref = model_poses(model), model_poses(reference)
    names = sorted(ref)
    if len(names) < 2:
        raise ValueError(f"the reference has {len(names)} posed image(s); at least 2 are needed")
    pe = relative_pose_errors(poses, ref)
    errs = {(a, b): pe.get((a, b), float("inf")) for i, a in enumerate(names) for b in names[i + 1:]}
    auc = pose_auc(list(errs.values()), thresholds)
    per_image = {n: float(np.median([e for (a, b), e in errs.items() if n in (a, b)])) for n in names}
    return {"registered": sum(n in poses for n in names), "images": len(names),
            **{k: round(100 * v, 1) for k, v in auc.items()},
            "per_image": per_image}


def verified_pair_errors(database: Union[str, Path], reference: Union[str, Path, Any]) -> List[Dict[str, Any]]:
    """Each verified pair of ``database`` whose images the reference model holds: its inlier count
    and the error (deg, as :func:`camera_agreement`) of the relative pose re-estimated from its
    inliers with the reference's cameras. Keypoints must be in the reference cameras' pixels (the
    same image sizes)."""
    import pycolmap

    from ..io.colmap_model import read_model

    rec = reference if isinstance(reference, pycolmap.Reconstruction) else read_model(reference)
    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    ref = model_poses(rec)
    out: List[Dict[str, Any]] = []
    with pycolmap.Database.open(str(database)) as db:
        images = {im.image_id: im for im in db.read_all_images()}
        cameras = {c.camera_id: c for c in db.read_all_cameras()}
        ids, geoms = db.read_two_view_geometries()
        for pid, g in zip(ids, geoms):
            i, j = pycolmap.pair_id_to_image_pair(pid)
            a, b = images[i].name, images[j].name
            inl = np.asarray(g.inlier_matches)
            if a not in by_name or b not in by_name or len(inl) < 5:
                continue
            cams = []
            for db_im, name in ((images[i], a), (images[j], b)):
                cam, dbc = rec.cameras[by_name[name].camera_id], cameras[db_im.camera_id]
                if (cam.width, cam.height) != (dbc.width, dbc.height):
                    raise ValueError(f"{database}: image {name} is {dbc.width}×{dbc.height} in the database "
                                     f"but {cam.width}×{cam.height} in the reference; use a reference "
                                     f"built from the same images")
                cams.append(cam)
            k0 = np.asarray(db.read_keypoints(i))[inl[:, 0], :2].astype(np.float64)
            k1 = np.asarray(db.read_keypoints(j))[inl[:, 1], :2].astype(np.float64)
            est = pycolmap.estimate_essential_matrix(k0, k1, cams[0], cams[1])
            err = float("inf")
            if est is not None:
                T = np.vstack([np.asarray(est["cam2_from_cam1"].matrix()), [0.0, 0.0, 0.0, 1.0]])
                err = relative_pose_errors({a: np.eye(4), b: T}, {a: ref[a], b: ref[b]})[(a, b)]
            out.append({"pair": (a, b), "inliers": int(len(inl)), "error": err})
    return sorted(out, key=lambda r: r["pair"])
