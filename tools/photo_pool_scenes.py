"""Group the photo pool (../shared/data/photos) into multi-view scenes, in the train_multiview layout.

The pool is "unrelated photos" for the homographic and rendered sources, but its file names say
where each came from, and several sources gave several photos of one place: a drone flight over
Cyprus (10), a Nadar close-range set (12), KITTI street frames 000100–000119 (20), Flickr photos
of Piazza San Marco (10), St Paul's (7), London Bridge (4), the Temple of Baal (4), Berlin
(OpenSfM, 3) and the US Capitol (2). Labelled with `fmrt-sfm datasets label`, they are real
training pairs beside the 14 training scenes of train_multiview (docs/training.md).

Rules (all recorded in each scene's SOURCE.txt):
- scene = the name's prefix before "__", or, for Flickr/YFCC names "<place>_<id>_<id>.jpg", the place;
- photos the homographic/rendered sources hold out for their validation (`split_photos`) are left
  out, so that their validation stays unseen;
- groups already in train_multiview are left out (`freiburg__*` are the frames of
  tum_fr3_freiburg_sequence);
- each photo is decoded with its EXIF orientation applied, downscaled to a longer side ≤ 1024 px
  (INTER_AREA) and written as JPEG q90 without EXIF; filelist.txt gives the source and scale.

    python tools/photo_pool_scenes.py --photos ../shared/data/photos --out data/photo_pool_multiview
    fmrt-sfm datasets label --root data/photo_pool_multiview --out data/labels/photo_pool
"""
from __future__ import annotations

import argparse
import re
import shutil
import sys
from collections import defaultdict
from pathlib import Path
from typing import Dict, List

import cv2

from fmrt_sfm.datasets.folder import split_photos
from fmrt_sfm.image import walk_images

SKIP_GROUPS = {"freiburg": "the same TUM frames as train_multiview/tum_fr3_freiburg_sequence"}
ORIGIN = {
    "berlin": "OpenSfM data/berlin (street photos, BSD-2-Clause, Mapillary)",
    "cyprus": "deep-image-matching example 'cyprus' (drone photos)",
    "kitti": "KITTI odometry frames (CC BY-NC-SA 3.0)",
    "nadar": "deep-image-matching example 'nadar' (close-range frames)",
    "london_bridge": "YFCC100M / Image Matching Challenge photo-tourism photos via SuperGlue/ALIKED assets",
    "piazza_san_marco": "YFCC100M / Image Matching Challenge photo-tourism photos via SuperGlue/ALIKED assets",
    "st_pauls_cathedral": "YFCC100M / Image Matching Challenge photo-tourism photos via SuperGlue/ALIKED assets",
    "united_states_capitol": "YFCC100M / Image Matching Challenge photo-tourism photos via SuperGlue/ALIKED assets",
    "temple_baal": "Temple of Baal photos (deep-image-matching / Flickr)",
}
_FLICKR = re.compile(r"^(?P<place>[a-z_]+?)_\d+_\d+$")


def scene_of(stem: str) -> str:
    if "__" in stem:
        return stem.split("__", 1)[0]
    m = _FLICKR.match(stem)
    return m.group("place") if m else stem


def group_pool(photos: Path) -> Dict[str, List[Path]]:
    _, held_out = split_photos(photos)
    held = {p.name for p in held_out}
    groups: Dict[str, List[Path]] = defaultdict(list)
    names, _ = walk_images(photos, recursive=False)
    for p in (photos / n for n in names):
        if p.name not in held:
            groups[scene_of(p.stem)].append(p)
    return {g: sorted(v) for g, v in sorted(groups.items()) if g not in SKIP_GROUPS and len(v) >= 2}


def write_scene(name: str, files: List[Path], out: Path, max_side: int = 1024) -> None:
    img_dir = out / name / "images"
    if img_dir.exists():  # --overwrite: photos no longer in the group must not stay behind
        shutil.rmtree(img_dir)
    img_dir.mkdir(parents=True)
    rows = []
    for src in files:
        im = cv2.imread(str(src), cv2.IMREAD_COLOR)  # applies EXIF orientation
        if im is None:
            raise SystemExit(f"{src}: cannot decode this photo")
        h, w = im.shape[:2]
        s = min(1.0, max_side / max(h, w))
        if s < 1.0:
            im = cv2.resize(im, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
        stored = src.stem.split("__", 1)[-1] + ".jpg"
        cv2.imwrite(str(img_dir / stored), im, [cv2.IMWRITE_JPEG_QUALITY, 90])
        rows.append(f"{stored}\t{src.name}\tscale={s:.6f}")
    (out / name / "filelist.txt").write_text("\n".join(rows) + "\n")
    (out / name / "SOURCE.txt").write_text(
        f"origin: ../shared/data/photos ({ORIGIN.get(name, 'see ../shared/data/README.md')})\n"
        f"made by: python tools/photo_pool_scenes.py (prefix '{name}', {len(files)} photos; the pool's "
        f"homographic-validation photos left out)\n"
        "licence: as the photo pool's source (research use; do not ship these images)\n"
        f"stored resolution: longer side <= {max_side}, JPEG q90, EXIF orientation applied, no EXIF kept\n"
        "GT: none\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--photos", type=Path, default=Path("../shared/data/photos"))
    ap.add_argument("--out", type=Path, default=Path("data/photo_pool_multiview"))
    ap.add_argument("--overwrite", action="store_true", help="rewrite scenes that exist already")
    args = ap.parse_args(argv)
    groups = group_pool(args.photos)
    for name, files in groups.items():
        if (args.out / name).exists() and not args.overwrite:
            print(f"{name:24s} exists, kept (--overwrite to rewrite)")
            continue
        write_scene(name, files, args.out)
        print(f"{name:24s} {len(files):3d} photos")
    for g, why in SKIP_GROUPS.items():
        print(f"{g:24s} left out: {why}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
