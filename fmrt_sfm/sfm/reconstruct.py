"""``fmrt-sfm reconstruct``: a folder of photos → a COLMAP model built from matcher output.

Stages (each recorded in ``OUT/reconstruct_state.json`` and reused by a re-run with the same
inputs; ``overwrite=True`` starts over, removing only what this pipeline wrote — the output
folder protocol of fmrt_sfm.io.stage):

1. pairs      exhaustive (small sets), sequential:K, retrieval:K, file:PATH, covisibility:MODEL
2. matching   fmrt_sfm.match → ``OUT/matches/{features,matches}.h5`` (hloc layout, resumes per pair)
3. database   ``OUT/database.db`` via pycolmap: cameras (EXIF, one shared, per image, or a file),
              keypoints (+0.5 into COLMAP's convention), raw matches; pycolmap geometric verification
4. mapping    pycolmap incremental (default) or global (GLOMAP) mapping → ``OUT/sparse/<k>``;
              or, with a reference model, triangulation into its fixed poses
5. output     the largest model in ``OUT/model`` (binary), ``OUT/model/text`` and
              ``OUT/model/points3D.ply``; ``OUT/summary.json``; match plots in ``OUT/plots``.

A re-run reuses the database only if it is the one the stage wrote (images and ids, keypoints per
image, verified pairs and totals checked against the state) and the model only if every file of
it checks whole (fmrt_sfm.io.colmap_model); otherwise that stage runs again and one log line says
why. The model is written into a temporary folder and renamed into place when complete. A
``--reference`` model is checked the same way and refused with one line if damaged.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import pycolmap

from ..log import __version__, logger
from ..errors import UserError
from ..io.atomic import write_json_atomic
from ..io.colmap_model import DamagedModelError, read_model
from . import colmap as C

STATE_FILE = "reconstruct_state.json"
STATE_FORMAT = "fmrt-sfm-reconstruct/2"
# everything the pipeline writes into OUT (what --overwrite may remove; nothing else is touched)
OUTPUTS = ("matches", "database.db", "database.db-wal", "database.db-shm", "database.db-journal", "sparse", "model",
           *(p.name for p in C.model_temp_names(Path("model"))), "plots", "summary.json", "colmap.log",
           C.VERIFY_PAIRS_FILE, "export-colmap-undistorted", "export-nerfstudio", STATE_FILE)
DB_SLACK = 4 << 20  # SQLite's schema, cameras, images and its write-ahead log, beyond the estimate
COLMAP_UNREADABLE = (".webp",)


class StageFailed(UserError):
    """A pipeline stage ran but could not produce its result (no overlap, no model, ...)."""

    exit_code = 3


@dataclass
class ReconstructOptions:
    matcher: str = "fmrt"  # matcher conf name (fmrt_sfm.matchers.registry) or plugin name
    pairs: str = "auto"  # auto | exhaustive | sequential:K[:P] | retrieval:K | file:PATH | covisibility:MODEL[:K]
    mapper: str = "incremental"  # incremental | global
    camera_mode: str = "auto"  # auto | single | per_image | per_folder
    camera_model: Optional[str] = None  # COLMAP model for EXIF-inferred cameras (default SIMPLE_RADIAL)
    intrinsics: Optional[str] = None  # file: "name MODEL W H params..." per line
    reference: Optional[str] = None  # COLMAP model with known poses: triangulate instead of mapping
    matches: Optional[str] = None  # a match-stage folder to reuse (or fill) instead of OUT/matches
    weights: Optional[str] = None  # FMRT weight file (fmrt matcher)
    resize: Optional[int] = None  # longer side at the matcher (None: the conf's)
    # FMRT compute precision, fp32 | bf16 | auto (bf16 on a CPU with native bfloat16, else fp32; docs/design.md)
    precision: str = "auto"
    keypoint_adjustment: Optional[str] = None  # photometric | none (None: the conf's; fmrt_sfm.keypoint_adjustment)
    min_num_inliers: int = 15
    # two-view verification RANSAC (COLMAP's defaults; hloc uses 0.1 and 20000: see sfm/colmap.py)
    verify_min_inlier_ratio: float = C.VERIFY_OPTIONS["min_inlier_ratio"]
    verify_max_num_trials: int = C.VERIFY_OPTIONS["max_num_trials"]
    plots: int = 0  # match plots of this many pairs
    device: Optional[str] = None
    # COLMAP threads for mapping (−1: all cores). Verification is seeded, so only multi-threaded
    # mapping differs from run to run; 1 makes the whole reconstruction bit-reproducible
    mapping_threads: int = -1
    auto_exhaustive_max: int = 40  # "auto" pairs: exhaustive up to this many images, else retrieval:20 (pairs.py)
    follow_links: bool = False  # follow symbolic links in the image folder that lead outside it
    max_keypoints: Optional[int] = None  # at most this many keypoints per image into the database (sfm/density.py)
    verbose: bool = False

    def validate(self) -> "ReconstructOptions":
        """Every option checked before any stage starts: one UserError naming the first bad one."""
        from ..geometry import check_camera_model

        def bad(name: str, value: Any, want: str):
            raise UserError(f"{name} {value!r}: expected {want}")

        def is_int(v: Any) -> bool:
            return isinstance(v, int) and not isinstance(v, bool)

        if self.mapper not in ("incremental", "global"):
            bad("--mapper", self.mapper, "'incremental' or 'global'")
        if self.camera_mode not in C.CAMERA_MODES:
            bad("--camera-mode", self.camera_mode, f"one of {', '.join(C.CAMERA_MODES)}")
        if self.camera_model is not None:
            check_camera_model(self.camera_model, "--camera-model")
        if not is_int(self.min_num_inliers) or self.min_num_inliers < 1:
            bad("--min-inliers", self.min_num_inliers, "an integer ≥ 1")
        if not is_int(self.plots) or self.plots < 0:
            bad("--plots", self.plots, "an integer ≥ 0")
        if not is_int(self.mapping_threads) or (self.mapping_threads != -1 and self.mapping_threads < 1):
            bad("--mapping-threads", self.mapping_threads, "-1 (all cores) or an integer ≥ 1")
        if self.resize is not None and (not is_int(self.resize) or self.resize < 32):
            bad("--resize", self.resize, "an integer ≥ 32 (pixels)")
        from ..inference import PRECISIONS

        if self.precision not in (*PRECISIONS, "auto"):
            bad("--precision", self.precision, f"one of {', '.join(PRECISIONS)}, auto")
        if not (isinstance(self.verify_min_inlier_ratio, (int, float)) and 0 < self.verify_min_inlier_ratio <= 1):
            bad("verify_min_inlier_ratio", self.verify_min_inlier_ratio, "a number in (0, 1]")
        if not is_int(self.verify_max_num_trials) or self.verify_max_num_trials < 1:
            bad("verify_max_num_trials", self.verify_max_num_trials, "an integer ≥ 1")
        if self.max_keypoints is not None and (not is_int(self.max_keypoints) or self.max_keypoints < 100):
            bad("--max-keypoints", self.max_keypoints, "an integer ≥ 100")
        if not is_int(self.auto_exhaustive_max) or self.auto_exhaustive_max < 0:
            bad("auto_exhaustive_max", self.auto_exhaustive_max, "an integer ≥ 0")
        return self


def _sha(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def matcher_precision(opts: ReconstructOptions) -> Optional[str]:
    """The compute precision the run's matcher gets: ``auto`` resolved for an FMRT conf
    (fmrt_sfm.inference.resolve_precision), None for a matcher without one."""
    from ..inference import resolve_precision
    from ..matchers.registry import get_conf

    if opts.precision != "auto":
        return opts.precision
    if get_conf(opts.matcher)["model"].get("name") != "fmrt":
        return None
    return resolve_precision("auto", opts.device)


def matcher_conf(opts: ReconstructOptions) -> Dict[str, Any]:
    from ..matchers.registry import conf_for

    return conf_for(opts.matcher, opts.weights, opts.resize, precision=matcher_precision(opts),
                    keypoint_adjustment=opts.keypoint_adjustment)


def per_pair_cost(conf: Dict[str, Any]) -> bool:
    """Whether the conf's matcher costs per pair (detector-free) rather than per image."""
    from ..matchers.registry import get_matcher_class

    try:
        return get_matcher_class(conf["model"]["name"]).cost_model == "per-pair"
    except (KeyError, UserError):
        return False


