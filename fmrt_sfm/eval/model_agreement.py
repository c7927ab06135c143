"""How far a reconstruction's cameras are from reference cameras, and which verified pairs lie
(``fmrt-sfm compare MODEL --reference MODEL``).

"All images registered" does not say a model is right: on the bundled demo FMRT's model
registers 12/12 while some of its cameras are misplaced (docs/results.md, "Registered is not
right"). These functions score a model against reference cameras — ground truth, or, for a scene
without it, the model another matcher built — the way the pose benchmarks do:

* :func:`camera_agreement` — the relative pose of every pair of reference images, as
  max(rotation, translation-direction) error in degrees (sign-free, LoFTR's metric), summarised as
  pose AUC@5/10/20; a pair with an unregistered image counts as a failure. ``per_image`` gives each
  image's median error to the others, which points at the misplaced cameras.
* :func:`verified_pair_errors` — for every pair that passed geometric verification in a COLMAP
  database, the relative pose its own inliers give (essential matrix, with the reference model's
  cameras) against the reference's: the pairs that reach the mapper with a wrong geometry.
* :func:`compare_models` — both, from folders on disk, with one-line errors for bad input, and
  :func:`format_agreement` — the table the command prints.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from ..datasets.colmap import read_model
from ..datasets.sfm_labels import model_poses, relative_pose_errors
from ..errors import UserError
from .metrics import POSE_THRESHOLDS, pose_auc

PosesLike = Union[str, Path, Any, Dict[str, np.ndarray]]  # see model_poses
MODEL_FILES = ("cameras", "images", "points3D")
PLANAR = ("PLANAR", "PANORAMIC", "PLANAR_OR_PANORAMIC")  # two-view configurations without one relative pose

__all__ = ["AgreementError", "agreement_json", "camera_agreement", "compare_models", "format_agreement", "model_poses",
           "read_model_folder", "verified_pair_errors"]


class AgreementError(UserError, ValueError):
    """A model, reference or database that cannot be compared; the message names the file."""


def camera_agreement(model: PosesLike, reference: PosesLike,
                     thresholds: Sequence[float] = POSE_THRESHOLDS) -> Dict[str, Any]:
    """Pose AUC of the model's relative poses over all pairs of reference images (see module doc)."""
    poses, ref = model_poses(model), model_poses(reference)
    names = sorted(ref)
    if len(names) < 2:
        raise AgreementError(f"the reference has {len(names)} posed image(s); at least 2 are needed")
    pe = relative_pose_errors(poses, ref)
    errs = {(a, b): pe.get((a, b), float("inf")) for i, a in enumerate(names) for b in names[i + 1:]}
    auc = pose_auc(list(errs.values()), thresholds)
    per_image = {n: float(np.median([e for (a, b), e in errs.items() if n in (a, b)])) for n in names}
    return {"registered": sum(n in poses for n in names), "images": len(names),
            **{k: round(100 * v, 1) for k, v in auc.items()},
            "per_image": per_image, "unregistered": [n for n in names if n not in poses]}


