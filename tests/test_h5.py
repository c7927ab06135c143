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
    assert set(h5io.feature_images(path)) == set(feats)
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


# -- hostile files: nothing makes HDF5 read another file; indices fit their keypoints -------------
@pytest.fixture()
def sentinel(tmp_path_factory):
    """A file outside the test's folder, which no reader may read: raw float32 keypoints, and an
    HDF5 file holding them."""
    d = tmp_path_factory.mktemp("elsewhere")
    kp = np.array([[11.25, 22.5], [33.75, 44.0], [55.5, 66.25]], np.float32)
    (d / "secret.bin").write_bytes(kp.tobytes())
    with h5py.File(d / "secret.h5", "w") as f:
        f.create_dataset("kp", data=kp)
        f.create_dataset("m0", data=np.array([0, 1, 2], np.int32))
    return d, kp


def _hostile_features(path, how, sentinel_dir):
    with h5py.File(path, "w") as f:
        g = f.create_group("a.jpg")
        g.create_dataset("image_size", data=np.array([640, 480]))
        if how == "external-storage":
            g.create_dataset("keypoints", shape=(3, 2), dtype="f4",
                             external=[(str(sentinel_dir / "secret.bin"), 0, 24)])
        elif how == "external-link":
            g["keypoints"] = h5py.ExternalLink(str(sentinel_dir / "secret.h5"), "/kp")
        elif how == "external-link-group":
            f["b.jpg"] = h5py.ExternalLink(str(sentinel_dir / "secret.h5"), "/")
            g.create_dataset("keypoints", data=np.zeros((3, 2), np.float32))
        elif how == "soft-link-to-external-link":
            f["elsewhere"] = h5py.ExternalLink(str(sentinel_dir / "secret.h5"), "/")
            g["keypoints"] = h5py.SoftLink("/elsewhere/kp")
        elif how == "virtual":
            layout = h5py.VirtualLayout(shape=(3, 2), dtype="f4")
            layout[:] = h5py.VirtualSource(str(sentinel_dir / "secret.h5"), "kp", shape=(3, 2))
            g.create_virtual_dataset("keypoints", layout)
        elif how == "unknown-filter":  # stored unfiltered (optional filter), so h5py reads it as it is
            g.create_dataset("keypoints", data=np.ones((3, 2), np.float32), chunks=(3, 2), compression=32017,
                             allow_unknown_filter=True)
        elif how == "scaleoffset-filter":  # a built-in filter neither h5py's defaults nor hloc write
            g.create_dataset("keypoints", data=np.ones((3, 2), np.float32), scaleoffset=2)
        elif how == "external-storage-scores":
            g.create_dataset("keypoints", data=np.zeros((3, 2), np.float32))
            g.create_dataset("scores", shape=(3,), dtype="f4", external=[(str(sentinel_dir / "secret.bin"), 0, 12)])


HOSTILE = {"external-storage": "'/a.jpg/keypoints' keeps its data in the external file",
           "external-link": "'/a.jpg/keypoints' is an external link",
           "external-link-group": "'/b.jpg' is an external link",
           "soft-link-to-external-link": "'/elsewhere' is an external link",
           "virtual": "'/a.jpg/keypoints' is a virtual dataset",
           "unknown-filter": "'/a.jpg/keypoints' uses HDF5 filter 32017",
           "scaleoffset-filter": "'/a.jpg/keypoints' uses HDF5 filter 6",
           "external-storage-scores": "'/a.jpg/scores' keeps its data in the external file"}


@pytest.mark.parametrize("how", sorted(HOSTILE))
def test_features_that_would_read_another_file_are_refused_naming_the_dataset(tmp_path, sentinel, how):
    sdir, secret = sentinel
    path = tmp_path / "features.h5"
    _hostile_features(path, how, sdir)
    name = "b.jpg" if how == "external-link-group" else "a.jpg"
    readers = [lambda: h5io.read_features(path, name)]
    if how != "external-storage-scores":  # read_keypoints opens no other dataset
        readers.append(lambda: h5io.read_keypoints(path, name))
    if name == "a.jpg" and how != "external-storage-scores":  # the listing opens each group's keypoints
        readers.append(lambda: h5io.feature_images(path))
    for read in readers:
        with pytest.raises(h5io.H5UnsafeError) as e:
            read()
        msg = str(e.value)
        assert "\n" not in msg and str(path) in msg and HOSTILE[how] in msg and "refused" in msg


def test_matches_that_would_read_another_file_are_refused(tmp_path, sentinel):
    sdir, _ = sentinel
    path = tmp_path / "matches.h5"
    with h5py.File(path, "w") as f:
        f.create_group("a.jpg").create_dataset("b.jpg", data=0)  # only to make the key a group path
        del f["a.jpg/b.jpg"]
        f["a.jpg/b.jpg"] = h5py.ExternalLink(str(sdir / "secret.h5"), "/")  # the pair group is elsewhere
        g = f.create_group("c.jpg").create_group("d.jpg")
        g.create_dataset("matches0", shape=(3,), dtype="i4", external=[(str(sdir / "secret.bin"), 0, 12)])
        g = f.create_group("e.jpg").create_group("f.jpg")
        g["matches0"] = h5py.ExternalLink(str(sdir / "secret.h5"), "/m0")
    for (a, b), where in {("a.jpg", "b.jpg"): "'/a.jpg/b.jpg' is an external link",
                          ("c.jpg", "d.jpg"): "'/c.jpg/d.jpg/matches0' keeps its data in the external file",
                          ("f.jpg", "e.jpg"): "'/e.jpg/f.jpg/matches0' is an external link"}.items():
        with pytest.raises(h5io.H5UnsafeError, match=where):
            h5io.read_matches(path, a, b)
    with pytest.raises(h5io.H5UnsafeError, match="keeps its data in the external file"):
        h5io.list_pairs(path)


