"""hloc-layout HDF5 files: ``features.h5`` and ``matches.h5``, readable by hloc unchanged.

features.h5
    One group per image, named by its path relative to the image root (POSIX, so ``a/b.jpg``
    makes nested groups ``a`` → ``b.jpg``). Datasets: ``keypoints`` (N×2 float32, hloc's
    pixel-centre convention: the centre of the top-left pixel is (0, 0); COLMAP's is (0.5, 0.5),
    so add 0.5 when writing a COLMAP database), optional ``scores`` (N), optional
    ``descriptors`` (D×N, hloc's layout), ``image_size`` (W, H).
matches.h5
    One group per pair at :func:`pair_key` (``name0`` and ``name1`` with "/" replaced by "-",
    joined by "/": two group levels). Datasets ``matches0`` (N0 int32: index into image 1's
    keypoints, −1 = unmatched; int32 because int16 caps at 32767 keypoints) and
    ``matching_scores0`` (N0 float32). The group's attributes ``name0``/``name1`` keep the
    unescaped names.

Both files carry the root attribute ``fmrt_sfm_format`` (:data:`FORMAT_VERSION`). Readers accept
files without it (hloc's own), hloc's legacy "_"-joined pair keys and the reversed pair order.
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, Iterable, List, Mapping, Optional, Tuple, Union

import h5py
import numpy as np
from h5py import h5d, h5z

from ..errors import UserError

FORMAT_VERSION = "fmrt-sfm-h5/1"
FORMAT_ATTR = "fmrt_sfm_format"
KEYPOINT_CONVENTION = "pixel-centre: the centre of the top-left pixel is (0, 0)"
# how far (pixels) a keypoint may lie outside its image: sub-pixel refinement at a reduced size,
# scaled back, moves a border keypoint by a pixel or two; features of another image lie further out
KEYPOINT_MARGIN = 8.0

PathLike = Union[str, Path]


class H5FormatError(UserError, ValueError):
    """A features/matches file lacks an entry or does not follow the layout."""


# -- keys --------------------------------------------------------------------------------------
def pair_key(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's ``names_to_pair``: the one place pair keys are made."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def legacy_pair_key(name0: str, name1: str) -> str:
    """hloc's ``names_to_pair_old`` (flat, "_"-joined) — read-only support."""
    return pair_key(name0, name1, separator="_")


def check_name(name: str) -> str:
    """Image names are relative POSIX paths: no leading '/', no '.'/'..' parts, no backslashes."""
    parts = name.split("/")
    if not name or name.startswith("/") or "\\" in name or any(p in ("", ".", "..") for p in parts):
        raise H5FormatError(f"invalid image name {name!r}: use a path relative to the image root with '/' separators")
    return name


# -- writing -----------------------------------------------------------------------------------
def _stamp(f: h5py.File, kind: str) -> None:
    f.attrs[FORMAT_ATTR] = FORMAT_VERSION
    f.attrs["kind"] = kind
    if kind == "features":
        f.attrs["keypoint_convention"] = KEYPOINT_CONVENTION


def write_image_features(f: h5py.File, name: str, keypoints: np.ndarray, image_size: Iterable[int],
                         scores: Optional[np.ndarray] = None, descriptors: Optional[np.ndarray] = None,
                         **extra: np.ndarray) -> None:
    """Write one image's group into an open features file (``descriptors`` given N×D, stored D×N)."""
    check_name(name)
    if name in f:
        del f[name]
    kp = np.asarray(keypoints, np.float32).reshape(-1, 2)
    g = f.create_group(name)
    g.create_dataset("keypoints", data=kp)
    g.create_dataset("image_size", data=np.asarray(list(image_size), np.int64).reshape(2))
    if scores is not None:
        g.create_dataset("scores", data=np.asarray(scores, np.float32).reshape(-1))
    if descriptors is not None:
        d = np.asarray(descriptors)
        if d.ndim != 2 or d.shape[0] != len(kp):
            raise ValueError(f"descriptors of {name} must be N×D with N = {len(kp)}, got {d.shape}")
        g.create_dataset("descriptors", data=np.ascontiguousarray(d.T.astype(np.float32)))
    for k, v in extra.items():
        g.create_dataset(k, data=np.asarray(v))


