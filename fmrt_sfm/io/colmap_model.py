"""The one checked way to read a COLMAP model folder: its files are walked before pycolmap sees them.

pycolmap trusts the counts in a model's files: an empty or cut ``points3D.bin`` made it allocate
22 GB (a count read from past the end of the file), a file cut by one byte loads as if whole.
:func:`check_model` walks each file of the format pycolmap will read, cheaply (``struct`` over a
read-only memory map, nothing allocated per record):

* binary (``cameras.bin``, ``images.bin``, ``points3D.bin``; ``rigs.bin`` + ``frames.bin``, which
  pycolmap 4 writes): every count (records, parameters by camera model, name lengths, 2D points,
  track lengths, rig sensors, frame data ids) is bounded by the bytes left before it is used, and
  the records must end exactly at the end of the file;
* text (the same names, ``.txt``): every data line has the number of fields its own counts imply,
  ids are in range, a track names existing 2D points; a file COLMAP wrote (its header) must state
  its count (``# Number of points: N``), hold N records and end with a newline; an empty file is
  refused, except ``points3D.txt`` (how a model of known poses is given by hand).

So no count in a file can make the reader allocate more than the file's size implies.
:func:`read_model` checks and then loads with pycolmap, turning every failure into one line that
names the file and what is wrong. pycolmap is imported inside the functions only (this package is
the lowest layer).
"""
from __future__ import annotations

import mmap
import os
import stat
import struct
from pathlib import Path
from typing import Callable, Dict, List, Optional, Tuple, Type, Union

from ..errors import UserError

PathLike = Union[str, Path]
MODEL_FILES = ("cameras", "images", "points3D")
RIG_FILES = ("rigs", "frames")
SENSOR_TYPES = (0, 1)  # COLMAP's SensorType: CAMERA, IMU (INVALID = -1 is never written)
_U32, _U64 = (1 << 32), (1 << 64)
TEXT_HEADERS = {"cameras": "# Camera list with one line of data per camera:",
                "images": "# Image list with two lines of data per image:",
                "points3D": "# 3D point list with one line of data per point:",
                "rigs": "# Rig calib list with one line of data per calib:",
                "frames": "# Frame list with one line of data per frame:"}  # the first line COLMAP writes


class DamagedModelError(UserError):
    """A COLMAP model file is missing, cut short or inconsistent (the message names the file)."""


class _Damaged(Exception):
    """Internal: what is wrong with one file (turned into the caller's error with the file name)."""


_NUM_PARAMS: Optional[Dict[int, int]] = None
_MODEL_IDS: Optional[Dict[str, int]] = None


def camera_model_params() -> Tuple[Dict[int, int], Dict[str, int]]:
    """COLMAP camera model id → number of parameters, and model name → id, from pycolmap itself
    (a pycolmap with new models needs no change here)."""
    global _NUM_PARAMS, _MODEL_IDS
    if _NUM_PARAMS is None:
        import pycolmap

        nums, ids = {}, {}
        for name, m in pycolmap.CameraModelId.__members__.items():
            if int(m) < 0:
                continue
            cam = pycolmap.Camera.create_from_model_id(0, m, 1.0, 1, 1)
            nums[int(m)] = len(cam.params)
            ids[name] = int(m)
        _NUM_PARAMS, _MODEL_IDS = nums, ids
    return _NUM_PARAMS, _MODEL_IDS


def model_format(path: PathLike) -> Optional[str]:
    """"binary" or "text": which files pycolmap reads from ``path`` (all three .bin files, else all
    three .txt files); None when neither set is complete."""
    p = Path(path)
    for fmt, ext in (("binary", ".bin"), ("text", ".txt")):
        if all((p / f"{b}{ext}").exists() for b in MODEL_FILES):
            return fmt
    return None


def model_files(path: PathLike) -> List[Path]:
    """The files of ``path`` that pycolmap reads (empty when there is no complete model)."""
    fmt = model_format(path)
    if fmt is None:
        return []
    ext = ".bin" if fmt == "binary" else ".txt"
    return [Path(path) / f"{b}{ext}" for b in MODEL_FILES + RIG_FILES if (Path(path) / f"{b}{ext}").exists()]


