"""The hloc adapter against hloc's documented contract (docs/conventions.md §4).

hloc is not on PyPI, so the ``hloc_pkg`` fixture (tests/conftest.py) reproduces the two pieces of
hloc the adapter meets — exactly what ``hloc.match_dense`` uses to load a dense matcher:
``dynamic_load(matchers, conf["model"]["name"])`` then ``Model(conf["model"]).eval()`` and
``model({"image0": ..., "image1": ...})``.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from fmrt_sfm import FMRT, get_config, save_weights
from fmrt_sfm.errors import UserError
from fmrt_sfm.model.fmb import CELL_OFFSET, COARSE_STRIDE

@pytest.fixture()
def tiny_weights(tmp_path):
    torch.manual_seed(0)
    return save_weights(FMRT(get_config("tiny")), tmp_path / "tiny.pt")


def _images():
    g = torch.Generator().manual_seed(0)
    base = torch.nn.functional.avg_pool2d(torch.rand(1, 1, 264, 344, generator=g), 5, 1, 2)
    return base[..., 4:244, 4:324].contiguous(), base[..., :240, 12:332].contiguous()  # 320×240, shifted


def test_register_makes_fmrt_loadable_like_match_dense(hloc_pkg, tiny_weights):
    from fmrt_sfm.hloc_adapter import register

    confs = register(hloc_pkg, weights=str(tiny_weights))
    import importlib

    matchers = importlib.import_module(f"{hloc_pkg}.matchers")
    base_model = importlib.import_module(f"{hloc_pkg}.utils.base_model")
    conf = confs["fmrt"]
    # the LoFTR-style conf layout hloc's match_dense reads
    assert set(conf) == {"output", "model", "preprocessing", "max_error", "cell_size"}
    assert conf["preprocessing"]["dfactor"] == 8 and conf["preprocessing"]["grayscale"] is True
    Model = base_model.dynamic_load(matchers, conf["model"]["name"])
    assert issubclass(Model, base_model.BaseModel)
    assert conf["model"]["scale_search"] is True  # as fmrt-sfm's `fmrt` conf; the contract below is without it
    # the network's own points (the sub-pixel step, tested in test_subpixel.py, would move them)
    model = Model({**conf["model"], "match_threshold": 0.0, "scale_search": False, "subpixel": None}).eval()
    image0, image1 = _images()
    with torch.no_grad():
        pred = model({"image0": image0, "image1": image1})
    assert set(pred) == {"keypoints0", "keypoints1", "scores"}
    m = len(pred["scores"])
    assert m > 0 and pred["keypoints0"].shape == (m, 2) and pred["keypoints1"].shape == (m, 2)
    # refined points on image 0's side (hloc's convention), grid points on image 1's side
    g1 = (pred["keypoints1"].numpy() - CELL_OFFSET) / COARSE_STRIDE
    np.testing.assert_allclose(g1, np.round(g1), atol=1e-4)
    g0 = (pred["keypoints0"].numpy() - CELL_OFFSET) / COARSE_STRIDE
    assert np.abs(g0 - np.round(g0)).max() > 1e-3
    # and it is FMRT with the images swapped
    net = model.net
    with torch.no_grad():
        ref = net({"image0": image1, "image1": image0})
    np.testing.assert_allclose(pred["keypoints1"].numpy(), ref["keypoints0"].numpy(), atol=1e-5)
    np.testing.assert_allclose(pred["keypoints0"].numpy(), ref["keypoints1"].numpy().clip(-0.5, 319.5), atol=1e-5)
    np.testing.assert_allclose(pred["scores"].numpy(), ref["confidence"].numpy(), atol=1e-6)
    # hloc's pipeline then rescales with (k + .5) * scale - .5, which our pixel-centre output supports
    assert pred["keypoints0"].min() >= -0.5 and pred["keypoints0"][:, 0].max() <= 319.5


def test_adapter_pads_sizes_that_are_not_multiples_of_8(hloc_pkg, tiny_weights):
    from fmrt_sfm.hloc_adapter import register

    conf = register(hloc_pkg, weights=str(tiny_weights))["fmrt_aachen"]
    import importlib

    base_model = importlib.import_module(f"{hloc_pkg}.utils.base_model")
    Model = base_model.dynamic_load(importlib.import_module(f"{hloc_pkg}.matchers"), "fmrt")
    model = Model({**conf["model"], "match_threshold": 0.0, "max_num_matches": 3}).eval()
    image0, image1 = _images()
    with torch.no_grad():
        pred = model({"image0": image0[..., :237, :317], "image1": image1[..., :235, :301]})
    assert len(pred["scores"]) <= 3
    assert pred["keypoints0"][:, 0].max() <= 316.5 and pred["keypoints1"][:, 1].max() <= 234.5


def test_register_without_hloc_is_a_clear_error():
    from fmrt_sfm.hloc_adapter import register

    with pytest.raises(UserError, match="not importable.*install hloc"):
        register("hloc_that_is_not_installed")


def _load(hloc_pkg, name, **model_conf):
    import importlib

    from fmrt_sfm.hloc_adapter import register

    conf = register(hloc_pkg)[name]
    base_model = importlib.import_module(f"{hloc_pkg}.utils.base_model")
    Model = base_model.dynamic_load(importlib.import_module(f"{hloc_pkg}.matchers"), conf["model"]["name"])
    return Model({**conf["model"], **model_conf}).eval()


@pytest.mark.slow
def test_fmrt_rot_conf_matches_a_query_turned_by_a_quarter(hloc_pkg, test_data):
    """hloc's `fmrt_rot` conf (shipped weights) on a query photo turned by 90°: its refined
    keypoints0, turned back, agree with the upright pair's epipolar geometry, and it finds many
    more consistent matches than the plain conf on the same turned pair."""
    import cv2

    def load(name):
        img = cv2.imread(str(test_data / "lund_320" / name), cv2.IMREAD_GRAYSCALE)
        return img

    q, ref = load("02.jpg"), load("01.jpg")
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).float()[None, None] / 255.0  # noqa: E731
    turned = np.rot90(q, 1)  # 90° counter-clockwise
    rot, plain = _load(hloc_pkg, "fmrt_rot"), _load(hloc_pkg, "fmrt")
    with torch.no_grad():
        up = plain({"image0": t(q), "image1": t(ref)})
        out = rot({"image0": t(turned), "image1": t(ref)})
        bad = plain({"image0": t(turned), "image1": t(ref)})
    k_up0, k_up1 = up["keypoints0"].numpy().astype(np.float64), up["keypoints1"].numpy().astype(np.float64)
    F, _ = cv2.findFundamentalMat(k_up0, k_up1, cv2.USAC_MAGSAC, 1.0, 0.999, 10000)
    k0 = out["keypoints0"].numpy()
    assert len(k0) >= 50 and k0[:, 0].max() <= turned.shape[1] - 0.5 and k0[:, 1].max() <= turned.shape[0] - 0.5
    # a point (x, y) of rot90(A) is (W−1−y, x) in A
    k0_up = np.stack([q.shape[1] - 1 - k0[:, 1], k0[:, 0]], -1)
    lines = cv2.computeCorrespondEpilines(k0_up.reshape(-1, 1, 2).astype(np.float32), 1, F).reshape(-1, 3)
    k1 = out["keypoints1"].numpy()
    dist = np.abs((lines[:, :2] * k1).sum(1) + lines[:, 2]) / np.linalg.norm(lines[:, :2], axis=1)
    assert np.median(dist) < 2.0, np.median(dist)

    def consistent(p):
        a, b = p["keypoints0"].numpy().astype(np.float64), p["keypoints1"].numpy().astype(np.float64)
        if len(a) < 8:
            return 0
        _, inl = cv2.findFundamentalMat(a, b, cv2.USAC_MAGSAC, 1.0, 0.999, 10000)
        return 0 if inl is None else int(inl.sum())

    assert consistent(bad) < 0.5 * consistent(out)


@pytest.mark.slow
def test_fmrt_conf_searches_scale_as_fmrt_sfms_fmrt_conf(hloc_pkg, test_data):
    """hloc's `fmrt` conf (shipped weights) on a query that is a 2× zoom of the reference: the
    scale search finds the zoom (refined keypoints0 in the query, grid keypoints1 in the
    reference, both in hloc's input pixels), and gives the same matches as fmrt-sfm's `fmrt`
    conf with the images swapped; without the search far fewer are correct."""
    import cv2

    from fmrt_sfm.matchers.registry import get_conf, load_matcher

    ref = cv2.imread(str(test_data / "lund_320" / "01.jpg"), cv2.IMREAD_GRAYSCALE)
    zoom = cv2.resize(ref[60:180, 80:240], (320, 240), interpolation=cv2.INTER_CUBIC)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).float()[None, None] / 255.0  # noqa: E731

    def correct(k_ref, k_zoom):  # pixel centres: x_zoom = 2·(x_ref + 0.5 − (80, 60)) − 0.5
        want = 2 * (k_ref + 0.5 - np.array([80, 60])) - 0.5
        return int((np.linalg.norm(k_zoom - want, axis=1) < 3).sum())

    with torch.no_grad():
        out = _load(hloc_pkg, "fmrt")({"image0": t(zoom), "image1": t(ref)})
        plain = _load(hloc_pkg, "fmrt", scale_search=False)({"image0": t(zoom), "image1": t(ref)})
    n = correct(out["keypoints1"].numpy(), out["keypoints0"].numpy())
    assert n > 30 and n > 0.7 * len(out["scores"])
    assert correct(plain["keypoints1"].numpy(), plain["keypoints0"].numpy()) < 0.5 * n
    conf = get_conf("fmrt")
    conf["model"]["preprocessing"] = {"resize_max": None}  # hloc resizes before the model; here none
    ours = load_matcher(conf)({"image0": ref, "image1": zoom})
    np.testing.assert_allclose(np.sort(ours["keypoints0"], 0), np.sort(out["keypoints1"].numpy(), 0), atol=1e-3)
    np.testing.assert_allclose(np.sort(ours["keypoints1"], 0), np.sort(out["keypoints0"].numpy(), 0), atol=1e-3)