def write_pair_matches(f: h5py.File, name0: str, name1: str, matches0: np.ndarray,
                       matching_scores0: np.ndarray) -> str:
    """Write one pair's group into an open matches file; returns its key."""
    key = pair_key(check_name(name0), check_name(name1))
    if key in f:
        g = f[key]
        old = (g.attrs.get("name0"), g.attrs.get("name1"))
        if old != (name0, name1):
            raise H5FormatError(f"{f.filename}: pair keys collide: ({name0}, {name1}) and {old} both map to "
                                f"{key!r} (hloc replaces '/' by '-' in names); rename one of the images")
        del f[key]
    m = np.asarray(matches0)
    if m.size and (m.max() > np.iinfo(np.int32).max):
        raise ValueError("match index exceeds int32")
    g = f.create_group(key)
    g.create_dataset("matches0", data=m.astype(np.int32).reshape(-1))
    g.create_dataset("matching_scores0", data=np.asarray(matching_scores0, np.float32).reshape(-1))
    g.attrs["name0"] = name0
    g.attrs["name1"] = name1
    return key


def write_features(path: PathLike, features: Mapping[str, Mapping[str, np.ndarray]]) -> Path:
    """Write a whole features.h5 (``{name: {keypoints, image_size, [scores], [descriptors N×D]}}``)."""
    path = Path(path)
    with h5py.File(path, "w", track_order=True) as f:
        _stamp(f, "features")
        for name, d in features.items():
            d = dict(d)
            write_image_features(f, name, d.pop("keypoints"), d.pop("image_size"), d.pop("scores", None),
                                 d.pop("descriptors", None), **d)
    return path


def write_matches(path: PathLike, matches: Mapping[Tuple[str, str], Tuple[np.ndarray, np.ndarray]]) -> Path:
    """Write a whole matches.h5 (``{(name0, name1): (matches0, matching_scores0)}``)."""
    path = Path(path)
    with h5py.File(path, "w", track_order=True) as f:
        _stamp(f, "matches")
        for (n0, n1), (m, s) in matches.items():
            write_pair_matches(f, n0, n1, m, s)
    return path


# -- reading -----------------------------------------------------------------------------------
# Every file read here is untrusted: match files are passed between people and tools. The readers
# open objects one link at a time and check each dataset's storage before anything is read, so
# that nothing makes HDF5 read another file or load code: external links are refused (soft links
# are followed inside the file), and so are datasets kept in external files, virtual datasets and
# filters that h5py/hloc do not write (an unknown filter id makes HDF5 look for a plugin library).
ALLOWED_FILTERS = {h5z.FILTER_DEFLATE: "gzip", h5z.FILTER_SHUFFLE: "shuffle", h5z.FILTER_FLETCHER32: "fletcher32",
                   h5z.FILTER_LZF: "lzf"}
MAX_SOFT_LINKS = 16  # nested soft links followed at most (HDF5's own limit); a loop ends here
LARGE_DATASET = 2 ** 28  # bytes: a dataset above this is checked against the available memory first
_H5_ERRORS = (OSError, KeyError, ValueError, TypeError, RuntimeError)
NOT_THESE_FEATURES = "the matches are not of these features (match the images again, into one folder)"


class H5UnsafeError(H5FormatError):
    """A features/matches file that would make HDF5 read another file or load a plugin."""


def open_file(path: PathLike) -> h5py.File:
    """An HDF5 file opened for reading as one local file; one clear error when it is not one."""
    path = Path(path)
    if not path.is_file():
        raise H5FormatError(f"{path}: file not found")
    try:  # sec2: one local file, whatever driver the file or the environment names
        return h5py.File(path, "r", driver="sec2")
    except OSError as e:
        raise H5FormatError(f"{path}: not a readable HDF5 file ({e}); re-run the stage that writes it") from e


def format_version(path: PathLike) -> Optional[str]:
    """The ``fmrt_sfm_format`` attribute (None for files written by hloc itself)."""
    with open_file(path) as f:
        try:
            v = f.attrs.get(FORMAT_ATTR)
        except _H5_ERRORS as e:
            raise H5FormatError(f"{path}: attribute {FORMAT_ATTR!r} cannot be read ({e})") from e
    v = v.decode(errors="replace") if isinstance(v, bytes) else v
    return v if isinstance(v, str) else None