def resolve_pairs(spec: str, image_dir: Path, names: Sequence[str], auto_max: int, per_pair: bool = False
                  ) -> Tuple[str, List[Tuple[str, str]]]:
    """(the spec used, its pairs); ``auto`` is chosen by fmrt_sfm.pairs.auto_spec for the matcher's
    cost model and said in one log line."""
    from ..pairs import auto_spec, pairs_from_spec

    if spec == "auto":
        spec = auto_spec(names, per_pair, auto_max)
        pairs = pairs_from_spec(spec, image_dir, names)
        logger.info("pairs: auto → %s (%d pairs for %d images, %s matcher)", spec, len(pairs), len(names),
                    "a per-pair" if per_pair else "a per-image")
        return spec, pairs
    return spec, pairs_from_spec(spec, image_dir, names)


def create_database_from_reference(ref: pycolmap.Reconstruction, db_path: Path) -> Dict[str, int]:
    """A database whose cameras, rigs, frames and images carry the reference model's ids (so that
    pycolmap.triangulate_points can use the model's poses). Returns name → image_id."""
    C.remove_database(db_path)
    with pycolmap.Database.open(db_path) as db:
        for cam in ref.cameras.values():
            db.write_camera(cam, use_camera_id=True)
        for rig in ref.rigs.values():
            db.write_rig(rig, use_rig_id=True)
        for fr in ref.frames.values():
            db.write_frame(fr, use_frame_id=True)
        for iid, im in ref.images.items():
            new = pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=iid)
            new.frame_id = im.frame_id
            db.write_image(new, use_image_id=True)
    return {im.name: iid for iid, im in ref.images.items()}


