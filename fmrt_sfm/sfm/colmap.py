"""Thin, typed pycolmap stage functions: database, verification, mapping, triangulation, summary.

Keypoints come in hloc's pixel-centre convention (top-left pixel centre = (0, 0)) and are shifted
by +0.5 into COLMAP's (top-left pixel centre = (0.5, 0.5)) exactly once, in
:func:`import_features`. All COLMAP work is done by pycolmap; nothing here re-implements it.
"""
from __future__ import annotations

import contextlib
import errno
import faulthandler
import os
import shutil
import signal
import sqlite3
import stat
import sys
import threading
from pathlib import Path
from typing import Any, Callable, Collection, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np
import pycolmap

from ..log import logger
from ..errors import UserError
from ..io.colmap_model import DamagedModelError, free_bytes, model_records, ply_vertices

VERIFY_PAIRS_FILE = ".verify_pairs.txt"
CAMERA_MODES = {"auto": pycolmap.CameraMode.AUTO, "single": pycolmap.CameraMode.SINGLE,
                "per_image": pycolmap.CameraMode.PER_IMAGE, "per_folder": pycolmap.CameraMode.PER_FOLDER}


def open_log(path: Path) -> int:
    """A write-only, appending fd of the log file ``path``, never through a symbolic link (O_NOFOLLOW:
    a colmap.log that is a link to another file is refused, not followed) and only to a regular file
    (a FIFO or device is refused instead of blocking or writing elsewhere)."""
    flags = os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags, 0o644)
    except OSError as e:
        if e.errno in (errno.ELOOP, errno.EMLINK) or path.is_symlink():
            raise UserError(f"{path}: is a symbolic link; fmrt-sfm writes its COLMAP log only into a regular file "
                            f"in the output folder and never through a link — remove the link, then re-run") from None
        if e.errno == errno.ENXIO:
            raise UserError(f"{path}: is not a regular file (a FIFO?); remove it, then re-run") from None
        raise
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise UserError(f"{path}: is not a regular file; remove it, then re-run")
    os.set_blocking(fd, True)
    return fd


@contextlib.contextmanager
def colmap_log(path: Optional[Path], verbose: bool = False):
    """Send COLMAP's C++ logging (stdout/stderr at fd level) to ``path`` unless verbose.

    The redirect never swallows the end of a run: the fds are restored before any error leaves the
    block; a C++ abort inside COLMAP (it cannot be caught) still prints Python's fault report with
    the stage's stack on the real stderr (faulthandler, unless already enabled elsewhere); and a log
    that cannot be written (file size limit: SIGXFSZ) does not kill the process — its writes just fail.
    """
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 0  # INFO lines too (registrations, fallbacks), into the log
    if verbose or path is None:
        try:
            yield
        finally:
            pycolmap.logging.minloglevel = level
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = open_log(path)
    except BaseException:
        pycolmap.logging.minloglevel = level
        raise
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    fault = not faulthandler.is_enabled()
    if fault:
        faulthandler.enable(file=saved[1])
    xfsz = None
    if threading.current_thread() is threading.main_thread():
        xfsz = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    try:
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        if fault:
            faulthandler.disable()
        if xfsz is not None:
            signal.signal(signal.SIGXFSZ, xfsz)
        os.close(saved[0])
        os.close(saved[1])
        os.close(fd)
        pycolmap.logging.minloglevel = level


def require_free_space(folder: Path, need: int, what: str) -> None:
    """Refuse with one line, before ``what`` starts, when the file system of ``folder`` has less
    than ``need`` bytes free: COLMAP aborts the whole process (SIGABRT, no message) when SQLite finds
    the disk full inside its worker threads."""
    free = free_bytes(folder)
    if free is not None and free < need:
        raise UserError(f"{folder}: {free / 2 ** 20:.1f} MB free on its file system, {what} needs about "
                        f"{need / 2 ** 20:.1f} MB; free some space or choose an --out on another disk, then re-run "
                        f"(finished work is kept)")


