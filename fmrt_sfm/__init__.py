"""fmrt-sfm: FMRT (Feature Matching with Reconciliatory Transformer) for SfM and visual localization."""
from .log import __version__, logger  # noqa: F401

from .config import FMRTConfig, get_config  # noqa: E402
from .model import FMRT  # noqa: E402
from .weights import load_model, save_weights  # noqa: E402
from .api import match_images  # noqa: E402

__all__ = ["FMRT", "FMRTConfig", "get_config", "load_model", "save_weights", "match_images", "logger",
           "__version__"]
