import math

import pytest
import torch

from unisplat.metrics import NVSMetrics, build_lpips, lpips_available, lpips_distance, psnr, ssim, vgg_weights_path

skimage_metrics = pytest.importorskip("skimage.metrics", reason="scikit-image is the SSIM reference (dev extra)")


def _pair(*shape: int, seed: int = 0, noise: float = 0.2) -> tuple[torch.Tensor, torch.Tensor]:
    """A ground-truth image with structure and a noisy, clamped prediction of it (float64)."""
    g = torch.Generator().manual_seed(seed)
    gt = torch.nn.functional.avg_pool2d(torch.rand(*shape, generator=g, dtype=torch.float64).flatten(0, -4), 3, 1, 1)
    gt = gt.reshape(shape)
    pred = (gt + noise * torch.randn(shape, generator=g, dtype=torch.float64)).clamp(0, 1)
    return pred, gt


def test_psnr_hand_computed_per_image():
    gt = torch.zeros(3, 3, 4, 5)
    pred = torch.stack([torch.full((3, 4, 5), 0.1), torch.full((3, 4, 5), 0.01), gt[0]])
    values = psnr(pred, gt)
    assert torch.allclose(values[:2], torch.tensor([20.0, 40.0]), atol=1e-4)
    assert values[2] == math.inf  # identical images


def test_psnr_keeps_leading_dims_and_rejects_bad_shapes():
    pred, gt = _pair(2, 3, 3, 16, 16)
    assert psnr(pred, gt).shape == (2, 3)
    with pytest.raises(ValueError, match="psnr"):
        psnr(pred[..., :2, :, :], gt[..., :2, :, :])


@pytest.mark.parametrize(("hw", "noise"), [((32, 32), 0.2), ((40, 33), 0.05), ((24, 51), 1.0)])
def test_ssim_matches_scikit_image(hw, noise):
    pred, gt = _pair(4, 3, *hw, seed=hw[1], noise=noise)
    ours = ssim(pred, gt)
    reference = torch.tensor(
        [
            skimage_metrics.structural_similarity(
                p.numpy(), t.numpy(), gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                data_range=1, channel_axis=0,
            )
            for p, t in zip(pred, gt)
        ],
        dtype=torch.float64,
    )
    assert torch.allclose(ours, reference, atol=1e-6), (ours, reference)
    assert torch.allclose(ssim(pred.float(), gt.float()).double(), reference, atol=1e-4)


def test_ssim_per_image_over_leading_dims_and_identity():
    pred, gt = _pair(2, 2, 3, 20, 20)
    values = ssim(pred, gt)
    assert values.shape == (2, 2)
    assert torch.allclose(values[1, 0], ssim(pred[1, 0], gt[1, 0]))
    assert torch.allclose(ssim(gt, gt), torch.ones(2, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="at least 11"):
        ssim(pred[..., :8, :], gt[..., :8, :])


def test_nvs_metrics_mean_of_per_image_values_skips_invalid_and_clamps():
    pred, gt = _pair(3, 2, 3, 16, 16, seed=3)
    metric = NVSMetrics(use_lpips=False)
    metric.update(pred[:2], gt[:2], valid=torch.tensor([True, False]))
    over = gt[2:].clone()
    metric.update(over + 0.5, gt[2:])  # clamped to [0, 1] before scoring
    kept_pred = torch.cat([pred[0], (over + 0.5).clamp(0, 1)[0]])
    kept_gt = torch.cat([gt[0], gt[2]])
    result = metric.compute()
    assert torch.allclose(result["psnr"], psnr(kept_pred, kept_gt).mean())
    assert torch.allclose(result["ssim"], ssim(kept_pred, kept_gt).mean())
    assert result["lpips"] is None and metric.lpips_status == "unavailable"


def test_nvs_metrics_without_images_is_nan():
    with pytest.warns(UserWarning, match="before the ``update``"):
        result = NVSMetrics(use_lpips=False).compute()
    assert math.isnan(result["psnr"]) and math.isnan(result["ssim"])


def test_lpips_unavailable_without_vgg_weights(monkeypatch, tmp_path):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    assert vgg_weights_path() == tmp_path / "hub" / "checkpoints" / "vgg16-397923af.pth"
    assert not lpips_available()
    metric = NVSMetrics()  # auto: never silently built with random weights
    assert metric.lpips_net is None and metric.lpips_status == "unavailable"
    with pytest.raises(FileNotFoundError, match="hub/checkpoints"):
        NVSMetrics(use_lpips=True)
    with pytest.raises(FileNotFoundError, match="vgg16-397923af.pth"):
        build_lpips()
    vgg_weights_path().parent.mkdir(parents=True)
    vgg_weights_path().touch()
    assert lpips_available()


@pytest.fixture(scope="module")
def random_lpips():
    return build_lpips(random_backbone=True)


def test_lpips_distance_maps_unit_range_to_lpips_range(random_lpips):
    pred, gt = _pair(2, 2, 3, 32, 32, seed=5)
    pred, gt = pred.float(), gt.float()
    values = lpips_distance(random_lpips, pred, gt)
    assert values.shape == (2, 2)
    reference = random_lpips(pred.flatten(0, 1), gt.flatten(0, 1), normalize=True).reshape(2, 2)
    assert torch.allclose(values, reference, atol=1e-6)
    assert torch.allclose(lpips_distance(random_lpips, gt, gt), torch.zeros(2, 2), atol=1e-6)
    assert not any(p.requires_grad for p in random_lpips.parameters())


def test_nvs_metrics_with_a_supplied_lpips_network(random_lpips):
    pred, gt = _pair(3, 3, 32, 32, seed=6)
    metric = NVSMetrics(lpips_net=random_lpips)
    metric.update(pred.float(), gt.float())
    expected = lpips_distance(random_lpips, pred.float(), gt.float()).mean()
    assert metric.lpips_status == "vgg"
    assert torch.allclose(metric.compute()["lpips"].float(), expected, atol=1e-6)


@pytest.mark.skipif(not lpips_available(), reason="VGG-16 weights are not in $TORCH_HOME/hub/checkpoints")
def test_real_lpips_vgg_scores_identity_zero_and_noise_positive():
    net = build_lpips()
    pred, gt = _pair(2, 3, 64, 64, seed=7)
    values = lpips_distance(net, pred.float(), gt.float())
    assert (values > 0.01).all()
    assert torch.allclose(lpips_distance(net, gt.float(), gt.float()), torch.zeros(2), atol=1e-6)
