"""Open-vocabulary segmentation (LSM protocol, DESIGN §7): cosine logits → labels, confusion, mIoU/acc/mAcc.

Labels follow DESIGN §3: class id k ≥ 1 is ``classes[k − 1]``; 0 = ignore. The confusion matrix has rows =
ground truth, columns = prediction (class ids 1..K at indices 0..K−1) and is accumulated over the whole set.
Scores follow mmseg: IoU_k = TP / (GT + Pred − TP) and acc_k = TP / GT are NaN where the denominator is 0
(a class absent from the ground truth *and* the prediction has no IoU; absent from the ground truth only,
its IoU is 0 and its accuracy NaN); means ignore NaN.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float, Int
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.functional.classification import multiclass_confusion_matrix

from unisplat.classes import CLASSES
from unisplat.metrics._samples import expand_sample_mask

OVSS_CLASSES = CLASSES  # the LSM protocol's prompts are the built-in class list


def ovss_predict(
    features: Float[Tensor, "*batch c h2 w2"],
    text_embeddings: Float[Tensor, "k c"],
    out_hw: tuple[int, int],
) -> Int[Tensor, "*batch h w"]:
    """Class ids 1..K: argmax of the cosine logits, upsampled bilinearly from the feature to the label size."""
    if features.ndim < 3 or text_embeddings.ndim != 2 or features.shape[-3] != text_embeddings.shape[-1]:
        raise ValueError(
            f"ovss_predict: features must be [..., C, h, w] and text_embeddings [K, C] with the same C, got "
            f"{tuple(features.shape)} and {tuple(text_embeddings.shape)}"
        )
    lead = features.shape[:-3]
    with torch.autocast(device_type=features.device.type, enabled=False):  # fp32 logits even under bf16
        feats = F.normalize(features.reshape(-1, *features.shape[-3:]).float(), dim=1)  # [n, c, h2, w2]
        text = F.normalize(text_embeddings.float(), dim=1)
        logits = torch.einsum("nchw,kc->nkhw", feats, text)
        logits = F.interpolate(logits, size=tuple(out_hw), mode="bilinear", align_corners=False)
    return (logits.argmax(dim=1) + 1).reshape(*lead, *logits.shape[-2:])


def update_confusion(
    confusion: Int[Tensor, "k k"],
    pred_labels: Int[Tensor, "..."],
    gt_labels: Int[Tensor, "..."],
    num_classes: int,
    ignore_index: int = 0,
) -> Int[Tensor, "k k"]:
    """``confusion`` plus the counts of (gt, pred) pairs; pixels whose ground truth is ``ignore_index`` are
    skipped, every other label must be a class id in 1..num_classes."""
    if confusion.shape != (num_classes, num_classes):
        raise ValueError(
            f"update_confusion: confusion must be [{num_classes}, {num_classes}], got {tuple(confusion.shape)}"
        )
    if pred_labels.shape != gt_labels.shape:
        raise ValueError(
            f"update_confusion: pred_labels {tuple(pred_labels.shape)} and gt_labels {tuple(gt_labels.shape)} differ"
        )
    keep = gt_labels != ignore_index
    gt, pred = gt_labels[keep].long(), pred_labels[keep].long()
    for name, labels in (("gt_labels", gt), ("pred_labels", pred)):
        if labels.numel() and (labels.min() < 1 or labels.max() > num_classes):
            raise ValueError(
                f"update_confusion: {name} outside 1..{num_classes} (ignore_index={ignore_index}): "
                f"range [{int(labels.min())}, {int(labels.max())}]"
            )
    counts = multiclass_confusion_matrix(pred - 1, gt - 1, num_classes=num_classes, validate_args=False)
    return confusion + counts.to(confusion)


def segmentation_scores(confusion: Int[Tensor, "k k"]) -> dict[str, Tensor]:
    """``{"miou", "acc", "macc"}`` from a confusion matrix (rows = gt, cols = pred), as fractions in [0, 1]:
    mean IoU and mean class accuracy over the classes where they are defined, and pixel accuracy."""
    if confusion.ndim != 2 or confusion.shape[0] != confusion.shape[1]:
        raise ValueError(f"segmentation_scores: confusion must be square [K, K], got {tuple(confusion.shape)}")
    confusion = confusion.double()
    tp = confusion.diagonal()
    gt_count, pred_count = confusion.sum(dim=1), confusion.sum(dim=0)
    iou = tp / (gt_count + pred_count - tp)  # NaN where the class is in neither
    class_acc = tp / gt_count  # NaN where the class is absent from the ground truth
    return {"miou": iou.nanmean(), "acc": tp.sum() / confusion.sum(), "macc": class_acc.nanmean()}


class SegmentationMetric(Metric):
    """Confusion matrix over a set (summed across DDP ranks) scored by :func:`segmentation_scores`.

    Args:
        num_classes: number of classes K (8 for the LSM protocol's :data:`OVSS_CLASSES`).
        ignore_index: ground-truth label that is skipped.
    """

    full_state_update = False
    is_differentiable = False
    higher_is_better = True

    def __init__(self, num_classes: int = len(OVSS_CLASSES), ignore_index: int = 0, **kwargs) -> None:
        super().__init__(**kwargs)
        self.num_classes = num_classes
        self.ignore_index = ignore_index
        confusion = torch.zeros(num_classes, num_classes, dtype=torch.long)  # rows = gt, cols = pred
        self.add_state("confusion", default=confusion, dist_reduce_fx="sum")

    def update(
        self,
        pred_labels: Int[Tensor, "*batch h w"],
        gt_labels: Int[Tensor, "*batch h w"],
        valid: Bool[Tensor, "..."] | None = None,
    ) -> None:
        """Add label maps; samples with ``valid`` False (a prefix of the leading dims) are skipped."""
        if pred_labels.ndim < 2 or pred_labels.shape != gt_labels.shape:
            raise ValueError(
                f"SegmentationMetric.update: pred_labels and gt_labels must both be [..., H, W], got "
                f"{tuple(pred_labels.shape)} and {tuple(gt_labels.shape)}"
            )
        keep = expand_sample_mask(valid, gt_labels.shape[:-2], gt_labels.device, "SegmentationMetric.update")
        self.confusion = update_confusion(
            self.confusion, pred_labels[keep], gt_labels[keep], self.num_classes, self.ignore_index
        )

    def compute(self) -> dict[str, Tensor]:
        return segmentation_scores(self.confusion)
