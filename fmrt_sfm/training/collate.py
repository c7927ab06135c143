"""Batching of training samples (shared by the training loop and the validation batches)."""
from __future__ import annotations

from typing import Any, Dict, List

import torch


def collate(items: List[Dict[str, Any]]) -> Dict[str, Any]:
    """Stack tensors key by key; other values (e.g. ``source``) become lists."""
    out: Dict[str, Any] = {}
    for k in items[0]:
        vals = [it[k] for it in items]
        out[k] = torch.stack(vals) if torch.is_tensor(vals[0]) else vals
    return out
