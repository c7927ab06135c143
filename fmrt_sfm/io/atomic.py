"""Atomic file writes: a file is either the complete new version or untouched (never half-written).

Match files, stage states, logs, poses, pair lists, weights and reports go through
:func:`atomic_path`: the writer fills a temporary file next to the target, which replaces the
target only when the writer finished without an exception.
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Optional, Union

PathLike = Union[str, Path]


@contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is moved onto ``path``, else removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name + ".", suffix=".tmp")
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; outputs are ordinary files
        os.replace(tmp, path)
    except OSError as e:
        if e.filename is None and e.errno is not None:  # a failed flush/close names no file: name the target,
            raise OSError(e.errno, e.strerror, str(path)) from e  # so a full disk is reported where it is
        raise
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_text_atomic(path: PathLike, text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json_atomic(path: PathLike, obj: Any, indent: int = 1, **dump_kw) -> Path:
    """``json.dump(obj, indent=indent, **dump_kw)`` plus a final newline, atomically."""
    return write_text_atomic(path, json.dumps(obj, indent=indent, **dump_kw) + "\n")


def check_writable_file(path: PathLike, what: str = "output file") -> Path:
    """Refuse, before any work, an output file that could not be written: its folder missing and
    not creatable, not writable, or the path a folder. Creates nothing."""
    from ..errors import UserError

    path = Path(path)
    if path.is_dir():
        raise UserError(f"{path}: is a folder; give a file name for the {what}")
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise UserError(f"{path}: cannot write the {what} ({parent} is not a writable folder); choose another path")
    return path


def read_json_or_none(path: PathLike) -> Optional[Any]:
    """The JSON in ``path``, or None when it is missing or unreadable (e.g. a foreign or damaged state file)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None


def file_sha256(path: PathLike, chunk: int = 1 << 20) -> str:
    """sha256 of a file's bytes (weights, label files, inputs in fingerprints)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            h.update(block)
    return h.hexdigest()
