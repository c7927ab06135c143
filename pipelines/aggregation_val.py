"""Dense → sparse variants on the validation scenes, scored by the cameras they give (#14).

    python -m pipelines.aggregation_val [--labels data/labels/train_multiview] \\
        [--images ../shared/data/train_multiview] [--out outputs/aggregation_val] [--scenes a,b] \\
        [--variants none,ka,ka-all-links,tracks,tracks+ka] [--seeds 0] [--json F]

Each validation scene is matched once with the shipped `fmrt` conf (exhaustive pairs, the
keypoint adjustment off, raw pairs kept: `OUT/SCENE/matches`, resumed if present). The kept raw
pairs are then turned into keypoints and matches once per variant, with the match stage's own
functions:

- ``none``: the quantization alone (fmrt_sfm.quantize.aggregate_pairs);
- ``ka``: + the track-level keypoint adjustment as shipped (fmrt_sfm.keypoint_adjustment: its
  track trees on the matches that `consistent_tracks` leaves, every match written);
- ``ka-all-links``: the adjustment with its trees on every match (the first release's);
- ``tracks``: the matches `consistent_tracks` sets aside are dropped from matches.h5 too, no
  adjustment;
- ``tracks+ka``: dropped, then adjusted.

Each variant is imported into a COLMAP database, verified (seeded) and mapped with the shipped
retry chain on one thread, so every row is bit-reproducible. The cameras are scored by the
pairwise relative-pose error against the scene's ground-truth cameras, else the label set's SfM
(pipelines/mapping_options.py), as AUC@1/2/5/10/20. Never run on the test sets.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

VARIANTS = ("none", "ka", "ka-all-links", "tracks", "tracks+ka")


def match_scene(images: Path, out: Path) -> Path:
    """The scene's raw pairs, matched once with the shipped conf (keypoint adjustment off)."""
    from fmrt_sfm.match import run_match_stage
    from fmrt_sfm.matchers.registry import conf_for

    run_match_stage(images, "exhaustive", conf_for("fmrt", keypoint_adjustment="none"), out, keep_raw=True,
                    progress=False)
    return out


def aggregate(match_dir: Path, images: Path, variant: str):
    """Keypoints, pairs and matches0 of one variant from the kept raw pairs; and its counts."""
    from fmrt_sfm.image import read_image
    from fmrt_sfm.keypoint_adjustment import adjust_keypoints, consistent_tracks
    from fmrt_sfm.match import PAIRS_FILE, RAW_DIR, _hash_name, _npz
    from fmrt_sfm.matchers.registry import get_conf
    from fmrt_sfm.pairs import read_pairs_file
    from fmrt_sfm.quantize import aggregate_pairs

    conf = get_conf("fmrt")
    pairs = read_pairs_file(match_dir / PAIRS_FILE)
    files = [match_dir / RAW_DIR / "pairs" / f"{_hash_name(a, b)}.npz" for a, b in pairs]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise SystemExit(f"error: {missing[0]}: raw pair missing ({len(missing)} in all); the match folder was "
                         f"not run with --keep-raw: delete {match_dir} and run again")
    feats, pm = aggregate_pairs(pairs, lambda i: _npz(files[i]), conf["cell_size"], conf["max_error"])
    stats = {"keypoints": int(sum(len(f["keypoints"]) for f in feats.values())),
             "matches": int(sum((m0 >= 0).sum() for m0, _ in pm))}
    if variant.startswith("tracks"):
        pm, st = consistent_tracks(feats, pairs, pm)
        stats["tracks_dropped"] = st["dropped"]
    if variant.endswith("ka") or variant == "ka-all-links":
        t = time.perf_counter()
        adjusted, st = adjust_keypoints(feats, pairs, pm, lambda n: read_image(images / n, grayscale=True),
                                        load_pair=lambda i: _npz(files[i]), max_move=conf["max_error"],
                                        consistent=variant != "ka-all-links")
        for n, k in adjusted.items():
            feats[n]["keypoints"] = k
        stats.update(moved=st["moved"], in_tracks=st["in_tracks"], ka_s=round(time.perf_counter() - t, 1))
        if st["links_set_aside"]:
            stats["links_set_aside"] = st["links_set_aside"]
    return feats, pairs, pm, stats