def read_intrinsics_file(path: Path) -> Dict[str, pycolmap.Camera]:
    """``name MODEL W H params...`` per line (hloc's query list format; '#' comments)."""
    cams = {}
    if not Path(path).is_file():
        raise UserError(f"{path}: intrinsics file not found")
    from ..io.text import read_lines

    for ln, line in enumerate(read_lines(path, "intrinsics file"), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 5:
            raise UserError(f"{path}:{ln}: expected 'name MODEL WIDTH HEIGHT params...', got {line!r}")
        name, model, w, h, *params = parts
        from ..geometry import check_camera_model

        check_camera_model(model, f"{path}:{ln}")
        try:
            cam = pycolmap.Camera(model=model, width=int(w), height=int(h), params=[float(p) for p in params])
        except Exception as e:  # noqa: BLE001 - pycolmap raises various types for bad models
            raise UserError(f"{path}:{ln}: invalid camera {model} {params}: {e}") from e
        if not cam.verify_params():
            raise UserError(f"{path}:{ln}: wrong number of parameters for camera model {model}")
        from ..geometry import check_camera

        check_camera(cam, f"{path}:{ln}")
        cams[name] = cam
    return cams


def remove_database(db_path: Path) -> None:
    """Remove a database with its SQLite companions: a write-ahead log left by a killed run would
    otherwise be replayed into the next database of the same name."""
    for p in (db_path, *(db_path.with_name(db_path.name + x) for x in ("-wal", "-shm", "-journal"))):
        if p.is_symlink() or p.exists():
            p.unlink()


def camera_groups(image_dir: Path, image_names: Sequence[str], options: pycolmap.ImageReaderOptions,
                  own: Collection[str] = ()) -> List[List[str]]:
    """The images that share a camera in ``--camera-mode auto``: those whose EXIF gave a focal
    length (pycolmap.infer_camera_from_image), with the same folder, size, camera model and focal
    length in pixels (not the make or model, which pycolmap does not expose). A zoom or another
    focal length gets a camera of its own. Photos without an EXIF focal keep one camera each, as
    COLMAP's AUTO: a shared camera without a focal prior sends two-view verification to COLMAP's
    6-point shared-focal solver, which crashed pycolmap 4.2 (poselib::relpose_6pt_shared_focal,
    three 320 px Lund frames matched by trunk-mnn). Images in ``own`` (given intrinsics) and
    images pycolmap cannot read (refused later, by name) get one each."""
    groups: Dict[Tuple[Any, ...], List[str]] = {}
    for n in image_names:
        try:
            cam = None if n in own else pycolmap.infer_camera_from_image(image_dir / n, options)
        except Exception:  # unreadable: import_images skips it and create_database names it
            cam = None
        key = (n,) if cam is None or not cam.has_prior_focal_length else (
            str(Path(n).parent), cam.model.name, int(cam.width), int(cam.height),
            tuple(round(float(v), 3) for v in cam.params))
        groups.setdefault(key, []).append(n)
    return list(groups.values())


def create_database(db_path: Path, image_dir: Path, image_names: Sequence[str], camera_mode: str = "auto",
                    intrinsics: Optional[Dict[str, pycolmap.Camera]] = None,
                    camera_model: Optional[str] = None) -> Dict[str, int]:
    """New COLMAP database with one entry per image (cameras from EXIF via pycolmap, or given).

    ``camera_mode``: auto (:func:`camera_groups`: one camera per folder, size and EXIF focal length;
    photos without one get a camera each), single, per_image, per_folder. ``intrinsics``: name →
    pycolmap.Camera overriding the EXIF guess (kept fixed in mapping only if the caller says so).
    Returns name → image_id.
    """
    if camera_mode not in CAMERA_MODES:
        raise UserError(f"--camera-mode must be one of {sorted(CAMERA_MODES)}, got {camera_mode!r}")
    remove_database(db_path)
    pycolmap.Database.open(db_path).close()  # import_images needs an existing database
    opts = pycolmap.ImageReaderOptions()
    if camera_model:
        opts.camera_model = camera_model
    with colmap_log(db_path.parent / "colmap.log"):
        if camera_mode == "auto":  # pycolmap's AUTO gives every image its own camera
            for group in camera_groups(image_dir, image_names, opts, own=set(intrinsics or ())):
                pycolmap.import_images(db_path, image_dir, pycolmap.CameraMode.SINGLE, group, opts)
        else:
            pycolmap.import_images(db_path, image_dir, CAMERA_MODES[camera_mode], list(image_names), opts)
    ids = {}
    with pycolmap.Database.open(db_path) as db:
        for im in db.read_all_images():
            ids[im.name] = im.image_id
        missing = set(image_names) - set(ids)
        if missing:
            raise UserError(f"{image_dir}: COLMAP could not import {sorted(missing)[:5]} (unreadable images?)")
        if intrinsics:
            for im in db.read_all_images():
                if im.name in intrinsics:
                    cam = db.read_camera(im.camera_id)
                    given = intrinsics[im.name]
                    cam.model = given.model
                    cam.width, cam.height = given.width, given.height
                    cam.params = given.params
                    cam.has_prior_focal_length = True
                    db.update_camera(cam)
    return ids


def import_features(db_path: Path, image_ids: Dict[str, int], get_keypoints: Callable[[str], np.ndarray],
                    source: Optional[Path] = None) -> Dict[str, int]:
    """Write keypoints (hloc convention → COLMAP: +0.5) for every image; returns name → keypoint
    count. Keypoints outside their image (its camera's size in the database, give or take
    ``h5io.KEYPOINT_MARGIN``) are refused, naming ``source`` (the features file) and the image."""
    from ..io import h5 as h5io

    counts = {}
    with pycolmap.Database.open(db_path) as db:
        for name, iid in image_ids.items():
            kp = np.asarray(get_keypoints(name), np.float32).reshape(-1, 2)
            cam = db.read_camera(db.read_image(iid).camera_id)
            h5io.check_keypoints(kp, int(cam.width), int(cam.height), source or f"keypoints for {db_path}", name)
            db.write_keypoints(iid, kp + 0.5)
            counts[name] = len(kp)
    return counts


def import_matches(db_path: Path, image_ids: Dict[str, int], pairs: Iterable[Tuple[str, str]],
                   get_matches: Callable[[str, str], np.ndarray], source: Optional[Path] = None) -> int:
    """Write raw matches (M×2 keypoint indices) of each pair once; returns the number of pairs written.
    Each index is checked against the keypoint count of its image in the database before COLMAP
    sees it (an index beyond them crashes COLMAP); ``source`` (the matches file) names the file."""
    from ..io import h5 as h5io

    done = set()
    n = 0
    with pycolmap.Database.open(db_path) as db:
        counts: Dict[int, int] = {}

        def count(iid: int) -> int:
            if iid not in counts:
                counts[iid] = int(db.num_keypoints_for_image(iid))
            return counts[iid]

        for a, b in pairs:
            ia, ib = image_ids[a], image_ids[b]
            key = (min(ia, ib), max(ia, ib))
            if key in done or ia == ib:
                continue
            done.add(key)
            m = np.asarray(get_matches(a, b)).reshape(-1, 2)
            if m.size:
                bad = None
                if m.dtype.kind not in "iu":
                    bad = f"indices of type {m.dtype}"
                elif m.min() < 0:
                    bad = f"index {int(m.min())}"
                elif m[:, 0].max() >= count(ia):
                    bad = f"index {int(m[:, 0].max())} into {a!r}, which has {count(ia)} keypoints"
                elif m[:, 1].max() >= count(ib):
                    bad = f"index {int(m[:, 1].max())} into {b!r}, which has {count(ib)} keypoints"
                if bad:
                    raise h5io.H5FormatError(f"{source or 'matches for ' + str(db_path)}: pair ({a}, {b}): {bad}; "
                                             f"the matches do not fit the features (match the images again)")
            db.write_matches(ia, ib, m.astype(np.uint32))
            n += 1
    return n


# Two-view verification RANSAC: COLMAP's defaults. hloc lowers the minimum inlier ratio to 0.1
# and raises the trials to 20 000; on three validation scenes (study `mapping_options`, docs/design.md,
# FMRT matches) that gave the same cameras on Herz-Jesu P8 and slightly worse ones on the British
# Museum and NLE tower (pairwise AUC@10 32.9 → 30.3 and 5.2 → 0.0), so the defaults stay.
VERIFY_OPTIONS = {"min_inlier_ratio": 0.25, "max_num_trials": 10000}


def verify(db_path: Path, pairs: Sequence[Tuple[str, str]], min_num_inliers: int = 15,
           max_error: float = 4.0, ransac: Optional[Dict[str, float]] = None, seed: int = 0) -> int:
    """pycolmap geometric verification of the given pairs; returns the number of verified pairs.
    ``ransac``: RANSAC options (default :data:`VERIFY_OPTIONS`, hloc's). ``seed`` fixes RANSAC's
    draws (COLMAP's default, −1, draws afresh on every run: on 8 frames matched with fmrt, two runs
    kept different inliers on 20 of 28 pairs, and the cameras differed with them)."""
    opts = pycolmap.TwoViewGeometryOptions()
    opts.min_num_inliers = min_num_inliers
    opts.ransac.max_error = max_error
    opts.ransac.random_seed = int(seed)
    for k, v in (VERIFY_OPTIONS if ransac is None else ransac).items():
        setattr(opts.ransac, k, v)
    # a fixed name in the stage's folder (listed among its outputs), not a random temporary file
    # that a killed run would leave behind
    pairs_txt = db_path.parent / VERIFY_PAIRS_FILE
    pairs_txt.write_text("\n".join(f"{a} {b}" for a, b in pairs) + "\n")
    try:
        with colmap_log(db_path.parent / "colmap.log"):
            pycolmap.verify_matches(db_path, pairs_txt, options=opts)
    finally:
        os.unlink(pairs_txt)
    with pycolmap.Database.open(db_path) as db:
        return int(db.num_verified_image_pairs())


# Incremental-mapping attempts, tried in order while the best model registers fewer than
# `retry_below` of the images: COLMAP's defaults, then initial-pair constraints relaxed for forward
# motion along a street/corridor (COLMAP rejects initial pairs with forward motion > 0.95 and
# triangulation angle < 16°, which on such captures leaves only wide pairs with few matches);
# last, the same with the radial distortion held at its prior: on forward motion with ~1 px
# keypoint noise (detector-free matches after quantization), refining it in every bundle
# adjustment lets the model drift until later images fail to register (demo scene, fmrt: 8/12
# images registered with it refined, 12/12 held). `refine_extra_params` is a pipeline option;
# the other keys are mapper options.
MAPPING_ATTEMPTS = (
    {"name": "colmap-defaults"},
    {"name": "forward-motion", "init_max_forward_motion": 1.0, "init_min_tri_angle": 8.0},
    {"name": "forward-motion-narrow", "init_max_forward_motion": 1.0, "init_min_tri_angle": 4.0},
    {"name": "forward-motion-fixed-distortion", "init_max_forward_motion": 1.0, "init_min_tri_angle": 8.0,
     "refine_extra_params": False},
)
# The order for a per-pair (detector-free) matcher on a numbered sequence: forward motion first. On
# Lund's FMRT database (29 frames, one camera, bf16) COLMAP's defaults spent 6 of 6.5 minutes
# growing models from a wide initial pair that then failed (2 frames kept) before forward motion
# mapped all 29; forward motion first maps them in one attempt. Herz-Jesu P25's cameras are the
# same (AUC@10 96.7), the 60-frame walk's 97.5 against 98.0 (docs/design.md, "Reconstruction").
SEQUENCE_ORDER = ("forward-motion", "colmap-defaults", "forward-motion-narrow", "forward-motion-fixed-distortion")
# COLMAP's fallback to structure-less registration (2D-2D, when the 2D-3D pose fails) stays on, as
# pycolmap's default, set here so that a change of that default does not change the mapping: with
# one camera per physical camera (--camera-mode auto) Lund's FMRT model is the same with it or
# without it (29 of 29 frames, the same 3 581 points; docs/design.md, "Reconstruction").
STRUCTURE_LESS_FALLBACK = True


def is_thin(rec: Optional[pycolmap.Reconstruction], min_observations: int) -> bool:
    """A model registered mostly without structure: its images average fewer than half of
    ``min_observations`` (COLMAP's fewest 2D-3D inliers for a pose, ``abs_pose_min_num_inliers``)
    observed 3D points. The demo's frames with one-thread numbers mapped 11 of 12 frames with 9
    3D points in one attempt; a real model holds far more (SIFT's 3 of Lund's 8 frames at 320 px:
    49 points, 33 observations per image)."""
    if rec is None or rec.num_reg_images() == 0:
        return False
    return rec.compute_mean_observations_per_reg_image() < 0.5 * min_observations


def map_scene(db_path: Path, image_dir: Path, out_dir: Path, mapper: str = "incremental",
              refine_intrinsics: bool = True, fixed_cameras: bool = False, num_threads: int = -1,
              seed: int = 0, retry_below: float = 0.8, attempts_log: Optional[List[Dict]] = None,
              order: Optional[Sequence[str]] = None) -> Dict[int, pycolmap.Reconstruction]:
    """Run pycolmap's incremental (default) or global (GLOMAP) mapper; returns all models.

    Incremental mapping retries with relaxed initialisation (``MAPPING_ATTEMPTS``, in ``order`` of
    their names when given, e.g. :data:`SEQUENCE_ORDER`) while the largest model holds fewer than
    ``retry_below`` of the database's images; the attempt with the most registered images wins.
    A thin model (:func:`is_thin`) neither stops the chain nor beats one that is not thin.
    ``attempts_log`` (if given) receives one dict per attempt.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    with pycolmap.Database.open(db_path) as db:
        n_images = int(db.num_images())
    if mapper == "global":
        opts = pycolmap.GlobalPipelineOptions()
        if hasattr(opts, "num_threads"):
            opts.num_threads = num_threads
        if hasattr(opts, "random_seed"):
            opts.random_seed = seed
        with colmap_log(out_dir.parent / "colmap.log"):
            models = dict(pycolmap.global_mapping(db_path, image_dir, out_dir, options=opts))
        if attempts_log is not None:
            best = largest(models)
            attempts_log.append({"name": "glomap", "registered": best.num_reg_images() if best else 0})
        return models
    if mapper != "incremental":
        raise UserError(f"--mapper must be 'incremental' or 'global', got {mapper!r}")
    best_models: Dict[int, pycolmap.Reconstruction] = {}
    best_key: Tuple[bool, int] = (False, -1)  # (not thin, registered images)
    by_name = {a["name"]: a for a in MAPPING_ATTEMPTS}
    chain = [by_name[n] for n in order] if order else list(MAPPING_ATTEMPTS)
    for i, att in enumerate(chain):
        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads = num_threads
        opts.random_seed = seed
        opts.structure_less_registration_fallback = STRUCTURE_LESS_FALLBACK
        opts.ba_refine_focal_length = refine_intrinsics and not fixed_cameras
        opts.ba_refine_extra_params = refine_intrinsics and not fixed_cameras and att.get("refine_extra_params", True)
        opts.ba_refine_principal_point = False
        for k, v in att.items():
            if k not in ("name", "refine_extra_params"):
                setattr(opts.mapper, k, v)
        sub = out_dir / f"attempt{i}"
        sub.mkdir(parents=True, exist_ok=True)
        with colmap_log(out_dir.parent / "colmap.log"):
            models = dict(pycolmap.incremental_mapping(db_path, image_dir, sub, options=opts))
        rec = largest(models)
        n = rec.num_reg_images() if rec else 0
        thin = is_thin(rec, opts.mapper.abs_pose_min_num_inliers)
        logger.info("mapping attempt %d (%s): %d / %d images registered%s", i, att["name"], n, n_images,
                    f", thin ({rec.num_points3D()} 3D points, {rec.compute_mean_observations_per_reg_image():.1f}"
                    " observations per image)" if thin else "")
        if attempts_log is not None:
            attempts_log.append({"name": att["name"], "registered": n, "thin": thin})
        key = (not thin, n)
        if key > best_key:
            best_key, best_models = key, models
        if best_key[0] and best_key[1] >= retry_below * n_images:
            break
    return best_models


def triangulate(reference: pycolmap.Reconstruction, db_path: Path, image_dir: Path, out_dir: Path
                ) -> pycolmap.Reconstruction:
    """Triangulate the database's verified matches into the reference's fixed camera poses."""
    out_dir.mkdir(parents=True, exist_ok=True)
    opts = pycolmap.IncrementalPipelineOptions()
    with colmap_log(out_dir.parent / "colmap.log"):
        return pycolmap.triangulate_points(reference, db_path, image_dir, out_dir, clear_points=True,
                                           options=opts, refine_intrinsics=False)


def largest(models: Dict[int, pycolmap.Reconstruction]) -> Optional[pycolmap.Reconstruction]:
    if not models:
        return None
    return max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))


def summarize(rec: Optional[pycolmap.Reconstruction], n_images: int) -> Dict[str, float]:
    if rec is None:
        return {"images_given": n_images, "images_registered": 0, "points3D": 0, "mean_track_length": 0.0,
                "mean_reprojection_error": float("nan"), "mean_observations_per_image": 0.0}
    return {
        "images_given": n_images,
        "images_registered": int(rec.num_reg_images()),
        "points3D": int(rec.num_points3D()),
        "mean_track_length": float(rec.compute_mean_track_length()),
        "mean_reprojection_error": float(rec.compute_mean_reprojection_error()),
        "mean_observations_per_image": float(rec.compute_mean_observations_per_reg_image()),
    }


def _remove_own(path: Path) -> None:
    """Remove a temporary folder this module made (a link there is removed, never followed)."""
    if path.is_symlink() or path.is_file():
        path.unlink()
    elif path.is_dir():
        shutil.rmtree(path)


def model_temp_names(out_dir: Path) -> Tuple[Path, Path]:
    """The temporary folders beside ``out_dir`` that :func:`write_model` uses (new, previous)."""
    return out_dir.parent / f".{out_dir.name}.tmp", out_dir.parent / f".{out_dir.name}.old"


def _verify_written(rec: pycolmap.Reconstruction, tmp: Path) -> None:
    """Every file :func:`write_model` wrote is complete: pycolmap's writers do not report a full
    disk (they leave short or empty files), so each is walked and its counts compared with ``rec``."""
    want = {"cameras": rec.num_cameras(), "images": rec.num_images(), "points3D": rec.num_points3D(),
            "rigs": len(rec.rigs), "frames": len(rec.frames)}
    for folder, fmt in ((tmp, "binary"), (tmp / "text", "text")):
        got_fmt, records = model_records(folder)
        ext = ".bin" if fmt == "binary" else ".txt"
        for kind, n in want.items():
            found, stated = records.get(kind, (None, None))
            if got_fmt != fmt or found != n or stated != n:
                raise DamagedModelError(f"{folder / (kind + ext)}: holds {found} of the {n} records written "
                                        f"(header: {stated})")
    n = ply_vertices(tmp / "points3D.ply")
    if n != rec.num_points3D():
        raise DamagedModelError(f"{tmp / 'points3D.ply'}: {n} of the {rec.num_points3D()} points written")


def write_model(rec: pycolmap.Reconstruction, out_dir: Path) -> Dict[str, Path]:
    """Binary model in out_dir, text model in out_dir/text, PLY point cloud next to it.

    Written into a temporary folder beside ``out_dir`` and renamed into place only when every file
    checks complete: a failed write (a full disk) leaves no short file in ``out_dir``, and a previous
    complete model there stays. The error names the free space of the file system written to."""
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp, old = model_temp_names(out_dir)
    for p in (tmp, old):  # left by a killed run
        _remove_own(p)
    try:
        tmp.mkdir()
        rec.write_binary(str(tmp))
        (tmp / "text").mkdir()
        rec.write_text(str(tmp / "text"))
        rec.export_PLY(str(tmp / "points3D.ply"))
        _verify_written(rec, tmp)
    except (OSError, DamagedModelError, RuntimeError, ValueError) as e:
        _remove_own(tmp)
        free = free_bytes(out_dir.parent)
        why = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
        room = f"{free / 2 ** 20:.1f} MB free on the file system of {out_dir.parent}" if free is not None else \
            "free space unknown"
        raise UserError(f"{out_dir}: cannot write the model ({why}); {room}; free some space or choose an --out on "
                        f"another disk, then re-run (finished work is kept)") from None
    if out_dir.is_symlink() or out_dir.exists():
        os.replace(out_dir, old)
    os.replace(tmp, out_dir)
    _remove_own(old)
    return {"binary": out_dir, "text": out_dir / "text", "ply": out_dir / "points3D.ply"}


# -- checking a database before reuse -------------------------------------------------------------
def database_contents(db_path: Path) -> Dict[str, int]:
    """Totals that identify a database's contents (recorded in the stage state, compared on reuse):
    keypoints, raw matches and verified inlier matches, read with sqlite3 read-only."""
    with _ro(db_path) as db:
        q = lambda sql: int(db.execute(sql).fetchone()[0] or 0)  # noqa: E731
        return {"keypoints": q("SELECT SUM(rows) FROM keypoints"), "matches": q("SELECT SUM(rows) FROM matches"),
                "inlier_matches": q("SELECT SUM(rows) FROM two_view_geometries")}


@contextlib.contextmanager
def _ro(db_path: Path):
    db = sqlite3.connect(f"{Path(db_path).absolute().as_uri()}?mode=ro", uri=True)
    try:
        yield db
    finally:
        db.close()


def database_problem(db_path: Path, ids: Dict[str, int], num_keypoints: Callable[[str], int],
                     verified_pairs: int, contents: Optional[Dict[str, int]] = None) -> Optional[str]:
    """Why the database at ``db_path`` is not the one this stage wrote (None when it is): missing or
    not a file, not SQLite, damaged (``PRAGMA quick_check``), other images or ids than ``ids``,
    other keypoint counts than the features file's (``num_keypoints(name)``), another number of
    verified pairs, other totals than the recorded ``contents``."""
    try:
        st = os.lstat(db_path)
    except OSError:
        return "it is missing"
    if not stat.S_ISREG(st.st_mode):
        return "it is not a regular file"
    if st.st_size < 100:
        return f"it has {st.st_size} bytes, no SQLite database"
    with open(db_path, "rb") as f:
        if f.read(16) != b"SQLite format 3\x00":
            return "it is not an SQLite database"
    try:
        with _ro(db_path) as db:
            check = [r[0] for r in db.execute("PRAGMA quick_check").fetchall()]
            if check != ["ok"]:
                return f"SQLite finds it damaged ({'; '.join(map(str, check[:2]))})"
            have = {str(n): int(i) for i, n in db.execute("SELECT image_id, name FROM images")}
            if have != {n: int(i) for n, i in ids.items()}:
                other = sorted(set(have) ^ set(ids)) or sorted(n for n in ids if have.get(n) != ids[n])
                return f"its images or their ids are not this run's (e.g. {other[0]!r})"
            rows = {int(i): int(r) for i, r in db.execute("SELECT image_id, rows FROM keypoints")}
            for n, i in ids.items():
                k = num_keypoints(n)
                if rows.get(int(i)) != k:
                    return f"it holds {rows.get(int(i), 0)} keypoints for {n}, the features file {k}"
            # pycolmap counts every verified pair it wrote (num_verified_image_pairs: all rows)
            nv = int(db.execute("SELECT COUNT(*) FROM two_view_geometries").fetchone()[0])
            if nv != int(verified_pairs):
                return f"it holds {nv} verified pairs, the stage recorded {verified_pairs}"
    except sqlite3.Error as e:
        return f"SQLite cannot read it ({e})"
    if contents:
        now = database_contents(db_path)
        diff = [k for k in contents if now.get(k) != contents[k]]
        if diff:
            return f"its {diff[0].replace('_', ' ')} ({now.get(diff[0])}) differ from the recorded {contents[diff[0]]}"
    return None


def camera_centres(rec: pycolmap.Reconstruction) -> Dict[str, np.ndarray]:
    return {im.name: np.asarray(im.projection_center()) for im in rec.images.values() if im.has_pose}


def align_to_reference_centres(rec: pycolmap.Reconstruction, ref_centres: Dict[str, np.ndarray],
                               max_error: Optional[float] = None) -> Tuple[Optional[pycolmap.Sim3d], Dict[str, float]]:
    """Similarity-align ``rec``'s camera centres to reference centres with pycolmap's LO-RANSAC
    Sim3 estimator; returns (tgt_from_src, per-image centre error after alignment, in reference units).

    ``max_error`` is the inlier threshold in reference units (default: 10 % of the median distance
    of the reference centres to their mean).
    """
    ours = camera_centres(rec)
    names = [n for n in ours if n in ref_centres]
    if len(names) < 3:
        return None, {}
    src = np.stack([ours[n] for n in names]).astype(np.float64)
    tgt = np.stack([ref_centres[n] for n in names]).astype(np.float64)
    ro = pycolmap.RANSACOptions()
    ro.max_error = max_error if max_error is not None else _robust_scale(tgt)
    sim = pycolmap.estimate_sim3d_robust(src, tgt, ro)
    if isinstance(sim, dict):
        sim = sim.get("tgt_from_src")
    if sim is None:
        sim = pycolmap.estimate_sim3d(src, tgt)
    if sim is None:
        return None, {}
    M = np.asarray(sim.matrix())
    aligned = src @ M[:, :3].T + M[:, 3]
    err = {n: float(np.linalg.norm(aligned[i] - tgt[i])) for i, n in enumerate(names)}
    return sim, err


def _robust_scale(tgt: np.ndarray) -> float:
    d = np.linalg.norm(tgt - tgt.mean(0), axis=1)
    return float(max(np.median(d) * 0.1, 1e-6))
