"""EmbodiedScan detection AP/AR, occupancy IoU and grounding accuracy on hand-computed cases."""

import math

import pytest
import torch
from metrics.embodiedscan_cases import (
    DETECTION_EXPECTED,
    GROUNDING_EXPECTED,
    OCCUPANCY_EXPECTED,
    box,
    detection_scenes,
    grounding_prompts,
    occupancy_grids,
)

from unisplat.metrics import (
    Detection3DMetric,
    GroundingMetric,
    OccupancyMetric,
    average_precision,
    box3d_iou,
    is_view_dependent,
    match_detections,
    occupancy_grid,
    prompt_groups,
)
from unisplat.metrics.det3d import clamp_thin_boxes


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _update_detection(metric, scenes, valid=None):
    metric.update([s["boxes"] for s in scenes], [s["scores"] for s in scenes], [s["labels"] for s in scenes],
                  [s["gt"] for s in scenes], valid=valid)


def test_detection_ap_and_ar_match_the_hand_computed_voc_areas():
    metric = Detection3DMetric(3, class_names=["chair", "table", "lamp"], splits={"head": [1], "tail": [2, 3]})
    scenes = detection_scenes()
    _update_detection(metric, scenes[:1])
    _update_detection(metric, scenes[1:])  # accumulated across batches
    out = metric.compute()
    assert set(out["per_class"]) == {"chair", "table"}  # lamp: detections without ground truth, no AP
    for key, value in DETECTION_EXPECTED["class1"].items():
        assert out["per_class"]["chair"][key] == pytest.approx(value, abs=1e-12), key
    assert out["per_class"]["table"] == {"num_gt": 1, "AP_0.25": 0.0, "AR_0.25": 0.0, "AP_0.50": 0.0, "AR_0.50": 0.0}
    for key in ("mAP_0.25", "mAR_0.25", "mAP_0.50", "mAR_0.50"):
        assert out[key] == pytest.approx(DETECTION_EXPECTED[key], abs=1e-12), key
    assert out["head_mAP_0.25"] == pytest.approx(DETECTION_EXPECTED["class1"]["AP_0.25"])
    assert out["tail_mAP_0.25"] == 0.0 and out["tail_mAR_0.50"] == 0.0


def test_a_detection_whose_best_box_is_taken_is_a_false_positive_without_fallback():
    g1, g2 = box(0), box(0.25 + 1 / 3)  # the second detection: IoU 0.6 with g1, 0.5 with g2
    tp = match_detections(torch.tensor([box(0), box(0.25)], dtype=torch.float64), torch.tensor([0.9, 0.8]),
                          torch.tensor([g1, g2], dtype=torch.float64), thresholds=(0.25,))
    assert tp[:, 0].tolist() == [True, False]
    # the score order decides who matches first, not the row order
    tp = match_detections(torch.tensor([box(0.25), box(0)], dtype=torch.float64), torch.tensor([0.8, 0.9]),
                          torch.tensor([g1], dtype=torch.float64), thresholds=(0.25,))
    assert tp[:, 0].tolist() == [False, True]
    # strictly above the threshold: an IoU equal to it is not a hit
    det, gt = torch.tensor([box(1 / 3)], dtype=torch.float64), torch.tensor([g1], dtype=torch.float64)
    iou = float(box3d_iou(det, gt))
    assert iou == pytest.approx(0.5)
    assert match_detections(det, torch.tensor([1.0]), gt, thresholds=(0.25, iou)).tolist() == [[True, False]]


def test_average_precision_edge_cases_and_thin_boxes():
    assert average_precision(torch.tensor([True, True]), torch.tensor([0.5, 0.4]), 2) == (1.0, 1.0)
    assert average_precision(torch.zeros(0, dtype=torch.bool), torch.zeros(0), 3) == (0.0, 0.0)
    assert all(math.isnan(x) for x in average_precision(torch.tensor([True]), torch.tensor([0.5]), 0))
    ap, ar = average_precision(torch.tensor([False, True]), torch.tensor([0.9, 0.1]), 2)
    assert (ap, ar) == (pytest.approx(0.25), 0.5)
    thin = clamp_thin_boxes(torch.tensor([[0, 0, 0, 1.0, 1.0, 1e-4, 0, 0, 0], [0, 0, 0, 0.1, 0.1, 0.1, 0, 0, 0]]))
    assert thin[0, 3:6].tolist() == pytest.approx([1.0, 1.0, 0.02]) and thin[1, 3:6].tolist() == pytest.approx([0.1] * 3)


