import math

import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from unisplat.metrics import PoseAUC, pose_auc, pose_errors, relative_pose, relative_pose_errors


def _rotation(axis: torch.Tensor, degrees: float | torch.Tensor) -> torch.Tensor:
    axis = torch.nn.functional.normalize(axis.double(), dim=-1)
    return axis_angle_to_rotation_matrix(axis * torch.deg2rad(torch.as_tensor(degrees, dtype=torch.float64))[..., None])


def _random_w2c(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    T = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    T[:, :3, :3] = _rotation(torch.randn(n, 3, generator=g), 180 * torch.rand(n, generator=g))
    T[:, :3, 3] = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return T


def test_rotation_error_is_the_angle_of_the_difference_including_tiny_and_near_half_turn():
    axes = torch.randn(5, 3, generator=torch.Generator().manual_seed(0))
    angles = torch.tensor([10.0, 1e-4, 45.0, 179.9, 90.0], dtype=torch.float64)
    R_gt = _rotation(torch.randn(5, 3, generator=torch.Generator().manual_seed(1)), 70.0)
    R_pred = R_gt @ _rotation(axes, angles).transpose(-1, -2)
    t = torch.ones(5, 3)
    err_R, err_t = pose_errors(R_pred, t, R_gt, t)
    assert torch.allclose(err_R, angles, rtol=1e-7, atol=0)
    assert torch.equal(err_t, torch.zeros(5, dtype=torch.float64))


def test_translation_direction_error_is_folded_and_scale_free():
    t_gt = torch.tensor([1.0, 0.0, 0.0]).expand(5, 3)
    rad = torch.deg2rad(torch.tensor([30.0, 150.0, 180.0, 90.0, 0.0]))
    lengths = torch.tensor([[1.0], [2.0], [0.1], [5.0], [3.0]])
    t_pred = torch.stack([rad.cos(), rad.sin(), torch.zeros(5)], dim=-1) * lengths
    eye = torch.eye(3).expand(5, 3, 3)
    err_R, err_t = pose_errors(eye, t_pred, eye, t_gt)
    assert torch.allclose(err_t, torch.tensor([30.0, 30.0, 0.0, 90.0, 0.0], dtype=torch.float64), atol=1e-5)
    assert torch.equal(err_R, torch.zeros(5, dtype=torch.float64))


def test_zero_length_translations_give_no_nan():
    eye = torch.eye(3).expand(3, 3, 3)
    t_pred = torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    t_gt = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    _, err_t = pose_errors(eye, t_pred, eye, t_gt)
    assert err_t.tolist() == [90.0, 0.0, 0.0]  # no predicted direction: worst; pure rotation gt: nothing to miss


def test_relative_pose_never_assumes_view_zero_is_identity():
    w2c0, T01 = _random_w2c(4, seed=2), _random_w2c(4, seed=3)
    pair = torch.stack([w2c0, T01 @ w2c0], dim=1)  # [4, 2, 4, 4]
    assert torch.allclose(relative_pose(pair), T01, atol=1e-12)
    with pytest.raises(ValueError, match=r"\[..., 2, 4, 4\]"):
        relative_pose(pair[:, :1])


def test_relative_pose_errors_are_invariant_to_the_world_frame_and_scale():
    gt = torch.stack([_random_w2c(3, seed=4), _random_w2c(3, seed=5)], dim=1)
    world = _random_w2c(1, seed=6)[0]
    pred = gt @ torch.linalg.inv(world)  # the same cameras in another world frame ...
    pred[..., :3, 3] *= 2.5  # ... at another scale
    err_R, err_t = relative_pose_errors(pred, gt)
    assert torch.allclose(err_R, torch.zeros(3, dtype=torch.float64), atol=1e-5)
    assert torch.allclose(err_t, torch.zeros(3, dtype=torch.float64), atol=1e-5)


def test_auc_hand_computed_and_an_error_on_the_threshold_does_not_count():
    # sorted errors 0,1,2,3,20 with recall 0,.25,.5,.75,1; the error 20 equals the last threshold
    assert pose_auc([3.0, 1.0, 20.0, 2.0]) == pytest.approx([2.625 / 5, 6.375 / 10, 13.875 / 20])
    just_below = pose_auc([3.0, 1.0, 20.0 - 1e-9, 2.0], thresholds=(20,))[0]
    assert just_below == pytest.approx((1.125 + (0.75 + 1) / 2 * 17) / 20)


def test_perfect_poses_score_auc_one_and_a_ten_degree_rotation_follows_the_formula():
    gt = torch.stack([_random_w2c(6, seed=7), _random_w2c(6, seed=8)], dim=1)
    err_R, err_t = relative_pose_errors(gt.clone(), gt)
    assert pose_auc(torch.maximum(err_R, err_t)) == pytest.approx([1.0, 1.0, 1.0])
    pred = gt.clone()
    axes = torch.randn(6, 3, generator=torch.Generator().manual_seed(9))
    pred[:, 1, :3, :3] = _rotation(axes, 10.0) @ gt[:, 1, :3, :3]
    err_R, _ = relative_pose_errors(pred, gt)  # the relative rotation is off by exactly 10°
    assert torch.allclose(err_R, torch.full((6,), 10.0, dtype=torch.float64), atol=1e-9)
    n = 6  # curve: (0, 0) → (10, 1/n) … (10, 1) → flat to 20
    assert pose_auc(err_R, thresholds=(5, 20)) == pytest.approx([0.0, (5 / n + 10) / 20])  # 10 ± 1e-14: not @10


def test_auc_counts_nan_as_failure_and_empty_as_nan():
    assert pose_auc([0.0, float("nan")], thresholds=(5,)) == pytest.approx([0.5])
    assert all(math.isnan(a) for a in pose_auc([]))
    with pytest.raises(ValueError, match="thresholds must be > 0"):
        pose_auc([1.0], thresholds=(0,))


def test_pose_auc_metric_groups_by_overlap_tag_and_skips_invalid():
    metric = PoseAUC()
    metric.update(torch.tensor([1.0, 2.0, 30.0]), torch.tensor([4.0, 0.5, 0.0]), tags=["small", "large", None])
    padded = torch.tensor([True, False])
    metric.update(torch.tensor([3.0, 9.0]), torch.tensor([0.0, 0.0]), tags=["small", "small"], valid=padded)
    result = metric.compute()
    assert result["overall"] == {"auc": pytest.approx(pose_auc([4.0, 2.0, 30.0, 3.0])), "count": 4}
    assert result["small"] == {"auc": pytest.approx(pose_auc([4.0, 3.0])), "count": 2}
    assert result["large"]["count"] == 1 and result["medium"]["count"] == 0
    with pytest.raises(ValueError, match="unknown overlap tags"):
        metric.update(torch.zeros(1), torch.zeros(1), tags=["huge"])
