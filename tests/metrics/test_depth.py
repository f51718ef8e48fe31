import math

import pytest
import torch

import unisplat.metrics.depth as depth_module
from unisplat.metrics import DepthMetric, depth_metrics

GT = torch.tensor([[1.0, 2.0], [4.0, 0.0]])  # the 0 is an invalid pixel
PRED = torch.tensor([[1.01, 2.2], [4.0, 5.0]])


def _depth(seed: int, *shape: int) -> torch.Tensor:
    return 0.5 + 4 * torch.rand(*shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def test_hand_computed_without_alignment():
    scores = depth_metrics(PRED, GT, align="none")
    # valid: |Δ|/d = 0.01, 0.1, 0; ratios 1.01 (inlier), 1.1, 1.0 (inlier)
    assert scores["rel"].item() == pytest.approx(100 * 0.11 / 3)
    assert scores["tau"].item() == pytest.approx(100 * 2 / 3)


def test_extra_mask_restricts_the_pixels():
    valid = torch.tensor([[False, True], [True, True]])
    scores = depth_metrics(PRED, GT, valid=valid, align="none")
    assert scores["rel"].item() == pytest.approx(5.0)
    assert scores["tau"].item() == pytest.approx(50.0)


def test_perfect_depth_scores_rel_zero_tau_hundred():
    gt = _depth(0, 3, 2, 8, 8)
    for align in ("none", "median"):
        scores = depth_metrics(gt.clone(), gt, align=align)
        assert scores["rel"].item() == 0.0 and scores["tau"].item() == 100.0


@pytest.mark.parametrize(("factor", "rel", "tau"), [(1.02, 2.0, 100.0), (1.05, 5.0, 0.0), (0.98, 2.0, 100.0)])
def test_known_scale_perturbation_without_alignment(factor, rel, tau):
    gt = _depth(1, 4, 16, 16)
    scores = depth_metrics(gt * factor, gt, align="none")
    assert scores["rel"].item() == pytest.approx(rel)
    assert scores["tau"].item() == tau


def test_median_alignment_removes_a_per_image_scale():
    gt = _depth(2, 3, 16, 16)
    pred = gt * torch.tensor([0.37, 1.0, 12.0], dtype=torch.float64)[:, None, None]
    scores = depth_metrics(pred, gt, align="median", reduction="none")
    assert torch.allclose(scores["rel"], torch.zeros(3, dtype=torch.float64), atol=1e-10)
    assert torch.equal(scores["tau"], torch.full((3,), 100.0, dtype=torch.float64))


def test_median_is_the_mean_of_the_middle_values_for_even_counts():
    gt = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    scores = depth_metrics(torch.ones(2, 2), gt, align="median")  # median(gt) = 2.5 → prediction 2.5
    expected = 100 * (1.5 / 1 + 0.5 / 2 + 0.5 / 3 + 1.5 / 4) / 4
    assert scores["rel"].item() == pytest.approx(expected)
    assert scores["tau"].item() == 0.0


def test_ratio_exactly_on_the_threshold_is_not_an_inlier():
    gt = torch.tensor([[1.0, 1.03]], dtype=torch.float64)
    pred = torch.tensor([[1.03, 1.0]], dtype=torch.float64)  # d̂/d and d/d̂ exactly 1.03
    assert depth_metrics(pred, gt, align="none")["tau"].item() == 0.0
    assert depth_metrics(pred * (1 - 1e-9), gt, align="none")["tau"].item() == 50.0


def test_non_positive_predictions_are_outliers():
    scores = depth_metrics(torch.tensor([[-1.0, 0.0]]), torch.ones(1, 2), align="none")
    assert scores["rel"].item() == pytest.approx(150.0)
    assert scores["tau"].item() == 0.0


def test_images_without_valid_pixels_are_nan_per_image_and_left_out_of_the_mean():
    gt = torch.stack([GT, torch.zeros(2, 2)])
    per_image = depth_metrics(torch.stack([PRED, PRED]), gt, align="none", reduction="none")
    assert per_image["valid_pixels"].tolist() == [3, 0]
    assert math.isnan(per_image["rel"][1]) and math.isnan(per_image["tau"][1])
    mean = depth_metrics(torch.stack([PRED, PRED]), gt, align="none")
    assert mean["rel"].item() == pytest.approx(per_image["rel"][0].item())


def test_depth_metric_averages_images_and_skips_invalid_samples():
    gt, pred = _depth(3, 2, 2, 8, 8), _depth(4, 2, 2, 8, 8)
    gt[1, 1] = 0  # an image with no valid pixel: not counted
    metric = DepthMetric(align="median")
    metric.update(pred, gt, valid=torch.tensor([True, True]))
    metric.update(pred * 3, gt * 0.5, valid=torch.tensor([False, True]))
    per_image = depth_metrics(pred, gt, reduction="none")
    second = depth_metrics(pred[1, 0] * 3, gt[1, 0] * 0.5)
    expected_rel = (per_image["rel"][0].sum() + per_image["rel"][1, 0] + second["rel"]) / 4
    result = metric.compute()
    assert result["rel"].item() == pytest.approx(expected_rel.item())
    assert metric.count.item() == 4


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="align must be one of"):
        depth_metrics(PRED, GT, align="least_squares")
    with pytest.raises(ValueError, match="bool mask"):
        depth_metrics(PRED, GT, valid=torch.ones(2, 2))
    with pytest.raises(ValueError, match=r"\[..., H, W\]"):
        depth_metrics(PRED, GT[0])


def test_median_alignment_is_the_same_when_the_quantile_input_is_chunked(monkeypatch):
    gt, pred = _depth(5, 5, 4, 4), _depth(6, 5, 4, 4)
    whole = depth_metrics(pred, gt, reduction="none")
    monkeypatch.setattr(depth_module, "_QUANTILE_MAX_NUMEL", 32)  # two 16-pixel images per chunk
    chunked = depth_metrics(pred, gt, reduction="none")
    assert torch.equal(whole["rel"], chunked["rel"]) and torch.equal(whole["tau"], chunked["tau"])