def _plot_pairs(image_dir: Path, features: Path, matches: Path, db_path: Path, ids: Dict[str, int],
                pairs: Sequence[Tuple[str, str]], n: int, out: Path) -> List[Path]:
    """Side-by-side match plots (green: verified inliers, red: rejected) for ``n`` spread-out pairs."""
    import cv2

    from ..plots import match_panel
    from ..image import read_image
    from ..io import h5 as h5io

    out.mkdir(parents=True, exist_ok=True)
    written = []
    with pycolmap.Database.open(db_path) as db:
        pick = [pairs[i] for i in np.linspace(0, len(pairs) - 1, min(n, len(pairs))).round().astype(int)]
        for a, b in pick:
            k0, k1 = h5io.read_keypoints(features, a), h5io.read_keypoints(features, b)
            m, _ = h5io.read_matches(matches, a, b, len(k0), len(k1))
            k0, k1 = k0[m[:, 0]], k1[m[:, 1]]
            idx0 = m[:, 0]
            inl = np.zeros(len(idx0), bool)
            if db.exists_two_view_geometry(ids[a], ids[b]):
                # pycolmap returns the inliers oriented as asked (first column: image a's keypoints)
                im = np.asarray(db.read_two_view_geometry(ids[a], ids[b]).inlier_matches).reshape(-1, 2)
                inl = np.isin(idx0, im[:, 0])
            item = {"image0": read_image(image_dir / a), "image1": read_image(image_dir / b), "keypoints0": k0,
                    "keypoints1": k1, "correct": inl, "name0": a, "name1": b}
            panel = match_panel(item, "matches", correct_rule="green: verified by pycolmap")
            p = out / f"{Path(a).stem}--{Path(b).stem}.png"
            cv2.imwrite(str(p), panel)
            written.append(p)
    return written


def list_reconstruct_images(image_dir: Path, follow_links: bool = False) -> List[str]:
    """The images of ``image_dir`` by the project's one listing rule, refusing formats COLMAP's
    image reader does not take (it needs each image's size and EXIF)."""
    from ..pairs import list_images

    names = list_images(image_dir, follow_links)
    webp = [n for n in names if n.lower().endswith(COLMAP_UNREADABLE)]
    if webp:
        raise UserError(f"{image_dir / webp[0]}: COLMAP cannot read WebP images ({len(webp)} here); convert them to "
                        f"JPEG or PNG (e.g. `mogrify -format png *.webp`) or match them with `fmrt-sfm match`")
    return names


