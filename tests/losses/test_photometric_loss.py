"""L_rgb = L1 + λ·LPIPS(VGG): values, gradients, and the readiness check for the VGG weights."""

from __future__ import annotations

import pytest
import torch

from unisplat.losses.objective import UniSplatObjective
from unisplat.losses.photometric import PerceptualLoss, photometric_l1
from unisplat.metrics.perceptual import VGG16_WEIGHTS_FILE


@pytest.fixture
def empty_torch_home(tmp_path, monkeypatch):
    """``$TORCH_HOME`` pointing at an empty folder: no VGG weights."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    return tmp_path


def test_l1_value_and_shape_check():
    a = torch.zeros(1, 2, 3, 4, 4)
    b = torch.full((1, 2, 3, 4, 4), 0.25)
    b[0, 1] = 0.75
    assert photometric_l1(a, b).item() == pytest.approx(0.5)
    with pytest.raises(ValueError, match=r"\[b, v, 3, h, w\]"):
        photometric_l1(a, b[:, :1])


def test_check_ready_raises_without_vgg_weights(empty_torch_home):
    with pytest.raises(FileNotFoundError, match=r"\$TORCH_HOME/hub/checkpoints"):
        PerceptualLoss().check_ready()
    with pytest.raises(FileNotFoundError, match=VGG16_WEIGHTS_FILE):
        UniSplatObjective(lambda_lpips=0.05).check_ready()
    with pytest.raises(FileNotFoundError):  # first use fails the same way, it never downloads
        PerceptualLoss()(torch.rand(1, 1, 3, 16, 16), torch.rand(1, 1, 3, 16, 16))


def test_check_ready_passes_without_lpips_or_with_weights(empty_torch_home):
    UniSplatObjective(lambda_lpips=0.0).check_ready()
    UniSplatObjective(lambda_rgb=0.0, lambda_lpips=0.0).check_ready()  # "w/o self-sup."
    UniSplatObjective(lambda_lpips=0.0).check_ready()
    UniSplatObjective(lpips_random_backbone=True).check_ready()
    checkpoints = empty_torch_home / "hub" / "checkpoints"
    checkpoints.mkdir(parents=True)
    (checkpoints / VGG16_WEIGHTS_FILE).write_bytes(b"")  # presence is what is checked
    UniSplatObjective(lambda_lpips=0.05).check_ready()


def test_random_backbone_lpips_is_differentiable(empty_torch_home):
    loss_fn = PerceptualLoss(random_backbone=True)
    images = torch.rand(1, 2, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    rendered = images.flip(-1).clone().requires_grad_(True)
    value = loss_fn(rendered, images)
    assert value.ndim == 0 and value > 0
    value.backward()
    assert rendered.grad.abs().sum() > 0
    assert loss_fn(images, images).item() == pytest.approx(0.0, abs=1e-6)
    assert not any(p.requires_grad for p in loss_fn.network(images.device).parameters())
