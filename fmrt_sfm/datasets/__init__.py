"""Dataset formats, readers and checks. See fmrt_sfm.datasets.base for the pair schema and
datasets_spec/README.md for the formats.

``open_dataset(format, root, **opts)`` returns a reader (len, [i], iteration of pair samples);
``check(format, root)`` lists what is missing or malformed in a root.
"""
from .common import DatasetError, Problem
from .registry import READERS, iter_pairs, open_dataset
from .spec import assert_valid, check, check_report, list_formats, load_spec

__all__ = ["DatasetError", "Problem", "READERS", "open_dataset", "iter_pairs", "check", "check_report",
           "assert_valid", "list_formats", "load_spec"]
