"""--max-keypoints (issue #41): the cap keeps each image's keypoints matched in the most pairs, and
the database holds only matches between kept keypoints, re-indexed; the match files are untouched."""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from fmrt_sfm.errors import UserError
from fmrt_sfm.sfm.density import capped_readers, select_keypoints
from fmrt_sfm.sfm.reconstruct import ReconstructOptions, reconstruct

LUND = Path(__file__).resolve().parent / "data" / "lund_320"


def test_the_keypoints_matched_in_most_pairs_are_kept():
    counts = {"a": 5, "b": 4, "c": 3}
    matches = {("a", "b"): (np.array([[0, 0], [1, 1], [2, 2]]), np.array([0.9, 0.8, 0.7], np.float32)),
               ("a", "c"): (np.array([[1, 0], [4, 1]]), np.array([0.5, 0.95], np.float32)),
               ("b", "c"): (np.array([[1, 0], [3, 2]]), np.array([0.6, 0.6], np.float32))}
    kept = select_keypoints(counts, matches, 2)
    assert kept["a"].tolist() == [1, 4]  # 1 is in two pairs; then 4 (best score 0.95) over 0 (0.9) and 2
    assert kept["b"].tolist() == [0, 1]  # 1 in two pairs, then 0 (0.9) over 2 (0.7) and 3 (0.6)
    assert kept["c"].tolist() == [0, 1]  # 0 in two pairs, then 1 (0.95) over 2 (0.6)
    kp = {n: np.arange(c * 2, dtype=np.float32).reshape(c, 2) for n, c in counts.items()}
    get_kp, get_m, n_kept = capped_readers(counts, matches, kp.__getitem__, 2)
    assert n_kept == {"a": 2, "b": 2, "c": 2}
    assert np.array_equal(get_kp("a"), kp["a"][[1, 4]])
    assert get_m("a", "b").tolist() == [[0, 1]]  # (0, 0) and (2, 2) lost a keypoint
    assert get_m("c", "a").tolist() == [[0, 0], [1, 1]]  # the reverse order of a stored pair
    assert get_m("b", "c").tolist() == [[1, 0]]


@pytest.mark.slow
def test_a_capped_reconstruction_holds_at_most_n_keypoints_per_image(tmp_path):
    out = tmp_path / "rec"
    s = reconstruct(LUND, out, ReconstructOptions(matcher="sift", pairs="exhaustive", max_keypoints=300),
                    progress=False)
    h = hashlib.sha256((out / "matches" / "matches.h5").read_bytes()).hexdigest()
    with pycolmap.Database.open(out / "database.db") as db:
        ims = db.read_all_images()
        n = {im.image_id: db.num_keypoints_for_image(im.image_id) for im in ims}
        assert max(n.values()) == 300
        for i, a in enumerate(ims):
            for b in ims[i + 1:]:
                m = np.asarray(db.read_matches(a.image_id, b.image_id)).reshape(-1, 2)
                if len(m):
                    assert m[:, 0].max() < n[a.image_id] and m[:, 1].max() < n[b.image_id]
    assert s["images_registered"] >= 2
    # the same run without the cap matches nothing again: the match files are shared and unchanged
    full = reconstruct(LUND, tmp_path / "full", ReconstructOptions(matcher="sift", pairs="exhaustive",
                                                                   matches=str(out / "matches")), progress=False)
    assert hashlib.sha256((out / "matches" / "matches.h5").read_bytes()).hexdigest() == h
    with pycolmap.Database.open(tmp_path / "full" / "database.db") as db:
        assert max(db.num_keypoints_for_image(im.image_id) for im in db.read_all_images()) > 300
    assert full["images_registered"] >= 2


def test_a_cap_below_a_hundred_is_refused():
    with pytest.raises(UserError, match="--max-keypoints"):
        ReconstructOptions(max_keypoints=10).validate()
