"""L_sem = 1 − cos (eq. 14) with zero-norm teacher pixels masked."""

from __future__ import annotations

import pytest
import torch

from unisplat.losses.semantic import cosine_distance, semantic_distillation


def features(*pixels: tuple[float, float]) -> torch.Tensor:
    """[1, 1, 2, 1, n] from n 2-d pixel features."""
    return torch.tensor(pixels).T.reshape(1, 1, 2, 1, len(pixels))


def test_hand_value_and_zero_norm_teacher_pixels_are_masked():
    teacher = features((1.0, 0.0), (0.0, 2.0), (0.0, 0.0))
    pred = features((3.0, 0.0), (1.0, 0.0), (-1.0, 0.0))
    loss, valid = semantic_distillation(pred, teacher)
    assert loss.item() == pytest.approx((0.0 + 1.0) / 2)  # the third pixel does not count
    assert valid.tolist() == [[[[True, True, False]]]]
    other, _ = semantic_distillation(features((3.0, 0.0), (1.0, 0.0), (5.0, 7.0)), teacher)
    assert other.item() == pytest.approx(loss.item())


def test_no_valid_pixel_gives_attached_zero():
    pred = torch.randn(1, 2, 4, 3, 3, requires_grad=True)
    loss, valid = semantic_distillation(pred, torch.zeros(1, 2, 4, 3, 3))
    assert loss.item() == 0.0 and not valid.any() and loss.requires_grad


def test_gradient_and_shape_check():
    pred = torch.randn(2, 2, 8, 4, 4, requires_grad=True)
    loss, _ = semantic_distillation(pred, torch.randn(2, 2, 8, 4, 4))
    loss.backward()
    assert pred.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="teacher"):
        semantic_distillation(pred, torch.randn(2, 2, 8, 4, 5))


def test_cosine_distance_matches_torch_cosine_similarity_values_and_gradients():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(2, 3, 16, 5, 6, generator=g, dtype=torch.float64)
    b = torch.randn(2, 3, 16, 5, 6, generator=g, dtype=torch.float64)
    a[0, 0, :, 1, 2] = 0.0  # a zero vector: its norm is clamped at eps, the distance is 1 (as torch's)
    weight = torch.randn(2, 3, 5, 6, generator=g, dtype=torch.float64)
    grads = []
    for fn in (cosine_distance, lambda x, y: 1.0 - torch.nn.functional.cosine_similarity(x, y, dim=-3, eps=1e-8)):
        x, y = a.clone().requires_grad_(True), b.clone().requires_grad_(True)
        value = fn(x, y)
        (value * weight).sum().backward()
        grads.append((value.detach(), x.grad, y.grad))
    for ours, torch_s in zip(*grads):
        torch.testing.assert_close(ours, torch_s, rtol=1e-10, atol=1e-12)
    assert grads[0][0][0, 0, 1, 2] == 1.0
    tiny = torch.full((1, 4, 1, 1), 1e-12)  # both norms below eps: clamped, as torch clamps them
    other = torch.ones(1, 4, 1, 1)
    expected = 1.0 - torch.nn.functional.cosine_similarity(tiny, other, dim=-3, eps=1e-8)
    torch.testing.assert_close(cosine_distance(tiny, other), expected)
