import math

import pytest
import torch

from unisplat.metrics import OVSS_CLASSES, SegmentationMetric, ovss_predict, segmentation_scores, update_confusion

GT = torch.tensor([[1, 1, 1, 2, 2, 0, 0]])
PRED = torch.tensor([[1, 1, 2, 2, 3, 1, 3]])  # the last two pixels are ignored (gt 0)


def test_confusion_rows_are_gt_columns_pred_and_ignore_is_skipped():
    confusion = update_confusion(torch.zeros(3, 3, dtype=torch.long), PRED, GT, num_classes=3)
    assert confusion.tolist() == [[2, 1, 0], [0, 1, 1], [0, 0, 0]]
    twice = update_confusion(confusion, PRED, GT, num_classes=3)
    assert torch.equal(twice, 2 * confusion)


def test_scores_hand_computed_with_a_class_only_predicted():
    confusion = update_confusion(torch.zeros(3, 3, dtype=torch.long), PRED, GT, num_classes=3)
    scores = segmentation_scores(confusion)
    # IoU = [2/3, 1/3, 0] (class 3 is predicted once, never in gt); class acc = [2/3, 1/2, NaN]
    assert scores["miou"].item() == pytest.approx(1 / 3)
    assert scores["acc"].item() == pytest.approx(3 / 5)
    assert scores["macc"].item() == pytest.approx((2 / 3 + 1 / 2) / 2)


def test_a_class_absent_from_gt_and_prediction_is_left_out_of_the_means():
    confusion = update_confusion(torch.zeros(4, 4, dtype=torch.long), PRED, GT, num_classes=4)
    scores = segmentation_scores(confusion)
    assert scores["miou"].item() == pytest.approx(1 / 3)
    assert scores["macc"].item() == pytest.approx(7 / 12)


def test_perfect_labels_score_one_even_with_missing_classes():
    gt = torch.randint(0, 6, (2, 3, 8, 8), generator=torch.Generator().manual_seed(0))  # classes 6..8 absent
    pred = torch.where(gt == 0, 7, gt)  # any prediction on ignored pixels
    metric = SegmentationMetric(num_classes=len(OVSS_CLASSES))
    metric.update(pred, gt)
    assert {k: v.item() for k, v in metric.compute().items()} == {"miou": 1.0, "acc": 1.0, "macc": 1.0}


def test_empty_confusion_is_nan():
    scores = segmentation_scores(torch.zeros(8, 8, dtype=torch.long))
    assert all(math.isnan(v.item()) for v in scores.values())


def test_labels_outside_the_classes_raise():
    zeros = torch.zeros(3, 3, dtype=torch.long)
    with pytest.raises(ValueError, match="gt_labels outside 1..3"):
        update_confusion(zeros, torch.tensor([1]), torch.tensor([4]), num_classes=3)
    with pytest.raises(ValueError, match="pred_labels outside 1..3"):
        update_confusion(zeros, torch.tensor([0]), torch.tensor([2]), num_classes=3)
    with pytest.raises(ValueError, match=r"confusion must be \[4, 4\]"):
        update_confusion(zeros, torch.tensor([1]), torch.tensor([1]), num_classes=4)


def test_segmentation_metric_skips_invalid_samples():
    gt = torch.randint(0, 9, (2, 2, 4, 4), generator=torch.Generator().manual_seed(1))
    pred = torch.randint(1, 9, (2, 2, 4, 4), generator=torch.Generator().manual_seed(2))
    metric = SegmentationMetric()
    metric.update(pred, gt, valid=torch.tensor([True, False]))
    expected = update_confusion(torch.zeros(8, 8, dtype=torch.long), pred[0], gt[0], num_classes=8)
    assert torch.equal(metric.confusion, expected)


def test_ovss_predict_picks_the_most_similar_prompt_at_feature_resolution():
    text = torch.linalg.qr(torch.randn(16, 8, generator=torch.Generator().manual_seed(3)))[0].T  # 8 orthonormal
    ids = torch.tensor([[[0, 7], [3, 5]], [[1, 1], [6, 2]]])  # [b=2, 2, 2] zero-based prompt ids
    features = text[ids].permute(0, 3, 1, 2) * 3.0  # [2, 16, 2, 2], scale does not matter (cosine)
    assert torch.equal(ovss_predict(features, text, (2, 2)), ids + 1)
    many = ovss_predict(features[None].expand(3, -1, -1, -1, -1), text, (2, 2))  # leading dims kept
    assert many.shape == (3, 2, 2, 2) and torch.equal(many[2], ids + 1)


def test_ovss_predict_upsamples_logits_bilinearly_not_labels():
    e1, e2 = torch.eye(3)[0], torch.eye(3)[1]
    text = torch.stack([e1, e2, (e1 + e2) / 2**0.5])
    features = torch.stack([e1, e2], dim=-1)[None, :, None, :]  # [1, 3, 1, 2]: class 1 | class 2
    # the output's middle column lies halfway: logits (0.5, 0.5, 0.71) → class 3, never a label of either input
    assert ovss_predict(features, text, (1, 3)).tolist() == [[[1, 3, 2]]]
    assert ovss_predict(features, text, (2, 4)).tolist() == [[[1, 1, 2, 2], [1, 1, 2, 2]]]
    with pytest.raises(ValueError, match="same C"):
        ovss_predict(features, text[:, :2], (2, 4))