def check_dataset(d: h5py.Dataset, path: PathLike) -> h5py.Dataset:
    """``d`` if its data lives in this file, stored as h5py/hloc store it; else one clear error."""
    try:
        dcpl = d.id.get_create_plist()
        layout = dcpl.get_layout()
        external = [dcpl.get_external(i)[0] for i in range(dcpl.get_external_count())]
        filters = [dcpl.get_filter(i) for i in range(dcpl.get_nfilters())]
    except _H5_ERRORS as e:
        raise H5FormatError(f"{path}: dataset {d.name!r}: its storage cannot be read ({e}); "
                            f"re-run the stage that writes it") from e
    if layout == h5d.VIRTUAL:
        raise H5UnsafeError(f"{path}: dataset {d.name!r} is a virtual dataset (its data is read from other files); "
                            f"refused: a features/matches file must hold its own data")
    if external:
        name = external[0].decode(errors="replace") if isinstance(external[0], bytes) else external[0]
        raise H5UnsafeError(f"{path}: dataset {d.name!r} keeps its data in the external file {name!r}; "
                            f"refused: a features/matches file must hold its own data")
    for code, _flags, _values, fname in filters:
        if code not in ALLOWED_FILTERS:
            fname = fname.decode(errors="replace") if isinstance(fname, bytes) else str(fname)
            raise H5UnsafeError(f"{path}: dataset {d.name!r} uses HDF5 filter {code} ({fname!r}); refused: only "
                                f"{', '.join(ALLOWED_FILTERS.values())} are read (what h5py and hloc write)")
    return d


def safe_get(g: h5py.Group, name: str, path: PathLike, _hops: int = 0):
    """The object at ``name`` ('/'-separated, below ``g``; absolute when it starts with '/'), or
    None when there is none. Follows one link at a time: an external link is refused, a soft link
    is followed inside the file, and a dataset is returned only once :func:`check_dataset` passed."""
    if _hops > MAX_SOFT_LINKS:
        raise H5FormatError(f"{path}: {name!r}: more than {MAX_SOFT_LINKS} nested soft links (a loop?); "
                            f"the file does not follow hloc's layout")
    cur = g.file if name.startswith("/") else g
    for part in name.split("/"):
        if part in ("", "."):
            continue
        if not isinstance(cur, h5py.Group):
            return None
        try:
            link = cur.get(part, getlink=True)
        except _H5_ERRORS:  # absent, damaged, or a user-defined link type: never followed
            return None
        where = f"{cur.name.rstrip('/')}/{part}"
        if isinstance(link, h5py.ExternalLink):
            raise H5UnsafeError(f"{path}: {where!r} is an external link to {link.path!r} in {link.filename!r}; "
                                f"refused: a features/matches file must hold its own data")
        if isinstance(link, h5py.SoftLink):
            cur = safe_get(cur, link.path, path, _hops + 1)
        elif isinstance(link, h5py.HardLink):
            try:
                cur = cur.get(part)
            except _H5_ERRORS:
                return None
        else:
            return None
        if cur is None:
            return None
        if isinstance(cur, h5py.Dataset):
            check_dataset(cur, path)
    return cur


def _group(f: h5py.Group, name: str, path: Optional[PathLike] = None) -> Optional[h5py.Group]:
    g = safe_get(f, name, f.file.filename if path is None else path)
    return g if isinstance(g, h5py.Group) else None


def _dataset(g: h5py.Group, key: str, path: PathLike) -> Optional[h5py.Dataset]:
    d = safe_get(g, key, path)
    return d if isinstance(d, h5py.Dataset) else None


def read_dataset(d: h5py.Dataset, path: PathLike, what: str) -> np.ndarray:
    """The whole dataset (already checked), after its size was checked against the memory."""
    try:
        nbytes = int(np.prod(d.shape, dtype=np.float64) * d.dtype.itemsize) if d.shape is not None else 0
    except _H5_ERRORS as e:
        raise H5FormatError(f"{path}: {what}: dataset {d.name!r} cannot be read ({e})") from e
    if nbytes > LARGE_DATASET:
        from ..memory import check_memory

        check_memory(nbytes, f"{path}: {what}: dataset {d.name!r} ({d.dtype} {d.shape})",
                     "the file is damaged or not a features/matches file")
    try:
        return np.asarray(d[()])
    except _H5_ERRORS as e:
        raise H5FormatError(f"{path}: {what}: {d.name!r} cannot be read ({e}); re-run the stage that writes it") from e


