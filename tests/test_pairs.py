"""Pair selection: listing, exhaustive, sequential, pairs files, covisibility (real pycolmap model),
retrieval on real photos, and the up-front checks."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from fmrt_sfm.errors import UserError
from fmrt_sfm.pairs import (check_pairs, list_images, pairs_exhaustive, pairs_from_covisibility, pairs_from_retrieval,
                            pairs_from_spec, pairs_sequential, read_pairs_file, unique_pairs, vlad_descriptors,
                            write_pairs_file)


def _touch_images(root: Path, names):
    img = np.zeros((8, 8, 3), np.uint8)
    for n in names:
        (root / n).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / n), img)


def test_list_images_nested_natural_order(tmp_path):
    _touch_images(tmp_path, ["10.jpg", "2.jpg", "db/a.PNG", "db/sub/b.jpeg"])
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / ".hidden.jpg").write_bytes(b"")
    assert list_images(tmp_path) == ["2.jpg", "10.jpg", "db/a.PNG", "db/sub/b.jpeg"]


def test_empty_or_missing_image_root_is_one_clear_error(tmp_path):
    (tmp_path / "readme.txt").write_text("no images")
    with pytest.raises(UserError, match=f"{tmp_path}: no images found"):
        list_images(tmp_path)
    with pytest.raises(UserError, match="image folder not found"):
        list_images(tmp_path / "nope")


def test_exhaustive_and_sequential():
    names = [f"{i}.jpg" for i in range(10)]
    ex = pairs_exhaustive(names)
    assert len(ex) == 45 and len({frozenset(p) for p in ex}) == 45
    seq = pairs_sequential(names, 2)
    assert set(seq) == {(f"{i}.jpg", f"{j}.jpg") for i in range(10) for j in (i + 1, i + 2) if j < 10}
    loop = set(pairs_sequential(names, 1, loop_period=4))
    assert {("0.jpg", "4.jpg"), ("0.jpg", "8.jpg"), ("4.jpg", "8.jpg")} <= loop
    assert len(loop) == 9 + 3
    with pytest.raises(UserError):
        pairs_sequential(names, 0)


def test_unique_pairs_drops_reverse_and_self():
    assert unique_pairs([("a", "b"), ("b", "a"), ("a", "a"), ("a", "c")]) == [("a", "b"), ("a", "c")]


def test_pairs_file_round_trip_and_errors(tmp_path):
    p = write_pairs_file(tmp_path / "pairs.txt", [("db/a.jpg", "q/b.jpg"), ("c.jpg", "db/a.jpg")])
    assert read_pairs_file(p) == [("db/a.jpg", "q/b.jpg"), ("c.jpg", "db/a.jpg")]
    bad = tmp_path / "spaces.txt"
    bad.write_text("# comment\na.jpg b.jpg\nmy photo.jpg b.jpg\n")
    with pytest.raises(UserError, match=rf"{bad}:3: .*names with spaces"):
        read_pairs_file(bad)
    with pytest.raises(UserError, match="pairs file not found"):
        read_pairs_file(tmp_path / "missing.txt")


def test_check_pairs_names_the_missing_image(tmp_path):
    _touch_images(tmp_path, ["a.jpg", "b.jpg"])
    check_pairs([("a.jpg", "b.jpg")], tmp_path)
    with pytest.raises(UserError, match=r"not found under .*'c.jpg'"):
        check_pairs([("a.jpg", "b.jpg"), ("a.jpg", "c.jpg")], tmp_path)
    _touch_images(tmp_path, ["my photo.jpg"])
    with pytest.raises(UserError, match="spaces"):
        check_pairs([("a.jpg", "my photo.jpg")], tmp_path)
    with pytest.raises(UserError, match="relative"):
        check_pairs([("a.jpg", "../b.jpg")], tmp_path)


def test_spec_parsing(tmp_path):
    _touch_images(tmp_path, [f"{i:02d}.jpg" for i in range(5)])
    assert len(pairs_from_spec("exhaustive", tmp_path)) == 10
    assert len(pairs_from_spec("sequential:2", tmp_path)) == 7
    write_pairs_file(tmp_path / "p.txt", [("00.jpg", "03.jpg")])
    assert pairs_from_spec(f"file:{tmp_path / 'p.txt'}", tmp_path) == [("00.jpg", "03.jpg")]
    for bad in ("nonsense", "sequential", "sequential:x", "retrieval:", "exhaustive:3"):
        with pytest.raises(UserError, match="--pairs"):
            pairs_from_spec(bad, tmp_path)


def _write_text_model(root: Path):
    """A COLMAP text model: 3 images; points seen by (a, b), (a, b, c), (a, b), (b, c)."""
    root.mkdir(parents=True)
    (root / "cameras.txt").write_text("1 SIMPLE_PINHOLE 100 100 100 50 50\n")
    obs = {1: ("a.jpg", [1, 2, 3]), 2: ("sub/b.jpg", [1, 2, 3, 4]), 3: ("c.jpg", [2, 4])}
    lines, tracks = [], {}
    for iid, (name, pts) in obs.items():
        lines.append(f"{iid} 1 0 0 0 {iid} 0 0 1 {name}")
        lines.append(" ".join(f"{10 + k} {10 + k} {p}" for k, p in enumerate(pts)))
        for k, p in enumerate(pts):
            tracks.setdefault(p, []).append((iid, k))
    (root / "images.txt").write_text("\n".join(lines) + "\n")
    (root / "points3D.txt").write_text("".join(
        f"{p} 0 0 5 0 0 0 0.1 " + " ".join(f"{i} {k}" for i, k in t) + "\n" for p, t in tracks.items()))


def test_covisibility_from_a_real_colmap_model(tmp_path):
    _write_text_model(tmp_path / "model")
    pairs = pairs_from_covisibility(tmp_path / "model", num_matched=1)
    # a's most covisible image is b (3 shared points); c's is b (2); b's is a
    assert set(map(frozenset, pairs)) == {frozenset(("a.jpg", "sub/b.jpg")), frozenset(("c.jpg", "sub/b.jpg"))}
    all_pairs = pairs_from_spec(f"covisibility:{tmp_path / 'model'}:5", tmp_path)
    assert len(all_pairs) == 3
    with pytest.raises(UserError, match="COLMAP model folder not found"):
        pairs_from_covisibility(tmp_path / "nope")


@pytest.mark.shared
def test_retrieval_finds_overlapping_frames_and_separates_scenes(shared_data, tmp_path):
    """Lund frames 01–10 (a street walk) plus 5 Sceaux castle views: each image's 2 nearest
    neighbours must be from its own scene, and most Lund frames must retrieve an adjacent frame."""
    lund = [f"lund/{i:02d}.jpg" for i in range(1, 11)]
    sceaux = [f"sceaux/100_71{i:02d}.JPG" for i in range(0, 10, 2)]
    for n in lund:
        (tmp_path / "lund").mkdir(exist_ok=True)
        img = cv2.imread(str(shared_data / "scenes" / n), cv2.IMREAD_REDUCED_COLOR_2)
        cv2.imwrite(str(tmp_path / n), img)
    for n in sceaux:
        (tmp_path / "sceaux").mkdir(exist_ok=True)
        img = cv2.imread(str(shared_data / "eval/multiview" / n), cv2.IMREAD_REDUCED_COLOR_4)
        cv2.imwrite(str(tmp_path / n), img)
    names = lund + sceaux
    desc = vlad_descriptors(tmp_path, names, resize_max=512, max_features=1000)
    assert desc.shape == (15, 64 * 128)
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1, atol=1e-5)
    pairs = pairs_from_retrieval(tmp_path, names, 2, descriptors=desc)
    assert all(a.split("/")[0] == b.split("/")[0] for a, b in pairs), pairs
    adjacent = sum(any({a, b} == {lund[i], lund[i + 1]} for a, b in pairs) for i in range(len(lund) - 1))
    assert adjacent >= 6, pairs
    with pytest.raises(UserError, match="not among the images"):
        pairs_from_retrieval(tmp_path, names, 2, query_names=["x.jpg"], descriptors=desc)


def test_a_plain_path_is_a_pairs_file(tmp_path):
    """hloc's habit, `--pairs pairs.txt`, works like `file:pairs.txt`."""
    from fmrt_sfm.pairs import kind_of, pairs_from_spec

    _touch_images(tmp_path / "imgs", ["a.jpg", "b.jpg", "c.jpg"])
    p = tmp_path / "pairs.txt"
    p.write_text("a.jpg b.jpg\nb.jpg c.jpg\n")
    assert kind_of(str(p)) == "file" and kind_of("exhaustive") == "exhaustive" and kind_of("nope.txt") == ""
    assert pairs_from_spec(str(p), tmp_path / "imgs") == pairs_from_spec(f"file:{p}", tmp_path / "imgs")
    with pytest.raises(UserError, match="unknown pair spec"):
        pairs_from_spec(str(tmp_path / "missing.txt"), tmp_path / "imgs")


