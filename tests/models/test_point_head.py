"""DPT point head: shapes at image size (non-square grids too), confidence ≥ 1, activations, gradients."""

import pytest
import torch

from unisplat.models.heads.point import DPTPointHead, inverse_log
from unisplat.registry import HEADS


@pytest.mark.parametrize("n_layers, grid, image", [(4, (4, 4), (32, 32)), (2, (2, 4), (16, 32))])
def test_shapes_confidence_and_every_parameter_gets_a_gradient(n_layers, grid, image):
    torch.manual_seed(0)
    head = HEADS.build("dpt_point", dim=48, num_layers=n_layers, features=16, layer_channels=[16, 32, 64, 64][:n_layers])
    layers = [torch.randn(2, 3, grid[0] * grid[1], 48, requires_grad=True) for _ in range(n_layers)]
    points, conf = head(layers, grid, image)
    assert points.shape == (2, 3, *image, 3) and conf.shape == (2, 3, *image)
    assert torch.isfinite(points).all() and (conf >= 1).all()
    (points.square().mean() + conf.mean()).backward()
    missing = [n for n, p in head.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing and all(layer.grad.abs().sum() > 0 for layer in layers)


def test_inverse_log_is_odd_and_exact():
    x = torch.tensor([-2.0, -0.5, 0.0, 0.5, 2.0])
    want = torch.sign(x) * (torch.exp(x.abs()) - 1)
    assert torch.allclose(inverse_log(x), want)
    assert torch.allclose(inverse_log(-x), -inverse_log(x))


def test_bad_inputs_raise():
    head = DPTPointHead(48, 2, features=16, layer_channels=[16, 32])
    with pytest.raises(ValueError, match="expected 2 layers"):
        head([torch.randn(1, 1, 16, 48)], (4, 4), (32, 32))
    with pytest.raises(ValueError, match="do not fill"):
        head([torch.randn(1, 1, 15, 48)] * 2, (4, 4), (32, 32))


def test_prior_puts_zero_residual_points_on_the_starting_cameras_rays_at_the_prior_depth():
    head = DPTPointHead(48, 2, 2.5, features=16, layer_channels=[16, 32], prior_fov_deg=60.0)
    torch.nn.init.zeros_(head.out_conv2[-1].weight)
    torch.nn.init.zeros_(head.out_conv2[-1].bias)
    points, conf = head([torch.randn(1, 2, 16, 48)] * 2, (4, 4), (32, 32))
    assert torch.allclose(points[..., 2], torch.full((1, 2, 32, 32), 2.5))
    f = 16 / torch.tan(torch.tensor(torch.pi / 6))
    u = torch.arange(32) + 0.5
    assert torch.allclose(points[0, 0, 0, :, 0], (u - 16) / f * 2.5, atol=1e-5)
    assert torch.allclose(conf, torch.full_like(conf, 2.0))
