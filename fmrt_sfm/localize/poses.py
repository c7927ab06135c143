"""Poses files and localization accuracy (docs/conventions.md §3 and §4), hand-checkable.

Poses file (the format the visuallocalization.net / InLoc online benchmark takes, hloc's output;
read and written by :mod:`fmrt_sfm.poses`, re-exported here)::

    name qw qx qy qz tx ty tz [label]

one query per line, ``cam_from_world`` (world → camera: X_cam = R·X_world + t), unit quaternion
with w first. An optional 9th column is a label (the InLoc floor DUC1/DUC2 in rendered ground
truth, a sequence name, ...) that :func:`evaluate_poses` can use as the split. Blank lines and
``#`` comments are skipped.

Errors of an estimate (R, t) against the ground truth (R_gt, t_gt):

* position error ‖c − c_gt‖ with the camera centre c = −Rᵀt (units of the world frame, metres for
  InLoc and 7-Scenes);
* rotation error = angle of R_gtᵀ·R in degrees (:func:`fmrt_sfm.eval.metrics.angle_error_mat`).

Accuracy at (d m, a°) is the share of ground-truth queries with both errors within the bounds; a
query without an estimate (failed, or missing from the predictions) is a miss.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from ..log import logger
from ..errors import UserError
from ..io.text import read_lines
from ..geometry import angle_error_mat, qvec_to_rotmat, rotmat_to_qvec  # noqa: F401 (re-exported)
from ..poses import (Pose, PosesFileError, as_pose, format_pose_line, read_poses,  # noqa: F401 (re-exported)
                     write_poses)

PathLike = Union[str, Path]
DEFAULT_THRESHOLDS: Tuple[Tuple[float, float], ...] = ((0.25, 10.0), (0.5, 10.0), (1.0, 10.0))
ALL = "all"


def apply_similarity(pose: Union[Pose, np.ndarray], tgt_from_src: np.ndarray) -> Pose:
    """A cam_from_world pose in the source frame re-expressed in the target frame of a similarity
    X_tgt = s·R_s·X_src + t_s (``tgt_from_src`` = 3×4 [s·R_s | t_s], e.g. pycolmap's
    ``Sim3d.matrix()``): R' = R·R_sᵀ, c' = s·R_s·c + t_s, so distances come out in target units."""
    p = as_pose(pose)
    M = np.asarray(tgt_from_src, np.float64)[:3]
    s = float(np.cbrt(np.linalg.det(M[:, :3])))
    if not s > 0:
        raise ValueError("tgt_from_src must be a similarity with positive scale")
    Rs = M[:, :3] / s
    R = p.R @ Rs.T
    c = M[:, :3] @ p.centre + M[:, 3]
    return Pose(R, -R @ c)


# -- errors and accuracy -----------------------------------------------------------------------
def pose_errors(pred: Union[Pose, np.ndarray], gt: Union[Pose, np.ndarray]) -> Tuple[float, float]:
    """(position error ‖c − c_gt‖, rotation error in degrees = angle(R_gtᵀ·R)) of one estimate."""
    p, g = as_pose(pred), as_pose(gt)
    return float(np.linalg.norm(p.centre - g.centre)), angle_error_mat(g.R, p.R)


def parse_thresholds(items: Optional[Iterable[str]]) -> Tuple[Tuple[float, float], ...]:
    """``["0.25,10", "0.5,10"]`` → ((0.25, 10.0), (0.5, 10.0)); None/empty → the InLoc defaults."""
    if not items:
        return DEFAULT_THRESHOLDS
    out = []
    for s in items:
        parts = str(s).replace("m", "").replace("°", "").split(",")
        try:
            d, a = (float(v) for v in parts)
        except ValueError:
            raise UserError(f"--thresholds {s!r}: expected METRES,DEGREES such as 0.25,10") from None
        if not (d > 0 and a > 0):
            raise UserError(f"--thresholds {s!r}: both bounds must be positive")
        out.append((d, a))
    return tuple(out)


def match_names(pred_names: Iterable[str], gt_names: Iterable[str]) -> Dict[str, str]:
    """{gt name: pred name}: equal names first, else equal basenames when the basename is unique
    on both sides (hloc's InLoc poses use query basenames, e.g. IMG_0731.JPG)."""
    pred_names, gt_names = list(pred_names), list(gt_names)
    pred_set = set(pred_names)

    def by_base(names):
        d: Dict[str, List[str]] = {}
        for n in names:
            d.setdefault(n.rsplit("/", 1)[-1], []).append(n)
        return d

    pb, gb = by_base(pred_names), by_base(gt_names)
    out = {}
    for g in gt_names:
        if g in pred_set:
            out[g] = g
            continue
        b = g.rsplit("/", 1)[-1]
        if len(gb.get(b, ())) == 1 and len(pb.get(b, ())) == 1:
            out[g] = pb[b][0]
    return out


def split_of(name: str, spec: str, labels: Mapping[str, str], table: Optional[Mapping[str, str]] = None) -> str:
    """Split of a GT query: spec "auto" (the GT's label column, else "all"), "none" ("all"),
    "dir" (the name's first folder, e.g. seq-01), or "file" (``table``, from a 'name split' file)."""
    if spec == "auto":
        return labels.get(name, ALL)
    if spec == "none":
        return ALL
    if spec == "dir":
        return name.split("/", 1)[0] if "/" in name else ALL
    if spec == "file":
        t = table or {}
        return t.get(name, t.get(name.rsplit("/", 1)[-1], ALL))
    raise UserError(f"--split {spec!r}: expected auto, none, dir or a file of 'name split' lines")


def read_split_file(path: PathLike) -> Dict[str, str]:
    path = Path(path)
    out = {}
    for n, line in enumerate(read_lines(path, "split file"), 1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        if len(tok) != 2:
            raise UserError(f"{path}:{n}: expected 'name split', got {line!r}")
        out[tok[0]] = tok[1]
    return out


@dataclass
class AccuracyReport:
    """Per-query errors (∞ for a miss) and per-split accuracy; ``splits`` keeps the split order
    (sorted, with "all" last when there are several)."""

    thresholds: Tuple[Tuple[float, float], ...]
    per_query: Dict[str, Dict] = field(default_factory=dict)
    splits: Dict[str, Dict] = field(default_factory=dict)
    unmatched_predictions: List[str] = field(default_factory=list)

    def to_dict(self) -> Dict:
        def clean(v):
            return None if isinstance(v, float) and not math.isfinite(v) else v

        return {"thresholds": [list(t) for t in self.thresholds],
                "splits": {k: {kk: ([clean(x) for x in vv] if isinstance(vv, list) else clean(vv))
                               for kk, vv in v.items()} for k, v in self.splits.items()},
                "per_query": {k: {kk: clean(vv) for kk, vv in v.items()} for k, v in self.per_query.items()},
                "unmatched_predictions": self.unmatched_predictions}


def evaluate_poses(pred: Mapping[str, Union[Pose, np.ndarray]], gt: Mapping[str, Union[Pose, np.ndarray]],
                   thresholds: Sequence[Tuple[float, float]] = DEFAULT_THRESHOLDS, split: str = "auto",
                   labels: Optional[Mapping[str, str]] = None, split_table: Optional[Mapping[str, str]] = None,
                   ) -> AccuracyReport:
    """Errors and accuracy of predicted poses against ground truth (both cam_from_world).

    Every GT query counts; one without a prediction is a miss (errors ∞). Medians are over all
    queries of the split with misses as ∞ (so a median is ∞ when half the split failed), as in
    hloc's evaluation. Predictions for names not in the GT are listed in
    ``unmatched_predictions`` and ignored.
    """
    thresholds = tuple((float(d), float(a)) for d, a in thresholds)
    labels = labels or {}
    if not gt:
        raise UserError("ground truth holds no poses")
    mapping = match_names(pred.keys(), gt.keys())
    rep = AccuracyReport(thresholds)
    used = set(mapping.values())
    rep.unmatched_predictions = sorted(n for n in pred if n not in used)
    for g in gt:
        s = split_of(g, split, labels, split_table)
        if g in mapping:
            dp, dr = pose_errors(pred[mapping[g]], gt[g])
            rep.per_query[g] = {"split": s, "localized": True, "position_error": dp, "rotation_error": dr,
                                "prediction": mapping[g]}
        else:
            rep.per_query[g] = {"split": s, "localized": False, "position_error": math.inf,
                                "rotation_error": math.inf, "prediction": None}
    names = sorted({q["split"] for q in rep.per_query.values()})
    if len(names) > 1:
        names.append(ALL)
    for s in names:
        qs = [q for q in rep.per_query.values() if s == ALL or q["split"] == s]
        dp = np.array([q["position_error"] for q in qs])
        dr = np.array([q["rotation_error"] for q in qs])
        acc = [float(np.mean((dp <= d) & (dr <= a))) * 100.0 for d, a in thresholds]
        rep.splits[s] = {"queries": len(qs), "localized": int(sum(q["localized"] for q in qs)),
                         "accuracy": acc, "median_position_error": float(np.median(dp)),
                         "median_rotation_error": float(np.median(dr))}
    return rep


def _fmt_err(v: float, unit: str, digits: int) -> str:
    return "inf" if not math.isfinite(v) else f"{v:.{digits}f}{unit}"


def format_accuracy_table(rep: AccuracyReport, title: Optional[str] = None, unit: str = "m") -> str:
    """The accuracy table: one row per split, % of queries within each (distance, angle)."""
    heads = ["split", "queries", "localized"] + [f"({d:g}{unit}, {a:g}°)" for d, a in rep.thresholds] \
        + ["median pos.", "median rot."]
    rows = []
    for s, v in rep.splits.items():
        rows.append([s, str(v["queries"]), str(v["localized"])] + [f"{x:.1f}" for x in v["accuracy"]]
                    + [_fmt_err(v["median_position_error"], f" {unit}", 3),
                       _fmt_err(v["median_rotation_error"], "°", 2)])
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(heads)]
    lines = [title] if title else []
    lines.append("  ".join(h.ljust(w) if i == 0 else h.rjust(w) for i, (h, w) in enumerate(zip(heads, widths))))
    lines.append("  ".join("-" * w for w in widths))
    for r in rows:
        lines.append("  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))))
    if rep.unmatched_predictions:
        lines.append(f"({len(rep.unmatched_predictions)} predicted name(s) not in the ground truth, ignored, e.g. "
                     f"{rep.unmatched_predictions[0]})")
    return "\n".join(lines)


def evaluate_files(pred_path: PathLike, gt_path: PathLike,
                   thresholds: Sequence[Tuple[float, float]] = DEFAULT_THRESHOLDS,
                   split: str = "auto") -> AccuracyReport:
    """:func:`evaluate_poses` on two poses files. ``split``: auto | none | dir | PATH (a file of
    'name split' lines). Raises a UserError when no predicted name matches the ground truth."""
    pred = read_poses(pred_path)
    gt, labels = read_poses(gt_path, with_labels=True)
    table = None
    if split not in ("auto", "none", "dir"):
        if not Path(split).is_file():
            raise UserError(f"--split {split!r}: expected auto, none, dir or an existing file of 'name split' lines")
        table, split = read_split_file(split), "file"
    rep = evaluate_poses(pred, gt, thresholds, split, labels, table)
    if pred and not any(q["localized"] for q in rep.per_query.values()):
        raise UserError(f"{pred_path}: none of its {len(pred)} query names (e.g. {next(iter(pred))!r}) is in "
                        f"{gt_path} (e.g. {next(iter(gt))!r}); names must match exactly or by basename")
    if rep.unmatched_predictions:
        logger.warning("%s: %d predicted name(s) are not in %s and are ignored (e.g. %s)", pred_path,
                       len(rep.unmatched_predictions), gt_path, rep.unmatched_predictions[0])
    return rep
