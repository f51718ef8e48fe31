"""Photos as model input: every mode and orientation, even picking, crop windows that map back exactly, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from unisplat.data.views import window_intrinsics
from unisplat.geometry.camera import intrinsics_from_fov, project, unproject
from unisplat.reconstruction.images import (
    centre_crop_box,
    images_from_arrays,
    list_images,
    load_images,
    original_intrinsics,
    read_image,
    select_evenly,
)


def gradient(h: int, w: int) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x * 255 // max(w - 1, 1), y * 255 // max(h - 1, 1), (x + y) % 256], -1).astype(np.uint8)


def test_every_mode_becomes_uint8_rgb(tmp_path):
    rgb = gradient(20, 30)
    Image.fromarray(rgb[..., 0]).save(tmp_path / "grey.png")
    rgba = np.concatenate([rgb, np.full((20, 30, 1), 255, np.uint8)], -1)
    rgba[:5, :, 3] = 0  # fully transparent rows become white
    Image.fromarray(rgba, "RGBA").save(tmp_path / "rgba.png")
    Image.fromarray(rgb[..., 0].astype(np.uint16) * 257).save(tmp_path / "deep.png")
    Image.fromarray(rgb).convert("P", palette=Image.Palette.ADAPTIVE).save(tmp_path / "pal.png")
    Image.fromarray(rgb).convert("CMYK").save(tmp_path / "cmyk.jpg", quality=95)
    grey, _ = read_image(tmp_path / "grey.png")
    assert grey.shape == (20, 30, 3) and grey.dtype == np.uint8
    np.testing.assert_array_equal(grey[..., 1], rgb[..., 0])
    out, _ = read_image(tmp_path / "rgba.png")
    assert (out[:5] == 255).all()
    np.testing.assert_array_equal(out[5:], rgb[5:])
    deep, _ = read_image(tmp_path / "deep.png")
    np.testing.assert_array_equal(deep[..., 2], rgb[..., 0])
    assert read_image(tmp_path / "pal.png")[0].shape == (20, 30, 3)
    cmyk, _ = read_image(tmp_path / "cmyk.jpg")
    assert cmyk.shape == (20, 30, 3) and np.abs(cmyk.astype(int) - rgb).mean() < 12


def test_exif_orientation_is_applied(tmp_path):
    rgb = gradient(20, 30)
    exif = Image.Exif()
    exif[0x0112] = 6  # the camera was turned: rotate 90° clockwise to display
    Image.fromarray(rgb).save(tmp_path / "turned.jpg", exif=exif, quality=100)
    Image.fromarray(rgb).save(tmp_path / "plain.jpg", quality=100)
    turned, reoriented = read_image(tmp_path / "turned.jpg")
    plain, plain_reoriented = read_image(tmp_path / "plain.jpg")
    assert reoriented and not plain_reoriented
    assert turned.shape == (30, 20, 3)
    np.testing.assert_array_equal(turned, np.rot90(plain, k=-1))  # clockwise


def test_views_are_picked_evenly_keeping_first_and_last():
    assert select_evenly(10, 3) == [0, 4, 9] or select_evenly(10, 3) == [0, 5, 9]
    assert select_evenly(5, 5) == [0, 1, 2, 3, 4] and select_evenly(3, None) == [0, 1, 2]
    assert select_evenly(20, 8)[0] == 0 and select_evenly(20, 8)[-1] == 19 and len(select_evenly(20, 8)) == 8
    with pytest.raises(ValueError, match=">= 1"):
        select_evenly(4, 0)


def test_a_folder_loads_sorted_picks_evenly_and_says_which(tmp_path):
    for i in range(6):
        Image.fromarray(gradient(40 + i, 60)).save(tmp_path / f"img_{i}.png")
    (tmp_path / "notes.txt").write_text("not an image")
    assert [p.name for p in list_images(tmp_path)] == [f"img_{i}.png" for i in range(6)]
    inputs = load_images(tmp_path, (16, 16), max_views=3)
    assert inputs.images.shape == (3, 3, 16, 16) and inputs.images.dtype == torch.float32
    assert 0.0 <= float(inputs.images.min()) and float(inputs.images.max()) <= 1.0
    assert inputs.names == ["img_0.png", "img_2.png", "img_5.png"] or inputs.names == ["img_0.png", "img_3.png", "img_5.png"]
    assert inputs.selection_summary().startswith("using 3 of 6 images: img_0.png")
    assert inputs.views[-1].original_hw == (45, 60)


def test_crop_window_maps_model_pixels_and_cameras_back_to_the_original():
    hw, model_hw = (300, 400), (64, 96)
    box = centre_crop_box(hw, model_hw)
    x0, y0, x1, y1 = box
    assert (x1 - x0) / (y1 - y0) == pytest.approx(96 / 64) and (x0 + x1) / 2 == 200 and (y0 + y1) / 2 == 150
    assert x0 == pytest.approx(0.0) and y0 == pytest.approx(150 - 400 / 3)
    K_model = intrinsics_from_fov(torch.tensor(0.7, dtype=torch.float64), torch.tensor(1.0, dtype=torch.float64), model_hw)
    K_orig = original_intrinsics(K_model, box, model_hw)
    torch.testing.assert_close(window_intrinsics(K_orig, box, model_hw), K_model)
    assert float(K_orig[0, 2]) == pytest.approx(200) and float(K_orig[1, 2]) == pytest.approx(150)
    # a 3-D point seen at model pixel (u', v') is seen at the mapped original pixel by the original camera
    depth = torch.full((1, 64, 96), 3.0, dtype=torch.float64)
    pts = unproject(depth, K_model[None]).reshape(1, -1, 3)
    uv_model, _ = project(pts, K_model[None], torch.eye(4, dtype=torch.float64)[None])
    uv_orig, _ = project(pts, K_orig[None], torch.eye(4, dtype=torch.float64)[None])
    from unisplat.reconstruction.images import InputImages, InputView

    inputs = InputImages(torch.zeros(1, 3, 64, 96), [InputView("a.png", 0, hw, box)], 1)
    torch.testing.assert_close(inputs.to_original_pixels(uv_model), uv_orig)


def test_an_integer_centre_crop_is_a_plain_slice_of_the_original():
    rgb = gradient(24, 40)
    inputs = images_from_arrays([rgb], ["v0"], (24, 24))
    assert inputs.views[0].box == (8.0, 0.0, 32.0, 24.0)
    np.testing.assert_array_equal((inputs.images[0].permute(1, 2, 0) * 255).round().byte().numpy(), rgb[:, 8:32])


def test_bad_inputs_are_errors_that_name_the_file(tmp_path):
    Image.fromarray(gradient(10, 10)).save(tmp_path / "good.png")
    (tmp_path / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n but not really")
    with pytest.raises(ValueError, match=r"cannot read image .*broken\.png"):
        load_images([tmp_path / "good.png", tmp_path / "broken.png"], (8, 8))
    full = tmp_path / "full.jpg"
    Image.fromarray(gradient(64, 64)).save(full, quality=90)
    (tmp_path / "cut.jpg").write_bytes(full.read_bytes()[:200])
    with pytest.raises(ValueError, match=r"cannot read image .*cut\.jpg"):
        read_image(tmp_path / "cut.jpg")
    with pytest.raises(ValueError, match=r"1 image\(s\) given \(.*good\.png\) but at least 2 are needed"):
        load_images(tmp_path / "good.png", (8, 8))
    with pytest.raises(FileNotFoundError, match=r"no image file at .*missing\.png"):
        load_images([tmp_path / "good.png", tmp_path / "missing.png"], (8, 8))
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match=r"empty holds no image files"):
        load_images(empty, (8, 8))
    other = tmp_path / "other"
    other.mkdir()
    Image.fromarray(gradient(10, 10)).save(other / "good.png")
    with pytest.raises(ValueError, match=r"share the file name\(s\) \['good\.png'\]"):
        load_images([tmp_path / "good.png", other / "good.png"], (8, 8))
