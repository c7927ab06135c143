"""argparse types that check a number's range where it is parsed, so a bad option is one line
before any work starts (``argument --min-inliers: expected an integer ≥ 1, got '-1'``)."""
from __future__ import annotations

import argparse
import math
from typing import Callable, Optional


def int_at_least(lo: int) -> Callable[[str], int]:
    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer ≥ {lo}, got {s!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"expected an integer ≥ {lo}, got {s!r}")
        return v
    parse.__name__ = f"integer ≥ {lo}"
    return parse


def threads(s: str) -> int:
    """-1 (all cores) or a positive number of threads."""
    try:
        v = int(s)
    except ValueError:
        v = 0
    if v != -1 and v < 1:
        raise argparse.ArgumentTypeError(f"expected -1 (all cores) or a number of threads ≥ 1, got {s!r}")
    return v


def float_range(lo: Optional[float] = None, hi: Optional[float] = None, lo_open: bool = False
                ) -> Callable[[str], float]:
    """A finite float with lo ≤ v (lo < v with ``lo_open``) and v ≤ hi."""
    want = " and ".join(w for w in ((f"{'>' if lo_open else '≥'} {lo:g}" if lo is not None else ""),
                                    (f"≤ {hi:g}" if hi is not None else "")) if w)

    def parse(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            v = math.nan
        ok = math.isfinite(v) and (lo is None or (v > lo if lo_open else v >= lo)) and (hi is None or v <= hi)
        if not ok:
            raise argparse.ArgumentTypeError(f"expected a number {want}, got {s!r}")
        return v
    parse.__name__ = f"number {want}"
    return parse


positive_int = int_at_least(1)
count = int_at_least(0)
image_side = int_at_least(32)  # fmrt_sfm.image.MIN_IMAGE_SIDE: the smallest side any matcher takes
positive_float = float_range(0.0, lo_open=True)
nonneg_float = float_range(0.0)
fraction = float_range(0.0, 1.0)
