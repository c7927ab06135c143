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


# glibc mallopt parameters (malloc.h) and their defaults
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4
_DEFAULT_TRIM_THRESHOLD, _DEFAULT_MMAP_MAX = 128 * 1024, 65536


def _glibc():
    import ctypes
    import ctypes.util
    import sys

    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt.argtypes, libc.mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
        libc.malloc_trim.argtypes, libc.malloc_trim.restype = [ctypes.c_size_t], ctypes.c_int
        return libc
    except (OSError, AttributeError):
        return None


def tune_cpu_allocator() -> bool:
    """Let glibc keep freed memory for reuse instead of mapping and unmapping every large block.

    glibc serves each allocation above 32 MB with a fresh mmap and returns it on free, so every
    large activation of a forward pass (the 8C̄-channel LPFFN maps: 40–80 MB at 640×480) is
    page-faulted and zeroed again by the kernel: a third to a half of a RecFormer layer's time on
    CPU (docs/design.md, "CPU speed"). This turns mmap off for the heap and raises the trim
    threshold, so the blocks are reused — the same effect as running under jemalloc or tcmalloc,
    which PyTorch's CPU performance guide recommends. The price: the process keeps its peak memory
    while tuned. The CLI tunes for the duration of a command (:func:`cpu_allocator_tuned`; set
    ``FMRT_DEFAULT_MALLOC=1`` to skip); library users may call this themselves and undo it with
    :func:`restore_cpu_allocator`. Returns whether it took effect (False where the C library is
    not glibc, e.g. macOS, Windows, musl).
    """
    import os

    libc = None if os.environ.get("FMRT_DEFAULT_MALLOC") == "1" else _glibc()
    if libc is None:
        return False
    return bool(libc.mallopt(_M_MMAP_MAX, 0)) and bool(libc.mallopt(_M_TRIM_THRESHOLD, 2 ** 31 - 1))


def restore_cpu_allocator() -> None:
    """Undo :func:`tune_cpu_allocator` (glibc's default limits) and hand retained memory back."""
    libc = _glibc()
    if libc is not None:
        libc.mallopt(_M_MMAP_MAX, _DEFAULT_MMAP_MAX)
        libc.mallopt(_M_TRIM_THRESHOLD, _DEFAULT_TRIM_THRESHOLD)
        libc.malloc_trim(0)


def release_free_memory() -> None:
    """Return the allocator's free memory to the OS (glibc malloc_trim), so that the RSS counts
    only memory in use — memory measurements call this first."""
    libc = _glibc()
    if libc is not None:
        libc.malloc_trim(0)


class cpu_allocator_tuned:
    """``with cpu_allocator_tuned():`` — :func:`tune_cpu_allocator` for the body, then restored."""

    def __enter__(self):
        self.active = tune_cpu_allocator()
        return self

    def __exit__(self, *exc):
        if self.active:
            restore_cpu_allocator()
        return False
