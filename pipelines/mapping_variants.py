"""Mapper and verification variants on one finished database, scored against reference cameras (#14).

    python -m pipelines.mapping_variants --database OUT/database.db --images DIR \\
        --reference REF/model | --gt-scene SCENE [--labels LABELS] [--shared-images ROOT] \\
        [--variants incremental,global,verify2] [--seeds 0,1,2,3]

Each variant works on a copy of the database: ``incremental`` re-verifies the raw matches as
`reconstruct` does (COLMAP's 4 px) and maps with the shipped retry chain; ``global`` the same with
GLOMAP; ``verifyX`` re-verifies at X px and maps incrementally. Verification and mapping use the
seed, one thread (bit-reproducible). Prints registered images and pose AUC@5/10/20 against the
reference (pipelines/model_agreement.py) per seed. docs/design.md, "Registered is not right",
has the demo and validation tables it made. Never run on the test sets.
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path


def run_variant(database: Path, images: Path, variant: str, seed: int, reference):
    import pycolmap

    from fmrt_sfm.sfm import colmap as C
    from pipelines.mapping_options import score

    tmp = Path(tempfile.mkdtemp(prefix="fmrt-variant-"))
    try:
        db = tmp / "database.db"
        shutil.copy(database, db)
        with pycolmap.Database.open(db) as d:
            names = {im.image_id: im.name for im in d.read_all_images()}
            pairs = [(names[i], names[j]) for i, j in
                     (pycolmap.pair_id_to_image_pair(p) for p in d.read_all_matches()[0])]
            d.clear_two_view_geometries()
        max_error = float(variant[len("verify"):]) if variant.startswith("verify") else 4.0
        C.verify(db, pairs, max_error=max_error, seed=seed)
        mapper = "global" if variant == "global" else "incremental"
        rec = C.largest(C.map_scene(db, images, tmp / "sparse", mapper=mapper, num_threads=1, seed=seed))
        if rec is None:
            return {"registered": 0}
        return score(rec, reference)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--database", type=Path, required=True)
    ap.add_argument("--images", type=Path, required=True)
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--reference", type=Path, help="COLMAP model folder with the reference cameras")
    g.add_argument("--gt-scene", help="a train_multiview scene: its ground-truth (or label) cameras")
    ap.add_argument("--labels", type=Path, default=Path("data/labels/train_multiview"))
    ap.add_argument("--shared-images", type=Path, default=Path("../shared/data/train_multiview"))
    ap.add_argument("--variants", default="incremental,global,verify2")
    ap.add_argument("--seeds", default="0,1,2,3")
    a = ap.parse_args(argv)
    if not a.database.is_file():
        ap.error(f"{a.database}: database not found (run `fmrt-sfm reconstruct` first)")
    if a.gt_scene:
        from pipelines.mapping_options import reference_poses

        reference = reference_poses(a.labels, a.shared_images, a.gt_scene)
    else:
        reference = a.reference
    for v in a.variants.split(","):
        if v not in ("incremental", "global") and not v.startswith("verify"):
            ap.error(f"unknown variant {v!r}: incremental, global or verifyX (X px)")
        rows = [run_variant(a.database, a.images, v, int(s), reference) for s in a.seeds.split(",")]
        cells = [f"{r['registered']}/{r.get('images', '?')} {r.get('auc@5', 0):.1f}/{r.get('auc@10', 0):.1f}/"
                 f"{r.get('auc@20', 0):.1f}" for r in rows]
        print(f"{v:12s} " + " | ".join(cells), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