# -- binary --------------------------------------------------------------------------------------
class _Reader:
    """Bounded little-endian reads from a memory map; every read past the end is a _Damaged."""

    def __init__(self, buf, size: int):
        self.buf, self.size, self.o = buf, size, 0

    def need(self, n: int, what: str) -> None:
        if n < 0 or self.o + n > self.size:
            raise _Damaged(f"{what} at byte {self.o} needs {n} bytes, only {self.size - self.o} are left "
                           f"(the file is cut short or a count in it is wrong)")

    def take(self, fmt: str, what: str):
        n = struct.calcsize(fmt)
        self.need(n, what)
        v = struct.unpack_from(fmt, self.buf, self.o)
        self.o += n
        return v

    def skip(self, n: int, what: str) -> None:
        self.need(n, what)
        self.o += n

    def count(self, per_item: int, what: str) -> int:
        """A uint64 record count, at most what the rest of the file can hold."""
        (n,) = self.take("<Q", f"{what} count")
        left = self.size - self.o
        if per_item and n > left // per_item:
            raise _Damaged(f"the header says {n} {what}, but the {left} bytes left hold at most "
                           f"{left // per_item} (the file is cut short or damaged)")
        return n


def _walk_cameras(r: _Reader) -> Dict[str, int]:
    nums, _ = camera_model_params()
    n = r.count(24 + 8 * min(nums.values()), "cameras")
    for i in range(n):
        cid, model, w, h = r.take("<IiQQ", f"camera #{i + 1}")
        if model not in nums:
            raise _Damaged(f"camera {cid} (record #{i + 1}) has the unknown camera model id {model}")
        if not (0 < w < _U32 and 0 < h < _U32):
            raise _Damaged(f"camera {cid} (record #{i + 1}) has the image size {w}×{h}")
        r.skip(8 * nums[model], f"the parameters of camera {cid}")
    return {"cameras": n}


def _walk_images(r: _Reader) -> Dict[str, int]:
    n = r.count(64 + 1 + 8, "images")
    for i in range(n):
        (iid,) = r.take("<I", f"image #{i + 1}")
        r.skip(60, f"the pose and camera of image {iid}")
        end = r.buf.find(b"\0", r.o, r.size)
        if end < 0:
            raise _Damaged(f"the name of image {iid} (record #{i + 1}) has no end (the file is cut short)")
        if end == r.o:
            raise _Damaged(f"image {iid} (record #{i + 1}) has an empty name")
        r.o = end + 1
        (k,) = r.take("<Q", f"the 2D point count of image {iid}")
        if k > (r.size - r.o) // 24:
            raise _Damaged(f"image {iid} (record #{i + 1}) says it has {k} 2D points; the {r.size - r.o} bytes "
                           f"left hold at most {(r.size - r.o) // 24}")
        r.o += 24 * k
    return {"images": n}


def _walk_points(r: _Reader) -> Dict[str, int]:
    n = r.count(43 + 8, "3D points")
    size, buf, o = r.size, r.buf, r.o
    unpack = struct.Struct("<Q").unpack_from
    for i in range(n):  # the hot loop: one bounded read per point
        if o + 51 > size:
            r.o = o
            r.need(51, f"3D point #{i + 1}")
        (length,) = unpack(buf, o + 43)
        o += 51
        if length > (size - o) >> 3:
            raise _Damaged(f"3D point #{i + 1} says its track has {length} elements; the {size - o} bytes left "
                           f"hold at most {(size - o) >> 3}")
        o += length << 3
    r.o = o
    return {"points3D": n}


def _walk_rigs(r: _Reader) -> Dict[str, int]:
    n = r.count(8, "rigs")
    for i in range(n):
        rid, k = r.take("<II", f"rig #{i + 1}")
        if k == 0:
            continue
        if k > (r.size - r.o) // 8:
            raise _Damaged(f"rig {rid} says it has {k} sensors; the bytes left hold at most {(r.size - r.o) // 8}")
        stype, _ = r.take("<iI", f"the reference sensor of rig {rid}")
        if stype not in SENSOR_TYPES:
            raise _Damaged(f"rig {rid} has the unknown sensor type {stype}")
        for j in range(k - 1):
            stype, _, has_pose = r.take("<iIB", f"sensor {j + 2} of rig {rid}")
            if stype not in SENSOR_TYPES or has_pose > 1:
                raise _Damaged(f"sensor {j + 2} of rig {rid} has the sensor type {stype} / pose flag {has_pose}")
            if has_pose:
                r.skip(56, f"the pose of sensor {j + 2} of rig {rid}")
    return {"rigs": n}