def _database_reusable(done: Optional[Dict[str, Any]], db_fp: str, db_path: Path, feats: Path) -> bool:
    """The finished database stage's OUT/database.db may be reused: same inputs (``db_fp``) and the
    file is the one the stage wrote (images and ids, keypoints per image against the features file,
    verified pairs and totals against the state). Otherwise one log line says why it is redone."""
    if not done or done.get("fp") != db_fp:
        return False
    from ..io import h5 as h5io

    why = C.database_problem(db_path, done.get("ids") or {}, lambda n: len(h5io.read_keypoints(feats, n)),
                             done.get("verified_pairs", -1), done.get("contents"))
    if why is not None:
        logger.warning("database: %s is not the one this stage wrote (%s); building it again", db_path, why)
        return False
    return True


def _database_bytes(feats: Path, matches: Path, names: Sequence[str]) -> int:
    """A low estimate of the database's size: keypoints (2 float32 each) and matches (about the
    size of the matches file: raw and verified index pairs), plus SQLite's slack."""
    from ..io import h5 as h5io

    n_kpts = sum(len(h5io.read_keypoints(feats, n)) for n in names)
    return int(8 * n_kpts + matches.stat().st_size + DB_SLACK)


def _reusable_model(model_dir: Path, names: Sequence[str]) -> Optional[pycolmap.Reconstruction]:
    """The mapping stage's own OUT/model if it is whole (every file checked before pycolmap reads
    it) and of this run's images; else None, with one log line saying that mapping runs again."""
    try:
        rec = read_model(model_dir)
    except DamagedModelError as e:
        logger.warning("mapping: cannot reuse the previous model (%s); mapping again", e)
        return None
    other = sorted({im.name for im in rec.images.values()} - set(names))
    if other:
        logger.warning("mapping: %s holds images this run does not have (e.g. %r); mapping again", model_dir, other[0])
        return None
    return rec