def _array(g: h5py.Group, key: str, path: PathLike, what: str, ndim: int, cols: Optional[int] = None,
           length: Optional[int] = None, integer: bool = False, length_of: str = "",
           mismatch: str = "the file does not follow hloc's layout") -> np.ndarray:
    """A dataset of the layout's shape and kind, read; one clear error otherwise. The shape and
    kind are checked before the data is read."""
    d = _dataset(g, key, path)
    if d is None:
        raise H5FormatError(f"{path}: {what} has no {key!r} dataset")
    try:
        shape, dt = d.shape, d.dtype
    except _H5_ERRORS as e:
        raise H5FormatError(f"{path}: {what}: {key!r} cannot be read ({e})") from e
    shape = () if shape is None else tuple(shape)
    ok = len(shape) == ndim and dt.kind in ("iu" if integer else "iuf") and dt.fields is None
    if ok and cols is not None:
        ok = shape[1] == cols
    if ok and length is not None and shape[0] != length:
        raise H5FormatError(f"{path}: {what}: {key!r} has {shape[0]} entries, expected {length}"
                            f"{' (' + length_of + ')' if length_of else ''}; {mismatch}")
    if ok:
        a = read_dataset(d, path, what)
        ok = a.dtype.kind != "f" or bool(np.all(np.isfinite(a)))
    if not ok:
        want = f"{ndim}-D {'integer' if integer else 'numeric'}" + (f" ×{cols}" if cols else "") + \
            (f" of length {length}" if length is not None else "")
        raise H5FormatError(f"{path}: {what}: {key!r} is {dt} with shape {shape}, expected {want} (finite); "
                            f"the file does not follow hloc's layout")
    return a


def read_features(path: PathLike, name: str) -> Dict[str, np.ndarray]:
    """One image's datasets: ``keypoints`` N×2, ``image_size``, and when present ``scores``
    (also hloc's ``score``) and ``descriptors`` (returned N×D). Other numeric datasets of the
    group are returned as stored; others are left unread."""
    with open_file(path) as f:
        g = _group(f, name, path)
        if g is None or _dataset(g, "keypoints", path) is None:
            raise H5FormatError(f"{path}: no features for image {name!r}")
        what = f"image {name!r}"
        kp = _array(g, "keypoints", path, what, 2, cols=2)
        out = {"keypoints": kp}
        try:
            keys = list(g.keys())
        except _H5_ERRORS as e:
            raise H5FormatError(f"{path}: {what}: its datasets cannot be listed ({e})") from e
        for k in keys:
            if k == "keypoints" or "/" in k:
                continue
            d = _dataset(g, k, path)
            if d is None:
                continue
            if k in ("scores", "score"):
                out[k] = _array(g, k, path, what, 1, length=len(kp), length_of="one per keypoint")
            elif k == "descriptors":
                dsc = _array(g, k, path, what, 2)
                if dsc.shape[1] != len(kp):
                    raise H5FormatError(f"{path}: {what}: descriptors are {dsc.shape}, expected D×{len(kp)} "
                                        f"(hloc's layout)")
                out[k] = dsc
            elif k == "image_size":
                out[k] = _array(g, k, path, what, 1, length=2)
            elif d.shape is not None and d.dtype.kind in "biuf" and d.dtype.fields is None:
                out[k] = read_dataset(d, path, what)
    if "score" in out and "scores" not in out:
        out["scores"] = out.pop("score")
    if "descriptors" in out:
        out["descriptors"] = np.ascontiguousarray(out["descriptors"].T)
    return out


def read_keypoints(path: PathLike, name: str) -> np.ndarray:
    with open_file(path) as f:
        g = _group(f, name, path)
        if g is None or _dataset(g, "keypoints", path) is None:
            raise H5FormatError(f"{path}: no keypoints for image {name!r}")
        return _array(g, "keypoints", path, f"image {name!r}", 2, cols=2)


def check_keypoints(keypoints: np.ndarray, width: int, height: int, path: PathLike, name: str,
                    margin: float = KEYPOINT_MARGIN) -> np.ndarray:
    """``keypoints`` (N×2, hloc's convention) if all lie in the ``width``×``height`` image, give or
    take ``margin`` pixels; else one clear error naming the file and the image."""
    kp = np.asarray(keypoints, np.float64).reshape(-1, 2)
    lo, hi = -0.5 - margin, np.array([width, height], np.float64) - 0.5 + margin
    bad = ~(np.isfinite(kp).all(1) & (kp >= lo).all(1) & (kp <= hi).all(1))
    if bad.any():
        i = int(np.argmax(bad))
        raise H5FormatError(f"{path}: image {name!r}: keypoint {i} at ({kp[i, 0]:.6g}, {kp[i, 1]:.6g}) lies outside "
                            f"the image, {width}×{height} ({int(bad.sum())} of {len(kp)} do); these are not the "
                            f"image's features (match the images again)")
    return keypoints


def feature_images(path: PathLike) -> List[str]:
    """Names of all images in a features file (groups holding ``keypoints``), in key order."""
    names: List[str] = []
    with open_file(path) as f:
        def visit(n, obj):  # visits hard-linked objects only: soft and external links are not followed
            if isinstance(obj, h5py.Group) and _dataset(obj, "keypoints", path) is not None:
                names.append(n)
        _visit(f, visit, path)
    return names


