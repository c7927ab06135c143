"""Property-based fuzzing (hypothesis) of the files users hand us: pairs files, pose files and
hloc-layout HDF5 files. Any input gives a result or one clear UserError — never another exception."""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import string
import struct
import tempfile
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fmrt_sfm.errors import UserError
from fmrt_sfm.io import h5 as h5io
from fmrt_sfm.localize.poses import read_poses
from fmrt_sfm.pairs import check_pairs, read_pairs_file

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
NAMES = ["a.jpg", "b.jpg", "sub/c.png"]

token = st.one_of(
    st.sampled_from(NAMES + ["../a.jpg", "/etc/passwd", "a b.jpg", "./a.jpg", "sub//c.png", "#", "x\\y.jpg", ""]),
    st.text(alphabet=string.printable + "é☃\x00", max_size=12),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-10, 10).map(str),
)
line = st.lists(token, max_size=10).map(lambda t: " ".join(t))
text_file = st.one_of(st.lists(line, max_size=8).map("\n".join), st.binary(max_size=200))


def _write(tmp: Path, name: str, content) -> Path:
    p = tmp / name
    if isinstance(content, bytes):
        p.write_bytes(content)
    else:
        p.write_text(content, encoding="utf-8", errors="surrogateescape")
    return p


@pytest.fixture(scope="module")
def image_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("imgs")
    for n in NAMES:
        (root / n).parent.mkdir(parents=True, exist_ok=True)
        (root / n).write_bytes(b"\xff\xd8")
    return root


@SETTINGS
@given(content=text_file)
def test_pairs_files_give_pairs_or_one_clear_error(image_root, content):
    with tempfile.TemporaryDirectory() as d:
        p = _write(Path(d), "pairs.txt", content)
        try:
            pairs = read_pairs_file(p)
            check_pairs(pairs, image_root, source=str(p))
        except UserError as e:
            msg = str(e)  # one line, naming the pairs file or the image folder it was checked against
            assert "\n" not in msg and (str(p) in msg or str(image_root) in msg), msg
            return
        assert all(a in NAMES and b in NAMES and a != b for a, b in pairs)


@SETTINGS
@given(content=text_file)
def test_pose_files_give_poses_or_one_clear_error(content):
    with tempfile.TemporaryDirectory() as d:
        p = _write(Path(d), "poses.txt", content)
        try:
            poses = read_poses(p)
        except UserError as e:
            assert str(p) in str(e) and "\n" not in str(e)
            return
        for pose in poses.values():
            R = pose.matrix[:3, :3]
            assert np.all(np.isfinite(pose.matrix)) and np.allclose(R @ R.T, np.eye(3), atol=1e-5)


# -- HDF5 layouts --------------------------------------------------------------------------------
# Random trees of groups, datasets and links under the names the readers look for, with every
# dtype, index and coordinate range, and the HDF5 storage features that would make HDF5 read
# another file (external storage, external links, virtual datasets) or load a plugin (unknown
# filters). Every reader gives a result within its bounds or one clear UserError, and never opens
# a file other than the one it was given (watched with inotify on the folder those files are in).
DTYPES = ["i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8", "f2", "f4", "f8", "bool", "S4", "str"]
STORAGE = ["plain", "plain", "plain", "gzip", "shuffle+gzip", "lzf", "fletcher32", "scaleoffset", "unknown-filter",
           "external-storage", "virtual"]
LINKS = ["/", "/kp", "/m0", "/a.jpg", "/a.jpg/keypoints", "/a.jpg/b.jpg", "/a.jpg/b.jpg/matches0", "keypoints",
         "matches0", "x", "/x", "/a.jpg/x", "b.jpg", "..", ".", "/nowhere"]
int_value = st.one_of(st.integers(-1, 7), st.integers(-3, 40),
                      st.sampled_from([2 ** 31 - 1, -2 ** 31, 2 ** 32, 2 ** 63 - 1, -2 ** 63, 2 ** 64 - 1, 255, 65535]))
float_value = st.sampled_from([0.0, -0.5, 0.25, 3.0, 639.5, 1e4, -1e4, 6.5e4, 1e38, 1e300, 1e-45, float("nan"),
                               float("inf"), -float("inf")])
values = st.one_of(st.lists(int_value, min_size=1, max_size=5), st.lists(float_value, min_size=1, max_size=5))
shape = st.one_of(st.just(()), st.tuples(st.integers(0, 6)), st.tuples(st.integers(0, 5), st.integers(0, 3)),
                  st.tuples(st.integers(0, 2), st.integers(0, 2), st.integers(0, 2)))
node_name = st.sampled_from(["keypoints", "matches0", "matching_scores0", "scores", "score", "image_size",
                             "descriptors", "scales", "a.jpg", "b.jpg", "a.jpg_b.jpg", "x"])
leaf = st.one_of(st.tuples(st.just("data"), st.sampled_from(DTYPES), shape, values, st.sampled_from(STORAGE)),
                 st.tuples(st.just("external-link"), st.sampled_from(LINKS)),
                 st.tuples(st.just("soft-link"), st.sampled_from(LINKS)))


