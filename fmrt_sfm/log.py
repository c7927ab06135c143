"""The package logger and version (the lowest layer: every module may import this one)."""
import logging

__version__ = "0.1.0"

logger = logging.getLogger("fmrt_sfm")
if not logger.handlers:
    _h = logging.StreamHandler()
    _h.setFormatter(logging.Formatter("[%(asctime)s %(name)s %(levelname)s] %(message)s", "%H:%M:%S"))
    logger.addHandler(_h)
    logger.setLevel(logging.INFO)
    logger.propagate = False
