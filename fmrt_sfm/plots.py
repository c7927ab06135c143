"""Drawing shared by the pipelines and the benchmarks: match panels (OpenCV only, no matplotlib)."""
from __future__ import annotations

from typing import Any, Dict

import cv2
import numpy as np


def _text(img, s, org, scale=0.45, color=(0, 0, 0), thick=1):
    cv2.putText(img, s, (int(org[0]), int(org[1])), cv2.FONT_HERSHEY_SIMPLEX, scale, color, thick, cv2.LINE_AA)



def match_panel(item: Dict[str, Any], label: str, height: int = 280, max_lines: int = 250,
                seed: int = 0, correct_rule: str = "") -> np.ndarray:
    """Two images side by side, matches as lines (green correct, red wrong), a caption."""
    ims = []
    scales = []
    for i in (0, 1):
        im = np.asarray(item[f"image{i}"])
        if im.ndim == 2:
            im = cv2.cvtColor(im, cv2.COLOR_GRAY2BGR)
        else:
            im = cv2.cvtColor(im, cv2.COLOR_RGB2BGR)
        s = height / im.shape[0]
        ims.append(cv2.resize(im, (max(1, int(round(im.shape[1] * s))), height), interpolation=cv2.INTER_AREA))
        scales.append(s)
    canvas = np.concatenate([ims[0], np.full((height, 6, 3), 255, np.uint8), ims[1]], 1)
    canvas = (canvas * 0.75 + 255 * 0.25).astype(np.uint8)
    off = ims[0].shape[1] + 6
    k0, k1 = np.asarray(item["keypoints0"]), np.asarray(item["keypoints1"])
    ok = np.asarray(item["correct"], bool)
    idx = np.arange(len(k0))
    if len(idx) > max_lines:
        idx = np.sort(np.random.default_rng(seed).choice(idx, max_lines, replace=False))
    for j in idx:
        p = (int(round((k0[j, 0] + 0.5) * scales[0] - 0.5)), int(round((k0[j, 1] + 0.5) * scales[0] - 0.5)))
        q = (int(round((k1[j, 0] + 0.5) * scales[1] - 0.5)) + off, int(round((k1[j, 1] + 0.5) * scales[1] - 0.5)))
        cv2.line(canvas, p, q, (40, 190, 40) if ok[j] else (30, 30, 230), 1, cv2.LINE_AA)
    cap = np.full((36, canvas.shape[1], 3), 255, np.uint8)
    prec = ok.mean() if len(ok) else 0.0
    _text(cap, f"{label}: {len(k0)} matches, {100 * prec:.0f}% correct ({correct_rule})", (4, 14), 0.45, thick=1)
    names = f"{item['name0']}  -  {item['name1']}"
    max_chars = max(10, canvas.shape[1] // 7)
    if len(names) > max_chars:
        names = "..." + names[-(max_chars - 3):]
    _text(cap, names, (4, 30), 0.38, (90, 90, 90))
    return np.concatenate([cap, canvas], 0)
