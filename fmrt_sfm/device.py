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