@st.composite
def h5_tree(draw, depth=0):
    """A random nesting of groups, datasets and links under the names our readers look for."""
    children = {}
    for name in draw(st.lists(node_name, max_size=4, unique=True)):
        if depth < 2 and draw(st.booleans()):
            children[name] = draw(h5_tree(depth=depth + 1))
        else:
            children[name] = draw(leaf)
    return children


def _dataset(shp, index=False):
    """A dataset of shape ``shp`` (mostly) with any dtype, values and storage, or a link; ``index``:
    mostly valid match indices (−1, or a keypoint number)."""
    vals = st.lists(st.integers(-1, 6), min_size=1, max_size=6) if index else values
    right = st.tuples(st.just("data"), st.sampled_from(DTYPES[:11]), st.just(shp), vals, st.sampled_from(STORAGE))
    return st.one_of(right, right, right, leaf)


@st.composite
def h5_layout(draw):
    """(features tree, matches tree) close to hloc's layout: images a.jpg and b.jpg, their pair
    stored in either order or under the legacy key, with the right names and shapes (mostly)."""
    n = {"a.jpg": draw(st.integers(0, 6)), "b.jpg": draw(st.integers(0, 6))}
    features = {}
    for name, k in n.items():
        g = {"keypoints": draw(_dataset((k, 2)))}
        for key, shp in (("scores", (k,)), ("image_size", (2,)), ("descriptors", (3, k)), ("scales", (k,))):
            if draw(st.booleans()):
                g[key] = draw(_dataset(shp))
        features[name] = g
    first, second = draw(st.sampled_from([("a.jpg", "b.jpg"), ("b.jpg", "a.jpg")]))
    pair = {"matches0": draw(_dataset((n[first],), index=True))}
    if draw(st.booleans()):
        pair["matching_scores0"] = draw(_dataset((n[first],)))
    matches = {f"{first}_{second}": pair} if draw(st.booleans()) else {first: {second: pair}}
    return features, matches


def _files(tree_pair):
    features, matches = tree_pair
    return features, ({"a.jpg": {"b.jpg": matches}} if "keypoints" not in matches else matches)


h5_files = st.one_of(st.tuples(h5_tree(), h5_tree()).map(_files), h5_layout())


def _data(dt, shp, vals):
    """``vals`` repeated to ``shp`` and cast to ``dt`` as numpy casts (wrapping, overflowing)."""
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if dt in ("S4", "str"):
            a = np.resize(np.array([str(v) for v in vals], dtype=object), shp)
            return a.astype("S4") if dt == "S4" else a
        try:
            return np.resize(np.asarray(vals), shp).astype(dt)
        except (OverflowError, TypeError, ValueError):
            return np.zeros(shp, dt)


def _fill(g, tree, elsewhere: Path):
    for name, node in tree.items():
        if isinstance(node, dict):
            _fill(g.create_group(name), node, elsewhere)
        elif node[0] == "external-link":
            g[name] = h5py.ExternalLink(str(elsewhere / "other.h5"), node[1])
        elif node[0] == "soft-link":
            g[name] = h5py.SoftLink(node[1])
        else:
            _, dt, shp, vals, storage = node
            data = _data(dt, shp, vals)
            hdt = h5py.string_dtype() if dt == "str" else data.dtype
            kw = {"gzip": dict(compression="gzip"), "shuffle+gzip": dict(compression="gzip", shuffle=True),
                  "lzf": dict(compression="lzf"), "fletcher32": dict(fletcher32=True),
                  "scaleoffset": dict(scaleoffset=0 if data.dtype.kind in "iu" else 2),
                  "unknown-filter": dict(compression=32017, allow_unknown_filter=True)}.get(storage)
            try:
                if storage == "external-storage":  # shape only: the data would be written into the other file
                    g.create_dataset(name, shape=shp, dtype=hdt,
                                     external=[(str(elsewhere / "secret.bin"), 0, max(1, data.nbytes))])
                elif storage == "virtual":
                    layout = h5py.VirtualLayout(shape=shp, dtype=hdt)
                    layout[...] = h5py.VirtualSource(str(elsewhere / "other.h5"), "kp", shape=shp)
                    g.create_virtual_dataset(name, layout)
                elif kw:
                    g.create_dataset(name, data=data, dtype=hdt, **kw)
                else:
                    raise ValueError("plain")
            except (ValueError, TypeError, OSError):  # the option does not apply to this shape/dtype
                if name in g:
                    del g[name]
                g.create_dataset(name, data=data, dtype=hdt)


class OpenWatch:
    """Which files of a folder were opened or read since the last call (Linux inotify)."""

    IN_ACCESS, IN_OPEN = 0x001, 0x020

    def __init__(self, folder: Path):
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        self.fd = libc.inotify_init1(os.O_NONBLOCK) if hasattr(libc, "inotify_init1") else -1
        if self.fd < 0 or libc.inotify_add_watch(self.fd, str(folder).encode(), self.IN_ACCESS | self.IN_OPEN) < 0:
            pytest.skip("needs Linux inotify to see which files a reader opens")

    def events(self):
        names = []
        while True:
            try:
                buf = os.read(self.fd, 1 << 16)
            except BlockingIOError:
                return names
            i = 0
            while i < len(buf):
                _, _, _, n = struct.unpack_from("iIII", buf, i)
                names.append(buf[i + 16:i + 16 + n].rstrip(b"\0").decode())
                i += 16 + n


