"""The project's real-data folder (the one holding ``eval/``, ``photos/``, ``train_multiview/``).

The library assumes no location for it: a command takes it from its ``--data DIR`` option (or a
more specific one such as ``--images``), else from the ``FMRT_SHARED_DATA`` environment variable.
A user's clone has neither, and every command that can do without the data does (the demo, the
default test suite); one that needs it says, in one line, how to give it. The test suite and the
recipes in pipelines/ may default to a data folder beside the clone; the library does not.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Union

from ..errors import UserError

REPO = Path(__file__).resolve().parents[2]
DATA_ENV = "FMRT_SHARED_DATA"
HOW = f"pass --data DIR or set {DATA_ENV}"


def data_dir(option: Union[str, Path, None] = None) -> Optional[Path]:
    """``option`` (a command's ``--data``), else ``$FMRT_SHARED_DATA``, else None."""
    if option is not None and str(option):
        return Path(option)
    env = os.environ.get(DATA_ENV)
    return Path(env) if env else None


def require_data_dir(option: Union[str, Path, None] = None, what: str = "this command") -> Path:
    """:func:`data_dir`, or one clear :class:`UserError` when it is not given or not a folder."""
    d = data_dir(option)
    if d is None:
        raise UserError(f"{what} needs the shared data folder: {HOW}")
    if not d.is_dir():
        raise UserError(f"{d}: shared data folder not found ({HOW} pointing at the folder holding eval/, photos/)")
    return d