def test_soft_links_inside_the_file_and_hlocs_filters_are_read(tmp_path):
    kp = np.arange(8, dtype=np.float32).reshape(4, 2)
    path = tmp_path / "features.h5"
    with h5py.File(path, "w") as f:
        for n, kw in {"gzip.jpg": dict(compression="gzip", shuffle=True, fletcher32=True),
                      "lzf.jpg": dict(compression="lzf")}.items():
            f.create_group(n).create_dataset("keypoints", data=kp, **kw)
        f.create_group("soft.jpg")["keypoints"] = h5py.SoftLink("/gzip.jpg/keypoints")
        f.create_group("loop.jpg")["keypoints"] = h5py.SoftLink("/loop.jpg/keypoints")
    for n in ("gzip.jpg", "lzf.jpg", "soft.jpg"):
        np.testing.assert_array_equal(h5io.read_keypoints(path, n), kp)
    with pytest.raises(UserError, match="loop.jpg"):  # a link to itself ends with one line
        h5io.read_keypoints(path, "loop.jpg")


def _pair_file(path, m0, n0=None, rev=False):
    key = ("b.jpg", "a.jpg") if rev else ("a.jpg", "b.jpg")
    with h5py.File(path, "w") as f:
        g = f.create_group(key[0]).create_group(key[1])
        g.create_dataset("matches0", data=np.asarray(m0))
    return path


@pytest.mark.parametrize("m0, n0, n1, msg", [
    (np.array([0, 2**31 - 1, -1], np.int32), 3, 5, "holds index 2147483647 but 'b.jpg' has 5 keypoints"),
    (np.array([0, 1, -1, 2, 3], np.int32), 3, 5, "has 5 entries, expected 3 .one per keypoint of 'a.jpg'"),
    (np.array([0, 1], np.int32), 3, 5, "has 2 entries, expected 3"),
    (np.array([0, 2**64 - 1, 1], np.uint64), 3, 5, "holds 18446744073709551615"),
    (np.array([0, 5, 1], np.int64), 3, 5, "holds index 5 but 'b.jpg' has 5 keypoints"),
])
def test_match_indices_must_fit_the_keypoints_of_both_images(tmp_path, m0, n0, n1, msg):
    path = _pair_file(tmp_path / "matches.h5", m0)
    with pytest.raises(h5io.H5FormatError, match=msg) as e:
        h5io.read_matches(path, "a.jpg", "b.jpg", n0, n1)
    assert str(path) in str(e.value) and "'a.jpg/b.jpg'" in str(e.value) and "\n" not in str(e.value)


def test_match_bounds_follow_the_stored_order(tmp_path):
    """The file stores (b, a): matches0 has one entry per keypoint of b, indices into a."""
    path = _pair_file(tmp_path / "matches.h5", np.array([2, -1, 0, 1], np.int32), rev=True)
    m, _ = h5io.read_matches(path, "a.jpg", "b.jpg", n0=3, n1=4)
    np.testing.assert_array_equal(m, [[2, 0], [0, 2], [1, 3]])
    with pytest.raises(h5io.H5FormatError, match="holds index 2 but 'a.jpg' has 2 keypoints"):
        h5io.read_matches(path, "a.jpg", "b.jpg", n0=2, n1=4)
    with pytest.raises(h5io.H5FormatError, match="expected 5 .one per keypoint of 'b.jpg'"):
        h5io.read_matches(path, "a.jpg", "b.jpg", n0=3, n1=5)


def test_keypoints_outside_their_image_are_refused(tmp_path):
    kp = np.array([[-0.5, -0.5], [639.5, 479.5], [-8.5, 487.5]], np.float32)  # the corners, and the margin
    assert h5io.check_keypoints(kp, 640, 480, "f.h5", "a.jpg") is kp
    for bad in ([6400.0, 10.0], [10.0, -9.0], [np.nan, 1.0]):
        with pytest.raises(h5io.H5FormatError, match=r"f.h5: image 'a.jpg': keypoint 1 at .* outside the image, "
                                                     r"640×480 \(1 of 2 do\)"):
            h5io.check_keypoints(np.array([[1.0, 1.0], bad]), 640, 480, "f.h5", "a.jpg")


def test_a_small_file_declaring_a_huge_dataset_is_refused_before_it_is_read(tmp_path):
    path = tmp_path / "features.h5"
    with h5py.File(path, "w") as f:  # 8 TB of keypoints, never written: the file stays small
        f.create_group("a.jpg").create_dataset("keypoints", shape=(2 ** 40, 2), dtype="f4", chunks=(1024, 2),
                                               compression="gzip")
    assert path.stat().st_size < 100_000
    with pytest.raises(UserError, match=r"features.h5: image 'a.jpg': dataset '/a.jpg/keypoints' .* needs ≈ .* "
                                        r"of memory") as e:
        h5io.read_keypoints(path, "a.jpg")
    assert "\n" not in str(e.value)
