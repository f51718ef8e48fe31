"""The synthetic set's boxes, occupancy and prompts follow EmbodiedScan's conventions and feed its metrics."""

import re

import numpy as np
import pytest
import torch

from unisplat.data.synthetic.annotations import GRID_SHAPE, VOXEL
from unisplat.data.synthetic.generate import generate_scene
from unisplat.metrics import Detection3DMetric, GroundingMetric, OccupancyMetric, is_view_dependent, occupancy_grid
from unisplat.metrics.occupancy import GRID_SHAPE as ES_GRID_SHAPE
from unisplat.metrics.occupancy import VOXEL_SIZE as ES_VOXEL

NUM_CLASSES = 8


@pytest.fixture(scope="module")
def scenes():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield [generate_scene(seed, views=2, res=16, max_prompts=40) for seed in range(4)]
    finally:
        torch.set_num_threads(before)


def test_grid_and_prompt_fields_follow_embodiedscan(scenes):
    assert GRID_SHAPE == ES_GRID_SHAPE and VOXEL == ES_VOXEL
    n_view_dep = n_anchored = 0
    for s in scenes:
        boxes = s["boxes"]
        for p in s["refer"]:
            relational = re.search(r" (closest to|farthest from|left of|right of) the ", p["text"]) is not None
            assert (len(p["anchors"]) == 1) == relational, p
            for a in p["anchors"]:
                assert a != p["target"] and int((boxes[:, 9] == boxes[a, 9]).sum()) == 1  # a unique-class anchor
            assert is_view_dependent(p["text"]) == bool(re.search(r" (left|right) of ", p["text"])), p["text"]
            n_view_dep += is_view_dependent(p["text"])
            n_anchored += relational
    assert n_view_dep > 0 and n_anchored > 0


def test_ground_truth_as_prediction_scores_perfectly_and_a_shift_does_not(scenes):
    det, det_shift = Detection3DMetric(NUM_CLASSES), Detection3DMetric(NUM_CLASSES)
    ground, occ = GroundingMetric(), OccupancyMetric(NUM_CLASSES)
    for s in scenes:
        gt = torch.from_numpy(s["boxes"]).double()
        scores = torch.linspace(1, 0.5, len(gt), dtype=torch.float64)
        det.update([gt[:, :9]], [scores], [gt[:, 9].long()], [gt])
        shifted = gt[:, :9].clone()
        axis = torch.stack([torch.cos(gt[:, 6]), torch.sin(gt[:, 6])], dim=-1)  # the box's own x (yaw only)
        shifted[:, :2] += 0.4 * gt[:, 3:4] * axis  # IoU (1 - 0.4) / (1 + 0.4) ≈ 0.43: a hit at 0.25, not at 0.5
        det_shift.update([shifted], [scores], [gt[:, 9].long()], [gt])
        prompts = s["refer"]
        ranked = [torch.where(torch.arange(len(gt)) == p["target"], 2.0, 1.0).double() for p in prompts]
        ground.update([gt[:, :9]] * len(prompts), ranked, [gt[[p["target"]], :9] for p in prompts],
                      [p["text"] for p in prompts], [p["distractors"] for p in prompts])
        grid = occupancy_grid(torch.from_numpy(s["occ"].astype(np.int64)), GRID_SHAPE)
        occ.update(grid[None], grid[None])
    perfect = det.compute()
    assert perfect["mAP_0.25"] == pytest.approx(1.0) and perfect["mAR_0.50"] == pytest.approx(1.0)
    shifted = det_shift.compute()
    assert shifted["mAP_0.25"] == pytest.approx(1.0) and shifted["mAP_0.50"] == 0.0
    g = ground.compute()
    assert g["overall"]["count"] > 20 and g["overall"]["top1_0.50"] == 1.0
    o = occ.compute()
    assert o["miou"] == 1.0 and len(o["per_class"]) >= 6