def verified_pair_errors(database: Union[str, Path], reference: Union[str, Path, Any]) -> List[Dict[str, Any]]:
    """Each verified pair of ``database`` whose images the reference model holds: its inlier count
    and the error (deg, as :func:`camera_agreement`) of the relative pose re-estimated from its
    inliers with the reference's cameras, and the configuration verification gave it (``config``,
    e.g. ``CALIBRATED``, ``PLANAR_OR_PANORAMIC``). The essential matrix of inliers on one plane is
    ambiguous, so a planar pair can show a large error with right matches. Keypoints must be in the
    reference cameras' pixels (the same image sizes)."""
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
                    raise AgreementError(f"{database}: image {name} is {dbc.width}×{dbc.height} in the database "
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
            config = pycolmap.TwoViewGeometryConfiguration(int(g.config)).name
            out.append({"pair": (a, b), "inliers": int(len(inl)), "error": err, "config": config})
    return sorted(out, key=lambda r: r["pair"])

def _model_dir(path: Path) -> Optional[Path]:
    for d in (path, path / "model"):
        if all(any((d / f"{f}{ext}").is_file() for ext in (".bin", ".txt")) for f in MODEL_FILES):
            return d
    return None


def read_model_folder(path: Union[str, Path], what: str = "model") -> Tuple[Any, Path]:
    """(pycolmap.Reconstruction, its folder) of a COLMAP model folder or of a ``fmrt-sfm
    reconstruct`` output folder (its ``model/``); an :class:`AgreementError` naming the folder
    when there is none or it does not load."""
    path = Path(path)
    if not path.is_dir():
        raise AgreementError(f"{path}: {what} folder not found; pass a COLMAP model folder "
                             f"(e.g. OUT/model of fmrt-sfm reconstruct)")
    d = _model_dir(path)
    if d is None:
        raise AgreementError(f"{path}: no COLMAP model (cameras, images, points3D as .bin or .txt) in it or in "
                             f"{path / 'model'}; pass the {what} folder written by fmrt-sfm reconstruct")
    return read_model(d), d


def _check_database(path: Path) -> None:
    """A COLMAP database that exists and holds the tables read here, checked read-only (pycolmap
    would create a missing file and add tables to another SQLite file)."""
    import sqlite3

    if not path.is_file():
        raise AgreementError(f"{path}: database not found; pass the database.db of the model's reconstruct folder")
    with open(path, "rb") as f:
        if f.read(16) != b"SQLite format 3\x00":
            raise AgreementError(f"{path}: not an SQLite file; pass the COLMAP database.db the model was built from")
    try:
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        try:
            tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        finally:
            con.close()
    except sqlite3.Error as e:
        raise AgreementError(f"{path}: unreadable database ({e})") from e
    missing = {"images", "cameras", "keypoints", "two_view_geometries"} - tables
    if missing:
        raise AgreementError(f"{path}: not a COLMAP database (no {', '.join(sorted(missing))} table); pass the "
                             f"database.db of the model's reconstruct folder")


def compare_models(model: Union[str, Path], reference: Union[str, Path], database: Optional[Union[str, Path]] = None,
                   bad: float = 10.0) -> Dict[str, Any]:
    """:func:`camera_agreement` of the model folder ``model`` against ``reference`` (each a COLMAP
    model folder or a reconstruct output folder) and, with ``database``, :func:`verified_pair_errors`;
    pairs above ``bad`` degrees count as wrong. Bad input raises :class:`AgreementError` before
    any work."""
    if database is not None:
        _check_database(Path(database))
    rec, model_dir = read_model_folder(model, "model")
    ref, ref_dir = read_model_folder(reference, "reference")
    poses, ref_poses = model_poses(rec), model_poses(ref)
    if len(ref_poses) < 2:
        raise AgreementError(f"{ref_dir}: the reference has {len(ref_poses)} posed image(s); at least 2 are needed")
    if poses and not set(poses) & set(ref_poses):
        raise AgreementError(f"{model_dir}: none of its {len(poses)} posed images is in {ref_dir}; compare models "
                             f"of the same photos (image names must match)")
    res = {"model": str(model_dir), "reference": str(ref_dir), **camera_agreement(poses, ref_poses)}
    if database is not None:
        try:
            pairs = verified_pair_errors(database, ref)
        except RuntimeError as e:  # pycolmap's errors for a damaged database
            raise AgreementError(f"{database}: unreadable COLMAP database ({str(e).strip()[:200]})") from e
        wrong = [p for p in pairs if p["error"] > bad]
        res["database"] = str(database)
        res["bad_deg"] = bad
        res["verified_pairs"] = pairs
        res["wrong_pairs"] = len(wrong)
        res["wrong_inliers"] = sum(p["inliers"] for p in wrong)
        res["inliers"] = sum(p["inliers"] for p in pairs)
    return res


def _deg(e: float) -> str:
    return f"{e:.1f}" if math.isfinite(e) else "inf"


def format_agreement(res: Dict[str, Any]) -> str:
    """The text :func:`compare_models` is printed as: the AUC line, a row per reference image, and
    with a database the verified pairs with a wrong geometry."""
    n = res["images"]
    lines = [f"{res['model']} against {res['reference']}: {res['registered']}/{n} reference images registered",
             f"pose AUC@5/10/20: {res['auc@5']:.1f} / {res['auc@10']:.1f} / {res['auc@20']:.1f} over the "
             f"{n * (n - 1) // 2} pairs of reference images (max(rotation, translation direction) error; "
             f"an unregistered image's pairs fail)", ""]
    w = max(len("image"), *(len(k) for k in res["per_image"]))
    lines.append(f"{'image'.ljust(w)}  registered  median error to the others (deg)")
    unreg = set(res["unregistered"])
    for name, e in res["per_image"].items():
        lines.append(f"{name.ljust(w)}  {'no' if name in unreg else 'yes':10s}  {_deg(e)}")
    if "verified_pairs" in res:
        pairs, total = res["verified_pairs"], res["inliers"]
        share = f" ({100 * res['wrong_inliers'] / total:.0f} %)" if total else ""
        lines += ["", f"verified pairs in {res['database']}: {len(pairs)}; with a wrong geometry "
                      f"(> {res['bad_deg']:g}°): {res['wrong_pairs']}, holding {res['wrong_inliers']} of "
                      f"{total} inliers{share}"]
        for p in pairs:
            if p["error"] > res["bad_deg"]:
                planar = " (planar: its two-view pose is ambiguous)" if p.get("config") in PLANAR else ""
                lines.append(f"  {p['pair'][0]} – {p['pair'][1]}: {p['inliers']} inliers, "
                             f"{_deg(p['error'])}°{planar}")
    return "\n".join(lines)


def agreement_json(res: Dict[str, Any]) -> Dict[str, Any]:
    """``res`` as strict JSON: an infinite error (an unregistered image, a pair whose pose did not
    re-estimate) becomes null."""
    def fin(e):
        return e if math.isfinite(e) else None

    out = {**res, "per_image": {k: fin(v) for k, v in res["per_image"].items()}}
    if "verified_pairs" in res:
        out["verified_pairs"] = [{**p, "pair": list(p["pair"]), "error": fin(p["error"])}
                                 for p in res["verified_pairs"]]
    return out
