"""The bundled demo scene (a downscaled run of the Lund street walk, OpenSfM sample data, BSD-2)."""
from __future__ import annotations

from pathlib import Path

DEMO_DIR = Path(__file__).resolve().parents[1] / "demo" / "lund"
DEMO_PAIRS = "sequential:4"
DEMO_CAMERA_MODE = "single"
