"""hloc-layout features.h5 / matches.h5: round trips, hloc's raw layout, legacy keys, errors."""
from __future__ import annotations

import h5py
import numpy as np
import pytest

from fmrt_sfm.io import h5 as h5io
from fmrt_sfm.errors import UserError


def _features(rng, n, d=None, size=(4000, 3000)):
    f = {"keypoints": (rng.random((n, 2)) * np.array(size)).astype(np.float32),
         "scores": rng.random(n).astype(np.float32), "image_size": np.array(size)}
    if d:
        f["descriptors"] = rng.standard_normal((n, d)).astype(np.float32)
    return f


def test_pair_key_is_hlocs():
    assert h5io.pair_key("a.jpg", "b.jpg") == "a.jpg/b.jpg"
    assert h5io.pair_key("db/x/1.jpg", "query/2.jpg") == "db-x-1.jpg/query-2.jpg"
    assert h5io.legacy_pair_key("db/1.jpg", "q/2.jpg") == "db-1.jpg_q-2.jpg"


def test_features_round_trip_nested_names_and_many_keypoints(tmp_path):
    rng = np.random.default_rng(0)
    feats = {"top.jpg": _features(rng, 40_000, d=128),  # > 32767 keypoints
             "db/floor 1/img.png": _features(rng, 10, d=128),
             "db/floor2/deeper/img.png": _features(rng, 0)}
    path = h5io.write_features(tmp_path / "features.h5", feats)
    assert h5io.format_version(path) == h5io.FORMAT_VERSION
    assert set(h5io.list_images(path)) == set(feats)
    for name, f in feats.items():
        got = h5io.read_features(path, name)
        np.testing.assert_array_equal(got["keypoints"], f["keypoints"])
        np.testing.assert_array_equal(got["scores"], f["scores"])
        np.testing.assert_array_equal(got["image_size"], f["image_size"])
        if "descriptors" in f:
            np.testing.assert_array_equal(got["descriptors"], f["descriptors"])
    # the raw layout, read as hloc does: nested groups, D×N descriptors, (W, H) image_size
    with h5py.File(path, "r") as hf:
        assert isinstance(hf["db"], h5py.Group) and isinstance(hf["db/floor2/deeper"], h5py.Group)
        assert hf["top.jpg"]["keypoints"].shape == (40_000, 2)
        assert hf["top.jpg"]["keypoints"].dtype == np.float32
        assert hf["top.jpg"]["descriptors"].shape == (128, 40_000)
        assert tuple(hf["top.jpg"]["image_size"][()]) == (4000, 3000)
        assert hf.attrs["kind"] == "features"


def test_matches_round_trip_int32_and_reversed(tmp_path):
    rng = np.random.default_rng(1)
    n0, n1 = 40_000, 36_000
    m0 = np.full(n0, -1, np.int64)
    idx0 = rng.choice(n0, 5000, replace=False)
    m0[idx0] = rng.choice(n1, 5000, replace=False)
    assert m0.max() > 32767
    s0 = np.where(m0 >= 0, rng.random(n0), 0).astype(np.float32)
    path = h5io.write_matches(tmp_path / "matches.h5", {("db/a.jpg", "q/b.jpg"): (m0, s0),
                                                        ("c.jpg", "db/a.jpg"): (m0[:10], s0[:10])})
    with h5py.File(path, "r") as hf:  # hloc's reader: hfile[names_to_pair(n0, n1)]["matches0"]
        g = hf["db-a.jpg/q-b.jpg"]
        assert g["matches0"].dtype == np.int32
        np.testing.assert_array_equal(g["matches0"][()], m0)
        assert g["matching_scores0"].dtype == np.float32
    matches, scores = h5io.read_matches(path, "db/a.jpg", "q/b.jpg")
    assert len(matches) == 5000
    np.testing.assert_array_equal(m0[matches[:, 0]], matches[:, 1])
    np.testing.assert_array_equal(scores, s0[matches[:, 0]])
    rev, rev_scores = h5io.read_matches(path, "q/b.jpg", "db/a.jpg")
    np.testing.assert_array_equal(rev, matches[:, ::-1])
    np.testing.assert_array_equal(rev_scores, scores)
    assert sorted(h5io.list_pairs(path)) == [("c.jpg", "db/a.jpg"), ("db/a.jpg", "q/b.jpg")]


def test_reads_hloc_legacy_files(tmp_path):
    """A file as old hloc versions wrote it: flat "_"-joined keys, no format attribute."""
    path = tmp_path / "legacy.h5"
    with h5py.File(path, "w") as hf:
        g = hf.create_group("db-a.jpg_q-b.jpg")
        g.create_dataset("matches0", data=np.array([2, -1, 0], np.int16))
        g.create_dataset("matching_scores0", data=np.array([0.9, 0, 0.5], np.float16))
        f = hf.create_group("img.jpg")
        f.create_dataset("keypoints", data=np.zeros((3, 2), np.float32))
        f.create_dataset("score", data=np.ones(3, np.float32))  # hloc's other spelling
    assert h5io.format_version(path) is None
    m, s = h5io.read_matches(path, "db/a.jpg", "q/b.jpg")
    np.testing.assert_array_equal(m, [[0, 2], [2, 0]])
    np.testing.assert_allclose(s, [0.9, 0.5], atol=1e-3)
    m, _ = h5io.read_matches(path, "q/b.jpg", "db/a.jpg")
    np.testing.assert_array_equal(m, [[2, 0], [0, 2]])
    assert h5io.read_features(path, "img.jpg")["scores"].shape == (3,)


def test_errors_are_user_errors(tmp_path):
    path = h5io.write_matches(tmp_path / "m.h5", {("a.jpg", "b.jpg"): (np.array([0]), np.array([1.0]))})
    with pytest.raises(UserError, match="no matches for pair"):
        h5io.read_matches(path, "a.jpg", "c.jpg")
    with pytest.raises(UserError, match="collide"):  # hloc's "/" → "-" escaping makes these one key
        h5io.write_matches(tmp_path / "c.h5", {("a/b.jpg", "c.jpg"): (np.array([0]), np.array([1.0])),
                                               ("a-b.jpg", "c.jpg"): (np.array([0]), np.array([1.0]))})
    with pytest.raises(UserError, match="relative"):
        h5io.write_features(tmp_path / "f.h5", {"../x.jpg": {"keypoints": np.zeros((1, 2)), "image_size": (1, 1)}})
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    with pytest.raises(UserError, match="not a readable HDF5"):
        h5io.read_keypoints(tmp_path / "junk.h5", "a.jpg")
    with pytest.raises(UserError, match="file not found"):
        h5io.read_keypoints(tmp_path / "missing.h5", "a.jpg")
