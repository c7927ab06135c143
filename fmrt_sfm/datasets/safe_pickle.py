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


def _read_npy_member(raw: bytes, source: str) -> np.ndarray:
    fp = io.BytesIO(raw)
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
    fp.seek(0)
    return np.load(fp, allow_pickle=False)


def load_npz_or_pickle(path: Path) -> Dict[str, Any]:
    """Load a scene-info file (real .npz or pickled dict) safely into a plain dict."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: scene-info file not found")
    raw = path.read_bytes()
    if raw[:4] == b"PK\x03\x04":  # zip → npz
        out: Dict[str, Any] = {}
        try:
            with zipfile.ZipFile(path) as z:
                for member in z.namelist():
                    if not member.endswith(".npy"):
                        continue
                    arr = _read_npy_member(z.read(member), f"{path}[{member}]")
                    if arr.dtype == object and arr.ndim == 0:
                        arr = arr.item()
                    out[member[:-4]] = arr
        except zipfile.BadZipFile as e:
            raise DatasetError(f"{path}: corrupt .npz archive ({e}); re-download or regenerate it") from e
        return out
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