def reconstruct(image_dir: os.PathLike, out_dir: os.PathLike, opts: Optional[ReconstructOptions] = None,
                overwrite: bool = False, progress: bool = True, client=None) -> Dict[str, Any]:
    """Run the whole pipeline; returns the summary dict (also written to OUT/summary.json).

    The output folder follows fmrt_sfm.io.stage: one run at a time, a re-run with the same inputs
    reuses finished stages, other inputs are refused unless ``overwrite`` — which removes only this
    pipeline's own outputs, never the images or other files. Raises
    :class:`fmrt_sfm.errors.UserError` for bad input and :class:`StageFailed` (naming the stage and
    the reason) when the scene does not reconstruct. ``client``: a ``dask.distributed.Client`` to
    match on (fmrt_sfm.cluster); everything else runs here.
    """
    from ..io.stage import file_signature, open_stage
    from ..match import run_match_stage

    opts = (opts or ReconstructOptions()).validate()
    image_dir, out = Path(image_dir), Path(out_dir)
    if not image_dir.is_dir():
        raise UserError(f"{image_dir}: image folder not found; pass the folder that holds the photos")
    names = list_reconstruct_images(image_dir, opts.follow_links)
    if len(names) < 2:
        raise UserError(f"{image_dir}: found {len(names)} image; a reconstruction needs at least 2")
    conf = matcher_conf(opts)
    options_fp = {k: v for k, v in asdict(opts).items()
                  if k not in ("plots", "verbose", "device", "mapping_threads", "follow_links")}
    precision = matcher_precision(opts)
    options_fp["precision"] = precision or "fp32"  # the precision the run has, however asked for
    if opts.precision == "auto" and precision:
        logger.info("precision: auto → %s%s", precision, " (this CPU computes bfloat16 natively; --precision "
                    "fp32 gives matches that do not depend on the CPU)" if precision == "bf16" else "")
    if opts.camera_mode == "auto":  # its grouping (sfm.colmap.camera_groups) is part of the run
        options_fp["camera_groups"] = "folder+size+exif-focal"
    options_fp.update(images=sorted(names), version=__version__, image_dir=str(image_dir.resolve()))
    inputs: List[Path] = [image_dir]
    ref = None
    if opts.reference:
        ref_dir = Path(opts.reference)
        if not ref_dir.is_dir():
            raise UserError(f"{ref_dir}: reference model folder not found")
        ref = read_model(ref_dir, UserError)  # checked before pycolmap trusts its counts (one line if damaged)
        missing = sorted({im.name for im in ref.images.values()} - set(names))
        if missing:
            raise UserError(f"{ref_dir}: reference images {missing[:3]} are not in {image_dir}; "
                            f"the model's image names must be paths relative to --images")
        names = sorted(im.name for im in ref.images.values())
        inputs.append(ref_dir)
    intr = C.read_intrinsics_file(Path(opts.intrinsics)) if opts.intrinsics else None
    if opts.intrinsics:
        inputs.append(Path(opts.intrinsics))
    times: Dict[str, float] = {}
    log_path = out / "colmap.log"

    with open_stage(out, "reconstruct", STATE_FORMAT, options_fp, outputs=OUTPUTS, inputs=inputs,
                    overwrite=overwrite, state_file=STATE_FILE) as run:
        # 1. pairs (a bad spec or pairs file is refused before the state is written)
        t = time.time()
        pair_spec, pairs = resolve_pairs(opts.pairs, image_dir, names, opts.auto_exhaustive_max, per_pair_cost(conf))
        times["pairs"] = time.time() - t
        stages: Dict[str, Any] = dict((run.previous or {}).get("stages") or {})
        run.begin(stages=stages)
        (out / C.VERIFY_PAIRS_FILE).unlink(missing_ok=True)  # left by a killed run

        # 2. matching (the match stage resumes per pair on its own)
        t = time.time()
        match_dir = Path(opts.matches) if opts.matches else out / "matches"
        mres = run_match_stage(image_dir, pairs, conf, match_dir, device=opts.device, progress=progress,
                               client=client, follow_links=opts.follow_links, pairs_source=f"--pairs {pair_spec}")
        times["matching"] = time.time() - t
        feats, matches = mres.features_path, mres.matches_path

        # 3. database + verification
        t = time.time()
        db_fp = _sha([options_fp, [feats.name, *file_signature(feats)], [matches.name, *file_signature(matches)]])
        db_path = out / "database.db"
        if _database_reusable(stages.get("database"), db_fp, db_path, feats):
            ids = stages["database"]["ids"]
            n_verified = stages["database"]["verified_pairs"]
            logger.info("database: reusing %s (%d verified pairs)", db_path, n_verified)
        else:
            C.require_free_space(out, _database_bytes(feats, matches, names), "the database stage")
            from ..io import h5 as h5io

            try:
                if ref is not None:
                    ids = create_database_from_reference(ref, db_path)
                else:
                    ids = C.create_database(db_path, image_dir, names, opts.camera_mode, intr, opts.camera_model)
                get_kp = lambda n: h5io.read_keypoints(feats, n)  # noqa: E731
                if opts.max_keypoints:
                    from .density import capped_readers, read_all_matches

                    counts = {n: len(get_kp(n)) for n in ids}
                    every = read_all_matches(pairs, lambda a, b: h5io.read_matches(matches, a, b, counts[a], counts[b]))
                    get_kp, get_m, _ = capped_readers(counts, every, get_kp, opts.max_keypoints)
                nkp = C.import_features(db_path, ids, get_kp, source=feats)
                if not opts.max_keypoints:
                    get_m = lambda a, b: h5io.read_matches(matches, a, b, nkp[a], nkp[b])[0]  # noqa: E731
                C.import_matches(db_path, ids, pairs, get_m, source=matches)
                n_verified = C.verify(db_path, pairs, min_num_inliers=opts.min_num_inliers,
                                      ransac={"min_inlier_ratio": opts.verify_min_inlier_ratio,
                                              "max_num_trials": opts.verify_max_num_trials})
            except BaseException:  # a refused input or an interruption: no half-built database stays
                C.remove_database(db_path)
                raise
            stages["database"] = {"fp": db_fp, "ids": ids, "verified_pairs": n_verified,
                                  "contents": C.database_contents(db_path)}
            stages.pop("mapping", None)
            run.save(stages=stages)
        times["database+verification"] = time.time() - t
        if n_verified == 0:
            raise StageFailed(f"geometric verification: none of the {len(pairs)} pairs has ≥ {opts.min_num_inliers} "
                              f"verified matches — the images do not overlap, or matching failed "
                              f"(look at --plots; COLMAP log: {log_path})")

        # 4. mapping / triangulation
        t = time.time()
        from ..pairs import is_sequence

        mapping_order = C.SEQUENCE_ORDER if per_pair_cost(conf) and is_sequence(names) else None
        map_fp = _sha([db_fp, opts.mapper, opts.reference, C.MAPPING_ATTEMPTS, mapping_order])
        model_dir = out / "model"
        rec = _reusable_model(model_dir, names) if stages.get("mapping", {}).get("fp") == map_fp else None
        if rec is not None:
            logger.info("mapping: reusing %s", model_dir)
        else:
            sparse = out / "sparse"
            if sparse.exists():
                shutil.rmtree(sparse)
            if ref is not None:
                rec = C.triangulate(pycolmap.Reconstruction(ref), db_path, image_dir, sparse / "0")
                models = {0: rec}
            else:
                attempts: List[Dict[str, Any]] = []
                models = C.map_scene(db_path, image_dir, sparse, opts.mapper, fixed_cameras=intr is not None,
                                     num_threads=opts.mapping_threads, attempts_log=attempts,
                                     order=mapping_order)
                run.save(mapping_attempts=attempts)
            rec = C.largest(models)
            if rec is None or rec.num_reg_images() < 2:
                raise StageFailed(f"mapping ({opts.mapper}): COLMAP built no model from {n_verified} verified "
                                  f"pairs — no pair has enough baseline/inliers to initialise (see {log_path})")
            C.write_model(rec, model_dir)  # via a temporary folder: a failed write leaves the previous model
            stages["mapping"] = {"fp": map_fp, "num_models": len(models)}
            run.save(stages=stages)
        times["mapping"] = time.time() - t

        # 5. summary + plots
        summary = C.summarize(rec, len(names))
        summary.update({
            "matcher": opts.matcher, "matcher_conf": conf, "pairs": pair_spec, "num_pairs": len(pairs),
            "verified_pairs": n_verified, "mapper": "triangulation" if ref is not None else opts.mapper,
            "mapping_attempts": run.state.get("mapping_attempts", []),
            "seconds": {k: round(v, 2) for k, v in times.items()}, "model": str(model_dir),
            "unregistered": sorted(set(names) - {im.name for im in rec.images.values() if im.has_pose}),
            "fmrt_sfm": __version__, "pycolmap": pycolmap.__version__,
        })
        if opts.plots:
            summary["plots"] = [str(p) for p in _plot_pairs(image_dir, feats, matches, db_path, ids, pairs,
                                                             opts.plots, out / "plots")]
        write_json_atomic(out / "summary.json", summary, indent=2, default=str)
        run.finish()
    return summary


def format_summary(s: Dict[str, Any]) -> str:
    rows = [
        ("matcher", s["matcher"]), ("pairs", f"{s['pairs']} ({s['num_pairs']} pairs, {s['verified_pairs']} verified)"),
        ("mapper", s["mapper"]), ("images registered / given", f"{s['images_registered']} / {s['images_given']}"),
        ("3D points", s["points3D"]), ("mean track length", f"{s['mean_track_length']:.2f}"),
        ("mean reprojection error", f"{s['mean_reprojection_error']:.3f} px"),
    ]
    rows += [(f"time: {k}", f"{v:.1f} s") for k, v in s["seconds"].items()]
    rows.append(("model", s["model"]))
    if s.get("unregistered"):
        rows.append(("not registered", ", ".join(s["unregistered"][:8]) + (" …" if len(s["unregistered"]) > 8 else "")))
    w = max(len(r[0]) for r in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)
