"""Hand-computed EmbodiedScan metric cases shared by the single-process and the DDP tests."""

from __future__ import annotations

import torch


def box(x: float, cls: int | None = None, y: float = 0.0, size: float = 1.0) -> list[float]:
    """A unit axis-aligned cube at (x, y, 0); shifting one along x by d gives IoU (1 − d) / (1 + d)."""
    row = [x, y, 0.0, size, size, size, 0.0, 0.0, 0.0]
    return row + ([float(cls)] if cls is not None else [])


D04 = 0.6 / 1.4  # shift giving IoU 0.4


def detection_scenes() -> list[dict]:
    """Two scenes. Class 1: 3 GT; detections sorted by score are TP, FP, FP, TP@.25 only, TP.
    Class 2: GT without detections (AP 0). Class 3: a detection without GT (no AP)."""
    scene0 = {
        "gt": torch.tensor([box(0, 1), box(5, 1), box(10, 2)], dtype=torch.float64),
        "boxes": torch.tensor([box(0), box(D04), box(5 + D04)], dtype=torch.float64),
        "scores": torch.tensor([0.9, 0.8, 0.7], dtype=torch.float64),
        "labels": torch.tensor([1, 1, 1]),
    }
    scene1 = {
        "gt": torch.tensor([box(0, 1)], dtype=torch.float64),
        "boxes": torch.tensor([box(20), box(0), box(30)], dtype=torch.float64),
        "scores": torch.tensor([0.85, 0.6, 0.95], dtype=torch.float64),
        "labels": torch.tensor([1, 1, 3]),
    }
    return [scene0, scene1]


DETECTION_EXPECTED = {
    "class1": {"AP_0.25": 1 / 3 + 0.4, "AR_0.25": 1.0, "AP_0.50": 1 / 3 + 0.4 / 3, "AR_0.50": 2 / 3},
    "mAP_0.25": (1 / 3 + 0.4) / 2, "mAR_0.25": 0.5, "mAP_0.50": (1 / 3 + 0.4 / 3) / 2, "mAR_0.50": 1 / 3,
}


def occupancy_grids() -> tuple[torch.Tensor, torch.Tensor]:
    """[2, 2, 2, 1] grids, 3 classes. Class 1 IoU 1/3, class 2 IoU 0, class 3 only at ignored voxels, geometry 2/3."""
    gt = torch.tensor([[1, 2, 0, 255], [0, 0, 0, 255]]).reshape(2, 2, 2, 1)
    pred = torch.tensor([[1, 1, 0, 2], [0, 0, 1, 3]]).reshape(2, 2, 2, 1)
    return pred, gt


OCCUPANCY_EXPECTED = {"geometry_iou": 2 / 3, "per_class": {"a": 1 / 3, "b": 0.0}, "miou": (2 / 3 + 1 / 3 + 0.0) / 3}


def grounding_prompts() -> list[dict]:
    """Three prompts (see the test for what each one hits)."""
    # p0: the exact box is ranked 11th (outside the top 10); an IoU-0.4 box is ranked 3rd; "left" is a view word
    boxes0 = [box(50 + 3 * i) for i in range(12)]
    boxes0[2], boxes0[11] = box(D04), box(0)
    scores0 = torch.linspace(1.0, 0.1, 12, dtype=torch.float64)
    # p1: unique, the top-1 box is exact
    # p2: two targets, the 2nd-ranked box has IoU 0.6 with the second target; "left," is not the word "left"
    d06 = 0.4 / 1.6
    return [
        {"boxes": torch.tensor(boxes0, dtype=torch.float64), "scores": scores0,
         "targets": torch.tensor([box(0)], dtype=torch.float64), "text": "the chair left of the table", "distractors": 2},
        {"boxes": torch.tensor([box(3), box(9)], dtype=torch.float64), "scores": torch.tensor([0.9, 0.1], dtype=torch.float64),
         "targets": torch.tensor([box(3)], dtype=torch.float64), "text": "the bed", "distractors": 0},
        {"boxes": torch.tensor([box(40), box(20 + d06), box(45)], dtype=torch.float64),
         "scores": torch.tensor([0.9, 0.8, 0.7], dtype=torch.float64),
         "targets": torch.tensor([box(10), box(20)], dtype=torch.float64), "text": "the lamp near the door left,", "distractors": 5},
    ]


GROUNDING_EXPECTED = {  # group: (count, acc@.25, acc@.5, top1@.25, top1@.5)
    "overall": (3, 1.0, 2 / 3, 1 / 3, 1 / 3),
    "easy": (2, 1.0, 0.5, 0.5, 0.5),
    "hard": (1, 1.0, 1.0, 0.0, 0.0),
    "view_dep": (1, 1.0, 0.0, 0.0, 0.0),
    "view_indep": (2, 1.0, 1.0, 0.5, 0.5),
    "unique": (1, 1.0, 1.0, 1.0, 1.0),
    "multiple": (2, 1.0, 0.5, 0.0, 0.0),
}


def evaluate_share(rank: int | None) -> dict[str, object]:
    """The three metrics over rank ``rank``'s share of the cases (None: all in one process).

    Rank 0 scores detection scene 0, occupancy sample 0 and prompts 0-1; rank 1 scene 1 plus a padded repeat of
    it flagged invalid, occupancy sample 1 (and its invalid repeat) and prompt 2. ``det_idle`` is updated on
    rank 0 only (rank 1 never calls update).
    """
    from unisplat.metrics import Detection3DMetric, GroundingMetric, OccupancyMetric

    scenes, prompts = detection_scenes(), grounding_prompts()
    pred, gt = occupancy_grids()
    splits = {"head": [1], "tail": [2, 3]}
    det, det_idle = Detection3DMetric(3, splits=splits), Detection3DMetric(3, splits=splits)
    occ, ground = OccupancyMetric(3), GroundingMetric()
    ids, valid = {None: ([0, 1], [True, True]), 0: ([0], [True]), 1: ([1, 1], [True, False])}[rank]
    det.update([scenes[i]["boxes"] for i in ids], [scenes[i]["scores"] for i in ids],
               [scenes[i]["labels"] for i in ids], [scenes[i]["gt"] for i in ids], valid=torch.tensor(valid))
    if rank in (None, 0):
        det_idle.update([s["boxes"] for s in scenes], [s["scores"] for s in scenes],
                        [s["labels"] for s in scenes], [s["gt"] for s in scenes])
    occ.update(pred[ids], gt[ids], valid=torch.tensor(valid))
    p_ids = {None: [0, 1, 2], 0: [0, 1], 1: [2]}[rank]
    ground.update([prompts[i]["boxes"] for i in p_ids], [prompts[i]["scores"] for i in p_ids],
                  [prompts[i]["targets"] for i in p_ids], [prompts[i]["text"] for i in p_ids],
                  [prompts[i]["distractors"] for i in p_ids])
    out = {"det": det.compute(), "det_idle": det_idle.compute(), "occ": occ.compute(), "ground": ground.compute()}
    # the downstream tasks' results files: their counts too must be the whole set's (their scores() use no self)
    from torch import nn

    from unisplat.tasks.downstream.det3d import Det3DTask
    from unisplat.tasks.downstream.occupancy import OccupancyTask

    out["det_task"] = Det3DTask.scores(None, nn.ModuleDict({"det": det}))
    out["occ_task"] = OccupancyTask.scores(None, nn.ModuleDict({"occupancy": occ}))
    return out
