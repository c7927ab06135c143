"""The localization batch driver shared by both reference kinds (SfM model, InLoc dataset).

What a run writes into its output folder ``OUT``:

=========================  ==========================================================================
``poses.txt``              ``name qw qx qy qz tx ty tz`` per localized query (cam_from_world), the
                           benchmark submission format; failed queries have no line (a miss)
``localize_log.json``      per query: status (``ok`` / ``too few matches`` / ``PnP failed`` /
                           ``error``), retrieved images, matches, 2D–3D correspondences, inliers,
                           camera, pose; plus the options and a status summary
``pairs-query.txt``        the query → database retrieval pairs that were matched
``matches/``               the match stage's ``features.h5`` / ``matches.h5`` (resumable per pair)
``localize_state.json``    what the outputs depend on (a re-run with the same inputs resumes)
``images/``                only when queries and database live in unrelated folders: two symlinks
                           (``db``, ``query``) giving the match stage one image root
=========================  ==========================================================================

Every query is localized inside its own ``try``: an exception becomes status ``error`` with the
message in the log, and the batch goes on. A query image that cannot be decoded is reported the
same way and left out of matching. All outputs are written through temporary files moved into
place. A folder holding another run's outputs is only reused with ``overwrite=True``.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
from tqdm import tqdm

from ..log import __version__, logger
from ..errors import UserError
from ..io.atomic import write_json_atomic as _write_json_atomic
from .pnp import camera_from_string, camera_to_dict
from .poses import Pose, write_poses

PathLike = Union[str, Path]
LOG_FORMAT = "fmrt-sfm-localize/1"
STATE_FORMAT = "fmrt-sfm-localize-state/3"
STATE_FILE = "localize_state.json"
LOG_FILE = "localize_log.json"
POSES_FILE = "poses.txt"
PAIRS_FILE = "pairs-query.txt"
MATCH_DIR = "matches"
LINK_DIR = "images"

OK, TOO_FEW, PNP_FAILED, ERROR = "ok", "too few matches", "PnP failed", "error"
STATUSES = (OK, TOO_FEW, PNP_FAILED, ERROR)


@dataclass
class LocalizeOptions:
    """Options of both modes (None = the mode's default, given in brackets: SfM model / InLoc)."""

    matcher: str = "fmrt"  # matcher conf name (fmrt_sfm.matchers.registry) or plugin name
    weights: Optional[str] = None  # FMRT weight file
    resize: Optional[int] = None  # longer side at the matcher (None: the conf's)
    precision: Optional[str] = None  # FMRT compute precision, fp32 | bf16 (None: the conf's, fp32)
    device: Optional[str] = None
    pairs: Optional[str] = None  # query → database pairs file (None: computed retrieval)
    num_retrieved: Optional[int] = None  # database images per query for computed retrieval [10 / 40]
    camera: Optional[str] = None  # "MODEL W H params..." for every query
    intrinsics: Optional[str] = None  # file of "name MODEL W H params..." lines
    ransac_thresh: Optional[float] = None  # PnP inlier threshold, query px [12 / 48 px per 4032 px longer side]
    min_inliers: int = 12  # a pose needs at least this many PnP inliers
    min_inlier_ratio: float = 0.0  # ... and at least this share of its 2D-3D correspondences (0: off, as hloc)
    covisibility_clustering: bool = False  # SfM model: try each covisibility cluster, keep the best
    lift_radius: float = 2.0  # SfM model: px from a match to the model keypoint it is lifted through
    min_cutout_matches: int = 20  # InLoc: skip cutouts with fewer matches (hloc's skip_matches)
    seed: int = 0  # RANSAC seed (results are reproducible)

    def validate(self) -> "LocalizeOptions":
        """Every option checked before any query is read: one UserError naming the first bad one
        (the --camera string and the --intrinsics file are parsed here too)."""
        import math

        def bad(name: str, value: Any, want: str):
            raise UserError(f"{name} {value!r}: expected {want}")

        def is_int(v: Any) -> bool:
            return isinstance(v, int) and not isinstance(v, bool)

        def is_num(v: Any) -> bool:
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        if self.resize is not None and (not is_int(self.resize) or self.resize < 32):
            bad("--resize", self.resize, "an integer ≥ 32 (pixels)")
        if self.num_retrieved is not None and (not is_int(self.num_retrieved) or self.num_retrieved < 1):
            bad("--num-retrieved", self.num_retrieved, "an integer ≥ 1")
        if self.ransac_thresh is not None and (not is_num(self.ransac_thresh) or self.ransac_thresh <= 0):
            bad("--ransac-thresh", self.ransac_thresh, "a number > 0 (pixels)")
        if not is_int(self.min_inliers) or self.min_inliers < 3:
            bad("--min-inliers", self.min_inliers, "an integer ≥ 3")
        if not is_num(self.min_inlier_ratio) or not 0 <= self.min_inlier_ratio <= 1:
            bad("--min-inlier-ratio", self.min_inlier_ratio, "a number in [0, 1]")
        if not is_num(self.lift_radius) or self.lift_radius <= 0:
            bad("--lift-radius", self.lift_radius, "a number > 0 (pixels)")
        if not is_int(self.min_cutout_matches) or self.min_cutout_matches < 0:
            bad("--min-cutout-matches", self.min_cutout_matches, "an integer ≥ 0")
        if self.camera is not None and self.intrinsics is not None:
            raise UserError("--camera and --intrinsics exclude each other; put per-query cameras in the intrinsics "
                            "file")
        if self.camera is not None:
            from .pnp import camera_from_string

            camera_from_string(self.camera)
        if self.intrinsics is not None:
            from ..sfm.colmap import read_intrinsics_file

            read_intrinsics_file(Path(self.intrinsics))
        return self


@dataclass
class LocalizeResult:
    out: Path
    poses_path: Path
    log_path: Path
    poses: Dict[str, Pose]  # by the name written in the poses file
    log: Dict[str, Any]

    @property
    def summary(self) -> Dict[str, int]:
        return self.log["summary"]


# -- small helpers -----------------------------------------------------------------------------
def write_json_atomic(path: Path, obj: Any) -> Path:
    return _write_json_atomic(path, obj, default=_json_default)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def sha(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=_json_default).encode()).hexdigest()[:16]


