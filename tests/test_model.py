"""The FMRT network (issue #2): sizes, parameter counts, invariants of each block, gradients,
determinism and ablations. CPU, small sizes, random weights; the paper preset is only counted,
never run (except one 64×64 forward).

Parameter counts are checked against an independent derivation from the paper / docs/design.md
(``_expected_params``), not only against the number the code prints.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest
import torch

from fmrt_sfm import FMRT, get_config, match_images
from fmrt_sfm.config import ABLATIONS, FMRTConfig
from fmrt_sfm.image import preprocess
from fmrt_sfm.model.awpe import AWPE
from fmrt_sfm.model.backbone import ResNetFPN_8_2
from fmrt_sfm.model.fmb import FMB, coarse_grid
from fmrt_sfm.model.recformer import RecFormerStack
from fmrt_sfm.training.losses import fmrt_loss
from fmrt_sfm.training.supervision import coarse_supervision

LOFTR_PARAMS = 11_561_456  # kornia.feature.LoFTR(pretrained=None), the 11.56 M of LoFTR's paper
PAPER_PARAMS = 14_422_768  # regression guard: the paper preset as the code builds it (derivation below)


def n_params(m: torch.nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


# -- an independent parameter count, from the paper's equations as docs/design.md reads them -------
def _recformer_params(d: int, t) -> int:
    h = d // 2
    ks = t.dw_kernels
    if t.attention == "gpal":
        fpl = sum(d * k * k + d * h for k in ks)  # DW k×k (no bias) + 1×1 to C/2 (no bias)
        qkv = 2 * h * h + 2 * d * h + 2 * d * h  # Q3,Q5: C/2→C/2; K3,K5,V3,V5: C→C/2
        score = {"channel": 2 * (h * h + h), "token": 2 * (h + 1), "none": 0}[t.pwl]
        attn = fpl + qkv + score + d * d + 2 * d  # PWL merge C→C + LayerNorm
    else:
        attn = 4 * d * d + 2 * d  # LoFTR: q, k, v, merge + LayerNorm
    if t.lpffn_dw:
        hid = t.lpffn_hidden or d
        ffn = 2 * d * sum(k * k for k in ks) + 4 * d * sum(k * k for k in ks) + 8 * d * hid + hid * d
    else:
        ffn = 2 * d * 2 * d + 2 * d * d
    return attn + ffn


def _conv1d_stack_params(cin, hidden, cout) -> int:
    total, c = 0, cin
    for w in list(hidden) + [cout]:
        total += c * w + w
        c = w
    return total


def _expected_params(cfg: FMRTConfig) -> int:
    assert cfg.backbone.type == "resnetfpn"
    backbone = n_params(ResNetFPN_8_2(cfg.backbone.initial_dim, cfg.backbone.block_dims))
    pe = {"awpe": 2 * _conv1d_stack_params(1, cfg.awpe_hidden, cfg.d_coarse),
          "mlp": _conv1d_stack_params(2, cfg.awpe_hidden, cfg.d_coarse), "sinusoidal": 0, "none": 0}[cfg.pos_encoding]
    coarse = 2 * cfg.l1 * _recformer_params(cfg.d_coarse, cfg.coarse)  # one self + one cross per repetition
    fmb = 0
    if cfg.use_fmb:
        fmb = 2 * cfg.l2 * _recformer_params(cfg.d_fine, cfg.fine)
        if cfg.fine_concat_coarse:
            fmb += cfg.d_coarse * cfg.d_fine + cfg.d_fine + 2 * cfg.d_fine * cfg.d_fine + cfg.d_fine
    return backbone + pe + coarse + fmb


def _texture(h, w, seed=0, cell=5, batch=1):
    g = torch.Generator().manual_seed(seed)
    small = torch.rand(batch, 1, h // cell + 2, w // cell + 2, generator=g)
    return torch.nn.functional.interpolate(small, size=(h, w), mode="bicubic", align_corners=False).clamp(0, 1)


def _pair(h=64, w=96, dx=16, dy=8, seed=0, batch=1):
    """image1 = image0 shifted by (dx, dy) px (whole cells: GT by a translation homography)."""
    big = _texture(h + dy + 8, w + dx + 8, seed=seed, batch=batch)
    i0 = big[..., :h, :w].contiguous()
    i1 = big[..., dy:dy + h, dx:dx + w].contiguous()
    H = torch.tensor([[1.0, 0, -dx], [0, 1.0, -dy], [0, 0, 1.0]])[None].repeat(batch, 1, 1)
    return i0, i1, H


def _tiny(seed=0, **over) -> FMRT:
    torch.manual_seed(seed)
    return FMRT(get_config("tiny", **over)).eval()


def _unzero(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Give the zero-initialised layers (residual branch outputs, AWPE's last Conv1d; docs/design.md
    "Initialisation") random weights, i.e. the weights a model has once training has moved them."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            if p.dim() > 1 and not p.any():
                p.copy_(torch.empty_like(p).uniform_(-1, 1, generator=g) * (6.0 / sum(p.shape[:2])) ** 0.5)
    return model


# -- parameter counts -------------------------------------------------------------------------------
def test_backbone_is_loftr_resnetfpn_8_2():
    ours = ResNetFPN_8_2()  # paper widths 128 / 196 / 256
    assert abs(n_params(ours) - 5.92e6) <= 0.01e6
    from kornia.feature.loftr.backbone import ResNetFPN_8_2 as KorniaFPN

    ref = KorniaFPN({"initial_dim": 128, "block_dims": [128, 196, 256]})
    assert n_params(ours) == n_params(ref)
    sd_ours, sd_ref = ours.state_dict(), ref.state_dict()
    assert sd_ours.keys() == sd_ref.keys()
    assert all(sd_ours[k].shape == sd_ref[k].shape for k in sd_ref)
    # with LoFTR's weights the 1/8 output is LoFTR's exactly (the 1/2 map differs only in the
    # bilinear upsampling convention, which any-size inputs need)
    ours.load_state_dict(sd_ref)
    ours.eval(), ref.eval()
    x = _texture(64, 80)
    with torch.inference_mode():
        c_ours, f_ours = ours(x)
        c_ref, f_ref = ref(x)
    torch.testing.assert_close(c_ours, c_ref, rtol=1e-4, atol=1e-4)
    assert f_ours.shape == f_ref.shape == (1, 128, 32, 40)


def test_paper_preset_parameter_count():
    cfg = get_config("paper")
    m = FMRT(cfg)
    n = n_params(m)
    assert n == PAPER_PARAMS
    assert n == _expected_params(cfg)
    assert 10e6 < n < 20e6  # LoFTR 11.56 M; FMRT adds a second attention branch, PWL and the DW LPFFN
    # block by block
    assert n_params(m.backbone) == 5_915_888
    assert n_params(m.pos_encoding) == 2 * _conv1d_stack_params(1, (32, 64, 128), 256) == 87_040
    assert n_params(m.coarse_transformer) == 8 * _recformer_params(256, cfg.coarse) == 7_833_600
    assert n_params(m.fmb) == 586_240
    assert len(m.coarse_transformer.self_layers) == len(m.coarse_transformer.cross_layers) == 4  # L1
    # L2 = 2 RecFormer layers (one self, one cross: LoFTR's fine transformer), i.e. one repetition
    assert len(m.fmb.recformer.self_layers) == len(m.fmb.recformer.cross_layers) == cfg.l2 == 1
    assert (cfg.d_coarse, cfg.d_fine, cfg.window, cfg.match_threshold, cfg.beta, cfg.gamma) == (256, 128, 5, 0.2, 0.2, 8.0)


def test_tiny_and_cpu_presets_are_the_same_blocks():
    tiny = get_config("tiny")
    assert n_params(FMRT(tiny)) == _expected_params(tiny)
    cpu_cfg = get_config("cpu")
    cpu = FMRT(cpu_cfg)
    assert n_params(cpu.coarse_transformer) == 2 * 4 * _recformer_params(128, cpu_cfg.coarse)
    assert n_params(cpu.fmb) == 2 * 1 * _recformer_params(64, cpu_cfg.fine) + (128 * 64 + 64) + (2 * 64 * 64 + 64)
    assert n_params(cpu.pos_encoding) == 2 * _conv1d_stack_params(1, (32, 64), 128)
    assert n_params(cpu) < n_params(FMRT(get_config("paper"))) / 3


# expected sign of (ablation − full) on the paper preset
_DIRECTION = {"no_awpe": -1, "pe_sinusoidal": -1, "pe_mlp": -1, "linear_attention": -1, "no_pwl": -1,
              "no_lpffn_dw": -1, "no_fmb": -1, "dw_3_7": +1, "dw_5_7": +1, "full": 0}


def test_every_ablation_is_covered():
    assert set(_DIRECTION) == set(ABLATIONS)


@pytest.mark.parametrize("ablation", sorted(ABLATIONS))
def test_paper_ablation_parameter_counts(ablation):
    full = n_params(FMRT(get_config("paper")))
    cfg = get_config("paper", ablation=ablation)
    n = n_params(FMRT(cfg))
    assert n == _expected_params(cfg)
    assert np.sign(n - full) == _DIRECTION[ablation]


def test_ablation_deltas_known_values():
    full = get_config("paper")
    n = lambda a: n_params(FMRT(get_config("paper", ablation=a)))  # noqa: E731
    base = n("full")
    assert base - n("no_awpe") == 87_040
    assert n("pe_sinusoidal") == n("no_awpe")  # a table, no parameters
    # PWL scores: 2·(C/2·C/2 + C/2) per RecFormer; 8 coarse (C = 256) + 2 fine (C = 128)
    assert base - n("no_pwl") == 8 * 2 * (128 * 128 + 128) + 2 * 2 * (64 * 64 + 64)
    # 5×5 → 7×7 in FPL (C ch) and both LPFFN stages (2C, 4C): 24 weights per channel
    assert n("dw_3_7") - base == 24 * 7 * (8 * 256 + 2 * 128)
    assert n("dw_5_7") - n("dw_3_7") == 16 * 7 * (8 * 256 + 2 * 128)  # then 3×3 → 5×5: 16 more
    assert base - n("no_fmb") == n_params(FMB(full))


@pytest.mark.parametrize("ablation", sorted(ABLATIONS))
def test_every_ablation_builds_and_runs_tiny(ablation):
    torch.manual_seed(0)
    cfg = get_config("tiny", ablation=ablation, match_threshold=0.0)
    m = FMRT(cfg).eval()
    i0, i1, _ = _pair(48, 64)
    with torch.inference_mode():
        out = m({"image0": i0, "image1": i1})
    k = out["keypoints0"].shape[0]
    assert k > 0
    assert out["keypoints1"].shape == (k, 2) and out["confidence"].shape == (k,)
    assert torch.isfinite(out["keypoints1"]).all() and torch.isfinite(out["confidence"]).all()
    if ablation == "no_fmb":
        assert m.fmb is None and torch.equal(out["keypoints1"], out["keypoints1_coarse"])
    else:
        assert (out["keypoints1"] != out["keypoints1_coarse"]).any()


def test_paper_preset_single_forward_64px():
    torch.manual_seed(0)
    m = FMRT(get_config("paper", match_threshold=0.0, border_rm=0)).eval()
    i0, i1, _ = _pair(64, 64)
    with torch.inference_mode():
        x = m.extract(i0)
        out = m({"image0": i0, "image1": i1})
    assert x["feat_c"].shape == (1, 256, 8, 8) and x["feat_f"].shape == (1, 128, 32, 32)
    assert out["keypoints0"].shape[0] > 0 and torch.isfinite(out["keypoints1"]).all()


# -- end to end through the public API -------------------------------------------------------------
# the network's own points: no view search (it may rescale image 0 off its grid), no sub-pixel step
NETWORK_ONLY = {"model": {"name": "fmrt", "scale_search": False, "subpixel": None}}


@pytest.mark.parametrize("shape0, shape1, resize", [
    ((333, 517), (517, 333), None),
    ((517, 333), (333, 517), None),
    ((333, 517), (240, 322), None),  # different sizes, both non-square
    ((333, 517), (517, 333), 256),   # resized: scales differ per axis
])
def test_odd_sizes_end_to_end(shape0, shape1, resize):
    rng = np.random.default_rng(0)
    small = rng.random((140, 140)).astype(np.float32)
    big = (cv2.resize(small, (700, 700), interpolation=cv2.INTER_CUBIC).clip(0, 1) * 255).astype(np.uint8)
    a = big[5:5 + shape0[0], 11:11 + shape0[1]]
    b = big[19:19 + shape1[0], 3:3 + shape1[1]]
    m = _tiny(match_threshold=0.0)
    out = match_images(m, a, b, resize=resize, conf=NETWORK_ONLY)
    k0, k1, conf = out["keypoints0"], out["keypoints1"], out["confidence"]
    assert len(conf) > 0 and k0.shape == k1.shape == (len(conf), 2)
    assert k0.dtype == k1.dtype == np.float32
    for k, (h, w) in ((k0, shape0), (k1, shape1)):
        assert (k[:, 0] >= -0.5).all() and (k[:, 0] <= w - 0.5).all()
        assert (k[:, 1] >= -0.5).all() and (k[:, 1] <= h - 0.5).all()
    # image-0 keypoints are coarse cell centres 8·x + 4.5 in the network image, mapped back per axis
    p0 = preprocess(a, resize)
    sx, sy = p0.scale[0].tolist()
    cx = ((k0[:, 0] + 0.5) / sx - 0.5 - 4.5) / 8
    cy = ((k0[:, 1] + 0.5) / sy - 0.5 - 4.5) / 8
    np.testing.assert_allclose(cx, np.round(cx), atol=1e-3)
    np.testing.assert_allclose(cy, np.round(cy), atol=1e-3)
    assert (np.round(cx) >= 2).all() and (np.round(cx) < p0.resized_size[0] // 8 - 2).all()  # border_rm


def test_padding_cells_never_match_end_to_end():
    """Padded regions holding the *same* texture in both images still produce no match."""
    m = _tiny(match_threshold=0.0, border_rm=0)
    tex = _texture(64, 64, seed=3)
    i0 = torch.zeros(1, 1, 64, 96)
    i1 = torch.zeros(1, 1, 64, 96)
    i0[..., :, :64] = _texture(64, 64, seed=4)
    i1[..., :, :64] = _texture(64, 64, seed=4).roll(8, -1)
    i0[..., :, 64:] = tex[..., :, :32]  # "padding" columns 8..11, identical content in both images
    i1[..., :, 64:] = tex[..., :, :32]
    mask = torch.ones(1, 8, 12, dtype=torch.bool)
    mask[..., 8:] = False
    with torch.inference_mode():
        free = m({"image0": i0, "image1": i1})
        masked = m({"image0": i0, "image1": i1, "mask0": mask, "mask1": mask})
    pad = lambda ids: (ids % 12) >= 8  # noqa: E731
    assert pad(free["i_ids"]).any()  # without masks the padded cells do match: the test can fail
    assert masked["i_ids"].numel() > 0
    assert not pad(masked["i_ids"]).any() and not pad(masked["j_ids"]).any()


def test_one_mask_alone_is_honoured():
    m = _tiny(match_threshold=0.0, border_rm=0)
    i0, i1, _ = _pair(64, 96, seed=5)
    mask0 = torch.ones(1, 8, 12, dtype=torch.bool)
    mask0[..., 8:] = False
    with torch.inference_mode():
        out = m({"image0": i0, "image1": i1, "mask0": mask0})
    assert out["i_ids"].numel() > 0
    assert not ((out["i_ids"] % 12) >= 8).any()


def test_first_self_attention_step_runs_once_per_image_and_changes_nothing():
    """The RTB's first self-attention step depends on one image only: ``extract`` runs it, the pair
    stage starts after it, and the matches are those of the whole stack run per pair."""
    from fmrt_sfm.model.recformer import i2s

    m = _unzero(_tiny(match_threshold=0.0, border_rm=0), seed=3)
    i0, i1, _ = _pair(64, 96, seed=4)
    mask0 = torch.ones(1, 8, 12, dtype=torch.bool)
    mask0[..., 10:] = False  # padding on one side only
    calls = []
    hook = m.coarse_transformer.self_layers[0].register_forward_hook(lambda *a: calls.append(1))
    with torch.inference_mode():
        x0, x1 = m.extract(i0, mask0), m.extract(i1)
        assert len(calls) == 2
        out = m.match_extracted(x0, x1)
        assert len(calls) == 2  # not again per pair
        # the same dicts without the per-image step: the pair stage computes it itself
        strip = lambda x: {k: v for k, v in x.items() if k != "seq_c"}  # noqa: E731
        again = m.match_extracted(strip(x0), strip(x1))
        for k in ("i_ids", "j_ids", "keypoints1", "confidence"):
            assert torch.equal(out[k], again[k]), k
        # and the stack run whole on the AWPE features gives the same coarse features
        hw0, hw1 = tuple(x0["feat_c"].shape[-2:]), tuple(x1["feat_c"].shape[-2:])
        ma, mb = x0["mask_c"].flatten(1), x1["mask_c"].flatten(1)
        whole = m.coarse_transformer(i2s(x0["feat_c"]), i2s(x1["feat_c"]), hw0, hw1, ma, mb)
        split = m.coarse_transformer(x0["seq_c"], x1["seq_c"], hw0, hw1, ma, mb, first_self_done=True)
    hook.remove()
    assert out["i_ids"].numel() > 0
    for w, s_ in zip(whole, split):
        assert w[torch.isfinite(w)].abs().max() > 0.1
        torch.testing.assert_close(s_, w, rtol=1e-5, atol=1e-5)


def test_padding_tokens_cannot_leak_into_valid_tokens():
    """RecFormer stack: changing the features of padded cells changes no valid cell's output."""
    torch.manual_seed(0)
    cfg = get_config("tiny")
    stack = _unzero(RecFormerStack(32, cfg.coarse, 2)).eval()  # trained-like: not the identity
    g = torch.Generator().manual_seed(1)
    fa, fb = torch.randn(2, 7 * 9, 32, generator=g), torch.randn(2, 6 * 10, 32, generator=g)
    ma = torch.zeros(2, 7, 9, dtype=torch.bool)
    ma[0, :5, :7] = True
    ma[1, :7, :4] = True
    mb = torch.zeros(2, 6, 10, dtype=torch.bool)
    mb[0, :6, :10] = True
    mb[1, :3, :8] = True
    ma, mb = ma.flatten(1), mb.flatten(1)
    fa2 = torch.where(ma[..., None], fa, 100 * torch.randn(fa.shape, generator=g))
    fb2 = torch.where(mb[..., None], fb, 100 * torch.randn(fb.shape, generator=g))
    with torch.inference_mode():
        oa, ob = stack(fa, fb, (7, 9), (6, 10), ma, mb)
        oa2, ob2 = stack(fa2, fb2, (7, 9), (6, 10), ma, mb)
        oa3, _ = stack(fa2, fb2, (7, 9), (6, 10))  # without masks the padding does leak
    torch.testing.assert_close(oa[ma], oa2[ma], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(ob[mb], ob2[mb], rtol=1e-4, atol=1e-5)
    assert (oa3[ma] - oa[ma]).abs().max() > 1e-2


# -- AWPE -------------------------------------------------------------------------------------------
def test_awpe_is_fx_plus_fy():
    torch.manual_seed(0)
    d, h, w = 16, 5, 7
    pe = AWPE(d, (8, 12)).eval()
    with torch.no_grad():
        assert not pe.encoding(h, w).any()  # starts at 0 (docs/design.md, "Initialisation")
        for stack in (pe.enc_x, pe.enc_y):  # trained-like weights for the property below
            stack[-1].weight.normal_(0, 0.5)
            stack[-1].bias.normal_(0, 0.5)
    feat = torch.randn(2, d, h, w)
    with torch.no_grad():
        out = pe(feat)
        # F^X, F^Y from each coordinate alone (normalised to [-1, 1] by the map size)
        fx = torch.stack([pe.enc_x(torch.tensor([[[2 * x / (w - 1) - 1]]]))[0, :, 0] for x in range(w)], 1)
        fy = torch.stack([pe.enc_y(torch.tensor([[[2 * y / (h - 1) - 1]]]))[0, :, 0] for y in range(h)], 1)
    assert fx.shape == (d, w) and fy.shape == (d, h)
    for y in range(h):
        for x in range(w):
            torch.testing.assert_close(out[:, :, y, x] - feat[:, :, y, x], (fx[:, x] + fy[:, y]).expand(2, d),
                                       rtol=1e-5, atol=1e-5)
    # two independent stacks (not one shared encoder), and a non-constant encoding
    assert not torch.allclose(fx[:, : min(h, w)], fy[:, : min(h, w)])
    assert (fx[:, 0] - fx[:, -1]).abs().max() > 1e-3 and (fy[:, 0] - fy[:, -1]).abs().max() > 1e-3
    # F^X does not depend on the height (and vice versa)
    with torch.no_grad():
        e1, e2 = pe.encoding(3, w), pe.encoding(9, w)
    torch.testing.assert_close(e1[:, 0] - e1[:, 0, :1], e2[:, 0] - e2[:, 0, :1], rtol=1e-5, atol=1e-6)


def test_awpe_encoding_of_valid_cells_is_padding_invariant():
    torch.manual_seed(0)
    pe = _unzero(AWPE(16, (8, 12))).eval()
    mask = torch.zeros(1, 6, 16, dtype=torch.bool)
    mask[:, :, :8] = True  # 8 real columns, 8 padded
    with torch.no_grad():
        e = pe.encoding(6, 8)
        e_padded = pe.encoding(6, 16, mask=mask)[0, :, :, :8]
        e_unmasked = pe.encoding(6, 16)[:, :, :8]
    torch.testing.assert_close(e, e_padded, rtol=1e-4, atol=1e-4)
    assert not torch.allclose(e, e_unmasked, atol=1e-3)  # without the mask it would differ: the test can fail


# -- FMB ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("win", [3, 5, 7])
def test_fmb_window_geometry_known_answer(win):
    """Raw features (no RecFormer, no coarse merge): a unique feature at fine pixel 4·j + 2 + d of B
    moves P_B by exactly 2·d px, i.e. onto that fine pixel's centre; never beyond 2·(w//2) px."""
    cfg = get_config("tiny", window=win, l2=0, fine_concat_coarse=False)
    fmb = FMB(cfg).eval()
    r = win // 2
    c, hc, wc = cfg.d_fine, 5, 6
    e = torch.zeros(c)
    e[3] = 40.0  # e·e/√C = 400: a one-hot heatmap
    i_cell, j_cell = 2 * wc + 3, 3 * wc + 2  # A: (y=2, x=3); B: (y=3, x=2)
    cases = [(dx, dy) for dx in range(-r, r + 1) for dy in range(-r, r + 1)] + [(r + 1, 0), (0, -(r + 2))]
    grid1 = coarse_grid(hc, wc)
    for dx, dy in cases:
        f0 = torch.zeros(1, c, 4 * hc, 4 * wc)
        f1 = torch.zeros(1, c, 4 * hc, 4 * wc)
        f0[0, :, 4 * 2 + 2, 4 * 3 + 2] = e
        f1[0, :, 4 * 3 + 2 + dy, 4 * 2 + 2 + dx] = e
        with torch.no_grad():
            out = fmb((f0, f1), (None, None), {"b_ids": torch.tensor([0]), "i_ids": torch.tensor([i_cell]),
                                               "j_ids": torch.tensor([j_cell])}, (wc, wc))
        off = out["offset"][0]
        assert off.abs().max() <= 2 * r + 1e-5
        if max(abs(dx), abs(dy)) <= r:
            torch.testing.assert_close(off, torch.tensor([2.0 * dx, 2.0 * dy]), rtol=0, atol=1e-4)
            # the refined keypoint is the centre of the fine pixel holding the feature (pixel-centre convention)
            kp = grid1[j_cell] + off
            fine_px = torch.tensor([4 * 2 + 2 + dx, 4 * 3 + 2 + dy], dtype=torch.float32)
            torch.testing.assert_close(kp, 2 * fine_px + 0.5, rtol=0, atol=1e-4)
        else:  # outside the window: a flat heatmap, σ = 0
            torch.testing.assert_close(off, torch.zeros(2), rtol=0, atol=1e-4)


def test_linear_attention_feature_map_is_elu_plus_one_with_its_gradient():
    """φ = elu + 1 (eq. 3's kernel), its values and its gradient, including at x = 0 exactly."""
    import torch.nn.functional as F

    from fmrt_sfm.model.recformer import elu_feature_map

    x = torch.cat([torch.linspace(-30, 30, 601), torch.zeros(3)]).requires_grad_()
    y = x.detach().clone().requires_grad_()
    a, b = elu_feature_map(x), F.elu(y) + 1
    torch.testing.assert_close(a, b, rtol=2e-7, atol=2e-7)
    (a * torch.arange(len(a))).sum().backward()
    (b * torch.arange(len(b))).sum().backward()
    torch.testing.assert_close(x.grad, y.grad, rtol=1e-6, atol=1e-6)
    with torch.no_grad():  # the in-place path without autograd gives the same values
        torch.testing.assert_close(elu_feature_map(x.detach()), b.detach(), rtol=2e-7, atol=2e-7)


@pytest.mark.parametrize("win", [3, 5, 7])
def test_fmb_windows_hold_the_fine_map_and_zeros_outside_it(win):
    """Every tap of a cropped window is the fine-map value at fine pixel 4·cell + 2 + d, or zero
    where that lies outside the map (as zero padding would give), for cells at every edge."""
    from fmrt_sfm.model.fmb import crop_windows

    hc, wc, c, r = 3, 4, 2, win // 2
    f = torch.arange(2 * c * 4 * hc * 4 * wc, dtype=torch.float32).reshape(2, c, 4 * hc, 4 * wc) + 1
    cells = torch.arange(hc * wc).repeat(2)
    b = torch.arange(2).repeat_interleave(hc * wc)
    out = crop_windows(f, b, cells, wc, win)  # K×win²×C
    assert out.shape == (2 * hc * wc, win * win, c)
    outside = 0
    for k in range(len(cells)):
        cy, cx = 4 * (int(cells[k]) // wc) + 2, 4 * (int(cells[k]) % wc) + 2
        for t in range(win * win):
            y, x = cy + t // win - r, cx + t % win - r
            inside = 0 <= y < 4 * hc and 0 <= x < 4 * wc
            outside += not inside
            want = f[b[k], :, y, x] if inside else torch.zeros(c)
            assert torch.equal(out[k, t], want), (k, t)
    assert (outside > 0) == (r >= 2)  # w ≥ 5 reaches past the last fine row / column (the test can fail)


def test_fine_offsets_stay_inside_window():
    m = _tiny(match_threshold=0.0, border_rm=0)
    i0, i1, _ = _pair(64, 96, seed=2)
    r_px = 2 * (m.config.window // 2)
    with torch.inference_mode():
        out = m({"image0": i0, "image1": i1})
        assert out["keypoints1"].shape[0] > 0
        d = (out["keypoints1"] - out["keypoints1_coarse"]).abs()
        assert (d <= r_px + 1e-5).all() and (d > 0).any()
        # extreme fine features (peaked heatmaps) still stay inside
        x0, x1 = m.extract(i0), m.extract(i1)
        x0["feat_f"] = x0["feat_f"] * 1e3
        x1["feat_f"] = x1["feat_f"] * 1e3
        out = m.match_extracted(x0, x1)
        d = (out["keypoints1"] - out["keypoints1_coarse"]).abs()
    assert (d <= r_px + 1e-4).all()
    assert d.max() > 0.5 * r_px


def test_returned_heatmaps_are_the_distributions_behind_the_offsets():
    m = _tiny(match_threshold=0.0, border_rm=0)
    i0, i1, _ = _pair(64, 96, seed=2)
    with torch.inference_mode():
        plain = m({"image0": i0, "image1": i1})
        out = m({"image0": i0, "image1": i1}, return_heatmaps=True)
    assert "heatmap" not in plain
    heat = out["heatmap"]
    ww = m.config.window ** 2
    assert heat.shape == (out["keypoints1"].shape[0], ww)
    torch.testing.assert_close(heat.sum(1), torch.ones(len(heat)))
    torch.testing.assert_close(heat @ m.fmb.grid, out["expec_f"])  # eq. 12: expectation over the grid
    torch.testing.assert_close(out["keypoints1"], plain["keypoints1"])  # the argument changes nothing else


# -- training step ------------------------------------------------------------------------------------
def _train_step(model, seed=0):
    cfg = model.config
    i0, i1, H = _pair(64, 64, seed=seed)
    data = {"image0": i0, "image1": i1, "H_0to1": H}
    data.update(coarse_supervision(data))
    assert int(data["spv_num_gt"][0]) > 10
    model.train()
    out = model(data)
    losses = fmrt_loss(out, data, cfg, model.fmb.radius_px)
    assert torch.isfinite(losses["loss"]) and losses["loss_f"] > 0 and int(losses["num_fine"]) > 0
    losses["loss"].backward()
    return losses


def _adam_steps(model, steps):
    """``steps`` training steps with Adam (AdamW as in training, without weight decay, so that only
    gradients can move a weight; per-parameter step sizes move even tiny-gradient weights)."""
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    for s in range(steps):
        opt.zero_grad(set_to_none=True)
        _train_step(model, seed=s)
        opt.step()


def test_one_training_step_reaches_and_moves_every_parameter():
    torch.manual_seed(0)
    model = _unzero(FMRT(get_config("tiny")))
    before = {k: v.detach().clone() for k, v in model.state_dict().items()}
    _train_step(model)
    no_grad = [n for n, p in model.named_parameters() if p.grad is None or not (p.grad != 0).any()]
    assert not no_grad, f"no gradient reaches {no_grad}"
    torch.optim.Adam(model.parameters(), lr=1e-3).step()
    after = model.state_dict()
    unmoved = [n for n, _ in model.named_parameters() if torch.equal(before[n], after[n])]
    assert not unmoved
    # every block is among them (by name)
    for block in ("backbone.", "pos_encoding.enc_x", "pos_encoding.enc_y", "coarse_transformer.self_layers",
                  "coarse_transformer.cross_layers", "fmb.recformer", "fmb.down_proj", "fmb.merge_feat",
                  ".gpal.fpl", ".gpal.q", ".gpal.k", ".gpal.v", ".pwl.score", ".lpffn.dw1", ".lpffn.dw2", ".lpffn.mlp"):
        assert any(block in n for n, _ in model.named_parameters()), block


def test_training_from_the_shipped_initialisation_moves_every_parameter():
    """Zero-initialised residual branches and AWPE output: the untrained stacks are the identity.
    Step 1 then reaches only those zero layers (and everything on the identity path); from step 2 on,
    gradients reach every parameter. Nothing stays stuck at its initial value."""
    torch.manual_seed(0)
    model = FMRT(get_config("tiny"))
    zero_init = {n for n, p in model.named_parameters() if p.dim() > 1 and not p.any()}
    assert any(".lpffn.mlp.2." in n for n in zero_init) and any("pos_encoding.enc_x" in n for n in zero_init)
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    _adam_steps(model, 1)
    assert all(not torch.equal(before[n], p) for n, p in model.named_parameters() if n in zero_init)
    _adam_steps(model, 1)  # a fresh optimiser: only the new gradients count
    unmoved = [n for n, p in model.named_parameters() if torch.equal(before[n], p)]
    assert not unmoved, unmoved


def test_cpu_preset_training_step_frozen_trunk():
    torch.manual_seed(0)
    model = _unzero(FMRT(get_config("cpu")))
    trunk = model.backbone.trunk
    before = {k: v.detach().clone() for k, v in model.state_dict().items()}
    _train_step(model)
    assert not trunk.training  # frozen BN statistics even in train()
    trunk_names = {"backbone.trunk." + n for n, _ in trunk.named_parameters()}
    assert trunk_names
    for n, p in model.named_parameters():
        if n in trunk_names:
            assert not p.requires_grad and p.grad is None, n
        else:
            assert p.grad is not None and (p.grad != 0).any(), f"no gradient reaches {n}"
    # Adam (per-parameter step size): the attention query/key gradients of this preset are ~1e-9 at
    # random initialisation, 4 orders below the value/FFN ones; plain SGD would not move them in fp32
    torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3).step()
    after = model.state_dict()
    for k in before:
        if k.startswith("backbone.trunk."):
            assert torch.equal(before[k], after[k]), k  # weights and running statistics
        elif k in dict(model.named_parameters()):
            assert not torch.equal(before[k], after[k]), k


# -- batching and determinism -----------------------------------------------------------------------
def test_eval_batch_of_two_equals_two_single_calls():
    m = _tiny(match_threshold=0.0)
    i0, i1, _ = _pair(64, 96, seed=7, batch=2)
    with torch.inference_mode():
        both = m({"image0": i0, "image1": i1})
        singles = [m({"image0": i0[b:b + 1], "image1": i1[b:b + 1]}) for b in range(2)]
    assert both["batch_indexes"].numel() == sum(s["i_ids"].numel() for s in singles) > 0
    for b, s in enumerate(singles):
        sel = both["batch_indexes"] == b
        assert torch.equal(both["i_ids"][sel], s["i_ids"]) and torch.equal(both["j_ids"][sel], s["j_ids"])
        for k in ("keypoints0", "keypoints1", "confidence"):
            torch.testing.assert_close(both[k][sel], s[k], rtol=1e-4, atol=1e-4)


def test_fixed_seed_gives_identical_models_and_outputs():
    a, b, c = _tiny(seed=0), _tiny(seed=0), _tiny(seed=1)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert any(not torch.equal(sa[k], sc[k]) for k in sa)
    i0, i1, H = _pair(64, 64, seed=3)
    with torch.inference_mode():
        oa, ob = a({"image0": i0, "image1": i1}), b({"image0": i0, "image1": i1})
        oa2 = a({"image0": i0, "image1": i1})
    for k in ("keypoints0", "keypoints1", "confidence", "i_ids", "j_ids"):
        assert torch.equal(oa[k], ob[k]) and torch.equal(oa[k], oa2[k]), k
    # training forward (random fine-stage sampling) is reproducible under the same seed too
    data = {"image0": i0, "image1": i1, "H_0to1": H}
    data.update(coarse_supervision(data))
    res = []
    for _ in range(2):
        m = _tiny(seed=0).train()
        torch.manual_seed(123)
        out = m(data)
        res.append((out["i_ids"], out["j_ids"], fmrt_loss(out, data, m.config, m.fmb.radius_px)["loss"].detach()))
    assert all(torch.equal(x, y) for x, y in zip(res[0], res[1]))


# -- 1600 px, slow ------------------------------------------------------------------------------------
def _slow_requested(config) -> bool:
    """Slow tests run only when asked for: ``-m slow`` or FMRT_SLOW=1 (a plain ``pytest`` skips them)."""
    expr = config.getoption("markexpr") or ""
    return os.environ.get("FMRT_SLOW") == "1" or ("slow" in expr and "not slow" not in expr)


_FULL_1600 = textwrap.dedent(r"""
    import json, sys, time, numpy as np, cv2, torch
    torch.set_num_threads(int(sys.argv[2]))
    from fmrt_sfm import FMRT, get_config, match_images
    def hwm_mb():
        return int(next(l for l in open("/proc/self/status") if l.startswith("VmHWM")).split()[1]) / 1024
    rng = np.random.default_rng(0)
    big = (cv2.resize(rng.random((400, 450)).astype(np.float32), (1800, 1400), interpolation=cv2.INTER_CUBIC)
           .clip(0, 1) * 255).astype(np.uint8)
    a, b = big[:1200, :1600], big[100:1300, 150:1750]
    torch.manual_seed(0)
    m = FMRT(get_config(sys.argv[1], match_threshold=0.0)).eval()  # random weights: MNN matches only
    before = hwm_mb()
    t = time.time()
    out = match_images(m, a, b, resize=1600, conf={"model": {"name": "fmrt", "scale_search": False, "subpixel": None}})
    print(json.dumps({"matches": int(len(out["confidence"])), "growth_mb": hwm_mb() - before,
                      "seconds": time.time() - t, "kp_max": out["keypoints1"].max(0).tolist()}))
""")


@pytest.mark.slow
def test_full_model_at_1600px_runs_in_bounded_memory(request):
    """cpu preset (random weights) on a 1600×1200 pair at resize=1600: runs, matches inside the image,
    and peak memory stays far below a dense 30 000² score-matrix pipeline (≥ 4 × 3.4 GiB).
    Measured here: +2.9 GB (of which ~2 GB is the CMB at chunk_size 4096), 85 s on one core."""
    if not _slow_requested(request.config):
        pytest.skip("slow (several minutes): run with -m slow or FMRT_SLOW=1")
    env = dict(os.environ, OMP_NUM_THREADS="1", MALLOC_MMAP_THRESHOLD_="65536")
    res = subprocess.run([sys.executable, "-c", _FULL_1600, "cpu", "1"], capture_output=True, text=True, env=env,
                         timeout=3600)
    assert res.returncode == 0, res.stderr[-3000:]
    r = json.loads(res.stdout.strip().splitlines()[-1])
    assert r["matches"] > 0 and r["growth_mb"] < 5000, r
    assert r["kp_max"][0] <= 1599.5 and r["kp_max"][1] <= 1199.5, r


# -- the benchmark command (fmrt-sfm benchmark model) -------------------------------------------------
def test_benchmark_model_command_runs(tmp_path, capsys):
    """Smoke run of the real command: tiny preset, one small size, JSON with timings and memory."""
    from fmrt_sfm.cli import main

    out = tmp_path / "bench.json"
    rc = main(["benchmark", "model", "--models", "tiny", "--sizes", "64x48", "--repeats", "1",
               "--fine-matches", "7", "--threads", "1", "--json", str(out)])
    assert rc == 0
    table = capsys.readouterr().out
    assert "tiny" in table and "64x48" in table
    r = json.loads(out.read_text())["results"][0]
    assert r["model"] == "tiny" and r["size"] == [64, 48] and r["params"] == n_params(FMRT(get_config("tiny")))
    assert r["forced"]["matches"] == 7  # exactly K matches went through the fine stage
    stages = r["forced"]["stages_s"]
    assert set(stages) == {"backbone", "coarse_tf", "matching", "fine"}
    # the stage times are parts of the pair's time, and the peak holds the working memory
    assert all(v > 0 for v in stages.values()) and sum(stages.values()) <= 2 * r["forced"]["median_s"]
    assert r["peak_mb"] >= r["work_mb"] >= 0 and r["peak_mb"] > 4 * r["params"] / 2 ** 20
    assert main(["benchmark", "model", "--sizes", "65x48"]) == 2  # sides must be multiples of 8


def test_config_parts_cover_every_field_once_and_only_architecture_decides_fit(tmp_path):
    """architecture / inference / training parts (#17): each field in exactly one part; weights
    load into a config that differs in inference or training settings, not in architecture."""
    from dataclasses import fields, is_dataclass

    from fmrt_sfm import FMRT, get_config, load_model, save_weights
    from fmrt_sfm.config import config_parts
    from fmrt_sfm.weights import WeightsError

    cfg = get_config("tiny")
    parts = config_parts(cfg)

    def leaves(d, prefix=""):
        return {prefix + k for k, v in d.items() for _ in [0] if not isinstance(v, dict)} | \
            {x for k, v in d.items() if isinstance(v, dict) for x in leaves(v, prefix + k + ".")}

    def all_fields(c, prefix=""):
        out = set()
        for f in fields(c):
            v = getattr(c, f.name)
            out |= all_fields(v, prefix + f.name + ".") if is_dataclass(v) else {prefix + f.name}
        return out

    got = [leaves(p) for p in parts.values()]
    assert set().union(*got) == all_fields(cfg) and sum(map(len, got)) == len(all_fields(cfg))
    assert "match_threshold" in parts["inference"] and "beta" in parts["training"]
    assert parts["training"]["backbone"] == {"freeze": cfg.backbone.freeze}
    w = save_weights(FMRT(cfg), tmp_path / "t.pt")
    m = load_model(w, config=cfg.replace(match_threshold=0.5, beta=1.0, chunk_size=64))
    assert m.config.match_threshold == 0.5
    with pytest.raises(WeightsError, match=r"they differ in \['l1"):
        load_model(w, config=cfg.replace(l1=cfg.l1 + 1))


def _recformer_by_the_equations(layer, u, r, hw, u_mask=None, r_mask=None):
    """RecF(U, R) written literally from eqs. 2–8, both LPFFN concatenations materialised (the
    reference the forward must reproduce)."""
    import torch.nn.functional as F
    from fmrt_sfm.model.recformer import i2s, s2i

    def masked(x, m):
        return x if m is None else x * m[..., None].to(x.dtype)

    def attention(q, k, v):  # eq. 3, LoFTR's einsums
        Q, K = F.elu(q) + 1, F.elu(k) + 1  # φ = elu + 1
        if u_mask is not None:
            Q = Q * u_mask[:, :, None, None]
        if r_mask is not None:
            K, v = K * r_mask[:, :, None, None], v * r_mask[:, :, None, None]
        s = v.shape[1]
        kv = torch.einsum("bshd,bshv->bhdv", K, v / s)
        z = 1.0 / (torch.einsum("blhd,bhd->blh", Q, K.sum(dim=1)) + 1e-6)
        return torch.einsum("blhd,bhdv,blh->blhv", Q, kv, z) * s

    g, b, n, s = layer.gpal, u.shape[0], u.shape[1], r.shape[1]
    msgs = []
    for fpl, q, k, v in zip(g.fpl, g.q, g.k, g.v):
        qi = q(i2s(fpl.pw(fpl.dw(s2i(masked(u, u_mask), hw))))).view(b, n, g.nhead, -1)  # eq. 2
        msgs.append(attention(qi, k(r).view(b, s, g.nhead, -1), v(r).view(b, s, g.nhead, -1)).reshape(b, n, -1))
    p = layer.pwl
    a = torch.softmax(torch.stack([p.score[0](msgs[0]), p.score[1](msgs[1])], 0), 0)  # eq. 4
    m = p.norm(p.merge(torch.cat([a[0] * msgs[0], a[1] * msgs[1]], -1)))  # eq. 5
    lp = layer.lpffn
    x = s2i(masked(torch.cat([u, m], -1), u_mask), hw)  # eq. 6
    x = F.gelu(torch.cat([c(x) for c in lp.dw1.convs], 1))  # eq. 7
    x = F.gelu(torch.cat([c(x) for c in lp.dw2.convs], 1))
    return u + lp.mlp(i2s(x))  # eq. 8


@pytest.mark.parametrize("preset", ["tiny", "cpu"])
def test_recformer_forward_equals_the_equations_written_literally(preset):
    """The forward (LPFFN without materialised concatenations) computes eqs. 2–8 as written — with
    masks, self and cross, and gradients."""
    from fmrt_sfm.model.recformer import RecFormer

    cfg = get_config(preset)
    torch.manual_seed(0)
    layer = RecFormer(cfg.d_coarse, cfg.coarse)
    for prm in layer.parameters():  # no zero-initialised branch: every term must matter
        torch.nn.init.normal_(prm, std=0.2)
    hw = (6, 7)
    u = torch.randn(2, 42, cfg.d_coarse, requires_grad=True)
    r = torch.randn(2, 42, cfg.d_coarse)
    mask = torch.ones(2, 42, dtype=torch.bool)
    mask[1, 30:] = False
    for args in ((u, u, hw), (u, r, hw), (u, r, hw, mask, mask)):
        ref = _recformer_by_the_equations(layer, *args)
        out = layer(*args)
        torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-4)
        g_out, = torch.autograd.grad(out.square().sum(), u)
        g_ref, = torch.autograd.grad(ref.square().sum(), u)
        torch.testing.assert_close(g_out, g_ref, rtol=1e-3, atol=1e-3)
