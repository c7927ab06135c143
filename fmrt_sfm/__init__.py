"""fmrt-sfm: FMRT (Feature Matching with Reconciliatory Transformer) for SfM and visual localization."""
import logging

__version__ = "0.1.0"

logger = logging.getLogger("fmrt_sfm")
if not logger.handlers:
    _h = logging.StreamHandler()
    _h.setFormatter(logging.Formatter("[%(asctime)s %(name)s %(levelname)s] %(message)s", "%H:%M:%S"))
    logger.addHandler(_h)
    logger.setLevel(logging.INFO)
    logger.propagate = False

from .config import FMRTConfig, get_config  # noqa: E402
from .model import FMRT  # noqa: E402
from .weights import load_model, save_weights  # noqa: E402
from .api import match_images  # noqa: E402

__all__ = ["FMRT", "FMRTConfig", "get_config", "load_model", "save_weights", "match_images", "logger",
           "__version__"]