def options_fingerprint(opts: LocalizeOptions) -> Dict[str, Any]:
    """The options a localization's results depend on (the device does not; the default
    precision spelled out is the default)."""
    return {**{k: v for k, v in vars(opts).items() if k != "device"}, "precision": opts.precision or "fp32"}


def matcher_conf(opts: LocalizeOptions) -> Dict[str, Any]:
    from ..matchers.registry import conf_for

    # no keypoint adjustment: database keypoints are lifted to the model's 3D points by position
    # (--lift-radius), and a query has no track to be consistent with
    return conf_for(opts.matcher, opts.weights, opts.resize, precision=opts.precision, keypoint_adjustment="none")


# -- queries -----------------------------------------------------------------------------------
@dataclass
class QuerySet:
    """Query images: names relative to ``root``; ``cameras``: per-query intrinsics from the list."""

    root: Path
    names: List[str]
    cameras: Dict[str, Any] = field(default_factory=dict)  # name → pycolmap.Camera
    source: str = ""


def read_queries(spec: PathLike, list_root: Optional[PathLike] = None) -> QuerySet:
    """``spec`` is a folder (every image under it; names relative to it) or a text file with one
    query per line: ``name`` or ``name MODEL W H params...`` (hloc's query list with intrinsics),
    names relative to ``list_root``."""
    from ..pairs import list_images

    spec = Path(spec)
    if spec.is_dir():
        return QuerySet(spec, list_images(spec), {}, str(spec))
    if not spec.is_file():
        raise UserError(f"{spec}: --queries must be a folder of query images or a query list file; not found")
    if list_root is None:
        raise UserError(f"{spec}: a query list needs the folder its names are relative to (--query-images)")
    root = Path(list_root)
    names, cams = [], {}
    from ..io.text import read_lines

    for n, line in enumerate(read_lines(spec, "query list"), 1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        name = tok[0]
        from ..io.h5 import H5FormatError, check_name

        try:
            check_name(name)  # the rule pairs files follow: relative, '/'-separated, no '..'
        except H5FormatError:
            raise UserError(f"{spec}:{n}: query name {name!r} is not a path relative to --query-images ({root}) "
                            f"with '/' separators and no '..'; fix the list") from None
        if len(tok) > 1:
            cams[name] = camera_from_string(" ".join(tok[1:]), where=f"{spec}:{n}:")
        if not (root / name).is_file():
            raise UserError(f"{spec}:{n}: query image {root / name} not found; list names relative to "
                            f"--query-images ({root})")
        if name in names:
            raise UserError(f"{spec}:{n}: query {name!r} listed twice")
        names.append(name)
    if not names:
        raise UserError(f"{spec}: no queries listed")
    return QuerySet(root, names, cams, str(spec))


def query_cameras(qs: QuerySet, sizes: Mapping[str, Tuple[int, int]], opts: LocalizeOptions,
                  default: Callable[[str, Tuple[int, int]], Any]) -> Dict[str, Tuple[Any, str]]:
    """{query: (pycolmap.Camera, source)} — list intrinsics, --intrinsics file, --camera, else
    ``default(name, (W, H))``. A camera whose size differs from the image is an error."""
    from ..sfm.colmap import read_intrinsics_file
    from .pnp import check_camera_size

    file_cams = read_intrinsics_file(Path(opts.intrinsics)) if opts.intrinsics else {}
    common = camera_from_string(opts.camera) if opts.camera else None
    out = {}
    for q in qs.names:
        if q not in sizes:
            continue
        if q in qs.cameras:
            cam, src = qs.cameras[q], f"query list {qs.source}"
        elif q in file_cams or Path(q).name in file_cams:
            cam, src = file_cams.get(q, file_cams.get(Path(q).name)), f"intrinsics file {opts.intrinsics}"
        elif common is not None:
            cam, src = common, "--camera"
        else:
            cam, src = default(q, sizes[q]), "default"
        check_camera_size(cam, sizes[q], q, src)
        out[q] = (cam, src)
    return out


def readable_sizes(root: Path, names: Sequence[str], progress: bool
                   ) -> Tuple[Dict[str, Tuple[int, int]], Dict[str, str]]:
    """(W, H) of every query that decodes, and {name: message} for those that do not."""
    from ..image import ImageReadError, check_image_size, read_image

    sizes, bad = {}, {}
    for n in tqdm(list(names), desc="reading queries", disable=not progress, leave=False):
        try:
            im = read_image(root / n, grayscale=True)
            check_image_size(root / n, int(im.shape[1]), int(im.shape[0]))
            sizes[n] = (int(im.shape[1]), int(im.shape[0]))
        except ImageReadError as e:
            bad[n] = str(e)
    return sizes, bad


# -- one image root for the match stage ----------------------------------------------------------
class ImageSpace:
    """Names of database and query images in the single image root the match stage needs.

    If the query folder is the database folder or inside it, that folder is the root (query names
    get the relative folder as prefix). Otherwise ``OUT/images`` holds two symlinks, ``db`` and
    ``query`` (made by :meth:`link`, once the output folder may be written), and names get those
    prefixes.
    """

    def __init__(self, db_root: Path, query_root: Path, out: Path):
        self.db_dir, self.query_dir = Path(db_root).resolve(), Path(query_root).resolve()
        self.db_prefix = self.query_prefix = ""
        self.linked = False
        if self.query_dir == self.db_dir:
            self.root = self.db_dir
        elif self.db_dir in self.query_dir.parents:
            self.root = self.db_dir
            self.query_prefix = self.query_dir.relative_to(self.db_dir).as_posix() + "/"
        else:
            self.root = Path(out) / LINK_DIR
            self.linked = True
            self.db_prefix, self.query_prefix = "db/", "query/"

    def link(self) -> None:
        """Create (or repair) the two symlinks when the image root is ``OUT/images``."""
        if not self.linked:
            return
        self.root.mkdir(parents=True, exist_ok=True)
        for link, target in (("db", self.db_dir), ("query", self.query_dir)):
            p = self.root / link
            if p.is_symlink() and Path(os.readlink(p)) != target:
                p.unlink()
            if not p.is_symlink():
                if p.exists():
                    raise UserError(f"{p}: exists and is not a symlink; remove it or use another --out")
                p.symlink_to(target, target_is_directory=True)

    @property
    def link_roots(self) -> List[Path]:
        """The folders the image root's own links lead to (the match stage reads through them)."""
        return [self.db_dir, self.query_dir] if self.linked else []

    def db(self, name: str) -> str:
        return self.db_prefix + name

    def query(self, name: str) -> str:
        return self.query_prefix + name


# -- retrieval ---------------------------------------------------------------------------------
def computed_retrieval(space: ImageSpace, queries: Sequence[str], db: Sequence[str], k: int,
                       exclude: Optional[Mapping[str, str]] = None, progress: bool = True) -> Dict[str, List[str]]:
    """{query: its k most similar database images} by the VLAD-of-RootSIFT global descriptor of
    fmrt_sfm.pairs (vocabulary learnt on queries + database; nothing is downloaded).
    ``exclude``: query → a database name that is the same file (never retrieved)."""
    from ..pairs import vlad_descriptors

    names = [space.query(q) for q in queries] + [space.db(d) for d in db]
    prog = (lambda it, **kw: tqdm(it, leave=False, **kw)) if progress else None
    desc = vlad_descriptors(space.root, names, progress=prog)
    dq, dd = desc[:len(queries)], desc[len(queries):]
    sim = dq @ dd.T
    out = {}
    for i, q in enumerate(queries):
        row = sim[i].copy()
        if exclude and q in exclude:
            row[list(db).index(exclude[q])] = -np.inf
        order = np.argsort(-row, kind="stable")[:k]
        out[q] = [db[j] for j in order if np.isfinite(row[j])]
    return out


def retrieval_from_file(path: PathLike, queries: Sequence[str], space: ImageSpace, db_names: Sequence[str],
                        db_alias: Optional[Callable[[str], Optional[str]]] = None) -> Dict[str, List[str]]:
    """{query: database names} from an hloc pairs file ``query db`` per line. A file query name
    may be the query's name, its name in the match root, or (when unique) its basename. Lines of
    queries not being localized are ignored; database names must be known."""
    from ..pairs import read_pairs_file

    pairs = read_pairs_file(path)
    by = {}
    for q in queries:
        by[q] = q
        by[space.query(q)] = q
    bases = Counter(Path(q).name for q in queries)
    by_base = {Path(q).name: q for q in queries if bases[Path(q).name] == 1}
    known = set(db_names)
    out: Dict[str, List[str]] = {q: [] for q in queries}
    unknown_q, unknown_db = set(), []
    for a, b in pairs:
        q = by.get(a)
        if q is None:
            q = by_base.get(Path(a).name)
        if q is None:
            unknown_q.add(a)
            continue
        d = b if b in known else (db_alias(b) if db_alias else None)
        if d is None or d not in known:
            unknown_db.append(b)
            continue
        if d not in out[q]:
            out[q].append(d)
    if unknown_db:
        raise UserError(f"{path}: {len(set(unknown_db))} database name(s) are not in the reference, e.g. "
                        f"{unknown_db[0]!r}; the pairs must name reference images as the reference does")
    if pairs and not any(out.values()):
        raise UserError(f"{path}: none of its query names (e.g. {pairs[0][0]!r}) is among the {len(queries)} queries "
                        f"(e.g. {queries[0]!r}); names must match the query names")
    if unknown_q:
        logger.info("%s: ignoring pairs of %d image(s) that are not queries of this run", path, len(unknown_q))
    return out


# -- output folder -------------------------------------------------------------------------------
OUTPUTS = (STATE_FILE, LOG_FILE, POSES_FILE, PAIRS_FILE, "accuracy.json", MATCH_DIR, LINK_DIR)


def open_output(out: Path, fingerprint: Dict[str, Any], overwrite: bool, inputs: Sequence[Path] = ()):
    """The output folder under fmrt_sfm.io.stage's protocol (lock, resume, --overwrite removes only
    this stage's outputs); the state is written once the caller's checks passed. Use as a
    context manager; the run is passed on to :func:`run_matching` and :func:`finish`."""
    from ..io.stage import open_stage

    return open_stage(out, "localize", STATE_FORMAT, fingerprint, outputs=OUTPUTS, inputs=inputs,
                      overwrite=overwrite, state_file=STATE_FILE,
                      own_links=(f"{LINK_DIR}/db", f"{LINK_DIR}/query"))


def run_matching(space: ImageSpace, retrieved: Mapping[str, Sequence[str]], opts: LocalizeOptions, out: Path,
                 run, progress: bool, client=None):
    """Match every query with its retrieved database images (queries unquantized); returns the
    match stage's result (paths of features.h5 / matches.h5)."""
    from ..match import OutputExistsError, run_match_stage
    from ..pairs import write_pairs_file

    overwrite = not run.resumed  # the match folder belongs to this localization: a new run replaces it
    space.link()
    pairs = [(space.query(q), space.db(d)) for q, ds in retrieved.items() for d in ds]
    write_pairs_file(out / PAIRS_FILE, pairs)
    conf = matcher_conf(opts)
    unq = sorted({space.query(q) for q in retrieved})
    try:
        return run_match_stage(space.root, pairs, conf, out / MATCH_DIR, unquantized=unq, device=opts.device,
                               progress=progress, client=client, link_roots=space.link_roots)
    except OutputExistsError:
        if not overwrite:
            raise
        return run_match_stage(space.root, pairs, conf, out / MATCH_DIR, unquantized=unq, device=opts.device,
                               overwrite=True, progress=progress, client=client, link_roots=space.link_roots)


# -- the batch -----------------------------------------------------------------------------------
def run_batch(names: Sequence[str], localize_one: Callable[[str], Dict[str, Any]], progress: bool = True,
              desc: str = "localizing") -> Dict[str, Dict[str, Any]]:
    """Call ``localize_one(name)`` for every query (a dict with at least ``status``); an
    exception becomes ``{"status": "error", "message": ...}`` and the batch goes on."""
    entries: Dict[str, Dict[str, Any]] = {}
    for q in tqdm(list(names), desc=desc, disable=not progress):
        try:
            e = localize_one(q)
        except Exception as ex:  # noqa: BLE001 - one query must never stop the batch
            logger.warning("%s: localization failed with %s: %s", q, type(ex).__name__, ex)
            e = {"status": ERROR, "message": f"{type(ex).__name__}: {ex}"}
        if e.get("status") not in STATUSES:
            raise AssertionError(f"{q}: invalid status {e.get('status')!r}")
        entries[q] = e
    return entries


def pose_entry(T: np.ndarray) -> Dict[str, List[float]]:
    p = Pose.from_matrix(T)
    return {"qvec": [float(v) for v in p.qvec], "tvec": [float(v) for v in p.t]}


def finish(run, mode: str, entries: Dict[str, Dict[str, Any]], output_name: Callable[[str], str],
           opts: LocalizeOptions, info: Dict[str, Any], t0: float) -> LocalizeResult:
    """Write poses.txt, the JSON log and the finished state; return the result."""
    out = run.out
    poses: Dict[str, Pose] = {}
    for q, e in entries.items():
        if e["status"] == OK:
            name = output_name(q)
            if name in poses:
                raise UserError(f"two queries are written as {name!r} in the poses file (InLoc uses basenames); "
                                f"rename one of them")
            poses[name] = Pose.from_qt(e["pose"]["qvec"], e["pose"]["tvec"])
            e["output_name"] = name
    counts = Counter(e["status"] for e in entries.values())
    summary = {"queries": len(entries), **{s: int(counts.get(s, 0)) for s in STATUSES}}
    log = {"format": LOG_FORMAT, "mode": mode, "fmrt_sfm": __version__, "options": asdict(opts),
           **info, "summary": summary, "seconds": round(time.time() - t0, 2), "queries": entries}
    poses_path = write_poses(out / POSES_FILE, poses)
    log_path = write_json_atomic(out / LOG_FILE, log)
    run.finish()
    logger.info("localized %d / %d queries (%s); poses: %s, log: %s", summary[OK], summary["queries"],
                ", ".join(f"{s}: {summary[s]}" for s in STATUSES[1:] if summary[s]) or "no failures",
                poses_path, log_path)
    return LocalizeResult(out, poses_path, log_path, poses, log)


def camera_log(cam, src: str) -> Dict[str, Any]:
    return {**camera_to_dict(cam), "source": src}
