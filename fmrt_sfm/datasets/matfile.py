"""Minimal, safe MATLAB MAT-file reader for InLoc's ``.jpg.mat`` cutout files (no SciPy).

Decision (documented in datasets_spec/README.md): SciPy is not a dependency of fmrt-sfm, and the
InLoc files only hold plain numeric arrays (``XYZcut`` H×W×3 double, optional ``RGBcut``), so we
read them ourselves:

* **v5 / v6 / v7** (the "MATLAB 5.0 MAT-file" layout, little- or big-endian, with or without zlib
  compression): numeric, logical and char matrices are decoded; cells, structs, objects and sparse
  matrices are skipped (asking for one by name is an error). Data is column-major and is returned
  with MATLAB's shape, values cast to the MATLAB class (MATLAB stores integer-valued doubles as
  small integer types; ``double`` variables always come back as float64).
* **v7.3** (HDF5 with a 512-byte user block): read with h5py; MATLAB writes arrays with reversed
  axes, so they are transposed back.

Nothing is ever executed or unpickled.
"""
from __future__ import annotations

import struct
import time
import zlib
from pathlib import Path
from typing import Dict, Iterable, Optional, Union

import numpy as np

from .common import DatasetError

_MI = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 9: "f8", 12: "i8", 13: "u8",
       16: "u1", 17: "u2", 18: "u4"}
_MI_MATRIX, _MI_COMPRESSED = 14, 15
_CLASS = {6: "f8", 7: "f4", 8: "i1", 9: "u1", 10: "i2", 11: "u2", 12: "i4", 13: "u4", 14: "i8", 15: "u8"}
_CLASS_NAMES = {1: "cell", 2: "struct", 3: "object", 4: "char", 5: "sparse"}
_H5_CLASS = {"double": "f8", "single": "f4", "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2",
             "int32": "i4", "uint32": "u4", "int64": "i8", "uint64": "u8", "logical": "?"}


class _Reader:
    def __init__(self, buf: bytes, endian: str, source: str):
        self.buf, self.e, self.src = buf, endian, source

    def elements(self, pos: int = 0, end: Optional[int] = None, pad: bool = True):
        """Yield (type, payload bytes) for the data elements in buf[pos:end]."""
        end = len(self.buf) if end is None else end
        while pos + 8 <= end:
            first, second = struct.unpack_from(self.e + "II", self.buf, pos)
            if first >> 16:  # small data element: type and size packed in 4 bytes, data in the next 4
                typ, n = first & 0xFFFF, first >> 16
                if n > 4:
                    raise DatasetError(f"{self.src}: malformed MAT-file (small element of {n} bytes)")
                yield typ, self.buf[pos + 4:pos + 4 + n]
                pos += 8
                continue
            typ, n = first, second
            start = pos + 8
            if start + n > end:
                raise DatasetError(f"{self.src}: truncated MAT-file (element needs {n} bytes, "
                                   f"{end - start} left); re-copy the file")
            yield typ, self.buf[start:start + n]
            pos = start + n
            if pad and typ != _MI_COMPRESSED:
                pos += (-n) % 8

    def numeric(self, typ: int, data: bytes) -> np.ndarray:
        if typ not in _MI:
            raise DatasetError(f"{self.src}: unsupported MAT data type {typ}")
        return np.frombuffer(data, dtype=np.dtype(_MI[typ]).newbyteorder(self.e))

    def matrix(self, payload: bytes):
        """Decode one miMATRIX payload → (name, value or None if unsupported class, class name)."""
        sub = _Reader(payload, self.e, self.src)
        parts = list(sub.elements())
        if not parts:
            return None, None, "empty"
        flags = sub.numeric(*parts[0]).astype(np.uint32)
        cls, complex_ = int(flags[0] & 0xFF), bool(flags[0] & 0x0800)
        logical = bool(flags[0] & 0x0200)
        if cls in (1, 2, 3, 5) or len(parts) < 3:
            name = parts[2][1].decode("latin1") if len(parts) > 2 else None
            return name, None, _CLASS_NAMES.get(cls, str(cls))
        dims = tuple(int(d) for d in sub.numeric(*parts[1]))
        name = parts[2][1].decode("latin1")
        if len(parts) < 4:
            raise DatasetError(f"{self.src}: variable {name!r} has no data")
        real = sub.numeric(*parts[3])
        if cls == 4:  # char
            codes = real.astype(np.uint32).reshape(dims, order="F")
            if codes.ndim == 2 and codes.shape[0] == 1:
                return name, "".join(map(chr, codes[0])), "char"
            return name, np.vectorize(chr)(codes), "char"
        if cls not in _CLASS:
            return name, None, str(cls)
        dt = np.dtype(_CLASS[cls])
        if real.size != int(np.prod(dims)):
            raise DatasetError(f"{self.src}: variable {name!r} has {real.size} values for shape {dims}")
        arr = real.astype(dt).reshape(dims, order="F")
        if complex_:
            imag = sub.numeric(*parts[4]).astype(dt).reshape(dims, order="F")
            arr = arr + 1j * imag
        if logical:
            arr = arr.astype(bool)
        return name, np.ascontiguousarray(arr), "numeric"


