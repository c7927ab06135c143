"""``fmrt-sfm benchmark reconstruct``: whole ``reconstruct`` runs, matchers side by side, in one run.

Each (scene, matcher) is one ``fmrt-sfm reconstruct --overwrite`` in a child process, so its wall
time and peak memory are the command's own. Per run the table gives the pairs matched, the stage
times (matching, database + verification, mapping), the peak resident memory, images registered, 3D
points, mean track length, how often COLMAP fell back to structure-less registration and the median
share of an image's correspondences that were triangulated when it was registered (both read from
the run's colmap.log), and — where the scene has reference cameras — the relative-pose AUC@5/10/20
over all pairs of reference images (a pair with an unregistered image counts as a failure) and the
camera-centre error after a similarity alignment (median / max, % of the reference cameras' spread);
where it has none, the same AUC against the next matcher's model ("vs sift": agreement, not accuracy).
A closing table gives, per matcher, seconds and pairs per photo against the photo count (how time
grows with the scene) and the ratio of each matcher's wall time to the first one's.

Scenes (``--scenes``): ``demo`` (the bundled Lund frames, 12), and from the data folder (``--data``
or ``$FMRT_SHARED_DATA``) ``sceaux`` (the Sceaux castle test set, 11 photos at 1024 px, reference
poses), ``lund`` (29 frames of a street walk), ``castle_p30`` (Strecha, 30, ground truth),
``temple_ring`` (Middlebury, 47, ground truth), and ``walk50`` / ``walk100``: one rendered street
walk (fmrt_sfm.synthetic, exact cameras) at two frame rates — 100 frames, and every second one of
them; ``tm:NAME`` any train_multiview scene, ``walk:FRAMES:SEED`` another walk. Results are kept per
run in ``OUT/runs/<scene>-<matcher>.json``: an interrupted benchmark resumes (``--rerun`` measures
again).
"""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np

from ..errors import UserError
from ..io.atomic import write_json_atomic
from ..io.paths import HOW
from ..log import logger

FALLBACK_LINE = "Registering image with structure-less fallback"
SEES_LINE = re.compile(r"=> Image sees (\d+) / (\d+) (?:points|correspondences)")
WALK_FRAMES = 100
# the child: the CLI, then its own peak resident memory (and its children's) into argv[1]
_WRAP = ("import json, resource, sys\nfrom fmrt_sfm.cli import main\nrc = 1\ntry:\n    rc = main(sys.argv[2:])\n"
         "finally:\n    m = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, "
         "resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n"
         "    open(sys.argv[1], 'w').write(json.dumps({'maxrss_kib': m}))\nsys.exit(rc)\n")
SCENES = ("demo", "sceaux", "lund", "castle_p30", "temple_ring", "walk50", "walk100")
SCEAUX_SIDE = 1024  # Sceaux's 3072 px photos are matched downscaled to this long side


@dataclass
class Scene:
    name: str
    images: Path
    title: str
    gt: Optional[Callable[[], Dict[str, np.ndarray]]] = None  # name → 4×4 cam_from_world
    camera_mode: str = "auto"


def _train_multiview_gt(scene_dir: Path) -> Optional[Callable[[], Dict[str, np.ndarray]]]:
    """The scene's reference cameras (fmrt_sfm.datasets.sfm_labels.gt_cameras), or None when
    its gt/ folder holds none that are ground truth."""
    from ..datasets.sfm_labels import gt_cameras

    gt, _why = gt_cameras(scene_dir)
    return (lambda: gt) if gt else None


