"""The ``rendered`` training source (fmrt_sfm.synthetic.source)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from fmrt_sfm.errors import UserError
from fmrt_sfm.synthetic.source import RenderedPairs, training_source
from fmrt_sfm.training.sources import SOURCES, build_sources
from fmrt_sfm.training.supervision import coarse_supervision
from fmrt_sfm.training.train import TrainConfig, collate

KEYS = {"image0", "image1", "mask0", "mask1", "valid0", "valid1", "depth0", "depth1", "K0", "K1", "T_0to1", "source"}


def _cfg(**kw):
    d = dict(sources={"rendered": {"photos": "none", "weight": 1.0}}, size=[160, 120], epoch_steps=2, batch_size=2)
    d.update(kw)
    return TrainConfig.from_dict(d)


def test_registered_and_built_from_train_config():
    ds = build_sources(_cfg())
    assert "rendered" in SOURCES
    item = ds[0]
    assert set(item) == KEYS and item["source"] == "rendered"
    assert item["image0"].shape == (1, 120, 160) and item["image0"].dtype == torch.float32
    assert 0 <= float(item["image0"].min()) and float(item["image0"].max()) <= 1
    assert item["depth0"].shape == (120, 160) and item["mask0"].shape == (15, 20)
    assert item["K0"].shape == (3, 3) and item["T_0to1"].shape == (4, 4)
    assert float(item["depth0"].max()) > 0


def _warp(item):
    d0 = item["depth0"].numpy().astype(np.float64)
    ys, xs = np.nonzero(d0 > 0)
    z = d0[ys, xs]
    K0, K1, T = (item[k].numpy().astype(np.float64) for k in ("K0", "K1", "T_0to1"))
    X1 = (np.stack([xs, ys, np.ones_like(xs)], 1) @ np.linalg.inv(K0).T * z[:, None]) @ T[:3, :3].T + T[:3, 3]
    p = X1 @ K1.T
    return xs, ys, p[:, :2] / p[:, 2:], X1[:, 2]


def test_pairs_are_geometrically_consistent_and_overlap():
    """Pixel + depth0 + K0 + T_0to1 lands in image 1 where depth1 has the same depth (for the
    pixels not occluded), and the image content agrees there."""
    import cv2

    ds = RenderedPairs(size=(160, 120), length=10, seed=1, min_overlap=0.3, photometric=0.0)
    for i in range(4):
        item = ds[i]
        xs, ys, p, z1 = _warp(item)
        H, W = 120, 160
        xi, yi = np.round(p[:, 0]).astype(int), np.round(p[:, 1]).astype(int)
        inb = (z1 > 0) & (xi >= 0) & (yi >= 0) & (xi < W) & (yi < H)
        d1 = item["depth1"].numpy()[yi[inb], xi[inb]]
        same = np.abs(d1 - z1[inb]) < 0.03 * z1[inb]
        assert same.sum() / len(xs) > 0.25  # min_overlap is measured the same way (quarter resolution)
        # without photometric changes, intensities at corresponding pixels agree
        g0 = item["image0"][0].numpy()[ys[inb][same], xs[inb][same]]
        m = p[inb][same].astype(np.float32)
        g1 = cv2.remap(item["image1"][0].numpy(), m[:, 0][None], m[:, 1][None], cv2.INTER_LINEAR)[0]
        shuffled = np.corrcoef(g0, np.random.default_rng(0).permutation(g1))[0, 1]
        assert np.corrcoef(g0, g1)[0, 1] > 0.8 and abs(shuffled) < 0.3


def test_supervision_finds_ground_truth_matches():
    ds = RenderedPairs(size=(160, 120), length=4, seed=2)
    batch = collate([ds[0], ds[1]])
    spv = coarse_supervision(batch)
    assert int(spv["spv_num_gt"].min()) > 20
    # every GT match: the warped cell centre of image 0 falls in the matched cell of image 1
    from fmrt_sfm.model.fmb import CELL_OFFSET, COARSE_STRIDE

    w = spv["spv_w_pt0"][spv["spv_b_ids"], spv["spv_i_ids"]]
    j = spv["spv_j_ids"]
    cx, cy = (j % 20) * COARSE_STRIDE + CELL_OFFSET, (j // 20) * COARSE_STRIDE + CELL_OFFSET
    half = COARSE_STRIDE / 2 + 1e-4
    assert torch.all((w[:, 0] - cx).abs() <= half) and torch.all((w[:, 1] - cy).abs() <= half)


def test_photometric_strength_changes_images():
    a = RenderedPairs(size=(96, 64), length=4, seed=5, photometric=0.0)[0]
    b = RenderedPairs(size=(96, 64), length=4, seed=5, photometric=1.0)[0]
    assert torch.equal(a["depth1"], b["depth1"])  # same geometry
    assert (a["image1"] - b["image1"]).abs().mean() > 0.01


def test_deterministic_per_index_and_epoch():
    a = RenderedPairs(size=(96, 64), length=8, seed=3, scenes_per_epoch=2)
    b = RenderedPairs(size=(96, 64), length=8, seed=3, scenes_per_epoch=2)
    x, y = a[5], b[5]
    for k in KEYS - {"source"}:
        assert torch.equal(x[k], y[k]), k
    assert not torch.equal(a[5]["image0"], a[6]["image0"])
    b.set_epoch(1)  # new epoch: new scenes
    assert not torch.equal(b[5]["depth0"], x["depth0"])


def test_viewpoint_change_grows_with_max_angle():
    def angles(max_angle):
        ds = RenderedPairs(size=(96, 64), length=16, seed=4, max_angle=max_angle, min_overlap=0.0)
        out = []
        for i in range(8):
            R = ds[i]["T_0to1"][:3, :3].double().numpy()
            out.append(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
        return np.median(out)

    assert angles(60.0) > angles(5.0) + 5


def test_mixes_with_megadepth_pairs_in_one_batch(tmp_path):
    from fmrt_sfm.datasets.megadepth import MegaDepthDataset, MegaDepthTraining
    from fmrt_sfm.synthetic.generate import generate_megadepth

    generate_megadepth(tmp_path / "md", seed=0, n_views=4, size=(160, 120), photos="none", min_overlap=0.0)
    md = MegaDepthTraining(MegaDepthDataset(tmp_path / "md"), (160, 120))
    r = RenderedPairs(size=(160, 120), length=2, seed=0)
    a, b = md[0], r[0]
    assert set(a) == set(b)
    batch = collate([a, b])
    assert batch["image0"].shape == (2, 1, 120, 160) and batch["source"] == ["megadepth", "rendered"]
    assert int(coarse_supervision(batch)["spv_num_gt"][1]) > 0


def test_bad_specs_are_user_errors(tmp_path):
    cfg = _cfg()
    with pytest.raises(UserError, match="unknown keys"):
        training_source({"photos": "none", "colour": 1}, cfg, 0)
    with pytest.raises(UserError, match="scene kind 'castle'.*object"):  # names the kinds there are
        training_source({"photos": "none", "scenes": ["castle"]}, cfg, 0)
    src = training_source({"photos": "none", "scenes": ["room", "object"], "object_angle": 30}, cfg, 0)
    assert src.kinds == ["room", "object"] and src.object_angle == 30.0
    ev = tmp_path / "shared" / "data" / "eval"
    ev.mkdir(parents=True)
    with pytest.raises(UserError, match="evaluation"):
        training_source({"photos": str(ev)}, cfg, 0)


def test_textures_from_training_photos_only(shared_data):
    from fmrt_sfm.training.sources import split_photos

    ds = training_source({"photos": str(shared_data / "photos")}, _cfg(), 0)
    train, val = split_photos(shared_data / "photos")
    assert ds.photo_paths == train and not set(val) & set(ds.photo_paths)
    item = ds[0]
    assert item["source"] == "rendered" and float(item["image0"].std()) > 0.02


def _rotation_deg(item):
    R = item["T_0to1"][:3, :3].double().numpy()
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def test_object_scenes_turn_around_boxes_by_up_to_object_angle_with_exact_geometry():
    """``object`` scenes: 2–5 boxes, every side a focus looked at from up to 80° off its normal;
    pairs turn by up to ``object_angle`` (not the rooms' max_angle), and the depth warp still
    lands on the same surface."""
    import cv2

    def turn(ds, i):
        _, c0, c1, _ = ds.sample_pair(i)
        R = c1.R @ c0.R.T
        return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))

    obj = RenderedPairs(size=(160, 120), length=16, seed=6, scenes=("object",), photometric=0.0)
    for k in range(6):
        sc = obj.scene(k)
        assert sc.kind == "object" and 2 <= len(sc.focus) // 4 <= 5  # four sides per box
        assert all(f.max_angle == 80.0 for f in sc.focus)
    narrow = RenderedPairs(size=(160, 120), length=16, seed=6, scenes=("object",), object_angle=20.0)
    wide = [turn(obj, i) for i in range(12)]
    assert max(wide) > 60 and max(turn(narrow, i) for i in range(12)) < 45  # 20° + rolls and look-at jitter
    for i in range(3):
        item = obj[i]
        xs, ys, p, z1 = _warp(item)
        xi, yi = np.round(p[:, 0]).astype(int), np.round(p[:, 1]).astype(int)
        inb = (z1 > 0) & (xi >= 0) & (yi >= 0) & (xi < 160) & (yi < 120)
        same = np.abs(item["depth1"].numpy()[yi[inb], xi[inb]] - z1[inb]) < 0.03 * z1[inb]
        assert same.sum() > 0.1 * len(xs)
        m = p[inb][same].astype(np.float32)
        g0 = item["image0"][0].numpy()[ys[inb][same], xs[inb][same]]
        g1 = cv2.remap(item["image1"][0].numpy(), m[:, 0][None], m[:, 1][None], cv2.INTER_LINEAR)[0]
        assert np.corrcoef(g0, g1)[0, 1] > 0.7


def test_a_kind_named_twice_gets_twice_the_share_of_scenes():
    src = RenderedPairs(size=(64, 48), length=4, scenes=["object", "object", "room", "street"], scenes_per_epoch=8)
    kinds = [src.scene(i).kind for i in range(8)]
    assert kinds.count("object") == 4 and kinds.count("room") == 2 and kinds.count("street") == 2
