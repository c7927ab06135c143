"""Dataset recipes: build scenes, sample cameras, render, and write a standard-format dataset.

Each ``generate_<kind>(out, seed=..., ...)`` writes a complete dataset folder atomically (a
temporary sibling folder renamed into place; an existing ``out`` is only replaced with
``overwrite=True``) and returns a summary dict (also written as ``out/synthetic.json``). All
randomness comes from ``numpy.random.default_rng([seed, ...])``, so a seed reproduces a dataset
bit for bit (JPEG encoding included, for the same OpenCV build).

- ``megadepth``: room/street scenes, "photo collection" cameras around a few focus points each
  (varied intrinsics, viewing angles up to ±55° from the surface normal, scale changes), pairs
  with overlap scores from the exact depth maps.
- ``hpatches``: ``i_*`` sequences (fixed camera, strong photometric changes incl. night-like
  darkening; H = I) and ``v_*`` sequences (a textured plane seen from increasingly oblique,
  rotated and scaled viewpoints; exact plane-induced H).
- ``inloc``: two "buildings" (floors DUC1, DUC2 — separate rooms), laser "scans" with cutouts at
  yaw/pitch steps, XYZcut in each scan's own frame + P_after_GICP alignments, iPhone-like queries
  (f = W·28/36, principal point at the image centre) with ground-truth poses and building labels,
  optional deliberately unmatchable queries (textureless surfaces), retrieval pairs by GT
  co-visibility.
- ``colmap``: images + the ground-truth model (cameras, poses, 3D points with tracks).
"""
from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..log import logger
from ..errors import UserError
from .render import View, covisible, covisible_share, photometric_rgb, render, visibility
from .scene import Camera, Scene, build_scene, intrinsics, look_at, plane_scene, room_scene, yaw_pitch_rotation
from ..io.paths import DATA_ENV, data_dir
from .textures import PhotoPool, TextureFactory, list_photos
from .writers import (atomic_dir, write_colmap_model, write_hpatches_sequence, write_inloc_alignment,
                      write_depth_h5, write_image, write_inloc_cutout, write_megadepth_scene)
from ..poses import Pose, write_poses


def default_photos() -> Optional[Path]:
    """The project's photo pool, ``$FMRT_SHARED_DATA/photos``, where the variable is set."""
    d = data_dir()
    return None if d is None else d / "photos"


def texture_factory(photos, max_side: int = 1024, size: int = 256) -> TextureFactory:
    """``photos``: folder of real photos, None for the default pool (:func:`default_photos`) if
    present, or "none"."""
    if photos is not None and str(photos).lower() == "none":
        return TextureFactory(None, size=size)
    if photos is None:
        default = default_photos()
        if default is None or not default.is_dir():
            logger.warning("no photo pool (%s): procedural textures only (pass --photos DIR, or set %s to the "
                           "folder holding photos/)", f"{DATA_ENV} unset" if default is None else f"no {default}",
                           DATA_ENV)
            return TextureFactory(None, size=size)
        photos = default
    return TextureFactory(PhotoPool(list_photos(Path(photos)), max_side=max_side), size=size)


def _progress(it, desc: str, total: Optional[int] = None):
    from tqdm import tqdm  # here: the training path imports this package where tqdm may be missing

    return tqdm(it, desc=desc, total=total, unit="view", leave=False, disable=None)


def _check_size(size) -> Tuple[int, int]:
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise UserError(f"--size {size!r}: expected two integers W H") from None
    if w < 16 or h < 16 or w > 8192 or h > 8192:
        raise UserError(f"--size {w} {h}: image sides must be between 16 and 8192 pixels")
    return w, h


def _positive(name: str, v, minimum: int = 1) -> int:
    if int(v) < minimum:
        raise UserError(f"{name} {v}: must be at least {minimum}")
    return int(v)


BASELINE_BANDS = ((1.0, 8.0), (8.0, 20.0), (20.0, 40.0), (40.0, 60.0))  # deg between viewing directions


