"""Property-based fuzzing (hypothesis) of the files users hand us: pairs files, pose files and
hloc-layout HDF5 files. Any input gives a result or one clear UserError — never another exception."""
from __future__ import annotations

import string
import tempfile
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
            assert "\n" not in str(e) and str(p) in str(e) or "names" in str(e) or str(image_root) in str(e)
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
dtype = st.sampled_from(["f4", "f8", "i4", "i8", "i2", "u1", "S4", "bool"])
shape = st.one_of(st.just(()), st.tuples(st.integers(0, 6)), st.tuples(st.integers(0, 5), st.integers(0, 3)))
node_name = st.sampled_from(["keypoints", "matches0", "matching_scores0", "scores", "image_size", "descriptors",
                             "a.jpg", "b.jpg", "a.jpg/b.jpg", "x"])


@st.composite
def h5_tree(draw, depth=0):
    """A random nesting of groups and datasets under the names our readers look for."""
    children = {}
    for name in draw(st.lists(node_name, max_size=4, unique=True)):
        if depth < 2 and draw(st.booleans()):
            children[name] = draw(h5_tree(depth=depth + 1))
        else:
            children[name] = (draw(dtype), draw(shape), draw(st.integers(-3, 40)))
    return children


def _fill(g, tree):
    for name, node in tree.items():
        if "/" in name:
            continue
        if isinstance(node, dict):
            _fill(g.create_group(name), node)
        else:
            dt, shp, val = node
            g.create_dataset(name, data=np.full(shp, val).astype(dt))


@SETTINGS
@given(features=h5_tree(), matches=h5_tree(), garbage=st.one_of(st.none(), st.binary(max_size=64)))
def test_h5_layouts_give_results_or_one_clear_error(features, matches, garbage):
    from fmrt_sfm.match import _check_outputs

    with tempfile.TemporaryDirectory() as d:
        fp, mp = Path(d) / "features.h5", Path(d) / "matches.h5"
        with h5py.File(fp, "w") as f:
            _fill(f, features)
        with h5py.File(mp, "w") as f:
            _fill(f, {"a.jpg": {"b.jpg": matches}} if "keypoints" not in matches else matches)
        if garbage is not None:
            mp.write_bytes(garbage)
        calls = [lambda: h5io.read_keypoints(fp, "a.jpg"), lambda: h5io.read_features(fp, "b.jpg"),
                 lambda: h5io.list_images(fp), lambda: h5io.read_matches(mp, "a.jpg", "b.jpg"),
                 lambda: h5io.list_pairs(mp), lambda: h5io.format_version(mp)]
        for call in calls:
            try:
                call()
            except UserError as e:
                assert "\n" not in str(e)
        r = _check_outputs(fp, mp, ["a.jpg", "b.jpg"], [("a.jpg", "b.jpg")], {})
        assert r is None or isinstance(r, str)