def _walk(out: Path, data: Optional[Path], every: int, frames: int = WALK_FRAMES, seed: int = 3) -> Scene:
    """The rendered walk (built once into OUT/scenes/), every ``every``-th frame."""
    from ..synthetic.generate import generate_colmap

    tag = "" if seed == 3 else f"s{seed}"
    full = out / "scenes" / f"walk{frames}{tag}"
    if not (full / "sparse" / "0").is_dir():
        photos = data / "photos" if data is not None and (data / "photos").is_dir() else None
        logger.info("rendering the street walk (%d frames, seed %d) into %s", frames, seed, full)
        generate_colmap(full, seed=seed, scene="street", trajectory="walk", n_views=frames, size=(640, 480),
                        photos=str(photos) if photos else None, overwrite=True)
    names = sorted(p.name for p in (full / "images").iterdir())[::every]
    n = len(names)
    images = full / "images" if every == 1 else out / "scenes" / f"walk{n}{tag}" / "images"
    if every != 1 and not images.is_dir():
        tmp = images.parent / ".images.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        for nm in names:
            shutil.copy2(full / "images" / nm, tmp / nm)
        tmp.rename(images)

    def gt():
        from ..datasets.sfm_labels import model_poses

        poses = model_poses(full / "sparse" / "0")
        return {k: v for k, v in poses.items() if k in set(names)}
    rate = "full rate" if every == 1 else f"1/{every} rate"
    return Scene(f"walk{n}{tag}", images, f"rendered street walk{' ' + tag if tag else ''}, {n} frames ({rate}; "
                 f"exact cameras)", gt, "single")


def _sceaux(out: Path, data: Path) -> Scene:
    """Sceaux castle (the eval set: 11 photos, openMVG reference poses), downscaled once into
    OUT/scenes/sceaux/images."""
    import cv2

    from ..datasets.multiview import MultiViewDataset

    src = data / "eval" / "multiview" / "sceaux"
    if not src.is_dir():
        raise UserError(f"--scenes sceaux: {src} not found; check --data")
    images = out / "scenes" / "sceaux" / "images"
    if not images.is_dir():
        tmp = images.parent / ".images.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        for f in sorted(src.glob("*.JPG")):
            im = cv2.imread(str(f))
            if im is None:
                raise UserError(f"{f}: not a readable image")
            k = SCEAUX_SIDE / max(im.shape[:2])
            cv2.imwrite(str(tmp / f.name), cv2.resize(im, None, fx=k, fy=k, interpolation=cv2.INTER_AREA),
                        [cv2.IMWRITE_JPEG_QUALITY, 92])
        tmp.rename(images)

    def gt():
        return {n: c["cam_from_world"] for n, c in MultiViewDataset(src).cameras().items()}
    return Scene("sceaux", images, f"Sceaux castle, 11 photos at {SCEAUX_SIDE} px (test set; reference poses)", gt,
                 "single")


def scenes(names: Sequence[str], out: Path, data: Optional[Path]) -> List[Scene]:
    from .demo import DEMO_DIR

    found: List[Scene] = []
    for s in names:
        if s == "demo":
            found.append(Scene("demo", DEMO_DIR / "images", "demo: Lund street, 12 frames"))
            continue
        if s.startswith("walk"):
            m = re.fullmatch(r"walk:(\d+):(\d+)", s)  # walk:FRAMES:SEED, another rendered walk
            every = {"walk100": 1, "walk50": 2}.get(s)
            if m is None and every is None:
                raise UserError(f"--scenes: unknown scene {s!r}; known: {', '.join(SCENES)}, walk:FRAMES:SEED, tm:NAME")
            found.append(_walk(out, data, 1, int(m.group(1)), int(m.group(2))) if m else _walk(out, data, every))
            continue
        if s.startswith("tm:"):  # any scene of the data folder's train_multiview/
            if data is None:
                raise UserError(f"--scenes {s}: needs the data folder; {HOW}")
            from .labels import choose_camera_mode

            d = data / "train_multiview" / s[3:]
            if not (d / "images").is_dir():
                raise UserError(f"--scenes {s}: {d / 'images'} not found")
            found.append(Scene(s[3:], d / "images", f"{s[3:]} (train_multiview)",
                               _train_multiview_gt(d) if (d / "gt").is_dir() else None, choose_camera_mode(d)))
            continue
        if s not in SCENES:
            raise UserError(f"--scenes: unknown scene {s!r}; known: {', '.join(SCENES)}")
        if data is None:
            raise UserError(f"--scenes {s}: needs the data folder; {HOW}")
        if s == "sceaux":
            found.append(_sceaux(out, data))
        elif s == "lund":
            found.append(Scene("lund", data / "scenes" / "lund", "Lund street walk, 29 frames (no reference)"))
        elif s in ("castle_p30", "temple_ring"):
            d = data / "train_multiview" / {"castle_p30": "strecha_castle_p30", "temple_ring": "middlebury_temple_ring"}[s]
            title = {"castle_p30": "Strecha castle-P30, 30 photos", "temple_ring": "Middlebury temple ring, 47 photos"}[s]
            found.append(Scene(s, d / "images", f"{title} (reference cameras)", _train_multiview_gt(d), "single"))
    for sc in found:
        if not sc.images.is_dir():
            raise UserError(f"{sc.images}: images of scene {sc.name} not found; check --data")
    return found


