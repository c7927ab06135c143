"""Build the bundled demo scene (fmrt_sfm/demo/lund) from ../shared/data/scenes/lund.

Downscales a contiguous run of the Lund street walk (OpenSfM sample data, BSD-2-Clause,
Copyright 2014 Mapillary) to a 640 px longer side and keeps each photo's EXIF block, so that
pycolmap can still infer the camera from the 35 mm-equivalent focal length.

    python tools/make_demo_scene.py [--src ../shared/data/scenes/lund] [--first 1 --last 12]
"""
from __future__ import annotations

import argparse
import shutil
import struct
from pathlib import Path

import cv2

LICENSE = """Lund street walk, frames {first:02d}-{last:02d} of mapillary/OpenSfM data/lund, downscaled to a
{side} px longer side by tools/make_demo_scene.py (EXIF kept).

BSD 2-Clause License. Copyright (c) 2014, Mapillary AB. All rights reserved.
Redistribution and use in source and binary forms, with or without modification, are permitted
provided that the following conditions are met:
1. Redistributions of source code must retain the above copyright notice, this list of
   conditions and the following disclaimer.
2. Redistributions in binary form must reproduce the above copyright notice, this list of
   conditions and the following disclaimer in the documentation and/or other materials provided
   with the distribution.
THIS SOFTWARE IS PROVIDED BY THE COPYRIGHT HOLDERS AND CONTRIBUTORS "AS IS" AND ANY EXPRESS OR
IMPLIED WARRANTIES, INCLUDING, BUT NOT LIMITED TO, THE IMPLIED WARRANTIES OF MERCHANTABILITY AND
FITNESS FOR A PARTICULAR PURPOSE ARE DISCLAIMED. IN NO EVENT SHALL THE COPYRIGHT HOLDER OR
CONTRIBUTORS BE LIABLE FOR ANY DIRECT, INDIRECT, INCIDENTAL, SPECIAL, EXEMPLARY, OR CONSEQUENTIAL
DAMAGES ARISING IN ANY WAY OUT OF THE USE OF THIS SOFTWARE, EVEN IF ADVISED OF THE POSSIBILITY OF
SUCH DAMAGE.
"""


def exif_segment(jpeg: bytes) -> bytes:
    """The raw APP1 'Exif' segment of a JPEG file (b'' if none)."""
    i = 2
    while i + 4 <= len(jpeg) and jpeg[i] == 0xFF:
        marker = jpeg[i + 1]
        (length,) = struct.unpack(">H", jpeg[i + 2:i + 4])
        if marker == 0xE1 and jpeg[i + 4:i + 10] == b"Exif\x00\x00":
            return jpeg[i:i + 2 + length]
        if marker == 0xDA:  # start of scan: no more headers
            break
        i += 2 + length
    return b""


def with_exif(jpeg: bytes, exif: bytes) -> bytes:
    return jpeg[:2] + exif + jpeg[2:] if exif else jpeg


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--src", type=Path, default=Path(__file__).resolve().parents[1].parent / "shared/data/scenes/lund")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "fmrt_sfm/demo/lund")
    ap.add_argument("--first", type=int, default=1)
    ap.add_argument("--last", type=int, default=12)
    ap.add_argument("--side", type=int, default=640)
    ap.add_argument("--quality", type=int, default=88)
    a = ap.parse_args()
    if a.out.exists():
        shutil.rmtree(a.out)
    (a.out / "images").mkdir(parents=True)
    for i in range(a.first, a.last + 1):
        src = a.src / f"{i:02d}.jpg"
        raw = src.read_bytes()
        img = cv2.imread(str(src))
        s = a.side / max(img.shape[:2])
        img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        ok, enc = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, a.quality])
        (a.out / "images" / src.name).write_bytes(with_exif(enc.tobytes(), exif_segment(raw)))
    (a.out / "LICENSE.txt").write_text(LICENSE.format(first=a.first, last=a.last, side=a.side))
    print(f"wrote {a.last - a.first + 1} images to {a.out}")


if __name__ == "__main__":
    main()
