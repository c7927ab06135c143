"""fmrt-sfm: FMRT (Feature Matching with Reconciliatory Transformer) for SfM and visual localization."""
import os as _os
import sys as _sys

# COLMAP's logging (glog, inside pycolmap) writes log files into /tmp unless it logs to stderr. The
# tool writes nothing outside --out: glog logs to stderr, warnings and errors only, and the stages
# send its INFO lines into OUT/colmap.log (fmrt_sfm.sfm.colmap.colmap_log). The environment sets
# glog's defaults when pycolmap loads; a pycolmap loaded before fmrt_sfm gets the flags directly.
_os.environ.setdefault("GLOG_logtostderr", "1")
_os.environ.setdefault("GLOG_minloglevel", "1")
if "pycolmap" in _sys.modules:
    _sys.modules["pycolmap"].logging.logtostderr = True
from .log import __version__, logger  # noqa: F401

from .config import FMRTConfig, get_config  # noqa: E402
from .model import FMRT  # noqa: E402
from .weights import load_model, save_weights  # noqa: E402
from .api import match_images  # noqa: E402

__all__ = ["FMRT", "FMRTConfig", "get_config", "load_model", "save_weights", "match_images", "logger",
           "__version__"]
