"""The importance target |∇d̃| / q99 ∈ [0, 1] and L_imp (DESIGN §5.4)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from unisplat.data.synthetic.generate import generate_scene
from unisplat.geometry.camera import encode_pose, relative_viewmats, transform_points
from unisplat.losses.importance import geometry_richness, importance_loss, teacher_depth

from .conftest import FixedTextEncoder


def step_depth(h: int = 32, w: int = 32) -> torch.Tensor:
    """[1, 1, h, w]: a slanted wall (2 → 3 m across the image) with a 1 m box in front of columns 12–19."""
    depth = torch.linspace(2.0, 3.0, w).expand(h, w).clone()
    depth[8:24, 12:20] = 1.0
    return depth[None, None]


def test_target_in_unit_range_and_highest_at_depth_edges():
    target, valid = geometry_richness(step_depth())
    assert target.shape == valid.shape == (1, 1, 1, 32, 32)
    assert target.min() >= 0 and target.max() <= 1
    t = target[0, 0, 0]
    edge = torch.zeros(32, 32, dtype=torch.bool)
    edge[8:24, 11:13] = edge[8:24, 19:21] = True  # the box's vertical silhouette columns
    edge[7:9, 12:20] = edge[23:25, 12:20] = True
    assert t.max() == 1.0 and t[edge].min() > 0.5 and t[edge].mean() > 0.8
    assert t[~edge].max() < 0.4 and t[~edge].mean() < 0.05
    assert t[2:6, 2:10].max() < 0.2  # the smooth slanted wall is not "rich"


def test_target_is_scale_invariant_and_skips_invalid_depth():
    depth = step_depth()
    torch.testing.assert_close(geometry_richness(depth * 7.0)[0], geometry_richness(depth)[0])
    holes = depth.clone()
    holes[..., 0:4, 0:4] = 0.0
    target, valid = geometry_richness(holes)
    assert not valid[..., 0:5, 0:5].any() and (target[~valid] == 0).all()
    assert valid[..., 6:, 6:].all()


def test_teacher_depth_is_camera_z_on_a_synthetic_clip():
    s = generate_scene(3, views=2, res=32, overlap=0.6, sem_encoder=FixedTextEncoder())
    t = s["teacher"]
    points = torch.from_numpy(t["points"].astype(np.float32))[None]
    depth = teacher_depth(points, torch.from_numpy(t["pose_enc"])[None], (32, 32))
    expected = torch.from_numpy(s["depth"].astype(np.float32))[None]
    torch.testing.assert_close(depth, expected, atol=1e-2, rtol=5e-3)  # float16 storage
    # The same through an encoding made here from the ground-truth cameras.
    viewmats = relative_viewmats(torch.from_numpy(s["cams"]))[None]
    enc = encode_pose(viewmats, torch.from_numpy(s["K"])[None], (32, 32))
    torch.testing.assert_close(teacher_depth(points, enc, (32, 32)), transform_points(viewmats, points)[..., 2])


def test_importance_loss_is_masked_mse():
    target, valid = geometry_richness(step_depth())
    pred = torch.full_like(target, 0.25, requires_grad=True)
    loss = importance_loss(pred, target, valid)
    expected = ((0.25 - target[valid]) ** 2).mean()
    assert loss.item() == pytest.approx(expected.item(), rel=1e-6)
    loss.backward()
    assert pred.grad[~valid].abs().sum() == 0 and pred.grad[valid].abs().sum() > 0
    with pytest.raises(ValueError, match="importance"):
        importance_loss(pred[..., :-1], target, valid)