def map_variant(feats, pairs, pm, images: Path, seed: int, work: Path):
    """Database → seeded verification → the shipped mapping chain on one thread → largest model."""
    from fmrt_sfm.sfm import colmap as C

    db = work / "database.db"
    if db.exists():
        db.unlink()
    names = sorted(feats)
    ids = C.create_database(db, images, names)
    C.import_features(db, ids, lambda n: feats[n]["keypoints"])
    m0s = {p: m0 for p, (m0, _) in zip(pairs, pm)}

    def matches(a, b):
        import numpy as np

        m0 = m0s[(a, b)]
        q = np.nonzero(m0 >= 0)[0]
        return np.stack([q, m0[q]], 1)

    C.import_matches(db, ids, pairs, matches)
    verified = C.verify(db, pairs, seed=seed)
    attempts = []
    models = C.map_scene(db, images, work / "sparse", num_threads=1, seed=seed, attempts_log=attempts)
    return C.largest(models), verified, [a["registered"] for a in attempts]


def main(argv=None) -> int:
    from fmrt_sfm.io.atomic import write_json_atomic
    from fmrt_sfm.datasets.sfm_labels import read_index, split_scenes
    from fmrt_sfm.eval.model_agreement import camera_agreement
    from pipelines.mapping_options import reference_poses

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--labels", type=Path, default=Path("data/labels/train_multiview"))
    ap.add_argument("--images", type=Path, default=Path("../shared/data/train_multiview"))
    ap.add_argument("--out", type=Path, default=Path("outputs/aggregation_val"))
    ap.add_argument("--scenes", help="comma-separated (default: the validation split)")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--seeds", default="0", help="verification and mapping seeds, comma-separated")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    variants = [v.strip() for v in a.variants.split(",") if v.strip()]
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        print(f"error: --variants {bad[0]}: must be among {', '.join(VARIANTS)}", file=sys.stderr)
        return 2
    val = split_scenes(read_index(a.labels), "val")
    scenes = a.scenes.split(",") if a.scenes else val
    if set(scenes) - set(val):
        print(f"error: --scenes {sorted(set(scenes) - set(val))[0]}: not a validation scene of {a.labels} "
              f"(these choose designs: {', '.join(val)})", file=sys.stderr)
        return 2
    seeds = [int(s) for s in a.seeds.split(",")]
    rows = {}
    print(f"{'scene':24s} {'variant':10s} seed  reg  AUC@1/2/5/10/20            matches  set aside  moved  attempts")
    for s in scenes:
        images = a.images / s / "images"
        ref = reference_poses(a.labels, a.images, s)
        t = time.time()
        match_dir = match_scene(images, a.out / s / "matches")
        match_s = round(time.time() - t, 1)
        for v in variants:
            feats, pairs, pm, stats = aggregate(match_dir, images, v)
            for seed in seeds:
                work = Path(tempfile.mkdtemp(prefix="fmrt-aggval-"))
                try:
                    rec, verified, attempts = map_variant(feats, pairs, pm, images, seed, work)
                    r = camera_agreement(rec, ref, (1, 2, 5, 10, 20)) if rec is not None else {"registered": 0}
                    r.pop("per_image", None)
                finally:
                    shutil.rmtree(work, ignore_errors=True)
                r.update(stats, verified_pairs=verified, attempts=attempts, match_s=match_s)
                rows[f"{s}/{v}/{seed}"] = r
                aucs = "/".join(f"{r.get(f'auc@{k}', 0):.1f}" for k in (1, 2, 5, 10, 20))
                print(f"{s:24s} {v:10s} {seed:4d} {r.get('registered', 0):4d}  {aucs:26s} {stats['matches']:8d} "
                      f"{stats.get('tracks_dropped', stats.get('links_set_aside', 0)):8d} {stats.get('moved', 0):6d}  {attempts}", flush=True)
    if a.json:
        write_json_atomic(a.json, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