# -- pairs for a per-pair matcher (issue #41) ------------------------------------------------------
@pytest.mark.parametrize("names,expect", [
    ([f"{i:02d}.jpg" for i in range(1, 30)], True),                      # a numbered walk (lund)
    ([f"frame_{i:05d}.png" for i in range(0, 200, 2)], True),            # every second video frame
    ([f"IMG_{i}.JPG" for i in (412, 413, 415, 416)], True),              # a camera's numbering, a gap of 2
    (["IMG_1.JPG", "IMG_2.JPG", "IMG_9.JPG"], False),                    # a gap: not one capture
    (["a.jpg", "b.jpg", "c.jpg"], False),                                # no numbers
    (["x_1.jpg", "x_2.jpg", "y_1.jpg", "y_2.jpg"], False),               # two naming patterns in one folder
    (["left/1.jpg", "left/2.jpg", "right/1.jpg", "right/2.jpg"], True),  # one per folder
])
def test_a_sequence_is_told_from_its_names(names, expect):
    from fmrt_sfm.pairs import is_sequence

    assert is_sequence(names) is expect


def test_auto_spends_a_pair_budget_for_a_per_pair_matcher_only():
    from fmrt_sfm.pairs import AUTO_PER_PAIR_EXHAUSTIVE_MAX, auto_spec

    seq = [f"{i:03d}.jpg" for i in range(100)]
    coll = [f"photo_{c}.jpg" for c in "abcdefghijklmnopqrstuvwxyz"]
    assert auto_spec(seq[:30], per_pair=False) == "exhaustive"  # SIFT: pairs are nearly free
    assert auto_spec(seq, per_pair=False).startswith("retrieval:")
    assert auto_spec(seq[:AUTO_PER_PAIR_EXHAUSTIVE_MAX], per_pair=True) == "exhaustive"
    assert auto_spec(seq, per_pair=True).startswith("sequential:") and "+retrieval:" in auto_spec(seq, True)
    assert auto_spec(coll, per_pair=True).startswith("retrieval:")


def test_pair_specs_joined_by_plus_give_the_union(tmp_path):
    names = [f"{i:02d}.jpg" for i in range(1, 13)]
    _touch_images(tmp_path, names)
    a = pairs_from_spec("sequential:2", tmp_path, names)
    b = pairs_from_spec("sequential:1:4", tmp_path, names)
    u = pairs_from_spec("sequential:2+sequential:1:4", tmp_path, names)
    key = lambda ps: {tuple(sorted(p)) for p in ps}  # noqa: E731
    assert key(u) == key(a) | key(b) and len(u) == len(key(u))  # no pair twice
    with pytest.raises(UserError):
        pairs_from_spec("sequential:2+bogus:3", tmp_path, names)
