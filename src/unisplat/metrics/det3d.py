"""3-D detection AP / AR at IoU thresholds, as EmbodiedScan's ``indoor_eval`` computes them (DESIGN §7).

Per scene and class, detections are taken in descending score; each is matched to the ground-truth box
of its class with the highest IoU (:func:`~unisplat.metrics.box_iou.box3d_iou`); it is a true positive
when that IoU is strictly above the threshold and the box is not matched yet, else a false positive (no
fall-back to the second best box). Over the whole set, per class, detections are sorted by score and

- AP = area under the interpolated precision–recall curve (VOC "area": precision made monotone from the
  right, summed over the recall steps),
- AR = the recall after the last detection (tp / number of ground-truth boxes).

Which classes count: a class with ground truth but no detection has AP = AR = 0; a class with detections
but no ground truth has no AP (EmbodiedScan's NaN, dropped); the means (``mAP``, ``mAR`` and those of the
head / common / tail splits) are over the classes that have an AP. Predicted boxes with a face smaller
than 2e-4 m² get their edges clamped to at least 2 cm, as EmbodiedScan does. Scores are sorted stably
(EmbodiedScan's ``np.argsort`` leaves ties in an unspecified order).

Matching is local to a scene and depends only on the order of that scene's detections, so
:class:`Detection3DMetric` matches in ``update`` and keeps per-detection (class, score, tp) rows that
concatenate across batches and DDP ranks; ground-truth counts are summed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

from unisplat.geometry.boxes import BOX_DIM
from unisplat.metrics.box_iou import box3d_iou

IOU_THRESHOLDS = (0.25, 0.5)
_THIN_FACE = 2e-4  # m²
_MIN_EDGE = 2e-2  # m


def clamp_thin_boxes(boxes: Float[Tensor, "n 9"]) -> Float[Tensor, "n 9"]:
    """Boxes with a face under 2e-4 m² get every edge clamped to ≥ 2 cm (EmbodiedScan's outlier handling)."""
    size = boxes[:, 3:6]
    faces = torch.stack([size[:, 0] * size[:, 1], size[:, 0] * size[:, 2], size[:, 1] * size[:, 2]], dim=-1)
    thin = (faces < _THIN_FACE).any(-1, keepdim=True)
    return torch.cat([boxes[:, :3], torch.where(thin, size.clamp_min(_MIN_EDGE), size), boxes[:, 6:]], dim=-1)


def match_detections(
    pred_boxes: Float[Tensor, "n 9"],
    pred_scores: Float[Tensor, "n"],
    gt_boxes: Float[Tensor, "m 9"],
    thresholds: Sequence[float] = IOU_THRESHOLDS,
) -> Bool[Tensor, "n t"]:
    """True positives of one scene's detections of one class (rows in the input order), per threshold."""
    n, t = len(pred_boxes), len(thresholds)
    tp = torch.zeros(n, t, dtype=torch.bool)
    if n == 0 or len(gt_boxes) == 0:
        return tp
    iou = box3d_iou(clamp_thin_boxes(pred_boxes.double()), gt_boxes.double()).cpu()  # [n, m]
    best_iou, best_gt = iou.max(dim=1)
    order = torch.sort(-pred_scores.double().cpu(), stable=True).indices
    for k, thr in enumerate(thresholds):
        taken = torch.zeros(len(gt_boxes), dtype=torch.bool)
        for d in order.tolist():
            j = int(best_gt[d])
            if best_iou[d] > thr and not taken[j]:
                tp[d, k] = taken[j] = True
    return tp


def average_precision(tp: Bool[Tensor, "n"], scores: Float[Tensor, "n"], num_gt: int) -> tuple[float, float]:
    """(AP, AR) of one class over the set: VOC area under the interpolated PR curve, and the final recall."""
    if num_gt == 0:
        return float("nan"), float("nan")
    if len(tp) == 0:
        return 0.0, 0.0
    order = torch.sort(-scores.double(), stable=True).indices
    hits = tp[order].double()
    tp_cum, fp_cum = hits.cumsum(0), (1 - hits).cumsum(0)
    recall = tp_cum / num_gt
    precision = tp_cum / torch.clamp(tp_cum + fp_cum, min=torch.finfo(torch.float64).eps)
    mrec = torch.cat([recall.new_zeros(1), recall, recall.new_ones(1)])
    mpre = torch.cat([precision.new_zeros(1), precision, precision.new_zeros(1)])
    mpre = mpre.flip(0).cummax(0).values.flip(0)  # precision envelope, monotone from the right
    step = mrec[1:] != mrec[:-1]
    ap = ((mrec[1:] - mrec[:-1]) * mpre[1:])[step].sum()
    return float(ap), float(recall[-1])


def detection_scores(
    labels: Int[Tensor, "n"],
    scores: Float[Tensor, "n"],
    tp: Bool[Tensor, "n t"],
    gt_counts: Int[Tensor, "k1"],
    thresholds: Sequence[float] = IOU_THRESHOLDS,
    class_names: Sequence[str] | None = None,
    splits: Mapping[str, Sequence[int]] | None = None,
) -> dict[str, object]:
    """Per-class AP/AR and their means from matched detections of a set.

    Args:
        labels: class id (1..K) of every detection; scores: its score; tp: its true-positive flags.
        gt_counts: [K + 1] number of ground-truth boxes per class id (index 0 unused).
        thresholds: the IoU thresholds the columns of ``tp`` belong to.
        class_names: names of class ids 1..K for the per-class keys (default: the ids).
        splits: e.g. ``{"head": [...], "common": [...], "tail": [...]}`` lists of class ids.

    Returns:
        ``{"mAP_0.25": .., "mAR_0.25": .., ..., "<split>_mAP_0.25": .., "per_class": {name: {"AP_0.25": ..,
        "AR_0.25": .., "num_gt": n}}}`` with the classes that have an AP only.
    """
    num_classes = len(gt_counts) - 1
    names = list(class_names) if class_names is not None else [str(k) for k in range(1, num_classes + 1)]
    if len(names) != num_classes:
        raise ValueError(f"detection_scores: {len(names)} class names for {num_classes} classes")
    present = sorted({int(c) for c in labels.tolist()} | {k for k in range(1, num_classes + 1) if gt_counts[k] > 0})
    per_class: dict[int, dict[str, float]] = {}
    for c in present:
        if gt_counts[c] == 0:
            continue  # detections without ground truth: EmbodiedScan's NaN AP, dropped
        sel = labels == c
        row: dict[str, float] = {"num_gt": int(gt_counts[c])}
        for k, thr in enumerate(thresholds):
            row[f"AP_{thr:.2f}"], row[f"AR_{thr:.2f}"] = average_precision(tp[sel, k], scores[sel], int(gt_counts[c]))
        per_class[c] = row
    out: dict[str, object] = {}
    groups = {"": list(per_class)}
    for split, ids in (splits or {}).items():
        groups[f"{split}_"] = [c for c in ids if c in per_class]
    for prefix, ids in groups.items():
        for thr in thresholds:
            for key in ("AP", "AR"):
                values = torch.tensor([per_class[c][f"{key}_{thr:.2f}"] for c in ids], dtype=torch.float64)
                out[f"{prefix}m{key}_{thr:.2f}"] = float(values.mean()) if len(values) else float("nan")
    out["per_class"] = {names[c - 1]: row for c, row in per_class.items()}
    return out


class Detection3DMetric(Metric):
    """EmbodiedScan-style 3-D detection AP/AR over a set (detections concatenated, GT counts summed over ranks).

    Args:
        num_classes: number of box classes K (class ids 1..K, as column 9 of the shard boxes).
        thresholds: IoU thresholds (strictly above counts as a hit).
        class_names: names of class ids 1..K for the per-class results.
        splits: optional ``{name: [class ids]}`` groups (EmbodiedScan's head / common / tail).
    """

    full_state_update = False
    is_differentiable = False
    higher_is_better = True

    def __init__(
        self,
        num_classes: int,
        thresholds: Sequence[float] = IOU_THRESHOLDS,
        class_names: Sequence[str] | None = None,
        splits: Mapping[str, Sequence[int]] | None = None,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        if num_classes < 1 or not thresholds:
            raise ValueError(f"Detection3DMetric: need num_classes >= 1 and thresholds, got {num_classes}, {thresholds}")
        self.num_classes, self.thresholds = num_classes, tuple(float(t) for t in thresholds)
        self.class_names = None if class_names is None else list(class_names)
        self.splits = None if splits is None else {k: [int(c) for c in v] for k, v in splits.items()}
        for name in ("det_labels", "det_scores", "det_tp"):  # det_tp: [n * t] flattened, float like the rest
            self.add_state(name, default=[], dist_reduce_fx="cat")
        self.add_state("gt_counts", default=torch.zeros(num_classes + 1, dtype=torch.long), dist_reduce_fx="sum")
        self.set_dtype(torch.float64)

    def _check(self, labels: Tensor, what: str) -> None:
        if labels.numel() and (labels.min() < 1 or labels.max() > self.num_classes):
            raise ValueError(
                f"Detection3DMetric.update: {what} class ids must be in 1..{self.num_classes}, got range "
                f"[{int(labels.min())}, {int(labels.max())}]"
            )

    def update(
        self,
        pred_boxes: Sequence[Float[Tensor, "n 9"]],
        pred_scores: Sequence[Float[Tensor, "n"]],
        pred_labels: Sequence[Int[Tensor, "n"]],
        gt_boxes: Sequence[Float[Tensor, "m 10"]],
        valid: Bool[Tensor, "b"] | None = None,
    ) -> None:
        """Add one batch of scenes: per scene the predictions and the ground-truth boxes [m, 10] (class in col 9).

        Boxes of a scene must share one frame (the dataset's, see ``geometry.boxes.boxes_to_world``).
        """
        if not len(pred_boxes) == len(pred_scores) == len(pred_labels) == len(gt_boxes):
            raise ValueError(
                f"Detection3DMetric.update: {len(pred_boxes)} pred_boxes, {len(pred_scores)} pred_scores, "
                f"{len(pred_labels)} pred_labels and {len(gt_boxes)} gt_boxes: one of each per scene"
            )
        for i, (boxes, scores, labels, gt) in enumerate(zip(pred_boxes, pred_scores, pred_labels, gt_boxes)):
            if valid is not None and not bool(valid[i]):
                continue
            if boxes.ndim != 2 or boxes.shape[1] < BOX_DIM or scores.shape != (len(boxes),) or labels.shape != (len(boxes),):
                raise ValueError(
                    f"Detection3DMetric.update: scene {i}: pred_boxes must be [n, 9], scores and labels [n], got "
                    f"{tuple(boxes.shape)}, {tuple(scores.shape)}, {tuple(labels.shape)}"
                )
            if gt.ndim != 2 or gt.shape[1] != BOX_DIM + 1:
                raise ValueError(f"Detection3DMetric.update: scene {i}: gt_boxes must be [m, 10], got {tuple(gt.shape)}")
            gt_labels = gt[:, BOX_DIM].round().long().cpu()
            labels = labels.long().cpu()
            self._check(labels, "predicted")
            self._check(gt_labels, "ground-truth")
            tp = torch.zeros(len(boxes), len(self.thresholds), dtype=torch.bool)
            for c in labels.unique().tolist():
                sel = labels == c
                tp[sel] = match_detections(boxes[sel.to(boxes.device)], scores[sel.to(scores.device)],
                                           gt[gt_labels.to(gt.device) == c, :BOX_DIM], self.thresholds)
            self.det_labels.append(labels.to(self.device, self.dtype))
            self.det_scores.append(scores.detach().to(self.device, self.dtype))
            self.det_tp.append(tp.flatten().to(self.device, self.dtype))
            self.gt_counts += torch.bincount(gt_labels, minlength=self.num_classes + 1).to(self.gt_counts)

    def compute(self) -> dict[str, object]:
        labels, scores, tp = (dim_zero_cat(s).cpu() if len(s) else torch.zeros(0, dtype=torch.float64)
                              for s in (self.det_labels, self.det_scores, self.det_tp))
        return detection_scores(
            labels.long(), scores, tp.reshape(-1, len(self.thresholds)).bool(), self.gt_counts.cpu(),
            self.thresholds, self.class_names, self.splits,
        )


__all__ = [
    "IOU_THRESHOLDS",
    "Detection3DMetric",
    "average_precision",
    "clamp_thin_boxes",
    "detection_scores",
    "match_detections",
]
