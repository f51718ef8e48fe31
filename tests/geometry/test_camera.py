import math

import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from unisplat.geometry.camera import (
    closed_form_inverse_se3,
    crop_intrinsics,
    decode_pose,
    encode_pose,
    intrinsics_from_fov,
    project,
    relative_viewmats,
    scale_intrinsics,
    unproject,
)


def random_viewmats(n: int, dtype=torch.float64, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    aa = torch.randn(n, 3, generator=g, dtype=dtype) * 1.5
    T = torch.eye(4, dtype=dtype).repeat(n, 1, 1)
    T[:, :3, :3] = axis_angle_to_rotation_matrix(aa)
    T[:, :3, 3] = torch.randn(n, 3, generator=g, dtype=dtype) * 3
    return T


def random_Ks(n: int, hw, dtype=torch.float64, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    fov_h = torch.rand(n, generator=g, dtype=dtype) * 2.0 + 0.3
    fov_w = torch.rand(n, generator=g, dtype=dtype) * 2.0 + 0.3
    return intrinsics_from_fov(fov_h, fov_w, hw)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-6), (torch.float32, 1e-5)])
def test_encode_decode_round_trip(dtype, tol):
    hw = (48, 80)
    T = random_viewmats(256, dtype)
    K = random_Ks(256, hw, dtype)
    enc = encode_pose(T, K, hw)
    assert enc.shape == (256, 9)
    assert (enc[:, 6] >= 0).all(), "scalar-last quaternion has w >= 0"
    T2, K2 = decode_pose(enc, hw)
    scale_T = T.abs().amax(dim=(-1, -2), keepdim=True)
    assert ((T2 - T).abs() / scale_T).max() < tol
    assert ((K2 - K).abs() / K.abs().amax(dim=(-1, -2), keepdim=True)).max() < tol
    # and encode(decode(enc)) == enc
    assert (encode_pose(T2, K2, hw) - enc).abs().max() < 10 * tol


def test_known_values():
    hw = (64, 64)
    K = intrinsics_from_fov(torch.tensor(math.pi / 2, dtype=torch.float64), torch.tensor(math.pi / 2, dtype=torch.float64), hw)
    assert torch.allclose(K, torch.tensor([[32.0, 0, 32], [0, 32, 32], [0, 0, 1]], dtype=torch.float64))
    enc = encode_pose(torch.eye(4, dtype=torch.float64), K, hw)
    expected = torch.tensor([0, 0, 0, 0, 0, 0, 1, math.pi / 2, math.pi / 2], dtype=torch.float64)
    assert torch.allclose(enc, expected, atol=1e-12)
    # a 90° rotation about y: quaternion (0, sin45, 0, cos45)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = axis_angle_to_rotation_matrix(torch.tensor([[0.0, math.pi / 2, 0.0]], dtype=torch.float64))[0]
    q = encode_pose(T, K, hw)[3:7]
    assert torch.allclose(q, torch.tensor([0, math.sqrt(0.5), 0, math.sqrt(0.5)], dtype=torch.float64), atol=1e-12)


def test_decode_normalises_and_clamps():
    enc = torch.tensor([[1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 5.0, 0.0, 10.0]], dtype=torch.float64)
    T, K = decode_pose(enc, (32, 32))
    assert torch.allclose(T[0, :3, :3], torch.eye(3, dtype=torch.float64))
    assert torch.isfinite(K).all() and K[0, 0, 0] > 0 and K[0, 1, 1] > 0


def test_batch_shapes():
    hw = (16, 24)
    T = random_viewmats(6).reshape(2, 3, 4, 4)
    K = random_Ks(6, hw).reshape(2, 3, 3, 3)
    enc = encode_pose(T, K, hw)
    assert enc.shape == (2, 3, 9)
    T2, K2 = decode_pose(enc, hw)
    assert T2.shape == (2, 3, 4, 4) and K2.shape == (2, 3, 3, 3)
    d = torch.rand(2, 3, hw[0], hw[1], dtype=torch.float64) + 1
    assert unproject(d, K, T).shape == (2, 3, *hw, 3)


def test_project_unproject_round_trip():
    hw = (12, 20)
    T = random_viewmats(4)
    K = random_Ks(4, hw)
    depth = torch.rand(4, *hw, dtype=torch.float64) * 5 + 0.5
    pts = unproject(depth, K, T)
    uv, z = project(pts, K, T)
    assert torch.allclose(z, depth, atol=1e-9)
    u = torch.arange(hw[1], dtype=torch.float64) + 0.5
    v = torch.arange(hw[0], dtype=torch.float64) + 0.5
    assert torch.allclose(uv[..., 0], u.expand_as(uv[..., 0]), atol=1e-9)
    assert torch.allclose(uv[..., 1], v[:, None].expand_as(uv[..., 1]), atol=1e-9)


def test_gradcheck_project_unproject():
    hw = (3, 4)
    T = random_viewmats(2).requires_grad_()
    K = random_Ks(2, hw).requires_grad_()
    depth = (torch.rand(2, *hw, dtype=torch.float64) + 1).requires_grad_()
    assert torch.autograd.gradcheck(lambda d, k, t: unproject(d, k, t), (depth, K, T))
    pts = (torch.randn(2, 5, 3, dtype=torch.float64) + torch.tensor([0, 0, 0.0], dtype=torch.float64)).requires_grad_()
    Tf = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    Tf[:, 2, 3] = 10.0
    Tf.requires_grad_()
    assert torch.autograd.gradcheck(lambda p, k, t: project(p, k, t)[0], (pts, K, Tf))


def test_relative_and_inverse():
    T = random_viewmats(5).reshape(1, 5, 4, 4)
    rel = relative_viewmats(T)
    assert torch.allclose(rel[0, 0], torch.eye(4, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(closed_form_inverse_se3(T), torch.linalg.inv(T), atol=1e-10)
    # a world point seen from camera i is the same camera point before and after re-expression
    p = torch.randn(1, 7, 3, dtype=torch.float64)
    p_ref = (T[0, 0, :3, :3] @ p[0].T).T + T[0, 0, :3, 3]  # world -> frame of view 0
    cam_a = (T[0, 3, :3, :3] @ p[0].T).T + T[0, 3, :3, 3]
    cam_b = (rel[0, 3, :3, :3] @ p_ref.T).T + rel[0, 3, :3, 3]
    assert torch.allclose(cam_a, cam_b, atol=1e-10)


def test_scale_and_crop_intrinsics_keep_projection_consistent():
    hw = (20, 30)
    K = random_Ks(1, hw)[0]
    T = torch.eye(4, dtype=torch.float64)
    pts = torch.randn(10, 3, dtype=torch.float64) + torch.tensor([0, 0, 5.0], dtype=torch.float64)
    uv, _ = project(pts, K, T)
    uv_s, _ = project(pts, scale_intrinsics(K, 0.5, 2.0), T)
    assert torch.allclose(uv_s, uv * torch.tensor([0.5, 2.0], dtype=torch.float64))
    uv_c, _ = project(pts, crop_intrinsics(K, 3, 4), T)
    assert torch.allclose(uv_c, uv - torch.tensor([3.0, 4.0], dtype=torch.float64))
