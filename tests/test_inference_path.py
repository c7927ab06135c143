"""One FMRT inference path (fmrt_sfm.inference): the matcher plugin, the hloc adapter and
``match_images`` give identical matches for the same conf, and the adapter's confs are the plugin's.

Real photos (tests/data/lund_320, 320×240: no resize at 840 px, so the plugin's original pixels
are the adapter's network pixels), the shipped weights. hloc is not installed; the ``hloc_pkg``
fixture (tests/conftest.py) gives the adapter the hloc pieces it meets.
"""
from __future__ import annotations

import importlib

import cv2
import numpy as np
import pytest
import torch

from fmrt_sfm import match_images
from fmrt_sfm.image import to_gray_float
from fmrt_sfm.matchers.registry import get_conf, load_matcher
from fmrt_sfm.model.fmb import CELL_OFFSET, COARSE_STRIDE
from fmrt_sfm.weights import DEFAULT_WEIGHTS, load_model


def _hloc_model(hloc_pkg, name):
    from fmrt_sfm.hloc_adapter import register

    conf = register(hloc_pkg)[name]
    base_model = importlib.import_module(f"{hloc_pkg}.utils.base_model")
    Model = base_model.dynamic_load(importlib.import_module(f"{hloc_pkg}.matchers"), conf["model"]["name"])
    return Model(conf["model"]).eval()


def _pairs(test_data):
    read = lambda n: cv2.imread(str(test_data / "lund_320" / n), cv2.IMREAD_GRAYSCALE)  # noqa: E731
    one, two = read("01.jpg"), read("02.jpg")
    zoom = np.ascontiguousarray(cv2.resize(one[60:180, 80:240], (320, 240), interpolation=cv2.INTER_CUBIC))
    return {"two frames": (one, two), "a 2x zoom": (one, zoom)}


@pytest.mark.parametrize("ours, hloc_name", [("fmrt", "fmrt"),
                                             pytest.param("fmrt-guided", "fmrt_guided", marks=pytest.mark.slow)])
@pytest.mark.slow
def test_plugin_hloc_adapter_and_api_give_identical_matches(hloc_pkg, test_data, ours, hloc_name):
    if not DEFAULT_WEIGHTS.is_file():
        pytest.skip(f"shipped FMRT weights {DEFAULT_WEIGHTS} not in this checkout")
    plugin = load_matcher(ours)
    adapter = _hloc_model(hloc_pkg, hloc_name)
    net = load_model(DEFAULT_WEIGHTS).train()  # match_images puts it in eval mode and back
    for what, (img0, img1) in _pairs(test_data).items():
        ref = plugin({"image0": img0, "image1": img1})
        assert len(ref["scores"]) > 50, what
        api = match_images(net, img0, img1, conf=ours)  # (with the name `ours` it is the plugin itself)
        # hloc's contract: 1×1×H×W gray in [0, 1] (the network image the plugin made), its image0 the
        # query, whose points FMRT refines: FMRT's image 1 is hloc's image0, and the outputs swap back
        with torch.no_grad():
            h = adapter({"image0": to_gray_float(img1), "image1": to_gray_float(img0)})
        to_px = lambda k: ((k + 0.5) * 1.0 - 0.5).numpy()  # noqa: E731 (hloc's rescale; scale 1 here)
        hloc = {"keypoints0": to_px(h["keypoints1"]), "keypoints1": to_px(h["keypoints0"]),
                "scores": h["scores"].numpy()}
        for k, a in (("keypoints0", "keypoints0"), ("keypoints1", "keypoints1"), ("scores", "confidence")):
            np.testing.assert_array_equal(api[a], ref[k], err_msg=f"{what}: {k} (match_images)")
            np.testing.assert_array_equal(hloc[k], ref[k], err_msg=f"{what}: {k} (hloc adapter)")
        grid = (ref["keypoints0"] - CELL_OFFSET) / COARSE_STRIDE
        on_grid = np.abs(grid - np.round(grid)).max() < 1e-3
        # the zoom's matches come from image 0 enlarged 2× by the scale search (off image 0's grid)
        assert on_grid == (what == "two frames"), what
    assert net.training  # the caller's mode is restored


def test_the_hloc_confs_are_the_plugins_named_confs(hloc_pkg):
    """One conf table: every hloc conf runs exactly its fmrt-sfm namesake's model options at the
    namesake's resolution; only hloc's own layout keys differ."""
    from fmrt_sfm.hloc_adapter import HLOC_ALIASES, register
    from fmrt_sfm.matchers.fmrt import FMRTMatcher

    confs = register(hloc_pkg)
    assert set(confs) == set(HLOC_ALIASES) >= {"fmrt", "fmrt_fast", "fmrt_rot", "fmrt_guided", "fmrt_aachen"}
    for name, conf in confs.items():
        ours = get_conf(HLOC_ALIASES[name][0])
        plugin = {**FMRTMatcher.default_conf, **ours["model"]}  # the options the plugin runs
        assert conf["model"] == {k: v for k, v in plugin.items() if k != "preprocessing"}, name
        assert conf["preprocessing"]["resize_max"] == ours["preprocessing"]["resize_max"], name
    assert confs["fmrt_rot"]["model"]["rotation_search"] and confs["fmrt_rot"]["model"]["scale_search"]
    assert confs["fmrt_guided"]["model"]["guided_matching"] == "epipolar"
    assert confs["fmrt_fast"]["preprocessing"]["resize_max"] == 640
