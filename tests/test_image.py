"""Image inputs (fmrt_sfm.image): every input form gives the same network image and the same
matches; unreadable files raise ImageReadError naming the file; resize / pad-to-8 bookkeeping."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from fmrt_sfm import FMRT, get_config, match_images
from fmrt_sfm.image import ImageReadError, preprocess, read_image, resized_size, to_gray_float


def _color_texture(h, w, seed=0, cell=6):
    """Smooth random colour texture (uint8 RGB), real-image-like statistics at small sizes."""
    rng = np.random.default_rng(seed)
    small = rng.random((h // cell + 2, w // cell + 2, 3)).astype(np.float32)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return FMRT(get_config("tiny", match_threshold=0.0)).eval()


@pytest.fixture(scope="module")
def rgb_pair():
    big = _color_texture(200, 260, seed=1)
    return np.ascontiguousarray(big[:120, :176]), np.ascontiguousarray(big[16:136, 24:200])


def _same_matches(a, b):
    assert a["keypoints0"].shape == b["keypoints0"].shape
    np.testing.assert_array_equal(a["keypoints0"], b["keypoints0"])
    np.testing.assert_allclose(a["keypoints1"], b["keypoints1"], atol=1e-4)
    np.testing.assert_allclose(a["confidence"], b["confidence"], rtol=1e-5, atol=1e-7)


def test_all_input_forms_give_the_same_matches(model, rgb_pair, tmp_path):
    rgb0, rgb1 = rgb_pair
    p0, p1 = tmp_path / "a.png", tmp_path / "b.png"
    cv2.imwrite(str(p0), rgb0[:, :, ::-1])  # cv2 writes BGR
    cv2.imwrite(str(p1), rgb1[:, :, ::-1])
    gray0 = cv2.cvtColor(rgb0, cv2.COLOR_RGB2GRAY)
    gray1 = cv2.cvtColor(rgb1, cv2.COLOR_RGB2GRAY)
    forms = {
        "path": (p0, p1),
        "str": (str(p0), str(p1)),
        "rgb_uint8": (rgb0, rgb1),
        "rgba_uint8": (np.dstack([rgb0, np.full(rgb0.shape[:2], 255, np.uint8)]),
                       np.dstack([rgb1, np.full(rgb1.shape[:2], 255, np.uint8)])),
        "gray_uint8": (gray0, gray1),
        "gray_hw1": (gray0[:, :, None], gray1[:, :, None]),
        "float_tensor_hw": (torch.from_numpy(gray0).float() / 255, torch.from_numpy(gray1).float() / 255),
        "float_tensor_1hw": (torch.from_numpy(gray0)[None].float() / 255, torch.from_numpy(gray1)[None].float() / 255),
        "float_array": (gray0.astype(np.float32) / 255, gray1.astype(np.float32) / 255),
        "uint8_tensor": (torch.from_numpy(gray0), torch.from_numpy(gray1)),
    }
    ref_img = to_gray_float(gray0)
    results = {}
    for name, (a, b) in forms.items():
        torch.testing.assert_close(to_gray_float(a), ref_img, rtol=0, atol=1e-7, msg=name)
        results[name] = match_images(model, a, b, resize=None)
    ref = results["gray_uint8"]
    assert len(ref["confidence"]) > 0
    for name, r in results.items():
        _same_matches(r, ref)


def test_rgb_float_inputs_are_close_to_uint8(rgb_pair):
    """Float RGB (tensor C×H×W or H×W×3 float64 array) cannot round like uint8, but stay within half a level."""
    rgb0, _ = rgb_pair
    ref = to_gray_float(rgb0)
    t = torch.from_numpy(rgb0).permute(2, 0, 1).float() / 255
    assert (to_gray_float(t) - ref).abs().max() <= 0.51 / 255
    assert (to_gray_float(t[None]) - ref).abs().max() <= 0.51 / 255
    arr64 = rgb0 / 255.0  # numpy's default float64
    assert (to_gray_float(arr64) - ref).abs().max() <= 0.51 / 255
    assert to_gray_float(arr64).dtype == torch.float32


def test_uint16_arrays_are_scaled_to_unit_range():
    g = (np.arange(64 * 48).reshape(48, 64) % 251).astype(np.uint8)
    g16 = g.astype(np.uint16) * 257  # same image as 16-bit
    torch.testing.assert_close(to_gray_float(g16), to_gray_float(g), rtol=0, atol=1e-6)
    rgb16 = np.repeat(g16[:, :, None], 3, 2)
    torch.testing.assert_close(to_gray_float(rgb16), to_gray_float(g), rtol=0, atol=1e-4)


def test_jpeg_path_equals_its_decoded_rgb_array(model, tmp_path):
    """A photo passed as a path must give what its RGB array gives (as read by read_image / cv2)."""
    rgb = _color_texture(120, 160, seed=3, cell=3)
    p = tmp_path / "photo.jpg"
    cv2.imwrite(str(p), rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 80])
    decoded = read_image(p)
    assert decoded.shape == (120, 160, 3) and decoded.dtype == np.uint8
    np.testing.assert_array_equal(decoded, cv2.imread(str(p))[:, :, ::-1])
    torch.testing.assert_close(to_gray_float(p), to_gray_float(decoded), rtol=0, atol=0)
    np.testing.assert_array_equal(read_image(p, grayscale=True), cv2.cvtColor(decoded, cv2.COLOR_RGB2GRAY))
    _same_matches(match_images(model, p, p, resize=None), match_images(model, decoded, decoded, resize=None))


@pytest.mark.parametrize("kind", ["garbage", "empty", "truncated_jpg", "truncated_png", "text_as_png"])
def test_corrupt_file_raises_image_read_error_naming_it(tmp_path, kind):
    rgb = _color_texture(64, 80)
    p = tmp_path / f"bad_{kind}.{'png' if 'png' in kind else 'jpg'}"
    if kind == "garbage":
        p.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    elif kind == "empty":
        p.write_bytes(b"")
    elif kind == "text_as_png":
        p.write_text("this is not a picture\n")
    else:
        ext = ".jpg" if "jpg" in kind else ".png"
        ok, enc = cv2.imencode(ext, rgb)
        assert ok
        p.write_bytes(enc.tobytes()[: len(enc) * 2 // 3])
    for call in (lambda: read_image(p), lambda: read_image(p, grayscale=True), lambda: to_gray_float(p),
                 lambda: preprocess(p)):
        with pytest.raises(ImageReadError, match=str(p.name)):
            call()


def test_missing_file_and_bad_inputs(tmp_path):
    with pytest.raises(ImageReadError, match="nope.png"):
        read_image(tmp_path / "nope.png")
    with pytest.raises(ImageReadError, match="subdir"):
        (tmp_path / "subdir").mkdir()
        read_image(tmp_path / "subdir")
    with pytest.raises(ValueError):
        to_gray_float(np.zeros((4, 5, 2), np.uint8))
    with pytest.raises(ValueError):
        to_gray_float(torch.zeros(2, 1, 8, 8))  # a batch is not one image
    with pytest.raises(TypeError):
        to_gray_float([[0, 1], [1, 0]])


@pytest.mark.parametrize("w, h, resize, exp", [
    (517, 333, None, (512, 328)),
    (333, 517, None, (328, 512)),
    (1296, 968, 640, (640, 472)),  # 968·640/1296 = 478.0 → floored to 472
    (640, 480, 840, (840, 624)),   # upscaling: 630 → 624
    (5, 3, None, (8, 8)),          # never below one cell
])
def test_resized_size(w, h, resize, exp):
    assert resized_size(w, h, resize) == exp


def test_preprocess_odd_size_scale_and_padding():
    img = _color_texture(333, 517)
    p = preprocess(img, resize=None)
    assert p.image.shape == (1, 1, 328, 512) and p.original_size == (517, 333) and p.resized_size == (512, 328)
    assert p.mask.shape == (1, 41, 64) and bool(p.mask.all())
    torch.testing.assert_close(p.scale, torch.tensor([[517 / 512, 333 / 328]]))
    # padded to a bigger canvas: zeros outside, mask True exactly on cells that cover the image
    q = preprocess(img, resize=256, pad_to=(256, 256))
    nw, nh = q.resized_size
    assert (nw, nh) == (256, 160)
    assert q.image.shape == (1, 1, 256, 256)
    assert (q.image[..., nh:, :] == 0).all() and (q.image[..., :, nw:] == 0).all()
    exp = torch.zeros(1, 32, 32, dtype=torch.bool)
    exp[:, : nh // 8, : nw // 8] = True
    assert torch.equal(q.mask, exp)
    with pytest.raises(ValueError):
        preprocess(img, resize=256, pad_to=(250, 256))  # not a multiple of 8
    with pytest.raises(ValueError):
        preprocess(img, resize=256, pad_to=(128, 256))  # smaller than the image


def test_model_rejects_sizes_not_multiple_of_8(model):
    with pytest.raises(ValueError, match="multiple of 8"):
        model({"image0": torch.rand(1, 1, 60, 64), "image1": torch.rand(1, 1, 64, 64)})
