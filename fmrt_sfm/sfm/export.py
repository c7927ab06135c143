"""Hand a COLMAP model onward: undistorted images and cameras for Gaussian splatting, NeRF and MVS.

``fmrt-sfm export MODEL --format colmap-undistorted|nerfstudio --images DIR --out OUT``

* ``colmap-undistorted`` — what gaussian-splatting, gsplat and COLMAP's MVS read: ``OUT/images/``
  (undistorted by pycolmap's ``undistort_images``, PINHOLE cameras), ``OUT/sparse/0/``
  (``cameras.bin``, ``images.bin``, ``points3D.bin``) and COLMAP's ``OUT/stereo/`` workspace.
* ``nerfstudio`` — the same plus ``OUT/transforms.json`` (nerfstudio's format,
  datasets_spec/nerfstudio.md): ``camera_model`` PINHOLE, per-frame ``fl_x, fl_y, cx, cy, w, h``,
  ``file_path`` (``images/<name>``) and ``transform_matrix``, camera-to-world in the OpenGL camera
  convention (x right, y up, z backward): c2w = inverse(cam_from_world), then its camera y and z
  axes negated. The world frame is COLMAP's, unchanged (``applied_transform`` is the identity;
  nerfstudio's own converter swaps and flips world axes instead).

Nothing here re-implements undistortion: pycolmap does it. The output folder follows
fmrt_sfm.io.stage (lock, refusal of another run's outputs without ``overwrite``).
"""
from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any, Dict, Union

import numpy as np

from ..errors import UserError
from ..io.atomic import file_sha256, write_json_atomic
from ..io.colmap_model import DamagedModelError, check_model, free_bytes, read_model
from ..io.stage import file_signature, open_stage
from ..log import logger

FORMATS = ("colmap-undistorted", "nerfstudio")
STATE_FORMAT = "fmrt-sfm-export/1"
OUTPUTS = ("images", "sparse", "stereo", "transforms.json", "run-colmap-geometric.sh", "run-colmap-photometric.sh")
OPENGL_FROM_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])  # camera axes: y down → up, z forward → backward

PathLike = Union[str, Path]


def _load_model(model_dir: Path):
    if not model_dir.is_dir():
        raise UserError(f"{model_dir}: model folder not found; pass a COLMAP model (e.g. a reconstruct OUT/model)")
    return read_model(model_dir, UserError)  # every file checked before pycolmap trusts its counts


def _complete(sparse0: Path) -> bool:
    """The export's own sparse/0 is whole (a damaged one is exported again)."""
    try:
        check_model(sparse0)
    except DamagedModelError as e:
        logger.warning("%s; exporting again", e)
        return False
    return True


def _written(sparse0: Path) -> None:
    """pycolmap's undistorter does not report a full disk (it leaves short files): check its model."""
    try:
        check_model(sparse0)
    except DamagedModelError as e:
        free = free_bytes(sparse0)
        room = f" ({free / 2 ** 20:.1f} MB free on the file system of {sparse0})" if free is not None else ""
        raise UserError(f"{e}{room}; the export was not written completely: free some space or choose an --out on "
                        f"another disk, then re-run") from None


def nerfstudio_transforms(rec) -> Dict[str, Any]:
    """transforms.json content for a model with PINHOLE / SIMPLE_PINHOLE cameras (undistorted)."""
    frames = []
    for im in sorted((i for i in rec.images.values() if i.has_pose), key=lambda i: i.name):
        cam = rec.cameras[im.camera_id]
        if cam.model.name not in ("PINHOLE", "SIMPLE_PINHOLE"):
            raise UserError(f"transforms.json needs undistorted (PINHOLE) cameras; {im.name} has {cam.model.name}")
        K = cam.calibration_matrix()
        w2c = np.vstack([np.asarray(im.cam_from_world().matrix()), [0, 0, 0, 1]])
        c2w = np.linalg.inv(w2c) @ OPENGL_FROM_OPENCV
        frames.append({"file_path": f"images/{im.name}", "fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]),
                       "cx": float(K[0, 2]), "cy": float(K[1, 2]), "w": int(cam.width), "h": int(cam.height),
                       "transform_matrix": c2w.tolist()})
    if not frames:
        raise UserError("the model has no registered images to export")
    return {"camera_model": "PINHOLE", "frames": frames, "applied_transform": np.eye(4)[:3].tolist(),
            "fmrt_sfm_note": "world frame = the COLMAP model's; cameras OpenGL (x right, y up, z back)"}


def export_model(model_dir: PathLike, images: PathLike, out: PathLike, fmt: str = "colmap-undistorted",
                 overwrite: bool = False) -> Path:
    """Export ``model_dir`` (images under ``images``) into ``out`` in ``fmt``; returns ``out``."""
    import pycolmap

    if fmt not in FORMATS:
        raise UserError(f"--format {fmt!r}: choose one of {', '.join(FORMATS)}")
    model_dir, images, out = Path(model_dir), Path(images), Path(out)
    rec = _load_model(model_dir)
    missing = [im.name for im in rec.images.values() if im.has_pose and not (images / im.name).is_file()]
    if missing:
        raise UserError(f"{images}: {len(missing)} of the model's images are not there, e.g. {missing[0]!r}; "
                        f"--images must be the folder the model was built from")
    fingerprint = {"format": fmt, "model": [file_signature(p) for p in sorted(model_dir.glob("*.bin"))] or
                   [file_sha256(p) for p in sorted(model_dir.glob("*.txt"))],
                   "model_dir": str(model_dir.resolve()), "images": str(images.resolve()),
                   "pycolmap": pycolmap.__version__}
    with open_stage(out, "export", STATE_FORMAT, fingerprint, outputs=OUTPUTS, inputs=[images, model_dir],
                    overwrite=overwrite) as run:
        if run.previously_done and _complete(out / "sparse" / "0"):
            logger.info("%s: up to date; nothing to do", out)
            return out
        run.begin()
        for n in ("images", "sparse", "stereo"):  # a half-written earlier attempt of this same export
            if (out / n).exists():
                shutil.rmtree(out / n)
        logger.info("undistorting %d images of %s into %s", rec.num_reg_images(), model_dir, out)
        pycolmap.undistort_images(str(out), str(model_dir), str(images), output_type="COLMAP")
        sparse = out / "sparse"
        (sparse / "0").mkdir(parents=True, exist_ok=True)
        for f in list(sparse.iterdir()):  # gaussian-splatting and gsplat read sparse/0
            if f.is_file():
                f.replace(sparse / "0" / f.name)
        _written(sparse / "0")
        if fmt == "nerfstudio":
            und = read_model(sparse / "0", UserError)
            write_json_atomic(out / "transforms.json", nerfstudio_transforms(und), indent=1)
        run.finish()
    return out


__all__ = ["export_model", "nerfstudio_transforms", "FORMATS"]
