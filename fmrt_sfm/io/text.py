"""Reading the text files users hand over (pairs, poses, query lists, intrinsics, configs):
bounded in size, UTF-8 with an optional byte-order mark (editors on Windows write one; it would
otherwise become part of the first name), one clear error naming the file otherwise."""
from __future__ import annotations

import os
from pathlib import Path
from typing import List, Union

from ..errors import UserError

# far above any real pairs / poses / query list (44,850 pairs of 300 images are ~2 MB)
MAX_TEXT_BYTES = 512 * 2 ** 20


class TextFileError(UserError, ValueError):
    """A text input that cannot be read as UTF-8 text within the size bound."""


def read_text(path: Union[str, Path], what: str = "text file", max_bytes: int = MAX_TEXT_BYTES) -> str:
    """The file's text: UTF-8, a leading byte-order mark dropped, at most ``max_bytes`` bytes."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size > max_bytes:
                raise TextFileError(f"{path}: {size / 2 ** 20:.0f} MB is too large for a {what} "
                                    f"(at most {max_bytes / 2 ** 20:.0f} MB); check that this is the right file")
            data = f.read(max_bytes + 1)
    except FileNotFoundError:
        raise TextFileError(f"{path}: {what} not found") from None
    except IsADirectoryError:
        raise TextFileError(f"{path}: is a folder, expected a {what}") from None
    except OSError as e:
        raise TextFileError(f"{path}: cannot read the {what} ({e.strerror})") from None
    if len(data) > max_bytes:
        raise TextFileError(f"{path}: larger than {max_bytes / 2 ** 20:.0f} MB, too large for a {what}")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise TextFileError(f"{path}: not a UTF-8 {what} (byte {e.start}: {e.reason}); save it as UTF-8 "
                            f"text") from None


def read_lines(path: Union[str, Path], what: str = "text file", max_bytes: int = MAX_TEXT_BYTES) -> List[str]:
    return read_text(path, what, max_bytes).splitlines()