def _log_stats(log: Path) -> Dict[str, Any]:
    try:
        text = log.read_text(errors="replace")
    except OSError:
        return {}
    sees = [int(a) / max(int(b), 1) for a, b in SEES_LINE.findall(text)]
    return {"structure_less_fallbacks": text.count(FALLBACK_LINE),
            "sees_triangulated_median": round(float(np.median(sees)), 4) if sees else None}


def camera_auc(model_dir: Path, gt: Dict[str, np.ndarray]) -> List[float]:
    """AUC@5/10/20 (%) of the relative poses of every pair of reference images; a pair with an
    image the model did not register counts as a failure."""
    from ..datasets.sfm_labels import model_poses, relative_pose_errors, roll_gt_to_images
    from ..eval.metrics import pose_auc

    poses = model_poses(model_dir)
    names = sorted(gt)
    if len(set(poses) & set(gt)) >= 2:
        gt, _ = roll_gt_to_images(poses, gt)
    err = relative_pose_errors(poses, gt)
    errs = [err.get((a, b), np.inf) for i, a in enumerate(names) for b in names[i + 1:]]
    auc = pose_auc(errs, (5, 10, 20))
    return [round(100 * auc[f"auc@{t}"], 1) for t in (5, 10, 20)]


def centre_error_pct(model_dir: Path, gt: Dict[str, np.ndarray]) -> Optional[List[float]]:
    """Median and max camera-centre error after a similarity alignment to the reference cameras
    (pycolmap's LO-RANSAC), in % of their spread (the largest distance of a reference centre from
    their centroid); None with fewer than 3 shared cameras."""
    from ..io.colmap_model import read_model
    from .colmap import align_to_reference_centres

    centres = {n: -T[:3, :3].T @ T[:3, 3] for n, T in gt.items()}
    _, err = align_to_reference_centres(read_model(model_dir), centres)
    if not err:
        return None
    c = np.stack(list(centres.values()))
    spread = float(np.linalg.norm(c - c.mean(0), axis=1).max())
    return [round(100 * float(np.median(list(err.values()))) / spread, 2),
            round(100 * float(max(err.values())) / spread, 2)]


def _run_dir(out: Path, scene: str, matcher: str) -> Path:
    """The ``reconstruct --out`` folder of one (scene, matcher) run."""
    return out / "work" / f"{scene}-{matcher.replace('+', '-')}"


def agreement(rows: Sequence[Dict[str, Any]], out: Path) -> None:
    """For a scene without reference cameras: each run's AUC@5/10/20 against the cameras of the next
    matcher's model (``auc_vs``: [matcher, AUC]) — agreement between two pipelines, not accuracy;
    a model far from every other one is suspect (registered is not right)."""
    from ..datasets.sfm_labels import model_poses

    ok = [(r, _run_dir(out, r["scene"], r["matcher"]) / "model") for r in rows
          if r.get("status") == "ok" and not r.get("baseline")]
    ok = [(r, m) for r, m in ok if m.is_dir()]
    if len(ok) < 2:
        return
    for i, (r, model) in enumerate(ok):
        other, ref = ok[(i + 1) % len(ok)]
        r["auc_vs"] = [other["matcher"], camera_auc(model, model_poses(ref))]