def sample_collection(scene: Scene, rng: np.random.Generator, n: int, width: int, height: int,
                      hfov: Tuple[float, float] = (50.0, 75.0), n_clusters: Optional[int] = None,
                      max_angle: float = 60.0, prefix: str = "") -> List[Camera]:
    """``n`` cameras like a photo collection: groups looking at the same few focus points.

    The first view of a group looks at its focus from within ``max_angle`` of the surface
    normal; each further one is placed relative to a random earlier view of the group, its
    viewing direction turned by an angle from the next band of :data:`BASELINE_BANDS` (small
    bands also keep the distance within ±15 % and the roll within ±3°), so baselines range from
    small to wide."""
    n_clusters = n_clusters or max(2, n // 6)
    foci = list(rng.choice(len(scene.focus), n_clusters, replace=n_clusters > len(scene.focus)))
    groups: List[List[Camera]] = [[] for _ in range(n_clusters)]
    cams: List[Camera] = []
    fails = 0
    while len(cams) < n:
        c = len(cams) % n_clusters
        fo = scene.focus[foci[c]]
        K = intrinsics(width, height, rng.uniform(*hfov))
        name = f"{prefix}{len(cams):04d}.jpg"
        if not groups[c]:
            cam = scene.sample_view(rng, K, width, height, focus=fo, max_angle=max_angle, name=name)
        else:
            anchor = groups[c][int(rng.integers(len(groups[c])))]
            d = anchor.center - fo.point
            dist = float(np.linalg.norm(d))
            band = BASELINE_BANDS[(len(groups[c]) - 1) % len(BASELINE_BANDS)]
            small = band[1] <= 20
            cam = scene.sample_view(rng, K, width, height, focus=fo, max_angle=max_angle, around=d / dist,
                                    angle_range=band, name=name, tries=30,
                                    distance=(0.85 * dist, 1.15 * dist) if small else None,
                                    roll_deg=3.0 if small else 8.0, jitter=0.03 if small else 0.08)
        if cam is None:
            fails += 1
            if not groups[c]:
                foci[c] = int(rng.integers(len(scene.focus)))
            if fails > 50 * n:
                raise RuntimeError(f"scene {scene.name}: cannot place {n} cameras")
            continue
        groups[c].append(cam)
        cams.append(cam)
    return cams


def _render_all(scene: Scene, cams: Sequence[Camera], desc: str) -> List[View]:
    return [render(scene, c) for c in _progress(cams, desc)]


def _summary(out_tmp: Path, info: Dict[str, Any]) -> Dict[str, Any]:
    (out_tmp / "synthetic.json").write_text(json.dumps(info, indent=2) + "\n")
    return info


def _central_matches(v0: View, v1: View, k: int = 100) -> np.ndarray:
    """Up to ``k`` exact correspondences (x0, y0, x1, y1) nearest the centre of image 0."""
    vis, uv = covisible(v0, v1, step=4)
    ys, xs = np.nonzero(vis)
    if len(ys) == 0:
        return np.zeros((0, 4), np.float32)
    H, W = v0.depth.shape
    px, py = xs * 4, ys * 4
    order = np.argsort((px - (W - 1) / 2) ** 2 + (py - (H - 1) / 2) ** 2)[:k]
    return np.stack([px[order], py[order], uv[ys[order], xs[order], 0], uv[ys[order], xs[order], 1]], 1).astype(np.float32)


# ---------------------------------------------------------------------------------------------
def generate_megadepth(out, seed: int = 0, scene: str = "room", n_scenes: int = 1, n_views: int = 36,
                       size=(640, 480), photos=None, photometric: float = 1.0, min_overlap: float = 0.1,
                       max_overlap: float = 1.0, overwrite: bool = False) -> Dict[str, Any]:
    """MegaDepth-style scenes: images, depth h5, scene_info/<scene>.npz with pair_infos.

    overlap = min of the two directional co-visible shares (share of image-i surface pixels,
    on a 4-px grid, that image j sees unoccluded); pairs with min_overlap < overlap ≤
    max_overlap are listed."""
    W, H = _check_size(size)
    n_views = _positive("--views", n_views, 2)
    n_scenes = _positive("--scenes", n_scenes)
    kinds = ["room", "street"] if scene == "mixed" else [scene]
    for k in kinds:
        if k not in ("room", "street"):
            raise UserError(f"--scene {scene!r}: choose room, street or mixed")
    tf = texture_factory(photos)
    info: Dict[str, Any] = {"kind": "megadepth", "seed": seed, "size": [W, H], "scenes": []}
    with atomic_dir(Path(out), overwrite) as tmp:
        for si in range(n_scenes):
            kind = kinds[si % len(kinds)]
            rng = np.random.default_rng([seed, 1, si])
            sc = build_scene(kind, rng, tf)
            name = f"synthetic_{kind}_{seed:04d}_{si:02d}"
            cams = sample_collection(sc, rng, n_views, W, H)
            views = _render_all(sc, cams, f"{name} render")
            images = [photometric_rgb(v.rgb, rng, photometric) for v in views]
            views = [replace(v, rgb=None, st=None) for v in views]  # overlaps need depth, xyz, quad
            pairs = []
            for i in range(len(views)):
                for j in range(i + 1, len(views)):
                    a = covisible_share(views[i], views[j], 4)
                    b = covisible_share(views[j], views[i], 4)
                    ov = min(a, b)
                    if min_overlap < ov <= max_overlap:
                        pairs.append(((i, j), ov, _central_matches(views[i], views[j])))
            write_megadepth_scene(tmp, name, [c.name for c in cams], images, [v.depth for v in views],
                                  [c.K for c in cams], [c.T for c in cams], pairs)
            ovs = [p[1] for p in pairs]
            info["scenes"].append({"name": name, "kind": kind, "views": len(cams), "pairs": len(pairs),
                                   "overlap_quartiles": [float(q) for q in np.quantile(ovs, [0.25, 0.5, 0.75])]
                                   if ovs else []})
            logger.info("megadepth scene %s: %d views, %d pairs", name, len(cams), len(pairs))
        _summary(tmp, info)
    return info


# ---------------------------------------------------------------------------------------------
def plane_homography(cam: Camera) -> np.ndarray:
    """Homography from world plane z = 0 coordinates (x, y, 1) to pixels: K·[r1 r2 t]."""
    return cam.K @ np.stack([cam.R[:, 0], cam.R[:, 1], cam.t], 1)


def _plane_covers(sc: Scene, cam: Camera) -> bool:
    """True when the plane quad covers the whole image: the rays of the 4 image corners hit it
    (the image of a convex quad is convex, so the whole image rectangle is inside then)."""
    W, H = cam.width, cam.height
    corners = np.array([[-0.5, -0.5, 1], [W - 0.5, -0.5, 1], [W - 0.5, H - 0.5, 1], [-0.5, H - 0.5, 1]])
    dirs = corners @ np.linalg.inv(cam.K).T @ cam.R
    lam, idx = sc.raycast(cam.center, dirs)
    return bool(np.all(idx == 0))


def _plane_views(sc: Scene, rng, W, H, n: int, max_angle: float = 60.0) -> List[Camera]:
    """Reference + n-1 increasingly oblique / rotated / scaled views, each fully covered by the plane."""
    quad = sc.quads[0]
    half_w = 0.5 * np.linalg.norm(quad.u)
    for _ in range(200):
        cams = []
        K0 = intrinsics(W, H, rng.uniform(50, 65))
        # reference: nearly fronto-parallel, seeing ~55 % of the plane width
        d0 = 0.55 * half_w / (0.5 * W / K0[0, 0])
        c0 = np.array([rng.normal(0, 0.05), rng.normal(0, 0.05), 1.0]) * [half_w, half_w, d0]
        R0 = look_at(c0, [0, 0, 0], up=(0, 1, 0), roll_deg=rng.uniform(-5, 5))
        cams.append(Camera.from_center(K0, R0, c0, W, H, "1"))
        angles = np.sort(rng.uniform(8, max_angle, n - 1))
        for k, ang in enumerate(angles, 2):
            for _ in range(50):
                a = math.radians(ang)
                phi = rng.uniform(0, 2 * math.pi)
                dist = d0 * rng.uniform(0.75, 1.35)
                dirn = np.array([math.sin(a) * math.cos(phi), math.sin(a) * math.sin(phi), math.cos(a)])
                target = rng.normal(0, 0.05 * half_w, 3) * [1, 1, 0]
                c = target + dist * dirn
                K = intrinsics(W, H, rng.uniform(50, 65))
                R = look_at(c, target, up=(0, 1, 0), roll_deg=rng.uniform(-25, 25))
                cam = Camera.from_center(K, R, c, W, H, str(k))
                if _plane_covers(sc, cam):
                    cams.append(cam)
                    break
            else:
                break
        if len(cams) == n:
            return cams
    raise RuntimeError("cannot place plane views fully covered by the plane")


def generate_hpatches(out, seed: int = 0, n_illumination: int = 3, n_viewpoint: int = 3, n_images: int = 6,
                      size=(640, 480), photos=None, ext: str = ".ppm", overwrite: bool = False) -> Dict[str, Any]:
    """HPatches-style sequences ``i_synth_NNN`` and ``v_synth_NNN`` with H_1_k files."""
    W, H = _check_size(size)
    n_images = _positive("--images", n_images, 2)
    if n_illumination < 0 or n_viewpoint < 0 or n_illumination + n_viewpoint == 0:
        raise UserError("--illumination/--viewpoint: need at least one sequence")
    if ext not in (".ppm", ".png", ".jpg"):
        raise UserError(f"--ext {ext!r}: choose .ppm, .png or .jpg")
    tf = texture_factory(photos)
    # planes are seen whole and close: photo crops at up to 2048 px so views stay sharp
    px = int(min(4096, max(1024, 3.2 * W)))
    tf_plane = texture_factory(photos, max_side=px, size=256)
    info: Dict[str, Any] = {"kind": "hpatches", "seed": seed, "size": [W, H], "sequences": []}
    with atomic_dir(Path(out), overwrite) as tmp:
        for k in _progress(range(n_illumination), "i_* sequences"):
            rng = np.random.default_rng([seed, 2, k])
            if k % 2 == 0:
                sc = plane_scene(rng, tf_plane, texture_px=px)
                cam = _plane_views(sc, rng, W, H, 1)[0]
            else:
                sc = build_scene(["room", "street"][(k // 2) % 2], rng, tf)
                cam = scene_view(sc, rng, W, H)
            clean = render(sc, cam).rgb
            imgs = [photometric_rgb(clean, rng, 0.3, night=False)]
            nights = set(rng.choice(np.arange(1, n_images), min(2, n_images - 1), replace=False).tolist())
            for j in range(1, n_images):
                imgs.append(photometric_rgb(clean, rng, 1.0, night=j in nights))
            seq = f"i_synth_{k:03d}"
            write_hpatches_sequence(tmp, seq, imgs, [np.eye(3)] * (n_images - 1), ext)
            info["sequences"].append(seq)
        for k in _progress(range(n_viewpoint), "v_* sequences"):
            rng = np.random.default_rng([seed, 3, k])
            sc = plane_scene(rng, tf_plane, photo=None if tf.photos else False, texture_px=px)
            cams = _plane_views(sc, rng, W, H, n_images)
            imgs = [photometric_rgb(render(sc, c).rgb, rng, 0.3, night=False) for c in cams]
            G0 = plane_homography(cams[0])
            Hs = [plane_homography(c) @ np.linalg.inv(G0) for c in cams[1:]]
            seq = f"v_synth_{k:03d}"
            write_hpatches_sequence(tmp, seq, imgs, Hs, ext)
            info["sequences"].append(seq)
        _summary(tmp, info)
    return info


def scene_view(sc: Scene, rng, W, H, hfov=(55, 70)) -> Camera:
    for _ in range(100):
        cam = sc.sample_view(rng, intrinsics(W, H, rng.uniform(*hfov)), W, H)
        if cam is not None:
            return cam
    raise RuntimeError(f"scene {sc.name}: cannot place a camera")


# ---------------------------------------------------------------------------------------------
INLOC_FLOORS = ("DUC1", "DUC2")
INLOC_CUTOUT_HFOV = 60.0  # cutout cameras: square pixels, principal point at the centre, 60° horizontal FOV


def inloc_query_K(width: int, height: int) -> np.ndarray:
    """iPhone 7 query intrinsics of docs/conventions.md §6 in our pixel-centre convention:
    f = W·28/36, principal point at the image centre (COLMAP's (W/2, H/2) = our ((W-1)/2, (H-1)/2))."""
    f = width * 28.0 / 36.0
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])


def _rigid(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def generate_inloc(out, seed: int = 0, scans: int = 2, yaw_step: int = 60, pitches: Sequence[int] = (0, 30),
                   cutout_size=(640, 480), query_size=(640, 480), queries: int = 4, unmatchable: int = 1,
                   photos=None, xyz_dtype: str = "double", topk: int = 20, overwrite: bool = False) -> Dict[str, Any]:
    """InLoc-style dataset with two floors (DUC1, DUC2).

    Ground truth: ``query/gt_poses.txt`` (``name qw qx qy qz tx ty tz floor``: hloc poses format,
    cam_from_world in the query's floor frame, plus the floor for DUC1/DUC2 reporting) and
    ``query/unmatchable.txt`` (names of the deliberately unmatchable queries: textureless
    surfaces, a localizer should fail on them). fmrt-sfm extension: ``query/depth/<stem>.h5``
    (dataset ``depth``, query z-depth in metres, 0 = none) for exact match checks. Cutout
    cameras: centre at the scan origin, cam_from_scan = yaw/pitch rotation
    (:func:`~fmrt_sfm.synthetic.scene.yaw_pitch_rotation`), K = intrinsics(W, H, 60°) (also in
    ``synthetic.json``). Retrieval pairs by GT co-visibility (an oracle
    stand-in for NetVLAD): ``pairs-query-covis<topk>.txt``. XYZcut is written as MATLAB
    ``double`` (as in InLoc) or ``single`` (half the size)."""
    CW, CH = _check_size(cutout_size)
    QW, QH = _check_size(query_size)
    scans = _positive("--scans", scans)
    queries = _positive("--queries", queries, 0)
    if unmatchable < 0:
        raise UserError(f"--unmatchable {unmatchable}: must be ≥ 0")
    if not (1 <= yaw_step <= 360) or 360 % yaw_step:
        raise UserError(f"--yaw-step {yaw_step}: must divide 360")
    if any(abs(p) > 80 for p in pitches):
        raise UserError(f"--pitches {list(pitches)}: each within ±80°")
    dtype = {"single": np.float32, "double": np.float64}.get(xyz_dtype)
    if dtype is None:
        raise UserError(f"--xyz-dtype {xyz_dtype!r}: choose single or double")
    tf = texture_factory(photos)
    Kc = intrinsics(CW, CH, INLOC_CUTOUT_HFOV)
    Kq = inloc_query_K(QW, QH)
    info: Dict[str, Any] = {"kind": "inloc", "seed": seed, "cutout_size": [CW, CH], "query_size": [QW, QH],
                            "cutout_K": Kc.tolist(), "query_K": Kq.tolist(),
                            "floors": {}, "queries": []}
    rng_names = np.random.default_rng([seed, 4, 99])
    n_q_total = len(INLOC_FLOORS) * (queries + unmatchable)
    qnums = np.sort(rng_names.choice(np.arange(1, 10000), n_q_total, replace=False))
    order = rng_names.permutation(n_q_total)  # interleave floors and kinds in the numbering
    qnames = [f"IMG_{qnums[order[k]]:04d}.JPG" for k in range(n_q_total)]
    poses, floors, qrows, pairs_lines = {}, {}, [], []
    with atomic_dir(Path(out), overwrite) as tmp:
        qk = 0
        for fi, floor in enumerate(INLOC_FLOORS):
            rng = np.random.default_rng([seed, 4, fi])
            sc = room_scene(rng, tf, size=(rng.uniform(9, 13), rng.uniform(7, 10), rng.uniform(2.8, 3.3)),
                            n_boxes=int(rng.integers(5, 9)), name=floor)
            scan_ids = sorted(int(v) for v in rng.choice(np.arange(1, 200), scans, replace=False))
            cut_views: List[Tuple[str, View]] = []
            floor_info = {"scans": [], "cutouts": 0}
            for sid in scan_ids:
                scan = f"{sid:03d}"
                for _ in range(200):
                    c = rng.uniform(sc.free_lo, sc.free_hi) * [1, 1, 0] + [0, 0, rng.uniform(1.3, 1.7)]
                    if sc.is_free(c, margin=0.6):
                        break
                else:
                    raise RuntimeError(f"{floor}: cannot place scan {scan}")
                Rz = _rot_z(rng.uniform(-math.pi, math.pi))
                P_after = _rigid(Rz, c)  # scan → floor
                jit = _rigid(_rot_z(rng.normal(0, 0.02)), rng.normal(0, 0.05, 3))
                write_inloc_alignment(tmp, floor, scan, P_after, jit @ P_after)
                floor_from_scan = P_after
                scan_from_floor = np.linalg.inv(P_after)
                cuts = [(yaw, pitch) for pitch in pitches for yaw in range(0, 360, yaw_step)]
                for yaw, pitch in _progress(cuts, f"{floor} scan {scan}"):
                    R_cs = yaw_pitch_rotation(yaw, pitch)  # cam_from_scan rotation, centre at the scan origin
                    T_cf = _rigid(R_cs, np.zeros(3)) @ scan_from_floor
                    cam = Camera(Kc, T_cf[:3, :3], T_cf[:3, 3], CW, CH)
                    v = render(sc, cam)
                    xyz = v.xyz.astype(np.float64)
                    xyz_scan = (xyz @ floor_from_scan[:3, :3]) - floor_from_scan[:3, 3] @ floor_from_scan[:3, :3]
                    xyz_scan[~v.valid] = np.nan
                    rel = write_inloc_cutout(tmp, floor, scan, yaw, pitch, v.rgb, xyz_scan, dtype)
                    cam.name = rel
                    # co-visibility with queries needs only the camera, depth and surface ids
                    cut_views.append((rel, View(cam, None, v.depth, None, v.quad, None)))
                floor_info["scans"].append(scan)
                floor_info["cutouts"] += len(cuts)
            # queries of this floor
            flat = sc.textureless(np.random.default_rng([seed, 4, fi, 7]))
            for qi in _progress(range(queries + unmatchable), f"{floor} queries"):
                kind = "normal" if qi < queries else "unmatchable"
                cam = _query_camera(sc, rng, Kq, QW, QH, [cv for _, cv in cut_views])
                name = qnames[qk]
                qk += 1
                v = render(sc, cam)  # geometry for co-visibility (textured scene)
                rgb = v.rgb if kind == "normal" else render(flat, cam).rgb
                rgb = photometric_rgb(rgb, rng, 0.8)
                write_image(tmp / "query" / "iphone7" / name, rgb, quality=92)
                write_depth_h5(tmp / "query" / "depth" / (Path(name).stem + ".h5"), v.depth)
                poses[name], floors[name] = Pose(cam.R, cam.t), floor
                if kind == "unmatchable":
                    qrows.append(name)
                shares = [(covisible_share(v, cv, 8), rel) for rel, cv in cut_views]
                ranked = [rel for s, rel in sorted(shares, key=lambda x: -x[0]) if s > 0][:topk]
                pairs_lines += [f"query/iphone7/{name} {rel}" for rel in ranked]
                info["queries"].append({"name": name, "floor": floor, "kind": kind, "retrieved": len(ranked)})
            info["floors"][floor] = floor_info
            logger.info("inloc %s: %d scans, %d cutouts", floor, len(scan_ids), floor_info["cutouts"])
        write_poses(tmp / "query" / "gt_poses.txt", poses, labels=floors)
        (tmp / "query" / "unmatchable.txt").write_text("".join(f"{n}\n" for n in qrows))
        (tmp / f"pairs-query-covis{topk}.txt").write_text("\n".join(pairs_lines) + "\n")
        _summary(tmp, info)
    return info


def _query_camera(sc: Scene, rng, K, W, H, db_views: Sequence[View], min_share: float = 0.3) -> Camera:
    """A query camera ≥ 0.5 m from every scan centre whose view the database covers: some cutout
    sees ≥ ``min_share`` of its surface pixels (best effort: the best of 200 tries otherwise)."""
    centres = np.stack([v.camera.center for v in db_views]) if db_views else np.zeros((0, 3))
    best, best_share = None, -1.0
    for _ in range(200):
        cam = sc.sample_view(rng, K, W, H, max_angle=50, dist_scale=(1.0, 2.0))
        if cam is None:
            continue
        if len(centres) and np.min(np.linalg.norm(centres - cam.center, axis=1)) < 0.5:
            continue
        small = render(sc, cam.resized(max(8, W // 4), max(8, H // 4)), with_rgb=False)
        share = max((covisible_share(small, v, 2) for v in db_views), default=1.0)
        if share > best_share:
            best, best_share = cam, share
        if share >= min_share:
            break
    if best is None:
        raise RuntimeError(f"{sc.name}: cannot place a query camera")
    return best


# ---------------------------------------------------------------------------------------------
def sample_walk(scene: Scene, rng: np.random.Generator, n: int, width: int, height: int,
                hfov: float = 60.0, prefix: str = "") -> List[Camera]:
    """``n`` frames of a hand-held video walked along a street scene (+x), like the Lund demo:
    eye height on one sidewalk, looking across and ahead at the far façades (yaw panning
    smoothly between 20° and 70° from the walking direction), with the small sway of a walk.
    Frames are evenly spaced, so every k-th frame of a walk is the same walk at 1/k the rate."""
    if scene.kind != "street":
        raise UserError(f"--trajectory walk needs --scene street (got {scene.kind})")
    K = intrinsics(width, height, hfov)
    x0, x1 = scene.free_lo[0] + 1.0, scene.free_hi[0] - 1.0
    y = scene.free_lo[1] + 0.6
    phase = rng.uniform(0, 2 * math.pi)
    cams = []
    for i in range(n):
        s = i / max(1, n - 1)
        x = x0 + s * (x1 - x0)
        yaw = 45.0 + 25.0 * math.sin(phase + 2 * math.pi * 1.5 * s)
        pitch = 4.0 + 2.0 * math.sin(phase + 2 * math.pi * 7 * s)
        c = np.array([x, y + 0.05 * math.sin(2 * math.pi * 9 * s), 1.6 + 0.03 * math.sin(2 * math.pi * 18 * s)])
        d = np.array([math.cos(math.radians(pitch)) * math.cos(math.radians(yaw)),
                      math.cos(math.radians(pitch)) * math.sin(math.radians(yaw)), math.sin(math.radians(pitch))])
        R = look_at(c, c + d, roll_deg=1.5 * math.sin(phase + 2 * math.pi * 5 * s))
        cams.append(Camera.from_center(K, R, c, width, height, f"{prefix}{i:04d}.jpg"))
    return cams


TRAJECTORIES = ("collection", "walk")


def generate_colmap(out, seed: int = 0, scene: str = "room", n_views: int = 24, size=(640, 480), photos=None,
                    photometric: float = 0.5, n_points: int = 5000, overwrite: bool = False,
                    trajectory: str = "collection") -> Dict[str, Any]:
    """``images/*.jpg`` and the ground-truth COLMAP model ``sparse/0`` (binary + text): PINHOLE
    cameras, exact poses, ``n_points`` surface points seen by ≥ 2 views with their tracks.
    ``trajectory``: ``collection`` (groups of photos around a few focus points, baselines from
    small to wide) or ``walk`` (a video along a street: :func:`sample_walk`)."""
    W, H = _check_size(size)
    n_views = _positive("--views", n_views, 2)
    n_points = _positive("--points", n_points)
    if scene not in ("room", "street"):
        raise UserError(f"--scene {scene!r}: choose room or street")
    if trajectory not in TRAJECTORIES:
        raise UserError(f"--trajectory {trajectory!r}: choose {' or '.join(TRAJECTORIES)}")
    tf = texture_factory(photos)
    rng = np.random.default_rng([seed, 5])
    sc = build_scene(scene, rng, tf)
    cams = (sample_walk(sc, rng, n_views, W, H) if trajectory == "walk"
            else sample_collection(sc, rng, n_views, W, H))
    with atomic_dir(Path(out), overwrite) as tmp:
        views = _render_all(sc, cams, "colmap render")
        for c, v in zip(cams, views):
            write_image(tmp / "images" / c.name, photometric_rgb(v.rgb, rng, photometric))
        X, colors, tracks = surface_points(views, rng, n_points)
        rec = write_colmap_model(tmp / "sparse" / "0", cams, X, colors, tracks)
        info = {"kind": "colmap", "seed": seed, "scene": scene, "trajectory": trajectory, "size": [W, H],
                "views": len(cams),
                "points3D": int(rec.num_points3D()), "mean_track_length": float(rec.compute_mean_track_length())}
        _summary(tmp, info)
    return info


def surface_points(views: Sequence[View], rng, n_points: int, min_track: int = 2):
    """Sample surface points from random pixels of random views; keep those ≥ ``min_track``
    views see. Returns (points N×3, colours N×3 uint8, tracks: per point [(view index, pixel)])."""
    pts, cols, tracks = [], [], []
    for _ in range(4):  # a few rounds in case many samples have short tracks
        need = n_points - len(pts)
        if need <= 0:
            break
        src = rng.integers(len(views), size=2 * need)
        for vi in np.unique(src):
            v = views[vi]
            ys, xs = np.nonzero(v.valid)
            if len(ys) == 0:
                continue
            k = rng.choice(len(ys), int((src == vi).sum()))
            y, x = ys[k], xs[k]
            X = v.xyz[y, x].astype(np.float64)
            q = v.quad[y, x]
            obs = []
            for wi, w in enumerate(views):
                vis, uv = visibility(w, X, q)
                obs.append((vis, uv))
            n_vis = np.sum([o[0] for o in obs], 0)
            for m in np.nonzero(n_vis >= min_track)[0]:
                pts.append(X[m])
                cols.append(v.rgb[y[m], x[m]])
                tracks.append([(wi, obs[wi][1][m]) for wi in range(len(views)) if obs[wi][0][m]])
                if len(pts) >= n_points:
                    break
            if len(pts) >= n_points:
                break
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), []
    return np.stack(pts), np.stack(cols).astype(np.uint8), tracks


GENERATORS = {"megadepth": generate_megadepth, "hpatches": generate_hpatches, "inloc": generate_inloc,
              "colmap": generate_colmap}
