"""Weight files (fmrt_sfm.weights): fp16 round trip, config checks, and clear errors — never a
silently random model."""
from __future__ import annotations

import json

import pytest
import torch

from fmrt_sfm import FMRT, get_config, load_model, save_weights
from fmrt_sfm.weights import DEFAULT_WEIGHTS, FORMAT, WeightsError, read_weights


def _pair(seed=0, h=64, w=96):
    g = torch.Generator().manual_seed(seed)
    big = torch.nn.functional.interpolate(torch.rand(1, 1, 30, 40, generator=g), size=(120, 160), mode="bilinear")
    return big[..., :h, :w].contiguous(), big[..., 8:8 + h, 16:16 + w].contiguous()


def _trained_like(cfg):
    """A model whose BN statistics are not the defaults (so they must be stored too)."""
    torch.manual_seed(0)
    m = FMRT(cfg)
    with torch.no_grad():
        for mod in m.modules():
            if isinstance(mod, torch.nn.BatchNorm2d) and mod.running_mean is not None:
                mod.running_mean.uniform_(-0.1, 0.1)
                mod.running_var.uniform_(0.5, 1.5)
    return m.eval()


def _outputs(model, i0, i1):
    with torch.inference_mode():
        x0, x1 = model.extract(i0), model.extract(i1)
        return x0, x1, model({"image0": i0, "image1": i1})


def test_round_trip_fp16(tmp_path):
    cfg = get_config("tiny", match_threshold=0.0)
    m = _trained_like(cfg)
    path = save_weights(m, tmp_path / "sub" / "tiny.pt", card={"trained_on": "nothing", "steps": 0})
    assert path.is_file() and not list(path.parent.glob("*.tmp"))
    # on disk: our format, fp16 floats, integer buffers kept, config + card, JSON sidecar
    blob = torch.load(path, map_location="cpu", weights_only=True)
    assert blob["format"] == FORMAT
    floats = [v for v in blob["state_dict"].values() if v.is_floating_point()]
    assert floats and all(v.dtype == torch.float16 for v in floats)
    assert blob["state_dict"]["backbone.bn1.num_batches_tracked"].dtype == torch.long
    assert set(blob["state_dict"]) == set(m.state_dict())
    side = json.loads(path.with_suffix(".pt.json").read_text())
    assert side["config"] == json.loads(cfg.to_json()) and side["card"]["trained_on"] == "nothing"

    loaded = load_model(path)
    assert not loaded.training and loaded.config == cfg and loaded.card["steps"] == 0
    # exactly the fp16-rounded weights
    for k, v in m.state_dict().items():
        lv = loaded.state_dict()[k]
        exp = v.half().float() if v.is_floating_point() else v
        assert torch.equal(lv, exp), k
    # outputs equal the original within fp16 tolerance
    i0, i1 = _pair()
    a0, a1, a = _outputs(m, i0, i1)
    b0, b1, b = _outputs(loaded, i0, i1)
    for k in ("feat_c", "feat_f"):
        scale = a0[k].abs().max()
        assert (a0[k] - b0[k]).abs().max() <= 5e-3 * scale, k
    assert a["keypoints0"].shape[0] > 0
    # the same coarse cells match (threshold 0: pure MNN), fine positions agree to a small fraction of a px
    common = set(zip(a["i_ids"].tolist(), a["j_ids"].tolist())) & set(zip(b["i_ids"].tolist(), b["j_ids"].tolist()))
    assert len(common) >= 0.8 * len(a["i_ids"])
    # and a model built from the fp16-rounded weights gives *identical* outputs (nothing else is lost)
    m16 = FMRT(cfg).eval()
    m16.load_state_dict({k: v.half().float() if v.is_floating_point() else v for k, v in m.state_dict().items()})
    _, _, c = _outputs(m16, i0, i1)
    assert torch.equal(c["i_ids"], b["i_ids"]) and torch.equal(c["j_ids"], b["j_ids"])
    torch.testing.assert_close(c["keypoints1"], b["keypoints1"], rtol=0, atol=0)


def test_fp32_save_is_lossless(tmp_path):
    m = _trained_like(get_config("tiny"))
    loaded = load_model(save_weights(m, tmp_path / "w32.pt", half=False))
    for k, v in m.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k


def test_inference_settings_may_change_but_not_architecture(tmp_path):
    path = save_weights(_trained_like(get_config("tiny")), tmp_path / "tiny.pt")
    m = load_model(path, config=get_config("tiny", match_threshold=0.5, chunk_size=64))
    assert m.config.match_threshold == 0.5 and m.config.chunk_size == 64

    with pytest.raises(WeightsError) as e:
        load_model(path, config=get_config("cpu"))
    msg = str(e.value)
    assert "'tiny'" in msg and "'cpu'" in msg and str(path) in msg

    # same preset name, different architecture (an ablation): the message names the differing key
    with pytest.raises(WeightsError, match=r"coarse\.pwl"):
        load_model(path, config=get_config("tiny", ablation="no_pwl"))


def test_missing_weights_file_is_a_clear_error(tmp_path):
    missing = tmp_path / "no_such_weights.pt"
    with pytest.raises(WeightsError, match="no_such_weights.pt.*not found"):
        load_model(missing)
    with pytest.raises(WeightsError):
        load_model(missing, config=get_config("tiny"))
    if not DEFAULT_WEIGHTS.is_file():  # before the shipped weights exist: an error, not random weights
        with pytest.raises(WeightsError, match=DEFAULT_WEIGHTS.name):
            load_model()
    else:
        m = load_model()
        assert m.weights_path == str(DEFAULT_WEIGHTS)


@pytest.mark.parametrize("kind", ["garbage", "plain_state_dict", "missing_key", "bad_config", "wrong_shapes"])
def test_malformed_files_raise_weights_error(tmp_path, kind):
    m = _trained_like(get_config("tiny"))
    path = save_weights(m, tmp_path / "w.pt")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    if kind == "garbage":
        path.write_bytes(b"\x00garbage" * 100)
    elif kind == "plain_state_dict":
        torch.save(m.state_dict(), path)
    elif kind == "missing_key":
        blob["state_dict"].pop("coarse_transformer.self_layers.0.lpffn.mlp.0.weight")
        torch.save(blob, path)
    elif kind == "bad_config":
        blob["config"]["no_such_field"] = 1
        torch.save(blob, path)
    elif kind == "wrong_shapes":  # config says tiny, tensors come from a wider network
        wide = FMRT(get_config("tiny", d_coarse=64, **{"backbone.block_dims": (16, 24, 64)}))
        blob["state_dict"] = {k: v.half() if v.is_floating_point() else v for k, v in wide.state_dict().items()}
        torch.save(blob, path)
    with pytest.raises(WeightsError, match="w.pt"):
        load_model(path)
    if kind in ("garbage", "plain_state_dict", "bad_config"):
        with pytest.raises(WeightsError):
            read_weights(path)
