"""Safe loading of numpy-pickled data (MegaDepth scene-info files).

MegaDepth scene-info files come in two shapes: a real ``.npz`` (zip of ``.npy`` members, object
members pickled inside) or a plain pickled ``dict`` saved under an ``.npz`` name. Unpickling
arbitrary data runs arbitrary code, so both go through :class:`RestrictedUnpickler`, which only
admits exact (module, name) pairs for numpy arrays, dtypes and scalars plus plain containers (dict, list, tuple, set, str, bytes,
numbers, None — those need no global look-up). Anything else is refused with a clear error.
Numeric ``.npz`` members are read with ``np.load(allow_pickle=False)``.
"""
from __future__ import annotations

import io
import pickle
import zipfile
from pathlib import Path
from typing import Any, Dict

import numpy as np

from .common import DatasetError

# (module, name) pairs a numpy pickle legitimately needs, numpy 1.x and 2.x spellings
_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "slice"), ("builtins", "complex"),
    ("builtins", "bytearray"), ("collections", "OrderedDict"),
    ("_codecs", "encode"),  # bytes pickled with protocol < 3 (py2-compatible numpy pickles)
}
# numpy 2's DType classes (numpy.dtypes.Float64DType, ...), by exact name. Never the whole module:
# protocol 4 resolves dotted names, and numpy.dtypes.__builtins__.get('eval') is one attribute walk
# away from any module.
_ALLOWED |= {("numpy.dtypes", n) for n in (
    "BoolDType", "ByteDType", "BytesDType", "CLongDoubleDType", "Complex128DType", "Complex64DType",
    "DateTime64DType", "Float16DType", "Float32DType", "Float64DType", "Int16DType", "Int32DType", "Int64DType",
    "Int8DType", "IntDType", "LongDType", "LongDoubleDType", "LongLongDType", "ObjectDType", "ShortDType",
    "StrDType", "StringDType", "TimeDelta64DType", "UByteDType", "UInt16DType", "UInt32DType", "UInt64DType",
    "UInt8DType", "UIntDType", "ULongDType", "ULongLongDType", "UShortDType", "VoidDType")}


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that refuses every global except numpy arrays/dtypes/scalars and containers."""

    def __init__(self, file, source: str = "?"):
        super().__init__(file, encoding="latin1")
        self.source = source
        self._reconstructor_ok = False

    def find_class(self, module: str, name: str):
        # exact (module, name) pairs only; a dotted name (protocol 4 attribute walk) is never admitted
        if "." not in name and (module, name) in _ALLOWED:
            return super().find_class(module, name)
        raise DatasetError(
            f"{self.source}: refusing to unpickle {module}.{name}; scene-info files may only contain "
            "numpy arrays and plain containers (dict/list/tuple/str/numbers). The file is not a "
            "MegaDepth scene-info file or was tampered with; regenerate it from the dataset release")


def restricted_loads(data: bytes, source: str = "?") -> Any:
    try:
        return RestrictedUnpickler(io.BytesIO(data), source).load()
    except DatasetError:
        raise
    except Exception as e:  # truncated / corrupt pickle
        raise DatasetError(f"{source}: cannot unpickle ({type(e).__name__}: {e}); the file is corrupt") from e


# A scene-info file far above MegaDepth's own (its largest are a few hundred MB unpacked) is refused
# before anything is read into memory; below it, the memory the members need is checked too.
MAX_SCENE_INFO_BYTES = 4 * 2 ** 30


def _check_size(path: Path, nbytes: int, what: str) -> None:
    from ..memory import check_memory

    if nbytes > MAX_SCENE_INFO_BYTES:
        raise DatasetError(f"{path}: {what} {nbytes / 2 ** 30:.1f} GiB, more than a scene-info file holds (at most "
                           f"{MAX_SCENE_INFO_BYTES / 2 ** 30:.0f} GiB); the file is not a MegaDepth scene-info file")
    try:
        check_memory(2 * nbytes, f"{path}: reading {what} {nbytes / 2 ** 20:.0f} MB",
                     "free memory or use a machine with more")
    except Exception as e:  # UserError → the dataset's error type
        raise DatasetError(str(e)) from None


def _read_npy_member(raw, source: str) -> np.ndarray:
    """One .npy member from bytes or a binary stream (a zip member, read without a copy)."""
    fp = io.BytesIO(raw) if isinstance(raw, (bytes, bytearray)) else raw
    try:
        version = np.lib.format.read_magic(fp)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fp)
        else:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fp)
    except ValueError as e:
        raise DatasetError(f"{source}: not a valid .npy member ({e})") from e
    if dtype.hasobject:
        arr = restricted_loads(fp.read(), source)
        if not isinstance(arr, np.ndarray):
            raise DatasetError(f"{source}: object member did not unpickle to an array")
        return arr
    n = int(np.prod(shape, dtype=np.int64)) if len(shape) else 1
    need = n * dtype.itemsize
    if need < 0 or need > MAX_SCENE_INFO_BYTES:
        raise DatasetError(f"{source}: header claims a {shape} {dtype} array ({need / 2 ** 30:.1f} GiB); not a "
                           f"scene-info member")
    try:
        data = fp.read(need)
    except Exception as e:  # noqa: BLE001 - zip CRC / inflate errors
        raise DatasetError(f"{source}: cannot read the member ({type(e).__name__}: {e}); the file is corrupt") from e
    if len(data) != need:
        raise DatasetError(f"{source}: member holds {len(data)} of the {need} bytes its header says; the file is "
                           f"truncated")
    arr = np.frombuffer(data, dtype=dtype)
    return (arr.reshape(shape[::-1]).T if fortran else arr.reshape(shape)).copy()


def load_npz_or_pickle(path: Path) -> Dict[str, Any]:
    """Load a scene-info file (real .npz or pickled dict) safely into a plain dict."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: scene-info file not found")
    with open(path, "rb") as f:
        magic = f.read(8)
    if magic[:4] == b"PK\x03\x04":  # zip → npz
        out: Dict[str, Any] = {}
        try:
            with zipfile.ZipFile(path) as z:
                members = [i for i in z.infolist() if i.filename.endswith(".npy")]
                _check_size(path, sum(i.file_size for i in members), "members of")
                for info in members:
                    member = info.filename
                    with z.open(info) as stream:
                        arr = _read_npy_member(stream, f"{path}[{member}]")
                    if arr.dtype == object and arr.ndim == 0:
                        arr = arr.item()
                    out[member[:-4]] = arr
        except zipfile.BadZipFile as e:
            raise DatasetError(f"{path}: corrupt .npz archive ({e}); re-download or regenerate it") from e
        return out
    _check_size(path, path.stat().st_size, "a file of")
    raw = path.read_bytes()
    if raw[:6] == b"\x93NUMPY":  # a single .npy holding a pickled dict (np.save of a dict)
        arr = _read_npy_member(raw, str(path))
        obj = arr.item() if arr.dtype == object and arr.ndim == 0 else arr
    elif raw[:1] == b"\x80" or raw[:1] in (b"(", b"}", b"]"):
        obj = restricted_loads(raw, str(path))
    else:
        raise DatasetError(f"{path}: neither an .npz archive nor a pickle; expected a MegaDepth scene-info file")
    if not isinstance(obj, dict):
        raise DatasetError(f"{path}: expected a dict of arrays, got {type(obj).__name__}")
    return obj
