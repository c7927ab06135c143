"""FMRT inference: the one path from two images to matches that every front end calls (the
matcher plugin, the hloc adapter, ``match_images``), and the steps around the network that are
not in the paper: view search (:mod:`.search`), the epipolar-guided second pass (:mod:`.guided`)
and the sub-pixel step (:mod:`.subpixel`). See :mod:`.core` for the order of the steps."""
from .core import (PRECISIONS, FMRTInference, InferenceOptions, bf16_transformers, cpu_has_native_bf16,
                   finalize_matches, match_views, resolve_precision)

__all__ = ["PRECISIONS", "FMRTInference", "InferenceOptions", "bf16_transformers", "cpu_has_native_bf16",
           "finalize_matches", "match_views", "resolve_precision"]
