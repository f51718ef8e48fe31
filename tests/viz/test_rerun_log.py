import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import torch

from unisplat.geometry.camera import closed_form_inverse_se3
from unisplat.viz import (
    LSM_CLASSES,
    RecordingFile,
    archetypes,
    class_colors,
    euler_zxy_to_quaternion_xyzw,
    log_boxes,
    log_cameras,
    log_depth,
    log_depth_as_points,
    log_gaussians,
    log_labels,
    log_mask,
    log_pca_features,
    log_scalar_map,
    log_scalars,
    log_views,
    patch_grid_hw,
    read_recording,
)

S45 = math.sqrt(0.5)


def record(tmp_path, log_fn):
    """Run ``log_fn(rec)`` into a fresh recording and read it back."""
    path = tmp_path / "t.rrd"
    with RecordingFile(path, recording_id="test") as f:
        f.stream.set_time("step", sequence=0)
        log_fn(f.stream)
    return read_recording(path)


def rot(axis: str, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def image_buffer(columns, prefix: str, row: int = 0) -> np.ndarray:
    fmt = columns[f"{prefix}:format"][row][0]
    buf = np.asarray(columns[f"{prefix}:buffer"][row][0], dtype=np.uint8)
    return buf.reshape(fmt["height"], fmt["width"], -1)


def test_box_rotated_90_about_z_logs_xyzw(tmp_path):
    boxes = np.array([[1, 2, 3, 4, 2, 1, math.pi / 2, 0, 0, 5]], dtype=np.float32)
    rec = record(tmp_path, lambda r: log_boxes(r, "world/boxes", boxes))
    cols = rec["world/boxes"]
    assert "Boxes3D" in archetypes(cols) and "AnnotationContext" in archetypes(cols)
    np.testing.assert_allclose(cols["Boxes3D:quaternions"][-1][0], [0, 0, S45, S45], atol=1e-6)
    np.testing.assert_allclose(cols["Boxes3D:half_sizes"][-1][0], [2, 1, 0.5])
    assert cols["Boxes3D:labels"][-1] == ["table"]
    assert cols["Boxes3D:class_ids"][-1] == [5]  # label ids: k = classes[k - 1]


def test_euler_zxy_matches_hand_composed_rotations():
    rng = np.random.default_rng(0)
    angles = rng.uniform(-math.pi, math.pi, size=(16, 3))
    quats = euler_zxy_to_quaternion_xyzw(angles)
    for a, q in zip(angles, quats):
        expected = rot("z", a[0]) @ rot("x", a[1]) @ rot("y", a[2])
        np.testing.assert_allclose(quat_xyzw_to_matrix(q), expected, atol=1e-6)
    about_x = euler_zxy_to_quaternion_xyzw(np.array([[0, math.pi / 2, 0]]))[0]
    np.testing.assert_allclose(about_x, [S45, 0, 0, S45], atol=1e-9)


def test_boxes_reject_bad_shape_and_class():
    rec = rr.RecordingStream("t", recording_id="x")
    with pytest.raises(ValueError, match=r"boxes: expected \[m, 10\]"):
        log_boxes(rec, "b", np.zeros((2, 9)))
    bad = np.zeros((1, 10))
    bad[0, 9] = 9
    with pytest.raises(ValueError, match="class ids must lie in"):
        log_boxes(rec, "b", bad)


def test_gaussians_wxyz_to_xyzw_and_subsample(tmp_path):
    n = 100
    means = torch.randn(n, 3)
    quats = torch.tensor([S45, 0.0, 0.0, S45]).repeat(n, 1) * 3.0  # wxyz, 90° about z, unnormalised
    scales = torch.rand(n, 3) + 0.1
    colors = torch.rand(n, 3)
    opac = torch.rand(n)
    rec = record(
        tmp_path, lambda r: log_gaussians(r, "world/g", means, quats, scales, colors, opac, max_count=10, n_sigma=2.0)
    )
    cols = rec["world/g"]
    assert archetypes(cols) == {"Ellipsoids3D"}
    centres = np.asarray(cols["Ellipsoids3D:centers"][0])
    assert centres.shape == (10, 3)
    idx = [int(np.argmin(np.abs(means.numpy() - c).sum(1))) for c in centres]
    np.testing.assert_allclose(centres, means.numpy()[idx], atol=1e-6)
    np.testing.assert_allclose(np.asarray(cols["Ellipsoids3D:half_sizes"][0]), 2.0 * scales.numpy()[idx], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(cols["Ellipsoids3D:quaternions"][0]), [[0, 0, S45, S45]] * 10, atol=1e-6)
    rgba = np.asarray(cols["Ellipsoids3D:colors"][0], dtype=np.uint32)
    alpha = (rgba & 0xFF).astype(np.float64) / 255.0
    np.testing.assert_allclose(alpha, opac.numpy()[idx], atol=1 / 255)


def test_cameras_child_from_parent_and_pinhole(tmp_path):
    T = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    T[1, :3, :3] = torch.tensor(rot("y", 0.3))
    T[1, :3, 3] = torch.tensor([0.5, -1.0, 2.0])
    K = torch.tensor([[40.0, 0, 32], [0, 42.0, 24], [0, 0, 1]]).repeat(2, 1, 1)
    rec = record(tmp_path, lambda r: log_cameras(r, "world/cams/gt", T, K, (48, 64), color=(255, 0, 0), label="gt"))
    for i in range(2):
        cols = rec[f"world/cams/gt/{i}"]
        assert archetypes(cols) == {"Transform3D", "Pinhole"}
        assert cols["Transform3D:relation"][0] == [rr.TransformRelation.ChildFromParent.value]
        np.testing.assert_allclose(cols["Transform3D:translation"][0][0], T[i, :3, 3].numpy(), atol=1e-6)
        mat = np.asarray(cols["Transform3D:mat3x3"][0][0]).reshape(3, 3).T  # stored column-major
        np.testing.assert_allclose(mat, T[i, :3, :3].numpy(), atol=1e-6)
        k = np.asarray(cols["Pinhole:image_from_camera"][0][0]).reshape(3, 3).T
        np.testing.assert_allclose(k, K[i].numpy())
        assert cols["Pinhole:resolution"][0][0] == [64.0, 48.0]
        assert cols["Pinhole:camera_xyz"][0][0] == [3, 2, 5]  # Right, Down, Forward
    centres = np.asarray(rec["world/cams/gt/centres"]["Points3D:positions"][0])
    np.testing.assert_allclose(centres, closed_form_inverse_se3(T)[:, :3, 3].numpy(), atol=1e-6)
    assert rec["world/cams/gt/centres"]["Points3D:labels"][0] == ["gt 0", "gt 1"]


def test_depth_as_points_unprojects_at_pixel_centres(tmp_path):
    h, w = 4, 6
    depth = torch.full((1, h, w), 2.0)
    depth[0, 0, 1] = 0.0  # invalid
    K = torch.tensor([[[3.0, 0, 3.0], [0, 3.0, 2.0], [0, 0, 1]]])
    viewmat = torch.eye(4)[None].clone()
    viewmat[0, :3, 3] = torch.tensor([0.0, 0.0, 1.0])  # world = camera shifted by -1 in z
    images = torch.rand(1, 3, h, w)
    rec = record(tmp_path, lambda r: log_depth_as_points(r, "world/points", depth, K, viewmat, images))
    cols = rec["world/points/0"]
    pts = np.asarray(cols["Points3D:positions"][0])
    assert pts.shape == (h * w - 1, 3)
    np.testing.assert_allclose(pts[0], [(0.5 - 3) / 3 * 2, (0.5 - 2) / 3 * 2, 1.0], atol=1e-6)
    np.testing.assert_allclose(pts[:, 2], 1.0, atol=1e-6)
    rgba = np.asarray(cols["Points3D:colors"][0], dtype=np.uint32)
    red = (rgba >> 24).astype(np.int64)
    expected_red = (images[0, 0].flatten().numpy() * 255 + 0.5).astype(np.int64)
    np.testing.assert_array_equal(red, np.delete(expected_red, 1))


def test_point_cap_strides_pixels(tmp_path):
    depth = torch.ones(2, 32, 32)
    K = torch.tensor([[16.0, 0, 16], [0, 16.0, 16], [0, 0, 1]]).repeat(2, 1, 1)
    rec = record(tmp_path, lambda r: log_depth_as_points(r, "p", depth, K, None, max_points=512))
    total = sum(len(rec[f"p/{i}"]["Points3D:positions"][0]) for i in range(2))
    assert 0 < total <= 512


def test_labels_use_fixed_class_colours(tmp_path):
    labels = np.arange(9, dtype=np.uint8).repeat(2).reshape(1, 3, 6)
    rec = record(tmp_path, lambda r: log_labels(r, "views", labels))
    cols = rec["views/0/label"]
    assert {"SegmentationImage", "AnnotationContext"} <= archetypes(cols)
    infos = [c["class_description"]["info"] for c in cols["AnnotationContext:context"][0][0]]
    assert [i["label"] for i in infos] == ["ignore", *LSM_CLASSES]
    packed = [int(r) << 24 | int(g) << 16 | int(b) << 8 | 255 for r, g, b in class_colors()]
    assert [i["color"] for i in infos] == packed
    assert len(set(packed)) == 9
    np.testing.assert_array_equal(image_buffer(cols, "SegmentationImage")[..., 0], labels[0])
    with pytest.raises(ValueError, match="class ids must lie in"):
        log_labels(rr.RecordingStream("t", recording_id="x"), "v", labels + 1)


def test_mask_upsamples_patches(tmp_path):
    mask = torch.tensor([[True, False, False, True]])  # 2x2 grid of 2x2 patches
    rec = record(tmp_path, lambda r: log_mask(r, "views", mask, (4, 4), name="enc_mask"))
    seg = image_buffer(rec["views/0/enc_mask"], "SegmentationImage")[..., 0]
    expected = np.kron(np.array([[1, 0], [0, 1]]), np.ones((2, 2)))
    np.testing.assert_array_equal(seg, expected)
    assert patch_grid_hw(8, (64, 128)) == (2, 4)
    with pytest.raises(ValueError, match="do not tile"):
        patch_grid_hw(7, (64, 64))


def test_images_depth_maps_pca_and_scalars(tmp_path):
    images = torch.rand(2, 3, 8, 10)
    uint8_images = (images.permute(0, 2, 3, 1) * 255 + 0.5).to(torch.uint8).numpy()

    def log(r):
        log_views(r, "views", images, name="input")
        log_views(r, "shard", uint8_images)
        log_depth(r, "views", torch.rand(2, 1, 8, 10) + 1)
        log_scalar_map(r, "views", torch.rand(2, 1, 8, 10), name="importance")
        log_pca_features(r, "views", torch.randn(2, 16, 8, 10, dtype=torch.bfloat16))
        log_scalars(r, "curves", {"loss/total": torch.tensor(0.5), "lr-AdamW": 1e-4})

    rec = record(tmp_path, log)
    for i in range(2):
        np.testing.assert_array_equal(image_buffer(rec[f"views/{i}/input"], "Image"), uint8_images[i])
        np.testing.assert_array_equal(image_buffer(rec[f"shard/{i}/rgb"], "Image"), uint8_images[i])
        assert archetypes(rec[f"views/{i}/depth"]) == {"DepthImage"}
        assert image_buffer(rec[f"views/{i}/importance"], "Image").shape == (8, 10, 1)
        assert image_buffer(rec[f"views/{i}/sem_pca"], "Image").shape == (8, 10, 3)
    assert rec["curves/loss/total"]["Scalars:scalars"] == [[0.5]]
    assert rec["curves/lr-AdamW"]["Scalars:scalars"] == [[1e-4]]
    with pytest.raises(ValueError, match="images: expected"):
        log_views(rr.RecordingStream("t", recording_id="x"), "v", torch.rand(2, 8, 10, 3))


def test_rerun_verifies_a_recording_of_every_archetype(tmp_path):
    rerun_cli = Path(sys.executable).parent / "rerun"
    if not rerun_cli.exists():
        pytest.skip("the rerun command line tool is not installed next to this python")
    path = tmp_path / "all.rrd"
    T = torch.eye(4)[None]
    K = torch.tensor([[[8.0, 0, 4], [0, 8.0, 4], [0, 0, 1]]])
    with RecordingFile(path, recording_id="all") as f:
        r = f.stream
        r.set_time("step", sequence=0)
        log_cameras(r, "world/cams", T, K, (8, 8), color=(0, 255, 0), label="c", plane_distance=0.5)
        log_views(r, "world/cams", torch.rand(1, 3, 8, 8))
        log_labels(r, "world/cams", np.ones((1, 8, 8), np.uint8))
        log_mask(r, "world/cams", torch.tensor([[True, False, True, False]]), (8, 8))
        log_depth(r, "views", torch.ones(1, 8, 8))
        log_depth_as_points(r, "world/points", torch.ones(1, 8, 8), K, T, torch.rand(1, 3, 8, 8))
        log_boxes(r, "world/boxes", np.array([[0, 0, 1, 1, 1, 1, 0.3, 0.2, 0.1, 1]], np.float32))
        log_gaussians(r, "world/g", torch.randn(4, 3), torch.randn(4, 4), torch.rand(4, 3), torch.rand(4, 3))
        log_scalars(r, "curves", {"loss": 1.0})
    result = subprocess.run([str(rerun_cli), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr
