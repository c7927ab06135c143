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

from ..errors import UserError

FORMAT_VERSION = "fmrt-sfm-h5/1"
FORMAT_ATTR = "fmrt_sfm_format"
KEYPOINT_CONVENTION = "pixel-centre: the centre of the top-left pixel is (0, 0)"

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


def find_pair(hfile: h5py.File, name0: str, name1: str) -> Tuple[str, bool]:
    """(key, reversed) of the pair in an open matches file, probing as hloc's ``find_pair`` does:
    new key, reversed new key, legacy key, reversed legacy key."""
    for key, rev in ((pair_key(name0, name1), False), (pair_key(name1, name0), True),
                     (legacy_pair_key(name0, name1), False), (legacy_pair_key(name1, name0), True)):
        g = _group(hfile, key)
        if g is not None and "matches0" in g:
            return key, rev
    raise H5FormatError(f"{hfile.filename}: no matches for pair ({name0}, {name1}) "
                        f"(tried {pair_key(name0, name1)!r}, its reverse and the legacy '_' keys)")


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
def _open(path: PathLike) -> h5py.File:
    path = Path(path)
    if not path.is_file():
        raise H5FormatError(f"{path}: file not found")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise H5FormatError(f"{path}: not a readable HDF5 file ({e}); re-run the stage that writes it") from e


def format_version(path: PathLike) -> Optional[str]:
    """The ``fmrt_sfm_format`` attribute (None for files written by hloc itself)."""
    with _open(path) as f:
        v = f.attrs.get(FORMAT_ATTR)
    return v.decode() if isinstance(v, bytes) else v


def _group(f: h5py.File, name: str) -> Optional[h5py.Group]:
    try:
        g = f.get(name)
    except (KeyError, ValueError, TypeError, RuntimeError):
        return None
    return g if isinstance(g, h5py.Group) else None


def _array(g: h5py.Group, key: str, path: PathLike, what: str, ndim: int, cols: Optional[int] = None,
           length: Optional[int] = None, integer: bool = False) -> np.ndarray:
    """A dataset of the layout's shape and kind, read; one clear error otherwise."""
    d = g.get(key) if key in g else None
    if not isinstance(d, h5py.Dataset):
        raise H5FormatError(f"{path}: {what} has no {key!r} dataset")
    try:
        a = d[()]
    except (OSError, ValueError, TypeError, RuntimeError) as e:
        raise H5FormatError(f"{path}: {what}: {key!r} cannot be read ({e}); re-run the stage that writes it") from e
    a = np.asarray(a)
    ok = a.ndim == ndim and a.dtype.kind in ("iu" if integer else "iuf")
    if ok and cols is not None:
        ok = a.shape[1] == cols
    if ok and length is not None:
        ok = a.shape[0] == length
    if ok and a.dtype.kind == "f":
        ok = bool(np.all(np.isfinite(a)))
    if not ok:
        want = f"{ndim}-D {'integer' if integer else 'numeric'}" + (f" ×{cols}" if cols else "") + \
            (f" of length {length}" if length is not None else "")
        raise H5FormatError(f"{path}: {what}: {key!r} is {a.dtype} with shape {a.shape}, expected {want} (finite); "
                            f"the file does not follow hloc's layout")
    return a


def read_features(path: PathLike, name: str) -> Dict[str, np.ndarray]:
    """One image's datasets: ``keypoints`` N×2, ``image_size``, and when present ``scores``
    (also hloc's ``score``) and ``descriptors`` (returned N×D)."""
    with _open(path) as f:
        g = _group(f, name)
        if g is None or "keypoints" not in g:
            raise H5FormatError(f"{path}: no features for image {name!r}")
        what = f"image {name!r}"
        kp = _array(g, "keypoints", path, what, 2, cols=2)
        out = {"keypoints": kp}
        for k in g.keys():
            if k == "keypoints" or not isinstance(g[k], h5py.Dataset):
                continue
            if k in ("scores", "score"):
                out[k] = _array(g, k, path, what, 1, length=len(kp))
            elif k == "descriptors":
                d = _array(g, k, path, what, 2)
                if d.shape[1] != len(kp):
                    raise H5FormatError(f"{path}: {what}: descriptors are {d.shape}, expected D×{len(kp)} "
                                        f"(hloc's layout)")
                out[k] = d
            elif k == "image_size":
                out[k] = _array(g, k, path, what, 1, length=2)
            else:
                try:
                    out[k] = g[k][()]
                except (OSError, ValueError, TypeError, RuntimeError) as e:
                    raise H5FormatError(f"{path}: {what}: {k!r} cannot be read ({e})") from e
    if "score" in out and "scores" not in out:
        out["scores"] = out.pop("score")
    if "descriptors" in out:
        out["descriptors"] = np.ascontiguousarray(out["descriptors"].T)
    return out


def read_keypoints(path: PathLike, name: str) -> np.ndarray:
    with _open(path) as f:
        g = _group(f, name)
        if g is None or "keypoints" not in g:
            raise H5FormatError(f"{path}: no keypoints for image {name!r}")
        return _array(g, "keypoints", path, f"image {name!r}", 2, cols=2)


def list_images(path: PathLike) -> List[str]:
    """Names of all images in a features file (groups holding ``keypoints``), in key order."""
    names: List[str] = []
    with _open(path) as f:
        def visit(n, obj):
            if isinstance(obj, h5py.Group) and "keypoints" in obj and isinstance(obj["keypoints"], h5py.Dataset):
                names.append(n)
        f.visititems(visit)
    return names


def read_matches(path: PathLike, name0: str, name1: str) -> Tuple[np.ndarray, np.ndarray]:
    """(M×2 int index pairs into image 0 / image 1 keypoints, M scores), whatever the stored order."""
    with _open(path) as f:
        key, rev = find_pair(f, name0, name1)
        what = f"pair {key!r}"
        m0 = _array(f[key], "matches0", path, what, 1, integer=True).astype(np.int64)
        if "matching_scores0" in f[key]:
            s0 = _array(f[key], "matching_scores0", path, what, 1, length=len(m0))
        else:
            s0 = np.ones(len(m0), np.float32)
    if m0.size and m0.min() < -1:
        raise H5FormatError(f"{path}: {what}: matches0 holds {int(m0.min())}; indices are ≥ 0, or -1 for unmatched")
    idx = np.nonzero(m0 != -1)[0]
    matches = np.stack([idx, m0[idx]], -1).reshape(-1, 2)
    scores = s0[idx].astype(np.float32)
    if rev:
        matches = np.flip(matches, -1).copy()
    return matches, scores


def list_pairs(path: PathLike) -> List[Tuple[str, str]]:
    """The (name0, name1) of every pair written with names stored (our files), in key order."""
    out: List[Tuple[str, str]] = []
    with _open(path) as f:
        def visit(n, obj):
            if isinstance(obj, h5py.Group) and "matches0" in obj:
                a, b = obj.attrs.get("name0"), obj.attrs.get("name1")
                if a is None or b is None:
                    raise H5FormatError(f"{path}: pair {n!r} has no stored names (written by another tool); "
                                        "use read_matches with the names from the pairs file")
                out.append((a.decode() if isinstance(a, bytes) else a, b.decode() if isinstance(b, bytes) else b))
        f.visititems(visit)
    return out