def _visit(f: h5py.File, fn, path: PathLike) -> None:
    try:
        f.visititems(fn)
    except H5FormatError:
        raise
    except _H5_ERRORS as e:
        raise H5FormatError(f"{path}: the file's groups cannot be listed ({e}); re-run the stage that writes it") from e


def _pair_group(hfile: h5py.File, name0: str, name1: str, path: PathLike) -> Tuple[str, bool, h5py.Group]:
    for key, rev in ((pair_key(name0, name1), False), (pair_key(name1, name0), True),
                     (legacy_pair_key(name0, name1), False), (legacy_pair_key(name1, name0), True)):
        g = _group(hfile, key, path)
        if g is not None and _dataset(g, "matches0", path) is not None:
            return key, rev, g
    raise H5FormatError(f"{path}: no matches for pair ({name0}, {name1}) "
                        f"(tried {pair_key(name0, name1)!r}, its reverse and the legacy '_' keys)")


def find_pair(hfile: h5py.File, name0: str, name1: str) -> Tuple[str, bool]:
    """(key, reversed) of the pair in an open matches file, probing as hloc's ``find_pair`` does:
    new key, reversed new key, legacy key, reversed legacy key."""
    key, rev, _ = _pair_group(hfile, name0, name1, hfile.filename)
    return key, rev


def read_matches(path: PathLike, name0: str, name1: str, n0: Optional[int] = None,
                 n1: Optional[int] = None) -> Tuple[np.ndarray, np.ndarray]:
    """(M×2 int index pairs into image 0 / image 1 keypoints, M scores), whatever the stored order.

    ``n0``/``n1``: the keypoint counts of image 0 / image 1. When given, matches that do not fit
    them are refused (matches0 holds one entry per keypoint of its first image and indices below
    the other's count), so the indices can be used on the keypoints as they are."""
    with open_file(path) as f:
        key, rev, g = _pair_group(f, name0, name1, path)
        what = f"pair {key!r}"
        first, other = (name1, name0) if rev else (name0, name1)  # the stored order
        n_first, n_other = (n1, n0) if rev else (n0, n1)
        m0 = _array(g, "matches0", path, what, 1, integer=True, length=n_first,
                    length_of=f"one per keypoint of {first!r}", mismatch=NOT_THESE_FEATURES)
        if _dataset(g, "matching_scores0", path) is not None:
            s0 = _array(g, "matching_scores0", path, what, 1, length=len(m0), length_of="one per entry of matches0")
        else:
            s0 = np.ones(len(m0), np.float32)
    if m0.size and m0.dtype.kind == "u" and m0.max() > np.iinfo(np.int64).max:
        raise H5FormatError(f"{path}: {what}: matches0 holds {int(m0.max())}; indices are keypoint numbers, or -1 "
                            f"for unmatched")
    m0 = m0.astype(np.int64)
    if m0.size and m0.min() < -1:
        raise H5FormatError(f"{path}: {what}: matches0 holds {int(m0.min())}; indices are ≥ 0, or -1 for unmatched")
    if n_other is not None and m0.size and m0.max() >= n_other:
        raise H5FormatError(f"{path}: {what}: matches0 holds index {int(m0.max())} but {other!r} has {n_other} "
                            f"keypoints; {NOT_THESE_FEATURES}")
    idx = np.nonzero(m0 != -1)[0]
    matches = np.stack([idx, m0[idx]], -1).reshape(-1, 2)
    scores = s0[idx].astype(np.float32)
    if rev:
        matches = np.flip(matches, -1).copy()
    return matches, scores


def list_pairs(path: PathLike) -> List[Tuple[str, str]]:
    """The (name0, name1) of every pair written with names stored (our files), in key order."""
    out: List[Tuple[str, str]] = []
    with open_file(path) as f:
        def visit(n, obj):
            if isinstance(obj, h5py.Group) and _dataset(obj, "matches0", path) is not None:
                try:
                    a, b = obj.attrs.get("name0"), obj.attrs.get("name1")
                except _H5_ERRORS as e:
                    raise H5FormatError(f"{path}: pair {n!r}: its names cannot be read ({e})") from e
                if a is None or b is None:
                    raise H5FormatError(f"{path}: pair {n!r} has no stored names (written by another tool); "
                                        "use read_matches with the names from the pairs file")
                a, b = (v.decode(errors="replace") if isinstance(v, bytes) else v for v in (a, b))
                if not (isinstance(a, str) and isinstance(b, str)):
                    raise H5FormatError(f"{path}: pair {n!r}: its name0/name1 attributes are not strings")
                out.append((a, b))
        _visit(f, visit, path)
    return out