def run_one(scene: Scene, matcher: str, out: Path, extra: Sequence[str] = ()) -> Dict[str, Any]:
    """One ``reconstruct`` in a child process; the row of the table."""
    rec_out = _run_dir(out, scene.name, matcher)
    rss = rec_out.parent / f".{rec_out.name}.rss.json"
    cmd = [sys.executable, "-c", _WRAP, str(rss), "reconstruct", "--images", str(scene.images), "--out", str(rec_out),
           "--matcher", matcher, "--camera-mode", scene.camera_mode, "--overwrite", "--no-progress", *extra]
    rss.parent.mkdir(parents=True, exist_ok=True)
    t = time.time()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.time() - t
    row: Dict[str, Any] = {"scene": scene.name, "matcher": matcher, "wall_s": round(wall, 1),
                           "args": list(extra), "returncode": r.returncode}
    try:
        row["peak_gb"] = round(json.loads(rss.read_text())["maxrss_kib"] / 2 ** 20, 2)
        rss.unlink()
    except (OSError, ValueError, KeyError):
        pass
    summ = rec_out / "summary.json"
    if r.returncode != 0 or not summ.is_file():
        row["status"] = (r.stderr.strip().splitlines() or ["failed"])[-1][:200]
        return row
    s = json.loads(summ.read_text())
    sec = s.get("seconds", {})
    row.update(status="ok", photos=s["images_given"], registered=s["images_registered"], points3D=s["points3D"],
               track_length=round(s["mean_track_length"], 2), reproj_px=round(s["mean_reprojection_error"], 3),
               pairs=s["num_pairs"], pair_spec=s["pairs"], verified_pairs=s.get("verified_pairs"),
               matching_s=sec.get("matching"), verification_s=sec.get("database+verification"),
               mapping_s=sec.get("mapping"), unregistered=s.get("unregistered", []))
    row.update(_log_stats(rec_out / "colmap.log"))
    if scene.gt is not None:
        gt = scene.gt()
        row["camera_auc"] = camera_auc(rec_out / "model", gt)
        row["centre_err_pct"] = centre_error_pct(rec_out / "model", gt)
    return row


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.1f}" if abs(v) >= 10 else f"{v:.2f}"
    return str(v)