def _load_v5(raw: bytes, source: str, want: Optional[set]) -> Dict[str, object]:
    ind = raw[126:128]
    if ind == b"IM":
        e = "<"
    elif ind == b"MI":
        e = ">"
    else:
        raise DatasetError(f"{source}: not a MATLAB v5+ MAT-file (bad endian indicator); "
                           "MATLAB v4 files are not supported, re-save with save(..., '-v7')")
    rd = _Reader(raw, e, source)
    out: Dict[str, object] = {}
    skipped: Dict[str, str] = {}

    def handle(typ, data):
        if typ == _MI_COMPRESSED:
            try:
                inner = zlib.decompress(data)
            except zlib.error as err:
                raise DatasetError(f"{source}: corrupt compressed variable ({err}); re-copy the file") from err
            for t2, d2 in _Reader(inner, e, source).elements():
                handle(t2, d2)
        elif typ == _MI_MATRIX:
            # peek the name cheaply is not possible without decoding flags; decode fully
            name, val, kind = rd.matrix(data)
            if name is None:
                return
            if val is None:
                skipped[name] = kind
            elif want is None or name in want:
                out[name] = val

    for typ, data in rd.elements(128):
        handle(typ, data)
    if want:
        for name in want - set(out):
            if name in skipped:
                raise DatasetError(f"{source}: variable {name!r} is a MATLAB {skipped[name]}, which this reader "
                                   "does not decode; store it as a numeric array")
    return out


def _load_v73(path: Path, want: Optional[set]) -> Dict[str, object]:
    """A v7.3 MAT-file (HDF5) through fmrt_sfm.io.h5's checked readers: no external links,
    external storage, virtual datasets or unknown filters (they would read other files)."""
    from ..io.h5 import H5FormatError

    try:
        return _load_v73_checked(path, want)
    except H5FormatError as e:
        raise DatasetError(str(e)) from None


def _load_v73_checked(path: Path, want: Optional[set]) -> Dict[str, object]:
    import h5py

    from ..io import h5 as h5io

    out: Dict[str, object] = {}
    with h5io.open_file(path) as f:
        for name in list(f.keys()):
            if name.startswith("#") or (want is not None and name not in want):
                continue
            obj = h5io.safe_get(f, name, path)
            if not isinstance(obj, h5py.Dataset):
                continue
            cls = obj.attrs.get("MATLAB_class", b"double")
            cls = cls.decode() if isinstance(cls, bytes) else str(cls)
            data = h5io.read_dataset(obj, path, f"variable {name!r}")
            if data.dtype.names and {"real", "imag"} <= set(data.dtype.names):
                data = data["real"] + 1j * data["imag"]
            data = np.asarray(data).T  # MATLAB writes column-major → reversed axes in HDF5
            if cls == "char":
                codes = data.astype(np.uint32)
                out[name] = "".join(map(chr, codes.ravel(order="F"))) if codes.ndim == 2 and codes.shape[0] == 1 \
                    else np.vectorize(chr)(codes)
            elif cls in _H5_CLASS:
                out[name] = np.ascontiguousarray(data.astype(_H5_CLASS[cls]))
    return out