@pytest.fixture(scope="module")
def elsewhere(tmp_path_factory):
    """Files outside every example's folder that the fuzzed files point at, and a watch on them."""
    d = tmp_path_factory.mktemp("someone_elses")
    (d / "secret.bin").write_bytes(b"SECRET!!" * 4096)
    with h5py.File(d / "other.h5", "w") as f:
        f.create_dataset("kp", data=np.full((7, 2), 3.0, np.float32))
        f.create_dataset("m0", data=np.arange(7, dtype=np.int32))
        f.create_group("a.jpg").create_dataset("keypoints", data=np.full((7, 2), 3.0, np.float32))
        f["a.jpg"].create_group("b.jpg").create_dataset("matches0", data=np.arange(7, dtype=np.int32))
    return d, OpenWatch(d)


def _check_result(call, r, n0, n1, fp):
    """What a reader returns must be within the bounds its callers rely on."""
    if call in ("read_keypoints", "read_features"):
        kp = r if call == "read_keypoints" else r["keypoints"]
        assert kp.ndim == 2 and kp.shape[1] == 2 and kp.dtype.kind in "iuf" and np.all(np.isfinite(kp))
        if call == "read_features":
            assert "score" not in r
            if "scores" in r:
                assert r["scores"].shape == (len(kp),) and np.all(np.isfinite(r["scores"]))
            if "descriptors" in r:
                assert r["descriptors"].ndim == 2 and len(r["descriptors"]) == len(kp)
            if "image_size" in r:
                assert r["image_size"].shape == (2,) and r["image_size"].dtype.kind in "iuf"
            assert all(isinstance(v, np.ndarray) and v.dtype.kind in "biuf" for v in r.values())
    elif call.startswith("read_matches"):
        m, sc = r
        assert m.ndim == 2 and m.shape[1] == 2 and m.dtype.kind == "i" and np.all(m >= 0)
        assert sc.shape == (len(m),) and np.all(np.isfinite(sc))
        if call == "read_matches_bounded":
            assert np.all(m[:, 0] < n0) and np.all(m[:, 1] < n1)
        elif call == "read_matches_as_reconstruct":
            k0, k1 = len(h5io.read_keypoints(fp, "a.jpg")), len(h5io.read_keypoints(fp, "b.jpg"))
            assert np.all(m[:, 0] < k0) and np.all(m[:, 1] < k1)
    elif call == "feature_images":
        assert all(isinstance(n, str) for n in r)
    elif call == "list_pairs":
        assert all(isinstance(a, str) and isinstance(b, str) for a, b in r)
    elif call == "format_version":
        assert r is None or isinstance(r, str)
    elif call == "check_outputs":
        assert r is None or (isinstance(r, str) and "\n" not in r)


@SETTINGS
@given(files=h5_files, garbage=st.one_of(st.none(), st.none(), st.binary(max_size=64)),
       n0=st.integers(0, 8), n1=st.integers(0, 8))
def test_h5_layouts_give_results_within_bounds_or_one_clear_error(elsewhere, files, garbage, n0, n1):
    from fmrt_sfm.match import _check_outputs

    other, watch = elsewhere
    features, matches = files
    with tempfile.TemporaryDirectory() as d:
        fp, mp = Path(d) / "features.h5", Path(d) / "matches.h5"
        with h5py.File(fp, "w") as f:
            _fill(f, features, other)
        with h5py.File(mp, "w") as f:
            _fill(f, matches, other)
        if garbage is not None:
            mp.write_bytes(garbage)
        watch.events()  # writing the files may touch nothing there either, but reading is what counts
        calls = {"read_keypoints": lambda: h5io.read_keypoints(fp, "a.jpg"),
                 "read_features": lambda: h5io.read_features(fp, "b.jpg"),
                 "feature_images": lambda: h5io.feature_images(fp),
                 "read_matches": lambda: h5io.read_matches(mp, "a.jpg", "b.jpg"),
                 "read_matches_bounded": lambda: h5io.read_matches(mp, "b.jpg", "a.jpg", n0, n1),
                 "read_matches_as_reconstruct": lambda: h5io.read_matches(  # bounds from the features file
                     mp, "a.jpg", "b.jpg", *(len(h5io.read_keypoints(fp, n)) for n in ("a.jpg", "b.jpg"))),
                 "list_pairs": lambda: h5io.list_pairs(mp), "format_version": lambda: h5io.format_version(mp),
                 "check_outputs": lambda: _check_outputs(fp, mp, ["a.jpg", "b.jpg"], [("a.jpg", "b.jpg")], {})}
        for call, fn in calls.items():
            try:
                r = fn()
            except UserError as e:
                assert "\n" not in str(e) and d in str(e), (call, str(e))
            else:
                _check_result(call, r, n0, n1, fp)
            assert watch.events() == [], f"{call} opened a file it was not given"
