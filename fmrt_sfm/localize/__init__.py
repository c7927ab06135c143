"""Visual localization: query photos → 6-DoF camera poses against a mapped place.

Two reference kinds, one batch driver (:mod:`fmrt_sfm.localize.run`):

* :func:`localize_sfm_model` — against a COLMAP model (e.g. from ``fmrt-sfm reconstruct``):
  retrieval, matching, lifting matches to the model's 3D points, PnP (:mod:`.sfm_model`);
* :func:`localize_inloc` — against an InLoc-layout dataset: cutouts' XYZcut + alignments, pooled
  PnP (:mod:`.inloc`); posed RGB-D frames become such a database with :func:`write_rgbd_database`.

Poses files and accuracy at the InLoc thresholds: :mod:`.poses`. Python API::

    from fmrt_sfm.localize import LocalizeOptions, localize_inloc, evaluate_files, format_accuracy_table
    res = localize_inloc("datasets/inloc", "out/loc-sift", LocalizeOptions(matcher="sift"))
    print(format_accuracy_table(evaluate_files(res.poses_path, "datasets/inloc/query/gt_poses.txt")))
"""
from .inloc import interpolate_xyz, localize_inloc
from .poses import (DEFAULT_THRESHOLDS, AccuracyReport, Pose, apply_similarity, evaluate_files, evaluate_poses,
                    format_accuracy_table, pose_errors, read_poses, write_poses)
from .rgbd import write_rgbd_database
from .run import LocalizeOptions, LocalizeResult
from .sfm_model import localize_sfm_model, reference_model_from_poses

__all__ = ["LocalizeOptions", "LocalizeResult", "localize_sfm_model", "localize_inloc", "reference_model_from_poses",
           "interpolate_xyz", "write_rgbd_database", "Pose", "apply_similarity", "read_poses", "write_poses",
           "pose_errors", "evaluate_poses", "evaluate_files", "format_accuracy_table", "AccuracyReport",
           "DEFAULT_THRESHOLDS"]