def loadmat(path: Union[str, Path], variables: Optional[Iterable[str]] = None) -> Dict[str, object]:
    """Read a MAT-file (v5/v6/v7 or v7.3) into {name: ndarray or str}.

    ``variables``: names to read (others are skipped); each one must be present, else a
    :class:`DatasetError` naming the file and the missing variable.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: MAT-file not found")
    want = set(variables) if variables is not None else None
    raw = path.read_bytes()
    if len(raw) < 128:
        raise DatasetError(f"{path}: too short to be a MAT-file ({len(raw)} bytes)")
    is_hdf5 = raw[512:520] == b"\x89HDF\r\n\x1a\n" or raw[:8] == b"\x89HDF\r\n\x1a\n"
    out = _load_v73(path, want) if is_hdf5 else _load_v5(raw, str(path), want)
    if want:
        missing = sorted(want - set(out))
        if missing:
            raise DatasetError(f"{path}: MAT-file has no variable {missing[0]!r} "
                               f"(found: {sorted(out) or 'none'})")
    return out


# -- writing (MATLAB Level 5 MAT-file) ---------------------------------------------------------
_MI_INT8, _MI_INT32, _MI_UINT32, _MI_SINGLE, _MI_DOUBLE, _MI_MATRIX, _MI_COMPRESSED = 1, 5, 6, 7, 9, 14, 15
_MX_CLASS = {np.dtype(np.float64): (6, _MI_DOUBLE), np.dtype(np.float32): (7, _MI_SINGLE)}


def _element(typ: int, payload: bytes) -> bytes:
    return struct.pack("<II", typ, len(payload)) + payload + b"\0" * ((-len(payload)) % 8)


def write_mat(path: Path, variables: Dict[str, np.ndarray], compress: bool = True) -> None:
    """Write float64/float32 arrays as a MATLAB Level 5 MAT-file (little-endian).

    Layout: 128-byte header (116 bytes of text, 8 bytes subsystem offset, version 0x0100, endian
    indicator "IM"), then per variable one miMATRIX element — array flags (miUINT32: class,
    nzmax), dimensions (miINT32), name (miINT8), real part (miDOUBLE or miSINGLE, column-major),
    each sub-element padded to 8 bytes — wrapped in a zlib miCOMPRESSED element if ``compress``.
    """
    path = Path(path)
    header = f"MATLAB 5.0 MAT-file, Platform: fmrt-sfm, Created on: {time.strftime('%a %b %d %H:%M:%S %Y')}"
    out = [header.encode("ascii")[:116].ljust(116, b" "), b"\0" * 8, struct.pack("<H", 0x0100), b"IM"]
    for name, arr in variables.items():
        arr = np.asarray(arr)
        if arr.dtype not in _MX_CLASS:
            raise ValueError(f"{path}: variable {name!r}: only float64/float32 arrays are written, got {arr.dtype}")
        if not name.isidentifier() or len(name) > 63:
            raise ValueError(f"{path}: {name!r} is not a valid MATLAB variable name")
        cls, mi = _MX_CLASS[arr.dtype]
        dims = arr.shape if arr.ndim >= 2 else (1, arr.size)
        body = (_element(_MI_UINT32, struct.pack("<II", cls, 0))
                + _element(_MI_INT32, struct.pack(f"<{len(dims)}i", *dims))
                + _element(_MI_INT8, name.encode("ascii"))
                + _element(mi, np.asarray(arr, arr.dtype.newbyteorder("<")).tobytes(order="F")))
        mat = struct.pack("<II", _MI_MATRIX, len(body)) + body
        if compress:
            z = zlib.compress(mat, 1)  # level 1: 4× faster than 6, within 2 % of its size on XYZcut
            out.append(struct.pack("<II", _MI_COMPRESSED, len(z)) + z)
        else:
            out.append(mat)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"".join(out))
