"""VGGT preprocessing geometry and the conversion of VGGT's exact output format to shard teacher fields."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from teacher_scenes import perfect_vggt_outputs, room
from unisplat.data.synthetic.generate import render_views, single_thread
from unisplat.data.teachers.vggt_convert import preprocess_images, vggt_frame, vggt_to_shard_fields
from unisplat.geometry.camera import encode_pose, relative_viewmats, unproject


@pytest.mark.parametrize(
    "hw, mode, resized, input_hw, offset",
    [
        ((64, 64), "crop", (518, 518), (518, 518), (0, 0)),
        ((48, 64), "crop", (392, 518), (392, 518), (0, 0)),  # 48·518/64/14 = 27.75 -> 28 · 14
        ((96, 64), "crop", (784, 518), (518, 518), (0, -133)),  # 55.5 rounds half to even -> 56; (784-518)//2
        ((96, 64), "pad", (518, 350), (518, 518), (84, 0)),  # 24.67 -> 25 · 14 = 350 wide, (518-350)//2
        ((32, 48), "pad", (350, 518), (518, 518), (0, 84)),
    ],
)
def test_vggt_frame_follows_vggts_resize_crop_and_pad_rule(hw, mode, resized, input_hw, offset):
    frame = vggt_frame(hw, mode)
    assert (frame.resized_hw, frame.input_hw, frame.offset) == (resized, input_hw, offset)
    assert all(s % 14 == 0 for s in frame.resized_hw + frame.input_hw)


def test_vggt_frame_rejects_bad_modes_and_extreme_aspect_ratios():
    with pytest.raises(ValueError, match="mode must be one of"):
        vggt_frame((32, 32), "stretch")
    with pytest.raises(ValueError, match="aspect ratio too extreme"):
        vggt_frame((2, 1000), "crop")


def test_preprocessing_is_pil_bicubic_then_centre_crop_or_white_pad():
    rng = np.random.default_rng(0)
    rgb8 = rng.integers(0, 256, size=(2, 96, 64, 3), dtype=np.uint8)
    images = torch.from_numpy(rgb8).permute(0, 3, 1, 2).float() / 255
    reference = np.stack([np.asarray(Image.fromarray(im).resize((518, 784), Image.Resampling.BICUBIC)) for im in rgb8])
    crop = preprocess_images(images, vggt_frame((96, 64), "crop"))
    assert crop.shape == (2, 3, 518, 518)
    torch.testing.assert_close(crop, torch.from_numpy(reference[:, 133:651]).permute(0, 3, 1, 2).float() / 255)
    pad = preprocess_images(images, vggt_frame((96, 64), "pad"))
    assert pad.shape == (2, 3, 518, 518)
    assert (pad[..., :84] == 1).all() and (pad[..., 84 + 350:] == 1).all()
    assert not (pad[..., 84:434] == 1).all()


@pytest.fixture(scope="module", params=[((32, 48), "crop"), ((48, 32), "crop"), ((48, 32), "pad")],
                ids=["resize", "resize+crop", "resize+pad"])
def converted(request):
    """A 2-view room, VGGT outputs fabricated exactly from it at VGGT's input size, and their conversion."""
    hw, mode = request.param
    layout, viewmats, Ks = room(seed=3, views=2, hw=hw)
    frame = vggt_frame(hw, mode)
    rows, cols = torch.meshgrid(torch.arange(frame.input_hw[0]), torch.arange(frame.input_hw[1]), indexing="ij")
    conf = (1 + (rows % 32) * 32 + cols % 32).float().expand(2, -1, -1)  # exact in float16, tells pixels apart
    scale = 0.37
    pose_enc, depth, depth_conf = perfect_vggt_outputs(layout, viewmats, Ks, frame, scale, conf)
    with single_thread():
        _, gt_depth, _ = render_views(layout, viewmats, Ks, hw)
    fields = vggt_to_shard_fields(pose_enc, depth, depth_conf, frame)
    return {"frame": frame, "viewmats": viewmats, "Ks": Ks, "gt_depth": gt_depth, "scale": scale, "fields": fields[0],
            "n": len(fields)}


def test_conversion_recovers_the_ground_truth_cameras_relative_to_view_0(converted):
    c = converted
    rel = relative_viewmats(c["viewmats"].double())
    rel[:, :3, 3] *= c["scale"]  # in the teacher's scale
    expected = encode_pose(rel, c["Ks"].double(), c["frame"].shard_hw)
    assert c["n"] == 1 and c["fields"]["pose_enc"].dtype == np.float32
    np.testing.assert_allclose(c["fields"]["pose_enc"], expected.numpy(), atol=2e-5)
    np.testing.assert_allclose(c["fields"]["pose_enc"][0, :7], [0, 0, 0, 0, 0, 0, 1], atol=1e-6)


def test_conversion_recovers_the_ground_truth_points_where_vggt_sees_the_pixel(converted):
    c = converted
    rel = relative_viewmats(c["viewmats"].double())
    expected = c["scale"] * unproject(c["gt_depth"].double(), c["Ks"].double(), rel)  # view-0 frame, teacher scale
    points = torch.from_numpy(c["fields"]["points"].astype(np.float64))
    seen = torch.from_numpy(c["fields"]["conf"] > 0)
    err = ((points - expected).norm(dim=-1) / expected.norm(dim=-1))[seen]
    assert err.median() < 1e-3  # float16 storage
    assert (err < 1e-2).double().mean() > 0.97  # the rest: depth edges, where bilinear resampling mixes surfaces


def test_confidence_is_the_vggt_pixel_under_each_shard_pixel_centre_and_zero_where_cropped(converted):
    c = converted
    frame = c["frame"]
    (h, w), (sx, sy), (ox, oy) = frame.shard_hw, frame.scale, frame.offset
    x = (np.arange(w) + 0.5) * sx + ox
    y = (np.arange(h) + 0.5) * sy + oy
    col, row = np.floor(x).astype(int), np.floor(y).astype(int)
    inside = (row[:, None] >= 0) & (row[:, None] < frame.input_hw[0]) & (col[None] >= 0) & (col[None] < frame.input_hw[1])
    expected = np.where(inside, 1 + (row[:, None] % 32) * 32 + col[None] % 32, 0)
    for view in c["fields"]["conf"]:
        np.testing.assert_array_equal(view, expected)
    assert inside.all() == (frame.offset[1] >= 0)  # only the portrait crop hides rows


def test_conversion_checks_vggts_output_format():
    frame = vggt_frame((32, 48), "crop")
    good = (torch.zeros(1, 2, 9), torch.ones(1, 2, 350, 518, 1), torch.ones(1, 2, 350, 518))
    with pytest.raises(ValueError, match=r"depth \[B, S, 350, 518, 1\]"):
        vggt_to_shard_fields(good[0], good[1][..., 0], good[2], frame)
    bad = good[1].clone()
    bad[0, 1, 3, 4] = float("nan")
    with pytest.raises(ValueError, match="depth holds NaN"):
        vggt_to_shard_fields(good[0], bad, good[2], frame)