def format_tables(rows: Sequence[Dict[str, Any]], titles: Dict[str, str]) -> str:
    head = ["matcher", "pairs", "reg./photos", "3D points", "track", "fallbacks", "sees", "match s", "verif. s",
            "map s", "total s", "× first", "peak GB", "AUC@5/10/20", "centre err. %"]
    out = []
    by_scene: Dict[str, List[Dict[str, Any]]] = {}
    for r in rows:
        by_scene.setdefault(r["scene"], []).append(r)
    for sc, rs in by_scene.items():
        out += [f"### {titles.get(sc, sc)}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        first = next((r["wall_s"] for r in rs if r.get("status") == "ok"), None)
        for r in rs:
            if r.get("status") != "ok":
                out.append(f"| {r['matcher']} | {r.get('status')} |" + " |" * (len(head) - 2))
                continue
            ratio = f"{r['wall_s'] / first:.1f}×" if first else "–"
            if "camera_auc" in r:
                auc = " / ".join(_fmt(a) for a in r["camera_auc"])
            elif r.get("auc_vs"):  # no reference cameras: agreement with the other matcher's model
                auc = " / ".join(_fmt(a) for a in r["auc_vs"][1]) + f" vs {r['auc_vs'][0]}"
            else:
                auc = "–"
            centre = " / ".join(_fmt(a) for a in r["centre_err_pct"]) if r.get("centre_err_pct") else "–"
            sees = f"{100 * r['sees_triangulated_median']:.0f} %" if r.get("sees_triangulated_median") else "–"
            vals = [r["matcher"], f"{r['pairs']} ({r['pair_spec']})", f"{r['registered']}/{r['photos']}",
                    r["points3D"], r["track_length"], r.get("structure_less_fallbacks"), sees, r.get("matching_s"),
                    r.get("verification_s"), r.get("mapping_s"), r["wall_s"], ratio, r.get("peak_gb"), auc, centre]
            out.append("| " + " | ".join(_fmt(v) for v in vals) + " |")
        out.append("")
    ok = [r for r in rows if r.get("status") == "ok"]
    if ok:
        out += ["### growth with the photo count", "", "| matcher | " + " | ".join(
            f"{r['scene']} ({r['photos']})" for r in ok if r["matcher"] == ok[0]["matcher"]) + " |"]
        cols = [r["scene"] for r in ok if r["matcher"] == ok[0]["matcher"]]
        out.append("|" + "---|" * (len(cols) + 1))
        for m in dict.fromkeys(r["matcher"] for r in ok):
            cells = []
            for sc in cols:
                r = next((x for x in ok if x["matcher"] == m and x["scene"] == sc), None)
                cells.append(f"{r['wall_s'] / r['photos']:.1f} s, {r['pairs'] / r['photos']:.1f} pairs per photo"
                             if r else "–")
            out.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def _read_run(path: Path) -> Dict[str, Any]:
    """One run file (this benchmark's own, or a baseline folder's: untrusted, bounded, checked)."""
    from ..io.text import read_text

    try:
        row = json.loads(read_text(path, "benchmark run file", max_bytes=1 << 20))
    except json.JSONDecodeError as e:
        raise UserError(f"{path}: not a benchmark run file ({e}); remove it to measure the run again")
    if not isinstance(row, dict) or not isinstance(row.get("scene"), str) or not isinstance(row.get("matcher"), str):
        raise UserError(f"{path}: not a benchmark run file (no scene / matcher); remove it to measure the run again")
    return row


def run_benchmark(out: Path, scene_names: Sequence[str], matchers: Sequence[str], data: Optional[Path],
                  rerun: bool = False, extra: Sequence[str] = (), tag: str = "",
                  baseline: Optional[Path] = None, baseline_label: str = "before") -> List[Dict[str, Any]]:
    """Each (scene, matcher) run, kept in ``out/runs``; with ``baseline`` (another benchmark's OUT,
    e.g. the same command run by an earlier release) its run of the same scene and matcher follows
    each row as ``<matcher> (<baseline_label>)``, so the table shows before and after."""
    out = Path(out)
    found = scenes(scene_names, out, data)
    rows = []
    for sc in found:
        scene_rows = len(rows)  # this scene's rows start here
        for m in matchers:
            res = out / "runs" / f"{sc.name}-{m.replace('+', '-')}{tag}.json"
            if res.is_file() and not rerun:
                row = _read_run(res)
                logger.info("%s / %s: kept from %s (--rerun measures again)", sc.name, m, res)
            else:
                logger.info("%s / %s: reconstructing %s", sc.name, m, sc.images)
                row = run_one(sc, m, out, extra)
                write_json_atomic(res, row)
            print(json.dumps({k: v for k, v in row.items() if k != "unregistered"}), flush=True)
            rows.append(row)
            base = Path(baseline) / "runs" / f"{sc.name}-{m.replace('+', '-')}.json" if baseline else None
            if base is not None and base.is_file():
                rows.append({**_read_run(base), "matcher": f"{m} ({baseline_label})", "baseline": True})
        if sc.gt is None:  # not kept in the run files: the models may be replaced by a --rerun
            agreement(rows[scene_rows:], out)
    titles = {sc.name: sc.title for sc in found}
    text = format_tables(rows, titles)
    write_json_atomic(out / f"benchmark{tag}.json", {"rows": rows, "titles": titles, "cpu_count": os.cpu_count()})
    (out / f"benchmark{tag}.md").write_text(text + "\n")
    return rows