def test_detection_metric_skips_padding_and_refuses_bad_input():
    metric = Detection3DMetric(3)
    scenes = detection_scenes()
    _update_detection(metric, scenes + scenes[:1], valid=torch.tensor([True, True, False]))
    reference = Detection3DMetric(3)
    _update_detection(reference, scenes)
    assert metric.compute() == reference.compute()
    with pytest.raises(ValueError, match=r"class ids must be in 1\.\.3"):
        metric.update([scenes[0]["boxes"]], [scenes[0]["scores"]], [torch.tensor([1, 4, 1])], [scenes[0]["gt"]])
    with pytest.raises(ValueError, match=r"gt_boxes must be \[m, 10\]"):
        metric.update([scenes[0]["boxes"]], [scenes[0]["scores"]], [scenes[0]["labels"]], [scenes[0]["gt"][:, :9]])


def test_occupancy_iou_skips_ignored_voxels_and_empty_unions_and_averages_with_geometry():
    pred, gt = occupancy_grids()
    metric = OccupancyMetric(3, class_names=["a", "b", "c"])
    metric.update(pred[:1], gt[:1])
    metric.update(pred[1:], gt[1:])
    out = metric.compute()
    assert out["per_class"].keys() == {"a", "b"}  # "c" only predicted at ignored voxels: empty union
    assert out["per_class"]["a"] == pytest.approx(OCCUPANCY_EXPECTED["per_class"]["a"])
    assert out["per_class"]["b"] == 0.0
    assert out["geometry_iou"] == pytest.approx(OCCUPANCY_EXPECTED["geometry_iou"])
    assert out["miou"] == pytest.approx(OCCUPANCY_EXPECTED["miou"])
    with pytest.raises(ValueError, match="labels must be 0"):
        metric.update(pred[:1] + 10, gt[:1])


def test_occupancy_grid_from_sparse_voxels():
    grid = occupancy_grid(torch.tensor([[1, 2, 3, 4], [0, 0, 0, 255]]), shape=(2, 3, 4))
    assert grid[1, 2, 3] == 4 and grid[0, 0, 0] == 255 and int((grid != 0).sum()) == 2
    with pytest.raises(ValueError, match="outside the grid"):
        occupancy_grid(torch.tensor([[2, 0, 0, 1]]), shape=(2, 3, 4))


def test_view_dependence_keyword_rule_and_groups():
    assert is_view_dependent("the chair on the left of the bed")
    assert not is_view_dependent("the chair on the left, near the bed")  # whitespace words, as EmbodiedScan
    assert not is_view_dependent("the Left chair") and not is_view_dependent("the leftover box")
    assert prompt_groups("facing the door", 4) == ("overall", "hard", "view_dep", "multiple")
    assert prompt_groups("the sofa", 0) == ("overall", "easy", "view_indep", "unique")
    assert prompt_groups("the sofa", 3)[1] == "easy"  # hard means more than three distractors


def test_grounding_accuracy_top10_and_top1_per_group():
    prompts = grounding_prompts()
    metric = GroundingMetric()
    metric.update([p["boxes"] for p in prompts], [p["scores"] for p in prompts], [p["targets"] for p in prompts],
                  [p["text"] for p in prompts], [p["distractors"] for p in prompts])
    out = metric.compute()
    for group, (count, acc25, acc50, top25, top50) in GROUNDING_EXPECTED.items():
        row = out[group]
        assert row["count"] == count, group
        assert (row["acc_0.25"], row["acc_0.50"], row["top1_0.25"], row["top1_0.50"]) == pytest.approx(
            (acc25, acc50, top25, top50)), group
    with pytest.warns(UserWarning, match="before the ``update``"):
        assert math.isnan(GroundingMetric().compute()["overall"]["acc_0.25"])
