"""Weight files: an fp16 state dict with its config (and training card) stored beside it.

File layout (a torch.save'd dict, loadable with ``weights_only=True``)::

    {"format": "fmrt-sfm-weights/1", "config": {...FMRTConfig...}, "state_dict": {...fp16...},
     "card": {...training card...}}

plus a human-readable ``<file>.json`` sidecar holding the same config and card.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional, Tuple, Union

import torch

from .config import FMRTConfig
from .errors import UserError
from .io.atomic import atomic_path, write_json_atomic
from .model import FMRT

FORMAT = "fmrt-sfm-weights/1"
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
DEFAULT_WEIGHTS = WEIGHTS_DIR / "fmrt_cpu.pt"


class WeightsError(UserError, RuntimeError):
    """A weight file is missing, malformed, or does not fit the requested config."""


def save_weights(model: FMRT, path: Union[str, Path], card: Optional[Dict[str, Any]] = None,
                 half: bool = True) -> Path:
    """Write ``model``'s weights (fp16 floats by default) atomically, with config and card."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sd = {}
    for k, v in model.state_dict().items():
        v = v.detach().cpu()
        sd[k] = v.half() if half and v.is_floating_point() else v.clone()
    blob = {"format": FORMAT, "config": model.config.to_dict(), "state_dict": sd, "card": card or {}}
    with atomic_path(path) as tmp:
        torch.save(blob, tmp)
    write_json_atomic(path.with_suffix(path.suffix + ".json"), {"config": blob["config"], "card": blob["card"]},
                      indent=2, sort_keys=True)
    return path


def read_weights(path: Union[str, Path]) -> Tuple[FMRTConfig, Dict[str, torch.Tensor], Dict[str, Any]]:
    """Return (config, state_dict, card) from a weight file, with clear errors."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"{path}: weights file not found (pass --weights PATH to an FMRT checkpoint)")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - report any unpickling failure the same way
        # one line, and never torch's advice to retry with weights_only=False (that runs code)
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        if "weights_only" in first or "Weights only load failed" in first:
            first = "it holds data a weights file cannot hold, or is not a torch file"
        raise WeightsError(f"{path}: not a readable FMRT weights file ({type(e).__name__}: {first[:160]}); pass a "
                           f"file written by `fmrt-sfm train` or fmrt_sfm.save_weights") from e
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise WeightsError(f"{path}: not an fmrt-sfm weights file (expected format {FORMAT!r})")
    try:
        cfg = FMRTConfig.from_dict(blob["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise WeightsError(f"{path}: stored config is invalid: {e}") from e
    return cfg, blob["state_dict"], blob.get("card", {})


def as_float32(sd: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """A stored (fp16) state dict with its floating tensors back in fp32 for loading."""
    return {k: v.float() if v.is_floating_point() else v for k, v in sd.items()}


def load_model(weights: Union[str, Path, None] = None, config: Optional[FMRTConfig] = None,
               device: Union[str, torch.device] = "cpu") -> FMRT:
    """Build FMRT from a weight file (default: the shipped ``fmrt_cpu.pt``) in eval mode.

    If ``config`` is given it must describe the same architecture as the file's stored config;
    its inference settings (threshold, chunk size, ...) are then used. Never returns random weights.
    """
    path = Path(weights) if weights is not None else DEFAULT_WEIGHTS
    stored, sd, card = read_weights(path)
    if config is not None:
        if config.architecture_dict() != stored.architecture_dict():
            diff = _diff(config.architecture_dict(), stored.architecture_dict())
            raise WeightsError(
                f"{path}: weights are for config {stored.name!r} but config {config.name!r} was requested; "
                f"they differ in {diff}")
        cfg = config
    else:
        cfg = stored
    model = FMRT(cfg)
    sd = as_float32(sd)
    try:
        missing, unexpected = model.load_state_dict(sd, strict=False)
    except RuntimeError as e:  # strict=False still raises on shape mismatches
        raise WeightsError(f"{path}: state dict does not fit config {cfg.name!r} ({str(e)[:400]})") from e
    if missing or unexpected:
        raise WeightsError(f"{path}: state dict does not fit config {cfg.name!r} "
                           f"(missing {sorted(missing)[:4]}, unexpected {sorted(unexpected)[:4]})")
    from .device import resolve_device

    model.weights_path = str(path)
    model.card = card
    return model.to(resolve_device(device) or "cpu").eval()


def _diff(a: Dict[str, Any], b: Dict[str, Any], prefix: str = "") -> list:
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _diff(va, vb, prefix + k + ".")
        elif va != vb:
            out.append(f"{prefix}{k}: {va!r} vs {vb!r}")
    return out[:6]
