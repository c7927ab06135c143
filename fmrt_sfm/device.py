"""The one reading of a user's ``--device``: a torch device that exists here, or one clear error."""
from __future__ import annotations

from typing import Optional, Union

import torch

from .errors import UserError


def resolve_device(device: Union[str, torch.device, None]) -> Optional[torch.device]:
    """``None`` stays None (the caller's default, CPU); ``"cpu"``, ``"cuda"``, ``"cuda:1"``, ``"mps"``
    become a torch.device after checking that this build and machine have it."""
    if device is None or device == "":
        return None
    if isinstance(device, torch.device):
        dev = device
    else:
        try:
            dev = torch.device(str(device))
        except (RuntimeError, ValueError):
            raise UserError(f"--device {device}: not a torch device; use cpu, or cuda / cuda:N on a machine "
                            f"with a CUDA build of PyTorch") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            why = "this PyTorch is a CPU build" if torch.version.cuda is None else "no CUDA GPU is visible"
            raise UserError(f"--device {device}: CUDA is not available here ({why}); use --device cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise UserError(f"--device {device}: only {torch.cuda.device_count()} CUDA device(s) here")
    elif dev.type == "mps":
        if not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
            raise UserError(f"--device {device}: Apple MPS is not available here; use --device cpu")
    elif dev.type != "cpu":
        raise UserError(f"--device {device}: fmrt-sfm runs on cpu, cuda or mps, not {dev.type}")
    return dev


# glibc mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4


def tune_cpu_allocator() -> bool:
    """Let glibc keep freed memory for reuse instead of mapping and unmapping every large block.

    glibc serves each allocation above 32 MB with a fresh mmap and returns it on free, so every
    large activation of a forward pass (the 8C̄-channel LPFFN maps: 40–80 MB at 640×480) is
    page-faulted and zeroed again by the kernel: a third to a half of a RecFormer layer's time on
    CPU (docs/design.md, "CPU speed"). This turns mmap off for the heap and raises the trim
    threshold, so the blocks are reused — the same effect as running under jemalloc or tcmalloc,
    which PyTorch's CPU performance guide recommends. The price: the process keeps its peak memory
    until it exits. The CLI calls this once at start (set ``FMRT_DEFAULT_MALLOC=1`` to skip);
    library users may call it themselves. Returns whether it took effect (False where the C
    library is not glibc, e.g. macOS, Windows, musl).
    """
    import ctypes
    import ctypes.util
    import os
    import sys

    if os.environ.get("FMRT_DEFAULT_MALLOC") == "1" or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, 2 ** 31 - 1))
