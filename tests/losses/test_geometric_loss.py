"""L_pose and L_point (eq. 14–15) against hand computations."""

from __future__ import annotations

import math

import pytest
import torch

from unisplat.losses.geometric import iterative_pose_loss, normalised_confidence, point_loss


def huber(d: float) -> float:
    """Huber with δ = 1, by hand."""
    return 0.5 * d * d if abs(d) <= 1 else abs(d) - 0.5


def test_pose_loss_equals_hand_computation():
    target = torch.zeros(1, 2, 9)
    first = torch.zeros(1, 2, 9)
    first[0, 0, 0], first[0, 1, 8] = 3.0, -0.5  # one entry in the linear regime, one in the quadratic
    last = torch.zeros(1, 2, 9)
    last[0, 1, 4] = 0.2
    per_iter = [(huber(3.0) + huber(-0.5)) / 18, huber(0.2) / 18]  # means over 2 views × 9 entries
    expected = (0.6 * per_iter[0] + 1.0 * per_iter[1]) / 2  # weights 0.6^(n−i−1), normalised by n = 2
    assert iterative_pose_loss([first, last], target).item() == pytest.approx(expected, rel=1e-6)
    three = iterative_pose_loss([first, first, last], target).item()
    assert three == pytest.approx((0.36 * per_iter[0] + 0.6 * per_iter[0] + per_iter[1]) / 3, rel=1e-6)


def test_pose_loss_rejects_bad_input():
    with pytest.raises(ValueError, match="at least one"):
        iterative_pose_loss([], torch.zeros(1, 2, 9))
    with pytest.raises(ValueError, match="iteration 0"):
        iterative_pose_loss([torch.zeros(1, 3, 9)], torch.zeros(1, 2, 9))


def test_point_loss_equals_hand_computation():
    # Three pixels of one view; the third has zero teacher confidence (and a NaN point) and is ignored.
    teacher_points = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [float("nan"), 0.0, 0.0]]).reshape(1, 1, 1, 3, 3)
    teacher_conf = torch.tensor([1.0, 3.0, 0.0]).reshape(1, 1, 1, 3)
    points = torch.tensor([[1.0, 0.0, 0.0], [1.0, 2.0, 3.0], [9.0, 9.0, 9.0]]).reshape(1, 1, 1, 3, 3)
    conf = torch.tensor([1.0, 2.0, 7.0]).reshape(1, 1, 1, 3)
    # Ũ = conf / mean over valid = [0.5, 1.5] weighs ‖P̃ − P‖₁ = [1, 3]; U regresses the raw C̃ = [1, 3] in
    # log space: |log 1 − log 1| = 0, |log 2 − log 3|.
    expected = (0.5 * 1 + 1.5 * 3) / 2 + (0.0 + math.log(3.0 / 2.0)) / 2
    assert point_loss(points, conf, teacher_points, teacher_conf).item() == pytest.approx(expected, rel=1e-6)


def test_point_loss_reaches_its_minimum_under_adam():
    """Free per-pixel P and U = 1 + eˣ against a teacher confidence spanning [1, 50]: L_point → 0 (DESIGN §5.8)."""
    torch.manual_seed(0)
    teacher_points = torch.randn(1, 2, 5, 5, 3)
    teacher_conf = torch.linspace(1.0, 50.0, 50).reshape(1, 2, 5, 5)
    points = torch.zeros(1, 2, 5, 5, 3, requires_grad=True)
    x = torch.zeros(1, 2, 5, 5, requires_grad=True)
    optimizer = torch.optim.Adam([points, x], lr=0.2)
    schedule = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=0.993)
    for _ in range(1500):
        optimizer.zero_grad()
        loss = point_loss(points, 1.0 + torch.exp(x), teacher_points, teacher_conf)
        loss.backward()
        optimizer.step()
        schedule.step()
    final = point_loss(points, 1.0 + torch.exp(x), teacher_points, teacher_conf).item()
    assert final < 1e-4, final


def test_confidence_is_normalised_per_view():
    conf = torch.rand(2, 3, 4, 5) + 0.1
    valid = torch.rand(2, 3, 4, 5) > 0.3
    u = normalised_confidence(conf * valid, valid)
    means = (u * valid).sum(dim=(-2, -1)) / valid.sum(dim=(-2, -1))
    torch.testing.assert_close(means, torch.ones(2, 3))


def test_point_loss_gradients_and_shape_checks():
    points = torch.randn(1, 2, 4, 4, 3, requires_grad=True)
    conf = (1 + torch.rand(1, 2, 4, 4)).requires_grad_(True)
    point_loss(points, conf, torch.randn(1, 2, 4, 4, 3), torch.rand(1, 2, 4, 4) + 0.5).backward()
    assert points.grad.abs().sum() > 0 and conf.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="confidences"):
        point_loss(points, conf[..., :3], torch.randn(1, 2, 4, 4, 3), torch.rand(1, 2, 4, 4))
