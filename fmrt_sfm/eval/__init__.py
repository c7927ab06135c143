"""Evaluation: reference metrics, the benchmark driver, its report, and the synthetic HPatches-style set.

* :mod:`fmrt_sfm.eval.metrics` — relative pose (LoFTR / SuperGlue), epipolar precision, HPatches
  corner accuracy, MMA: pure numpy / OpenCV;
* :mod:`fmrt_sfm.eval.runner` — :func:`evaluate` runs every matcher on the same pairs, timing each
  pair and its peak memory;
* :mod:`fmrt_sfm.eval.report` — the text table, JSON and PNG;
* :mod:`fmrt_sfm.eval.hpatches_synth` — the fixed-seed warped set made from the eval/ photos.

The command line is ``fmrt-sfm evaluate {pose,homography}`` (fmrt_sfm.commands.evaluate).
"""
from . import metrics  # noqa: F401
from .runner import EvalConfig, MatcherResult, evaluate, summarize  # noqa: F401

__all__ = ["metrics", "EvalConfig", "MatcherResult", "evaluate", "summarize"]