def _walk_frames(r: _Reader) -> Dict[str, int]:
    n = r.count(68, "frames")
    for i in range(n):
        fid, _ = r.take("<II", f"frame #{i + 1}")
        r.skip(56, f"the pose of frame {fid}")
        (k,) = r.take("<I", f"the data count of frame {fid}")
        if k > (r.size - r.o) // 16:
            raise _Damaged(f"frame {fid} says it has {k} data ids; the bytes left hold at most {(r.size - r.o) // 16}")
        for j in range(k):
            (stype,) = struct.unpack_from("<i", r.buf, r.o + 16 * j)
            if stype not in SENSOR_TYPES:
                raise _Damaged(f"data id {j + 1} of frame {fid} has the unknown sensor type {stype}")
        r.o += 16 * k
    return {"frames": n}


_BINARY: Dict[str, Callable[[_Reader], Dict[str, int]]] = {
    "cameras": _walk_cameras, "images": _walk_images, "points3D": _walk_points, "rigs": _walk_rigs,
    "frames": _walk_frames}


def _regular(path: Path) -> os.stat_result:
    try:
        st = path.stat()
    except OSError as e:
        raise _Damaged(f"cannot be read ({e.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise _Damaged("is not a regular file")
    return st


def check_binary_file(path: PathLike) -> Dict[str, int]:
    """Walk one COLMAP binary model file (its kind from its name); returns its record count.
    Raises _Damaged (internal) with what is wrong."""
    path = Path(path)
    walk = _BINARY[path.stem]
    size = _regular(path).st_size
    if size < 8:
        raise _Damaged(f"{size} bytes, shorter than the 8-byte record count every model file starts with "
                       f"(an empty or cut-off write)")
    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
        r = _Reader(buf, min(size, len(buf)))
        out = walk(r)
        if r.o != r.size:
            raise _Damaged(f"the records end at byte {r.o} but the file has {r.size} bytes "
                           f"(damaged, or not a COLMAP {path.stem} file)")
    return out


# -- text ----------------------------------------------------------------------------------------
def _data_lines(path: Path):
    """The lines, the header's stated count (or None), whether the file ends with a newline and
    whether it starts with COLMAP's header (which always states the count)."""
    stated = None
    text = path.read_bytes()
    try:
        s = text.decode("utf-8")
    except UnicodeDecodeError as e:
        raise _Damaged(f"not UTF-8 text (byte {e.start})") from None
    lines = s.split("\n")
    ends_nl = s.endswith("\n") or not s
    if ends_nl:
        lines = lines[:-1]
    for ln, line in enumerate(lines, 1):
        if line.startswith("#"):
            low = line[1:].strip().lower()
            if low.startswith("number of ") and ":" in low:
                num = low.split(":", 1)[1].split(",", 1)[0].strip()
                if num.isdigit():
                    stated = int(num)
    # COLMAP's header (which always states the count), or a file cut inside its first line
    first = lines[0] if lines else ""
    whole_first = len(lines) > 1 or ends_nl
    colmap = (first.startswith("#") and "of data per" in first if whole_first else
              bool(first) and TEXT_HEADERS.get(path.stem, "").startswith(first))
    return lines, stated, ends_nl, colmap


def _ints(fields: List[str], what: str, ln: int, lo: int = 0, hi: int = _U32) -> List[int]:
    out = []
    for f in fields:
        try:
            v = int(f)
        except ValueError:
            raise _Damaged(f"line {ln}: {what} {f!r} is not an integer") from None
        if not lo <= v < hi:
            raise _Damaged(f"line {ln}: {what} {v} is out of range")
        out.append(v)
    return out


def _check_text_file(path: Path, points2D: Dict[int, int]) -> Tuple[int, Optional[int]]:
    kind = path.stem
    _regular(path)
    lines, stated, ends_nl, colmap_header = _data_lines(path)
    if not lines and kind != "points3D":  # an empty points3D.txt is how known poses are given by hand
        raise _Damaged("empty (COLMAP writes its header even when there are no records)")
    if colmap_header and stated is None:
        raise _Damaged("COLMAP's header comment is cut short (no '# Number of ...' line)")
    nums, ids = camera_model_params() if kind == "cameras" else ({}, {})
    n = 0
    i = 0
    while i < len(lines):
        line = lines[i].strip()
        ln = i + 1
        i += 1
        if not line or line.startswith("#"):
            continue
        f = line.split()
        n += 1
        if kind == "cameras":
            if len(f) < 4 or f[1] not in ids:
                raise _Damaged(f"line {ln}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...' with a COLMAP model")
            _ints(f[:1], "camera id", ln)
            _ints(f[2:4], "image size", ln, 1)
            if len(f) != 4 + nums[ids[f[1]]]:
                raise _Damaged(f"line {ln}: camera model {f[1]} has {nums[ids[f[1]]]} parameters, the line "
                               f"{len(f) - 4}")
        elif kind == "images":
            if len(f) < 10:
                raise _Damaged(f"line {ln}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'")
            iid = _ints(f[:1], "image id", ln)[0]
            _ints(f[8:9], "camera id", ln)
            if i >= len(lines):
                raise _Damaged(f"line {ln}: image {iid} has no POINTS2D line after it (the file is cut short)")
            pts = lines[i].split()
            i += 1
            if len(pts) % 3:
                raise _Damaged(f"line {ln + 1}: the 2D points of image {iid} have {len(pts)} fields, not X Y "
                               f"POINT3D_ID triples")
            _ints(pts[2::3], "POINT3D_ID", ln + 1, -1, _U64)
            points2D[iid] = len(pts) // 3
        elif kind == "points3D":
            if len(f) < 8 or (len(f) - 8) % 2:
                raise _Damaged(f"line {ln}: expected 'POINT3D_ID X Y Z R G B ERROR' and (IMAGE_ID POINT2D_IDX) pairs")
            _ints(f[:1], "point id", ln, 0, _U64)
            _ints(f[4:7], "colour", ln, 0, 256)
            track = _ints(f[8:], "track entry", ln)
            for iid, idx in zip(track[::2], track[1::2]):
                if points2D and iid in points2D and idx >= points2D[iid]:
                    raise _Damaged(f"line {ln}: the track names 2D point {idx} of image {iid}, which has "
                                   f"{points2D[iid]}")
        elif kind == "rigs":
            if len(f) < 2:
                raise _Damaged(f"line {ln}: expected 'RIG_ID NUM_SENSORS ...'")
            k = _ints(f[1:2], "sensor count", ln)[0]
            need, j = 2 + (2 if k else 0), 4
            for _ in range(max(k - 1, 0)):  # TYPE ID HAS_POSE [QW QX QY QZ TX TY TZ] per other sensor
                step = 10 if j + 2 < len(f) and f[j + 2] == "1" else 3
                need, j = need + step, j + step
                if j > len(f):
                    break
            if len(f) != need:
                raise _Damaged(f"line {ln}: a rig of {k} sensors needs {need} fields, the line has {len(f)}")
        elif kind == "frames":
            if len(f) < 10:
                raise _Damaged(f"line {ln}: expected 'FRAME_ID RIG_ID QW QX QY QZ TX TY TZ NUM_DATA_IDS ...'")
            k = _ints(f[9:10], "data id count", ln)[0]
            if len(f) != 10 + 3 * k:
                raise _Damaged(f"line {ln}: a frame of {k} data ids needs {10 + 3 * k} fields, the line has {len(f)}")
    if stated is not None:
        if n != stated:
            raise _Damaged(f"the header says {stated} records, the file holds {n} (cut short or damaged)")
        if not ends_nl:
            raise _Damaged("the last line has no end (the file is cut short)")
    return n, stated


# -- the checked loader --------------------------------------------------------------------------
def check_model(path: PathLike, error: Type[Exception] = DamagedModelError) -> str:
    """Check the model folder ``path`` file by file (module doc); returns its format ("binary" or
    "text"). Raises ``error`` (a one-line message naming the file and what is wrong)."""
    return model_records(path, error)[0]


def model_records(path: PathLike, error: Type[Exception] = DamagedModelError
                  ) -> Tuple[str, Dict[str, Tuple[int, Optional[int]]]]:
    """:func:`check_model`, also returning per file kind (``cameras``, ``images``, ...) the number
    of records found and the number the file states (the binary header; a text file's header
    comment, None when it has none)."""
    path = Path(path)
    if not path.is_dir():
        raise error(f"{path}: COLMAP model folder not found")
    fmt = model_format(path)
    if fmt is None:
        missing = [f"{b}.bin/.txt" for b in MODEL_FILES
                   if not any((path / f"{b}{e}").exists() for e in (".bin", ".txt"))]
        raise error(f"{path}: no COLMAP model here (missing {', '.join(missing) or 'a complete .bin or .txt set'}); "
                    f"a model folder holds cameras, images and points3D as .bin or .txt")
    ext = ".bin" if fmt == "binary" else ".txt"
    rig = [(path / f"{b}{ext}").exists() for b in RIG_FILES]
    if any(rig) and not all(rig):
        have, lack = (RIG_FILES[0], RIG_FILES[1]) if rig[0] else (RIG_FILES[1], RIG_FILES[0])
        raise error(f"{path / (lack + ext)}: missing, while {have}{ext} is there (COLMAP writes both or neither); "
                    f"the model is incomplete")
    points2D: Dict[int, int] = {}
    records: Dict[str, Tuple[int, Optional[int]]] = {}
    for b in ("cameras", "rigs", "frames", "images", "points3D"):
        f = path / f"{b}{ext}"
        if not f.exists():
            continue
        try:
            if fmt == "binary":
                n = check_binary_file(f)[b]
                records[b] = (n, n)
            else:
                records[b] = _check_text_file(f, points2D)
        except _Damaged as e:
            raise error(f"{f}: damaged COLMAP model file: {e}") from None
        except OSError as e:
            raise error(f"{f}: cannot read the COLMAP model file ({e.strerror or e})") from None
    return fmt, records


_PLY_TYPES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
              "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def ply_vertices(path: PathLike) -> int:
    """The vertex count of a binary PLY point cloud (as pycolmap's ``export_PLY`` writes) after
    checking that its size is exactly header + vertices; raises DamagedModelError."""
    path = Path(path)
    try:
        size = _regular(path).st_size
        with open(path, "rb") as f:
            head = f.read(4096)
        end = head.find(b"end_header\n")
        if not head.startswith(b"ply\n") or end < 0:
            raise _Damaged("no complete PLY header")
        n, stride, binary = None, 0, False
        for line in head[:end].decode("ascii", "replace").splitlines():
            t = line.split()
            if t[:1] == ["format"]:
                binary = len(t) > 1 and t[1].startswith("binary")
            elif t[:2] == ["element", "vertex"] and len(t) == 3 and t[2].isdigit():
                n = int(t[2])
            elif t[:1] == ["element"]:
                raise _Damaged("elements other than vertices")
            elif t[:1] == ["property"] and n is not None:
                if len(t) != 3 or t[1] not in _PLY_TYPES:
                    raise _Damaged(f"unsupported property {line.strip()!r}")
                stride += _PLY_TYPES[t[1]]
        if n is None or not binary:
            raise _Damaged("not a binary PLY point cloud with a vertex count")
        if size != end + len(b"end_header\n") + n * stride:
            raise _Damaged(f"{n} vertices of {stride} bytes need {end + 11 + n * stride} bytes, the file has {size} "
                           f"(cut short or damaged)")
        return n
    except _Damaged as e:
        raise DamagedModelError(f"{path}: damaged PLY file: {e}") from None


def free_bytes(path: PathLike) -> Optional[int]:
    """Free bytes on the file system that holds ``path`` (its nearest existing ancestor), or None."""
    import shutil

    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        return int(shutil.disk_usage(p).free)
    except OSError:
        return None


def read_model(path: PathLike, error: Type[Exception] = DamagedModelError):
    """``pycolmap.Reconstruction`` of the model folder ``path`` after :func:`check_model`; any
    failure is ``error`` with one line naming the folder or file."""
    check_model(path, error)
    import pycolmap

    try:
        return pycolmap.Reconstruction(str(path))
    except MemoryError as e:
        raise error(f"{path}: the COLMAP model does not fit in memory ({e})") from None
    except Exception as e:  # noqa: BLE001 - pycolmap raises ValueError/RuntimeError/IndexError variants
        msg = " ".join(str(e).split())[:300]
        raise error(f"{path}: not a consistent COLMAP model ({type(e).__name__}: {msg})") from None


__all__ = ["DamagedModelError", "check_model", "model_records", "read_model", "model_format", "model_files",
           "camera_model_params", "ply_vertices", "free_bytes"]
