"""The 3DGS .ply, COLMAP text model and transforms.json writers: exact round trips through independent readers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from plyfile import PlyData

from .readers import colmap_camera, nerfstudio_cameras, read_colmap_text
from unisplat.export.colmap import write_colmap_text
from unisplat.export.nerfstudio import opencv_w2c_to_opengl_c2w, opengl_c2w_to_opencv_w2c, write_transforms_json
from unisplat.export.ply import (
    SH_C0,
    ply_property_names,
    read_gaussians_ply,
    read_ply_fields,
    sh_degree_of,
    write_gaussians_ply,
    write_point_cloud_ply,
)
from unisplat.geometry.camera import intrinsics_from_fov
from unisplat.types import Gaussians


def random_gaussians(n: int = 50, seed: int = 0, rgb: bool = True) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    features = {"rgb": torch.rand(1, n, 3, generator=g)} if rgb else {}
    return Gaussians(
        means=torch.randn(1, n, 3, generator=g) * 2,
        quats=torch.randn(1, n, 4, generator=g),  # not normalised: the writer normalises
        scales=torch.rand(1, n, 3, generator=g) * 0.3 + 1e-3,
        opacities=torch.rand(1, n, generator=g) * 0.98 + 0.01,
        features=features,
    )


def random_cameras(v: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int]]]:
    g = torch.Generator().manual_seed(seed)
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    T = torch.eye(4, dtype=torch.float64).repeat(v, 1, 1)
    T[:, :3, :3] = axis_angle_to_rotation_matrix(torch.randn(v, 3, generator=g, dtype=torch.float64))
    T[:, :3, 3] = torch.randn(v, 3, generator=g, dtype=torch.float64)
    sizes = [(480 + 16 * i, 640 - 8 * i) for i in range(v)]
    Ks = torch.stack([intrinsics_from_fov(torch.tensor(0.9 + 0.1 * i, dtype=torch.float64), torch.tensor(1.1), hw)
                      for i, hw in enumerate(sizes)])  # fmt: skip
    return T.numpy(), Ks.numpy(), sizes


def test_ply_has_the_3dgs_layout_in_order_and_stores_the_parameters_exactly(tmp_path):
    g = random_gaussians()
    path = write_gaussians_ply(tmp_path / "gaussians.ply", g)
    ply = PlyData.read(str(path))
    assert ply.text is False and ply.byte_order == "<" and [e.name for e in ply.elements] == ["vertex"]
    names = [p.name for p in ply["vertex"].properties]
    assert names[:9] == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    assert names[9:54] == [f"f_rest_{i}" for i in range(45)]
    assert names[54:] == ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    assert all(p.val_dtype == "f4" for p in ply["vertex"].properties)
    fields = read_ply_fields(path)
    # the stored values are exactly the float32 of the inverse activations computed by hand here
    d = lambda t: t[0].double().numpy()  # noqa: E731
    q = d(g.quats) / np.linalg.norm(d(g.quats), axis=-1, keepdims=True)
    p = d(g.opacities)
    expected = {
        "x": d(g.means)[:, 0], "z": d(g.means)[:, 2], "f_dc_1": (d(g.features["rgb"])[:, 1] - 0.5) / SH_C0,
        "opacity": np.log(p / (1 - p)), "scale_2": np.log(d(g.scales)[:, 2]), "rot_0": q[:, 0], "rot_3": q[:, 3],
    }  # fmt: skip
    for name, value in expected.items():
        np.testing.assert_array_equal(fields[name], value.astype(np.float32), err_msg=name)
    assert not fields["nx"].any() and not fields["f_rest_44"].any() and sh_degree_of(fields) == 3


def test_ply_read_back_gives_the_gaussians_after_activations(tmp_path):
    g = random_gaussians(seed=1)
    back = read_gaussians_ply(write_gaussians_ply(tmp_path / "g.ply", g))
    q = g.quats / g.quats.norm(dim=-1, keepdim=True)
    for name, a, b in [("means", back.means, g.means), ("quats", back.quats, q), ("scales", back.scales, g.scales),
                       ("opacities", back.opacities, g.opacities), ("rgb", back.features["rgb"], g.features["rgb"])]:  # fmt: skip
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7, msg=name)


def test_sh_degree_zero_omits_the_rest_bands_and_missing_rgb_is_grey(tmp_path):
    path = write_gaussians_ply(tmp_path / "g.ply", random_gaussians(rgb=False), sh_degree=0)
    fields = read_ply_fields(path)
    assert list(fields) == ply_property_names(0) and sh_degree_of(fields) == 0
    assert not any(n.startswith("f_rest") for n in fields)
    np.testing.assert_array_equal(fields["f_dc_0"], 0.0)  # grey: rgb 0.5


def test_ply_writer_refuses_nonfinite_values_and_batches_of_several_scenes(tmp_path):
    g = random_gaussians()
    g.means[0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="means holds NaN"):
        write_gaussians_ply(tmp_path / "bad.ply", g)
    two = random_gaussians()
    two.means = two.means.repeat(2, 1, 1)
    with pytest.raises(ValueError, match=r"one scene at a time"):
        write_gaussians_ply(tmp_path / "bad.ply", two)
    assert not (tmp_path / "bad.ply").exists()


def test_reading_a_ply_without_the_3dgs_properties_names_the_file_and_what_is_missing(tmp_path):
    path = write_point_cloud_ply(tmp_path / "points.ply", np.zeros((4, 3)), np.zeros((4, 3), np.uint8))
    with pytest.raises(ValueError, match=r"points\.ply lacks the properties \['nx'"):
        read_ply_fields(path)
    (tmp_path / "junk.ply").write_bytes(b"not a ply")
    with pytest.raises(ValueError, match=r"cannot read .*junk\.ply"):
        read_ply_fields(tmp_path / "junk.ply")


def test_point_cloud_ply_has_xyz_and_uint8_colours(tmp_path):
    pts = np.random.default_rng(0).normal(size=(7, 3)).astype(np.float32)
    cols = np.random.default_rng(1).integers(0, 256, size=(7, 3)).astype(np.uint8)
    vertex = PlyData.read(str(write_point_cloud_ply(tmp_path / "p.ply", pts, cols)))["vertex"]
    np.testing.assert_array_equal(np.stack([vertex[c] for c in "xyz"], -1), pts)
    np.testing.assert_array_equal(np.stack([vertex[c] for c in ("red", "green", "blue")], -1), cols)


def test_colmap_text_model_reads_back_to_the_same_cameras_and_points(tmp_path):
    T, K, sizes = random_cameras(3)
    names = ["a.jpg", "b.png", "c.JPG"]
    pts = np.random.default_rng(0).normal(size=(20, 3)).astype(np.float32)
    cols = np.random.default_rng(1).integers(0, 256, size=(20, 3)).astype(np.uint8)
    write_colmap_text(tmp_path, names, T, K, sizes, pts, cols)
    model = read_colmap_text(tmp_path)
    assert len(model["cameras"]) == 3 and set(model["images"]) == set(names)
    for i, name in enumerate(names):
        T_back, K_back, hw = colmap_camera(model, name)
        assert hw == sizes[i]
        np.testing.assert_allclose(T_back, T[i], atol=1e-12)
        np.testing.assert_allclose(K_back, K[i], rtol=1e-15)
        assert model["images"][name][0][0] >= 0  # w >= 0
        assert model["images"][name][3] == []  # no 2-D observations
    xyz = np.stack([model["points"][j + 1][0] for j in range(20)])
    np.testing.assert_array_equal(xyz.astype(np.float32), pts)
    np.testing.assert_array_equal(np.stack([model["points"][j + 1][1] for j in range(20)]), cols)


def test_colmap_export_refuses_names_with_spaces_and_duplicates(tmp_path):
    T, K, sizes = random_cameras(2)
    with pytest.raises(ValueError, match="without whitespace"):
        write_colmap_text(tmp_path, ["my photo.jpg", "b.jpg"], T, K, sizes)
    with pytest.raises(ValueError, match="unique"):
        write_colmap_text(tmp_path, ["a.jpg", "a.jpg"], T, K, sizes)


def test_transforms_json_is_opengl_camera_to_world_and_reads_back(tmp_path):
    T, K, sizes = random_cameras(3, seed=2)
    paths = ["images/a.jpg", "images/b.png", "images/c.png"]
    write_transforms_json(tmp_path / "transforms.json", paths, T, K, sizes, ply_file_path="points3D.ply")
    meta = json.loads((tmp_path / "transforms.json").read_text())
    assert meta["camera_model"] == "OPENCV" and meta["ply_file_path"] == "points3D.ply"
    cams = nerfstudio_cameras(tmp_path / "transforms.json")
    for i, p in enumerate(paths):
        w2c, K_back, hw = cams[p]
        np.testing.assert_allclose(w2c, T[i], atol=1e-12)
        np.testing.assert_allclose(K_back, K[i])
        assert hw == sizes[i]
        # OpenGL: the camera looks down its -z, so a point in front of the OpenCV camera has negative GL z
        c2w_gl = np.array(meta["frames"][i]["transform_matrix"])
        ahead = np.linalg.inv(T[i]) @ np.array([0.0, 0.0, 2.0, 1.0])
        assert (np.linalg.inv(c2w_gl) @ ahead)[2] == pytest.approx(-2.0)
    np.testing.assert_allclose(opengl_c2w_to_opencv_w2c(opencv_w2c_to_opengl_c2w(T)), T, atol=1e-12)
    assert math.isfinite(meta["frames"][0]["fl_x"])
