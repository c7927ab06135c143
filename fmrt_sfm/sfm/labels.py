"""The labelling pipeline behind ``fmrt-sfm datasets label``: reconstruct each scene of a
multi-view folder with a teacher matcher and write its label file (format and readers:
fmrt_sfm.datasets.sfm_labels), checked against ground-truth cameras where a scene has them."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, Optional, Sequence

import numpy as np

from ..log import __version__, logger
from ..datasets.sfm_labels import (DEFAULT_TEACHER, INDEX_FILE, LABEL_FORMAT, MAX_EXHAUSTIVE, MIN_SHARED, WINDOW,
                                   gt_cameras, list_scenes, model_poses, relative_pose_errors, roll_gt_to_images,
                                   write_scene_labels)
from ..errors import UserError
from ..io.atomic import file_sha256, write_json_atomic
from ..io.colmap_model import read_model
from ..io.stage import OutputExistsError


def compare_with_gt(poses: Dict[str, np.ndarray], gt: Dict[str, np.ndarray]) -> Dict[str, Any]:
    """How close SfM cameras are to ground truth: camera-centre error after a similarity
    alignment (% of the GT centres' spread) and the pairwise relative-pose error (max of rotation
    and translation-direction angles, deg) with its AUC@5/10/20 (%)."""
    import pycolmap

    from ..eval.metrics import pose_auc

    names = sorted(set(poses) & set(gt))
    res: Dict[str, Any] = {"images_compared": len(names)}
    if len(names) < 3:
        return res
    gt, k = roll_gt_to_images(poses, gt)
    if k:
        res["gt_roll_deg"] = 90 * k  # the GT is for images stored rotated by this much

    def centre(T):
        return -T[:3, :3].T @ T[:3, 3]

    src = np.stack([centre(poses[n]) for n in names])
    tgt = np.stack([centre(gt[n]) for n in names])
    sim = pycolmap.estimate_sim3d(src, tgt)
    if sim is not None:
        M = np.asarray(sim.matrix())
        err = np.linalg.norm(src @ M[:, :3].T + M[:, 3] - tgt, axis=1)
        spread = float(np.linalg.norm(tgt - tgt.mean(0), axis=1).max())
        res.update(centre_err_median_pct=round(100 * float(np.median(err)) / spread, 3),
                   centre_err_max_pct=round(100 * float(err.max()) / spread, 3))
    pair_err = relative_pose_errors(poses, gt)
    errs = [pair_err[(a, b)] for i, a in enumerate(names) for b in names[i + 1:]]
    auc = pose_auc(errs, (5, 10, 20))
    res.update(pairs_compared=len(errs), rel_pose_err_median_deg=round(float(np.median(errs)), 3),
               rel_pose_auc=[round(100 * auc[f"auc@{t}"], 2) for t in (5, 10, 20)])
    return res


def choose_camera_mode(scene: Path) -> str:
    """``single`` when every image has the same size and none carries EXIF (one camera moved
    around: turntables, video, the Strecha and Middlebury sets), else ``auto`` (photos of one EXIF
    focal, size and folder share a camera: fmrt_sfm.sfm.colmap.camera_groups)."""
    import cv2

    from ..pairs import list_images

    sizes, exif = set(), False
    for n in list_images(scene / "images", allow_empty=True):
        data = (scene / "images" / n).read_bytes()
        exif |= b"Exif\x00\x00" in data[:65536]
        im = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_8)
        sizes.add(None if im is None else im.shape)
    return "single" if len(sizes) == 1 and not exif else "auto"


def label_scenes(root: Path, out: Path, work: Optional[Path] = None, matcher: str = DEFAULT_TEACHER,
                 scenes: Optional[Sequence[str]] = None, overwrite: bool = False, progress: bool = True,
                 min_shared: int = MIN_SHARED, device: Optional[str] = None) -> Dict[str, Any]:
    """Label every scene of ``root`` into ``out`` (see the module doc); the teacher's matches and
    models stay in ``work`` (default ``out/work``), so a re-run resumes and an interrupted run loses
    at most the scene in progress. Returns the index written to ``out/index.json``."""
    import pycolmap

    from ..sfm.reconstruct import ReconstructOptions, StageFailed, reconstruct

    root, out = Path(root), Path(out)
    work = Path(work) if work else out / "work"
    names = list(scenes) if scenes else list_scenes(root)
    unknown = [s for s in names if not (root / s / "images").is_dir()]
    if unknown:
        raise UserError(f"{root}: no scene {unknown[0]!r} (a folder with images/)")
    out.mkdir(parents=True, exist_ok=True)
    index_path = out / INDEX_FILE
    index: Dict[str, Any] = {}
    if index_path.is_file():
        try:
            index = json.loads(index_path.read_text())
        except json.JSONDecodeError:
            index = {}
    if index.get("format") not in (None, LABEL_FORMAT):
        raise UserError(f"{index_path}: a label set of another format ({index.get('format')}); use another --out")
    index.setdefault("scenes", {})
    index.update(format=LABEL_FORMAT, fmrt_sfm=__version__, pycolmap=pycolmap.__version__,
                 min_shared=min_shared, root=str(root.resolve()))

    def list_teachers() -> None:
        index["teachers"] = sorted({e["teacher"] for e in index["scenes"].values()
                                    if isinstance(e, dict) and isinstance(e.get("teacher"), str)})

    def save(scene: str, entry: Dict[str, Any]) -> None:
        """Record a scene (with its teacher: a set can grow with another one) and write the index."""
        index["scenes"][scene] = {**entry, "teacher": matcher}
        list_teachers()
        write_json_atomic(index_path, index, indent=1, sort_keys=True)

    list_teachers()
    for s in names:
        label_path = out / f"{s}.h5"
        if label_path.is_file() and not overwrite and s in index["scenes"]:
            logger.info("%s: labelled already (%s)", s, label_path)
            continue
        mode = choose_camera_mode(root / s)
        # every pair of images, in sorted-name order (a pairs file, so that the teacher's matches
        # do not depend on how a later version orders folder listings)
        from ..pairs import list_images, pairs_exhaustive, write_pairs_file

        names_s = sorted(list_images(root / s / "images"))
        pairs_file = work / s / "pairs-teacher.txt"
        if len(names_s) <= MAX_EXHAUSTIVE:
            write_pairs_file(pairs_file, pairs_exhaustive(names_s))
        else:  # rings and sequences: neighbours in name order, the ring closed
            n = len(names_s)
            write_pairs_file(pairs_file, [(names_s[i], names_s[(i + d) % n]) for i in range(n)
                                          for d in range(1, WINDOW + 1) if i < (i + d) % n or i + d >= n])
        gt, kind = gt_cameras(root / s)
        # with ground truth, both camera modes are tried and the one that agrees better is kept
        modes = [mode] + ([m for m in ("single", "per_image") if m != mode] if gt is not None else [])
        tried: Dict[str, Any] = {}
        best = None
        for md in modes:
            opts = ReconstructOptions(matcher=matcher, pairs=f"file:{Path(pairs_file).resolve()}", camera_mode=md,
                                      matches=str((work / s / "matches").resolve()), device=device)
            logger.info("%s: reconstructing with %s (camera mode %s)", s, matcher, md)
            try:
                # work/<scene>/sfm-<mode> is this command's own scratch: the same teacher options
                # reuse it, a model made with other ones is replaced (the teacher's matches, the
                # expensive part, are reused or refused by the match stage's own fingerprint)
                try:
                    summ = reconstruct(root / s / "images", work / s / f"sfm-{md}", opts, progress=progress)
                except OutputExistsError:
                    summ = reconstruct(root / s / "images", work / s / f"sfm-{md}", opts, overwrite=True,
                                       progress=progress)
            except StageFailed as e:
                tried[md] = {"error": str(e)}
                continue
            err = 0.0
            if gt is not None:
                chk = compare_with_gt(model_poses(summ["model"]), gt)
                err = chk.get("rel_pose_err_median_deg", float("inf"))
                tried[md] = {"registered": summ["images_registered"], "rel_pose_err_median_deg": err}
            if best is None or err < best[0]:
                best = (err, md, summ)
        if best is None:
            logger.warning("%s: no model (%s); no labels", s, tried)
            save(s, {"error": "; ".join(f"{k}: {v['error']}" for k, v in tried.items())})
            continue
        _, mode, summ = best
        rec = read_model(summ["model"])
        teacher = {"matcher": matcher, "matcher_conf": summ["matcher_conf"],
                   "pairs": "exhaustive" if len(names_s) <= MAX_EXHAUSTIVE else f"name-order window {WINDOW}, ring",
                   "camera_mode": mode, "camera_modes_tried": tried or None,
                   "mapping_attempts": summ.get("mapping_attempts")}
        info = write_scene_labels(rec, label_path, s, teacher, images_root=f"{s}/images", min_shared=min_shared,
                                  gt=gt)
        info.update(images_given=summ["images_given"], camera_mode=mode, unregistered=summ.get("unregistered", []))
        if gt is not None:
            info["gt_check"] = {"kind": kind, **compare_with_gt(model_poses(rec), gt)}
        else:
            info["gt_check"] = {"kind": kind}
        info["sha256"] = file_sha256(label_path)
        save(s, info)
        logger.info("%s: %d/%d images, %d points, %d pairs%s", s, info["images"], info["images_given"],
                    info["points3D"], info["pairs"],
                    f"; vs GT: {info['gt_check']}" if "rel_pose_auc" in info["gt_check"] else "")
    return index


