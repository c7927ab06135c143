"""Matcher plugins: FMRT (detector-free), SIFT (classical), DISK+LightGlue (learned, detector-based),
and third-party matchers through the ``fmrt_sfm.matchers`` entry-point group.

>>> from fmrt_sfm.matchers import load_matcher
>>> matcher = load_matcher("sift")                       # or "fmrt", "disk+lightglue", a conf dict
>>> out = matcher({"image0": "a.jpg", "image1": "b.jpg"})  # keypoints0, keypoints1, scores
"""
from .base import BaseMatcher, ConfError
from .registry import (ENTRY_POINT_GROUP, available_confs, available_matchers, get_conf, get_matcher_class,
                       load_matcher, register_matcher)

__all__ = ["BaseMatcher", "ConfError", "ENTRY_POINT_GROUP", "available_confs", "available_matchers", "get_conf",
           "get_matcher_class", "load_matcher", "register_matcher"]
