import math

import pytest
import torch
from scipy.spatial.transform import Rotation

from unisplat.geometry.boxes import (
    box_corners,
    boxes_to_model,
    boxes_to_world,
    euler_zxy_to_matrix,
    matrix_to_euler_zxy,
    points_in_boxes,
    transform_boxes,
)


def random_boxes(n: int, seed: int = 0, extra: bool = True) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    centre = torch.randn(n, 3, generator=g, dtype=torch.float64) * 2
    size = torch.rand(n, 3, generator=g, dtype=torch.float64) * 2 + 0.1
    angles = (torch.rand(n, 3, generator=g, dtype=torch.float64) * 2 - 1) * torch.tensor([math.pi, 1.4, math.pi])
    cols = [centre, size, angles] + ([torch.randint(1, 9, (n, 1), generator=g).double()] if extra else [])
    return torch.cat(cols, dim=1)


def random_rigid(seed: int = 1) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.from_numpy(Rotation.random(random_state=seed).as_matrix())
    T[:3, 3] = torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64)
    return T


def test_euler_zxy_is_intrinsic_z_then_x_then_y_as_scipy_and_pytorch3d_define_it():
    angles = random_boxes(64)[:, 6:9]
    ref = torch.from_numpy(Rotation.from_euler("ZXY", angles.numpy()).as_matrix())  # intrinsic = Rz·Rx·Ry
    torch.testing.assert_close(euler_zxy_to_matrix(angles), ref, atol=1e-12, rtol=0)
    a = torch.tensor([0.3, 0.0, 0.0], dtype=torch.float64)
    expected = torch.tensor([[math.cos(0.3), -math.sin(0.3), 0], [math.sin(0.3), math.cos(0.3), 0], [0, 0, 1]], dtype=torch.float64)
    torch.testing.assert_close(euler_zxy_to_matrix(a), expected, atol=1e-12, rtol=0)


def test_matrix_to_euler_round_trips_including_gimbal_lock():
    angles = random_boxes(256)[:, 6:9]
    R = euler_zxy_to_matrix(angles)
    back = matrix_to_euler_zxy(R)
    torch.testing.assert_close(back, angles, atol=1e-9, rtol=0)  # β in (−1.4, 1.4): the representation is unique
    locked = torch.tensor([[0.4, math.pi / 2, 0.3], [-1.0, -math.pi / 2, 0.5]], dtype=torch.float64)
    R = euler_zxy_to_matrix(locked)
    torch.testing.assert_close(euler_zxy_to_matrix(matrix_to_euler_zxy(R)), R, atol=1e-7, rtol=0)


def test_corners_of_an_axis_aligned_box_in_embodiedscan_order():
    box = torch.tensor([[1.0, 2.0, 3.0, 2.0, 4.0, 6.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    c = box_corners(box)[0]
    lo, hi = torch.tensor([0.0, 0.0, 0.0]), torch.tensor([2.0, 4.0, 6.0])
    signs = [(0, 0, 0), (0, 0, 1), (0, 1, 1), (0, 1, 0), (1, 0, 0), (1, 0, 1), (1, 1, 1), (1, 1, 0)]
    expected = torch.stack([torch.where(torch.tensor(s).bool(), hi, lo) for s in signs]).double()
    torch.testing.assert_close(c, expected)


def test_corners_of_a_yawed_box_and_point_containment():
    box = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 2.0, math.pi / 2, 0.0, 0.0]], dtype=torch.float64)
    c = box_corners(box)[0]  # its x axis now runs along world y
    torch.testing.assert_close(c.amax(0), torch.tensor([1.0, 2.0, 1.0], dtype=torch.float64), atol=1e-12, rtol=0)
    pts = torch.tensor([[0.0, 1.9, 0.0], [1.9, 0.0, 0.0], [0.0, 0.0, 1.05]], dtype=torch.float64)
    assert points_in_boxes(pts, box)[:, 0].tolist() == [True, False, False]
    assert points_in_boxes(pts, box, margin=0.1)[:, 0].tolist() == [True, False, True]


def test_transforming_boxes_moves_their_corners_and_keeps_sizes_and_extra_columns():
    boxes, T = random_boxes(32), random_rigid()
    moved = transform_boxes(boxes, T)
    corners = box_corners(boxes) @ T[:3, :3].T + T[:3, 3]
    torch.testing.assert_close(box_corners(moved), corners, atol=1e-9, rtol=0)
    torch.testing.assert_close(moved[:, 3:6], boxes[:, 3:6])
    torch.testing.assert_close(moved[:, 9:], boxes[:, 9:])


def test_boxes_to_model_and_back_is_the_identity_on_corners_batched():
    boxes = torch.stack([random_boxes(5, seed=s) for s in range(3)])  # [b, m, 10]
    world_from_model = torch.stack([random_rigid(seed=s) for s in range(3)])  # [b, 4, 4]
    model = boxes_to_model(boxes, world_from_model)
    c_model = box_corners(model)
    inv = torch.linalg.inv(world_from_model)
    expected = torch.einsum("bij,bmkj->bmki", inv[:, :3, :3], box_corners(boxes)) + inv[:, None, None, :3, 3]
    torch.testing.assert_close(c_model, expected, atol=1e-9, rtol=0)
    torch.testing.assert_close(box_corners(boxes_to_world(model, world_from_model)), box_corners(boxes), atol=1e-9, rtol=0)


def test_non_rigid_transforms_and_malformed_boxes_are_refused():
    T = torch.diag(torch.tensor([2.0, 1.0, 1.0, 1.0], dtype=torch.float64))
    with pytest.raises(ValueError, match="rigid"):
        transform_boxes(random_boxes(2), T)
    with pytest.raises(ValueError, match="rigid"):
        transform_boxes(random_boxes(2), torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=torch.float64)))
    with pytest.raises(ValueError, match="euler ZXY"):
        box_corners(torch.zeros(3, 7))
