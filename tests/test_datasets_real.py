"""The real data in ../shared/data passes `datasets check` for its format, and the readers'
geometry agrees with the images (SIFT matches obey the GT homography / epipolar geometry)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from fmrt_sfm.datasets import registry
from fmrt_sfm.datasets.spec import check_report

pytestmark = pytest.mark.shared

ROOTS = [  # format, path under shared/data, max_decode (None: everything), expected pairs
    ("scannet", "eval/scannet", None, 15),
    ("oxford", "eval/homography/graffiti", None, 1),
    ("evd", "eval/homography/evd", None, 7),
    ("multiview", "eval/multiview/sceaux", 3, 55),
    ("7scenes", "eval/rgbd/7scenes_stairs", None, 8),
    ("folder", "scenes/lund", 5, 28),
    ("folder", "photos", 3, 88),
]


@pytest.mark.parametrize("fmt,sub,max_decode,n_pairs", ROOTS, ids=[f"{f}:{s}" for f, s, _, _ in ROOTS])
def test_real_data_passes_check(shared_data, fmt, sub, max_decode, n_pairs):
    rep = check_report(fmt, shared_data / sub, max_decode=max_decode)
    assert rep.ok, "\n".join(map(str, rep.problems))
    assert rep.pairs == n_pairs


def _sift_matches(img0, img1, ratio=0.8):
    sift = cv2.SIFT_create(4000)
    g = [cv2.cvtColor(i, cv2.COLOR_RGB2GRAY) if i.ndim == 3 else i for i in (img0, img1)]
    (k0, d0), (k1, d1) = (sift.detectAndCompute(x, None) for x in g)
    good = [m for m, n in cv2.BFMatcher().knnMatch(d0, d1, k=2) if m.distance < ratio * n.distance]
    p0 = np.float64([k0[m.queryIdx].pt for m in good])
    p1 = np.float64([k1[m.trainIdx].pt for m in good])
    return p0, p1  # OpenCV keypoints use the pixel-centre convention, like our K and H


def _epipolar_px(p0, p1, K0, K1, T):
    """Symmetric point-to-epipolar-line distance in pixels."""
    t = T[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = np.linalg.inv(K1).T @ tx @ T[:3, :3] @ np.linalg.inv(K0)
    h0, h1 = np.c_[p0, np.ones(len(p0))], np.c_[p1, np.ones(len(p1))]
    l1, l0 = h0 @ F.T, h1 @ F
    d1 = np.abs((l1 * h1).sum(1)) / np.linalg.norm(l1[:, :2], axis=1)
    d0 = np.abs((l0 * h0).sum(1)) / np.linalg.norm(l0[:, :2], axis=1)
    return 0.5 * (d0 + d1)


def test_graffiti_homography_agrees_with_the_images(shared_data):
    s = registry.open_dataset("oxford", shared_data / "eval/homography/graffiti")[0]
    p0, p1 = _sift_matches(s["image0"], s["image1"])
    assert len(p0) > 100

    def inlier_share(H):
        q = np.c_[p0, np.ones(len(p0))] @ H.T
        return np.mean(np.linalg.norm(q[:, :2] / q[:, 2:] - p1, axis=1) < 3)

    good = inlier_share(s["H_0to1"])
    shifted = inlier_share(np.array([[1, 0, 4.0], [0, 1, 0], [0, 0, 1]]) @ s["H_0to1"])
    assert good > 0.5 and shifted < 0.5 * good, (good, shifted)


def test_sceaux_poses_agree_with_the_images(shared_data):
    """Name mapping (images/000NN.jpg → NN-th photo), R world→cam, C centre and K are consistent:
    SIFT matches lie on the GT epipolar lines; a neighbouring pair's pose does not fit."""
    ds = registry.open_dataset("multiview", shared_data / "eval/multiview/sceaux", resize_max=1000)
    names = ds.names()
    s = ds[names.index(("100_7100.JPG", "100_7101.JPG"))]
    wrong = ds[names.index(("100_7100.JPG", "100_7105.JPG"))]
    assert np.allclose(s["scale0"], [2832 / 1000, 2128 / 751])  # per-axis original / stored
    p0, p1 = _sift_matches(s["image0"], s["image1"])
    assert len(p0) > 100
    e_good = _epipolar_px(p0, p1, s["K0"], s["K1"], s["T_0to1"])
    e_wrong = _epipolar_px(p0, p1, s["K0"], s["K1"], wrong["T_0to1"])
    assert np.mean(e_good < 2) > 0.5, np.median(e_good)
    assert np.median(e_wrong) > 4 * np.median(e_good)


def test_scannet_values_match_the_pairs_file(shared_data):
    root = shared_data / "eval/scannet"
    ds = registry.open_dataset("scannet", root)
    line = (root / "pairs_with_gt.txt").read_text().splitlines()[4].split()
    s = ds[4]
    assert (s["name0"], s["name1"]) == (line[0], line[1])
    v = np.array(line[2:], float)
    assert np.allclose(s["K0"], v[2:11].reshape(3, 3)) and np.allclose(s["K1"], v[11:20].reshape(3, 3))
    assert np.allclose(s["T_0to1"], v[20:36].reshape(4, 4))
    assert s["image0"].shape == (968, 1296, 3)


def test_7scenes_depth_and_poses(shared_data):
    from fmrt_sfm.datasets import rgbd7scenes as S

    root = shared_data / "eval/rgbd/7scenes_stairs"
    assert len(S.list_frames(root, "test")) == 6 and len(S.list_frames(root, "train")) == 6
    assert len(registry.open_dataset("7scenes", root, pairs="query-to-map")) == 36
    s = registry.open_dataset("7scenes", root)[0]
    d = s["depth0"]
    assert d.dtype == np.float32 and 0.5 < np.mean(d > 0) < 1
    assert 0.2 < np.percentile(d[d > 0], 5) and np.percentile(d[d > 0], 95) < 6.0  # metres, indoor stairs
    raw = S.load_frame(root, s["name0"], depth="raw")["depth"]
    assert np.isclose(raw[240, 320], d[240, 320])  # principal ray unchanged by registration
    # consecutive frames of one sequence: small relative motion
    assert np.linalg.norm(s["T_0to1"][:3, 3]) < 0.5
