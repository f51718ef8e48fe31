"""Format ``transforms``: fixtures written in the instant-ngp / nerfstudio layout from scenes with known cameras."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from captures import smooth, c2w_opengl, make_capture, write_transforms
from distortion import distort_fisheye, distort_opencv, distorted_image, image_error, resample_pinhole
from PIL import Image

from unisplat.data.converters import ConvertOptions, FormatError, convert
from unisplat.export.nerfstudio import opengl_c2w_to_opencv_w2c
from unisplat.data.shards import index_urls, iter_samples, read_evaluation_index
from unisplat.data.synthetic.overlap import context_overlap, visible_mask


def samples_of(split_dir) -> list[dict]:
    return list(iter_samples(index_urls(split_dir)))


def expected_window(K: np.ndarray, hw: tuple[int, int], out_hw: tuple[int, int]) -> tuple[np.ndarray, tuple]:
    """The centred crop and its intrinsics, derived here by hand: the largest out_hw-shaped box around (cx, cy)."""
    (H, W), (h, w) = hw, out_hw
    cx, cy = K[0, 2], K[1, 2]
    half_w = min(cx, W - cx, (w / h) * min(cy, H - cy))
    half_h = half_w * h / w
    x0, y0, s = cx - half_w, cy - half_h, w / (2 * half_w)
    K_out = np.array([[K[0, 0] * s, 0, (cx - x0) * s], [0, K[1, 1] * s, (cy - y0) * s], [0, 0, 1]])
    return K_out, (x0, y0, cx + half_w, cy + half_h)


def test_a_transforms_capture_converts_with_exact_cameras_intrinsics_depth_and_evaluation_index(tmp_path):
    cap = make_capture(seed=1, views=7)
    write_transforms(tmp_path / "scene", cap)
    out_hw = (32, 32)
    report = convert("transforms", tmp_path / "scene", tmp_path / "out", ConvertOptions(res=out_hw, views=3, split="val"),
                     progress=False)
    samples = samples_of(tmp_path / "out" / "val")
    assert report["clips"] == len(samples) == 3 and report["frames"]["in_clips"] == 7  # 0-2, 3-5, 4-6 (ends on the last)
    by_id = {f"images/frame_{i + 1:05d}.png": i for i in range(7)}
    expected_K, box = expected_window(cap.K[0], cap.hw, out_hw)
    for sample in samples:
        ids = [by_id[f] for f in sample["meta"]["frames"]]
        assert ids == sorted(ids) and len(ids) == 3  # source frame ids kept, in sequence order
        np.testing.assert_allclose(sample["cams"], cap.w2c[ids], atol=1e-5)
        np.testing.assert_allclose(sample["K"], np.repeat(expected_K[None], 3, 0), atol=1e-4)
        for j, i in enumerate(ids):  # the image is the centred window of the source, resized
            ref = np.asarray(Image.fromarray(cap.rgb[i]).resize(out_hw[::-1], Image.Resampling.BICUBIC, box=box))
            assert np.abs(sample["rgb"][j].astype(int) - ref).max() <= 1
        # cross-view depth reprojection: view 0's depth lands on view 1's surface (5 % test) for most pixels
        depth = torch.from_numpy(sample["depth"].astype(np.float32))
        Ks, cams = torch.from_numpy(sample["K"]), torch.from_numpy(sample["cams"])
        seen = visible_mask(depth[0], depth[1], Ks[0], Ks[1], cams[0], cams[1])
        assert seen.float().mean() > 0.5
        np.testing.assert_allclose(sample["depth"][0], np.stack([cap.depth[i] for i in ids])[0][
            np.clip(np.floor(box[1] + (np.arange(32) + 0.5) * (box[3] - box[1]) / 32).astype(int), 0, 47)][:,
            np.clip(np.floor(box[0] + (np.arange(32) + 0.5) * (box[2] - box[0]) / 32).astype(int), 0, 63)], rtol=2e-3)
    entries = read_evaluation_index(tmp_path / "out" / "val")
    assert set(entries) == {s["__key__"] for s in samples}
    for sample in samples:
        entry = entries[sample["__key__"]]
        overlap = context_overlap(torch.from_numpy(sample["depth"].astype(np.float32)), torch.from_numpy(sample["K"]),
                                  torch.from_numpy(sample["cams"]), [0, 2])
        if 0.05 <= overlap <= 0.8:
            assert entry["context"] == [0, 2] and entry["target"] == [1] and entry["overlap_source"] == "depth"
            assert entry["overlap"] == pytest.approx(overlap, abs=1e-4)
        else:
            assert entry is None  # NoPoSplat's ignore bin
    assert report["evaluation"]["entries"] == 3


def test_opengl_camera_to_world_becomes_opencv_world_to_camera():
    # an OpenGL camera at (1, 2, 3) looking down world -z with world +y up on screen
    c2w_gl = np.eye(4)
    c2w_gl[:3, 3] = [1.0, 2.0, 3.0]
    w2c = opengl_c2w_to_opencv_w2c(c2w_gl[None])[0]
    ahead, above = np.array([1.0, 2.0, -2.0, 1.0]), np.array([1.0, 3.0, 3.0 - 5.0, 1.0])
    assert (w2c @ ahead)[:3] == pytest.approx([0, 0, 5])  # OpenCV: +z forward
    assert (w2c @ above)[1] < 0  # OpenCV: +y down, so a point above is at negative y
    assert (-w2c[:3, :3].T @ w2c[:3, 3]) == pytest.approx([1, 2, 3])  # c2w -> w2c: the centre is c2w's translation
    cap = make_capture(seed=2, views=2)
    np.testing.assert_allclose(opengl_c2w_to_opencv_w2c(c2w_opengl(cap.w2c[1])[None])[0], cap.w2c[1], atol=1e-12)


def test_applied_transform_is_undone_and_per_frame_intrinsics_are_used(tmp_path):
    cap = make_capture(seed=3, views=4)
    cap.K[2, 0, 0] *= 1.1  # one frame has its own focal length
    applied = np.eye(4)[[0, 2, 1, 3]]  # what ns-process-data writes for a COLMAP model
    applied[2] *= -1
    write_transforms(tmp_path / "s", cap, applied_transform=applied, per_frame_intrinsics=True, depth=False)
    report = convert("transforms", tmp_path / "s", tmp_path / "out", ConvertOptions(res=(24, 24), views=4), progress=False)
    (sample,) = samples_of(tmp_path / "out" / "train")
    np.testing.assert_allclose(sample["cams"], cap.w2c, atol=1e-5)
    for i in range(4):
        np.testing.assert_allclose(sample["K"][i], expected_window(cap.K[i], cap.hw, (24, 24))[0], atol=1e-4)
    assert "depth" not in sample
    assert any("applied_transform" in n for n in report["notes"])


def test_nerf_synthetic_rgba_without_extension_and_camera_angle_x(tmp_path):
    cap = make_capture(seed=4, views=3, shift=(0, 0))
    alpha = np.full(cap.hw, 255, np.uint8)
    alpha[:, : cap.hw[1] // 2] = 0  # left half transparent
    rgba = [np.dstack([cap.rgb[i], alpha]) for i in range(3)]
    fov_x = 2 * np.arctan(cap.hw[1] / (2 * cap.K[0, 0, 0]))
    folder = tmp_path / "lego"
    path = write_transforms(folder, cap, name="transforms_train.json", with_ext=False, depth=False, rgba=rgba)
    data = json.loads(path.read_text())
    data = {"camera_angle_x": fov_x, "frames": data["frames"]}  # NeRF-synthetic: no fl_x, no w / h
    path.write_text(json.dumps(data))
    report = convert("transforms", folder, tmp_path / "out", ConvertOptions(res=cap.hw, views=3), progress=False)
    (sample,) = samples_of(tmp_path / "out" / "train")
    assert report["conventions"] == {"rgba_composited": 3}
    W = cap.hw[1]
    assert (sample["rgb"][:, :, : W // 2 - 2] == 255).all()  # composited over white
    assert np.abs(sample["rgb"][:, :, W // 2 + 2 :].astype(int) - cap.rgb[:, :, W // 2 + 2 :]).max() <= 1
    np.testing.assert_allclose(sample["K"], cap.K, rtol=1e-5)
    assert sample["meta"]["frames"] == ["images/frame_00001", "images/frame_00002", "images/frame_00003"]


@pytest.mark.parametrize(
    "model", ["OPENCV", "ngp_no_model", "OPENCV_FISHEYE", "OPENCV_FISHEYE k=0", "ngp_is_fisheye k=0"]
)
def test_distorted_frames_are_undistorted_to_the_pinhole_image(tmp_path, model):
    cap = smooth(make_capture(seed=5, views=2, hw=(60, 80), shift=(0, 0)))
    if model == "OPENCV_FISHEYE":
        coeffs, distort = {"k1": -0.1, "k2": 0.01, "k3": 0.0, "k4": 0.0}, distort_fisheye
        extra, args = {"camera_model": "OPENCV_FISHEYE", **coeffs}, (-0.1, 0.01, 0.0, 0.0)
    elif model.endswith("k=0"):  # a fisheye with zero coefficients is still equidistant (r = f·θ), not a pinhole
        coeffs, distort = {"k1": 0.0, "k2": 0.0, "k3": 0.0, "k4": 0.0}, distort_fisheye
        named = {"camera_model": "OPENCV_FISHEYE"} if model.startswith("OPENCV") else {"is_fisheye": True}
        extra, args = named | coeffs, (0.0, 0.0, 0.0, 0.0)
    else:
        coeffs, distort = {"k1": -0.4, "k2": 0.1, "p1": 0.002, "p2": -0.001}, distort_opencv
        extra, args = ({"camera_model": "OPENCV"} if model == "OPENCV" else {}) | coeffs, (-0.4, 0.1, 0.002, -0.001)
    images = [distorted_image(cap.rgb[i], cap.K[i], distort, args) for i in range(2)]
    out_hw = (30, 40)

    def error(folder_extra: dict, name: str) -> float:
        write_transforms(tmp_path / name, cap, depth=False, images=images, extra=folder_extra)
        convert("transforms", tmp_path / name, tmp_path / name / "out", ConvertOptions(res=out_hw, views=2), progress=False)
        (sample,) = samples_of(tmp_path / name / "out" / "train")
        errs = []
        for i in range(2):
            ref = resample_pinhole(cap.rgb[i], cap.K[i], sample["K"][i].astype(np.float64), out_hw)
            errs.append(image_error(sample["rgb"][i], ref))
        return float(np.mean(errs))

    undistorted = error(extra, "undistorted")
    ignored = error({"camera_model": "PINHOLE"}, "ignored")
    assert undistorted < 0.35 * ignored and undistorted < 4.0, (undistorted, ignored)  # measured 1.0-2.8 vs 12


def test_listed_but_missing_frames_and_nonfinite_poses_are_skipped_and_counted(tmp_path):
    cap = make_capture(seed=6, views=6)
    path = write_transforms(tmp_path / "s", cap, depth=False)
    (tmp_path / "s" / "images" / "frame_00003.png").unlink()
    (tmp_path / "s" / "images" / "frame_00005.png").write_bytes(b"not a png")
    data = json.loads(path.read_text())
    bad = next(f for f in data["frames"] if f["file_path"] == "images/frame_00002.png")
    bad["transform_matrix"][0][3] = float("nan")
    path.write_text(json.dumps(data).replace("NaN", "NaN"))
    report = convert("transforms", tmp_path / "s", tmp_path / "out", ConvertOptions(res=(16, 16), views=3), progress=False)
    assert report["skipped_by_reason"] == {"missing_image": 1, "nonfinite_pose": 1, "unreadable_image": 1}
    (sample,) = samples_of(tmp_path / "out" / "train")
    assert sample["meta"]["frames"] == ["images/frame_00001.png", "images/frame_00004.png", "images/frame_00006.png"]
    np.testing.assert_allclose(sample["cams"], cap.w2c[[0, 3, 5]], atol=1e-5)
    reasons = {s["id"]: s["reason"] for s in report["per_scene"][0]["skipped"]}
    assert reasons == {"images/frame_00002.png": "nonfinite_pose", "images/frame_00003.png": "missing_image",
                       "images/frame_00005.png": "unreadable_image"}


def test_size_mismatch_is_skipped_and_a_missing_field_or_unknown_model_stops_with_its_name(tmp_path):
    cap = make_capture(seed=7, views=3)
    path = write_transforms(tmp_path / "s", cap, depth=False)
    Image.fromarray(cap.rgb[0][:, :-2]).save(tmp_path / "s" / "images" / "frame_00001.png")
    report = convert("transforms", tmp_path / "s", tmp_path / "out", ConvertOptions(res=(16, 16), views=2), progress=False)
    assert report["skipped_by_reason"] == {"size_mismatch": 1}
    data = json.loads(path.read_text())
    del data["frames"][1]["transform_matrix"]
    path.write_text(json.dumps(data))
    with pytest.raises(FormatError, match=r"frames\[1\].*'transform_matrix'"):
        convert("transforms", tmp_path / "s", tmp_path / "out2", progress=False)
    path.write_text(json.dumps({"frames": [], "camera_model": "EQUIRECTANGULAR"} | {"x": 1}))
    path.write_text(json.dumps({**json.loads(path.read_text()), "frames": [{"file_path": "images/frame_00002.png",
                                "transform_matrix": np.eye(4).tolist(), "fl_x": 10, "w": 64, "h": 48}]}))
    with pytest.raises(FormatError, match="EQUIRECTANGULAR"):
        convert("transforms", tmp_path / "s", tmp_path / "out3", progress=False)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FormatError, match="transforms.json"):
        convert("transforms", tmp_path / "empty", tmp_path / "out4", progress=False)
