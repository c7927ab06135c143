"""How much memory a new allocation may take, and the one refusal when work would need more
(used before decoding images, reading HDF5 datasets or scene-info members, and starting workers)."""
from __future__ import annotations

import os
from typing import Optional

from .errors import UserError


def available_memory() -> Optional[int]:
    """Bytes of memory available to a new allocation (Linux MemAvailable; None where unknown)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(need: int, what: str, hint: str) -> None:
    """Refuse work that would need more memory than is available (one line with both figures)."""
    have = available_memory()
    if have is not None and need > 0.8 * have:
        raise UserError(f"{what} needs ≈ {_size(need)} of memory, {_size(have)} are available; {hint}")


def _size(n: float) -> str:
    return f"{n / 2 ** 30:.1f} GiB" if n >= 2 ** 30 else f"{n / 2 ** 20:.0f} MiB"
