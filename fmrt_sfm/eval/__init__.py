"""Evaluation: metrics (fmrt_sfm.eval.metrics), the benchmark runner and its report."""
from . import metrics  # noqa: F401
