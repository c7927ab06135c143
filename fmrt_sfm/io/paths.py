"""Where the project's real-data folder is: ``$FMRT_SHARED_DATA``, else ``../shared/data`` next to
the repository (a user's clone has neither; the code that reads it says so or skips)."""
from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SHARED_DATA = Path(os.environ.get("FMRT_SHARED_DATA", REPO.parent / "shared" / "data"))
