"""Semantic occupancy IoU as EmbodiedScan's ``OccupancyMetric`` computes it (DESIGN §7).

Grids are dense label volumes (EmbodiedScan: 40 × 40 × 16 voxels of 0.16 m in the gravity-aligned
frame): 0 = empty, 1..K = class ids, 255 = ignored (unmapped labels, voxels outside the views' visible
mask). Ignored ground-truth voxels are skipped. Over the whole set, per class k:
IoU_k = |gt = k ∧ pred = k| / |gt = k ∨ pred = k|, and the geometry entry ("empty" in EmbodiedScan's
table) is the occupied-vs-free IoU |gt ≠ 0 ∧ pred ≠ 0| / |gt ≠ 0 ∨ pred ≠ 0|. Entries with an empty union
are skipped, and the reported mean runs over the remaining entries **including** the geometry one.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from jaxtyping import Bool, Int
from torch import Tensor
from torchmetrics import Metric

from unisplat.metrics._samples import expand_sample_mask

GRID_SHAPE = (40, 40, 16)
VOXEL_SIZE = 0.16
IGNORE_LABEL = 255


def occupancy_grid(
    voxels: Int[Tensor, "k 4"], shape: tuple[int, int, int] = GRID_SHAPE, fill: int = 0
) -> Int[Tensor, "x y z"]:
    """Dense label grid from sparse (i, j, k, label) rows (the shard ``occ`` field); other voxels get ``fill``."""
    if voxels.ndim != 2 or voxels.shape[1] != 4:
        raise ValueError(f"occupancy_grid: voxels must be [K, 4] (i, j, k, label), got {tuple(voxels.shape)}")
    v = voxels.long()
    limit = torch.tensor(shape, device=v.device)
    if len(v) and ((v[:, :3] < 0).any() or (v[:, :3] >= limit).any()):
        raise ValueError(f"occupancy_grid: voxel indices outside the grid {tuple(shape)}")
    grid = torch.full(shape, fill, dtype=torch.long, device=v.device)
    grid[v[:, 0], v[:, 1], v[:, 2]] = v[:, 3]
    return grid


def update_occupancy_counts(
    counts: Int[Tensor, "k1 3"], pred: Int[Tensor, "..."], gt: Int[Tensor, "..."]
) -> Int[Tensor, "k1 3"]:
    """``counts`` [K + 1, 3] plus (intersection, gt, pred) voxel counts; row 0 = occupied vs free, row k = class k."""
    if pred.shape != gt.shape:
        raise ValueError(f"update_occupancy_counts: pred {tuple(pred.shape)} and gt {tuple(gt.shape)} differ")
    num_classes = counts.shape[0] - 1
    keep = gt != IGNORE_LABEL
    g, p = gt[keep].long(), pred[keep].long()
    for name, labels in (("gt", g), ("pred", p)):
        if labels.numel() and (labels.min() < 0 or labels.max() > num_classes):
            raise ValueError(
                f"update_occupancy_counts: {name} labels must be 0 (empty), 1..{num_classes} or {IGNORE_LABEL} "
                f"(ignored, gt only), got range [{int(labels.min())}, {int(labels.max())}]"
            )
    k1 = num_classes + 1
    both = torch.bincount(g[g == p], minlength=k1)
    new = torch.stack([both, torch.bincount(g, minlength=k1), torch.bincount(p, minlength=k1)], dim=1)
    occupied = torch.stack([((g != 0) & (p != 0)).sum(), (g != 0).sum(), (p != 0).sum()])
    new[0] = occupied  # row 0: geometry (occupied vs free) instead of the "empty" class
    return counts + new.to(counts)


def occupancy_scores(counts: Int[Tensor, "k1 3"], class_names: Sequence[str] | None = None) -> dict[str, object]:
    """``{"geometry_iou", "miou", "per_class": {name: IoU}}``; entries with an empty union are left out."""
    c = counts.double()
    union = c[:, 1] + c[:, 2] - c[:, 0]
    iou = c[:, 0] / union
    names = list(class_names) if class_names is not None else [str(k) for k in range(1, len(c))]
    if len(names) != len(c) - 1:
        raise ValueError(f"occupancy_scores: {len(names)} class names for {len(c) - 1} classes")
    defined = union > 0
    return {
        "geometry_iou": float(iou[0]) if defined[0] else float("nan"),
        "miou": float(iou[defined].mean()) if defined.any() else float("nan"),
        "per_class": {names[k - 1]: float(iou[k]) for k in range(1, len(c)) if defined[k]},
    }


class OccupancyMetric(Metric):
    """Occupancy IoU counts summed over a set and DDP ranks, scored by :func:`occupancy_scores`.

    Args:
        num_classes: number of occupancy classes K (labels 1..K; 0 = empty, 255 = ignored).
        class_names: names of labels 1..K for the per-class results.
    """

    full_state_update = False
    is_differentiable = False
    higher_is_better = True

    def __init__(self, num_classes: int, class_names: Sequence[str] | None = None, **kwargs) -> None:
        super().__init__(**kwargs)
        if num_classes < 1:
            raise ValueError(f"OccupancyMetric: num_classes must be >= 1, got {num_classes}")
        self.num_classes = num_classes
        self.class_names = None if class_names is None else list(class_names)
        self.add_state("counts", default=torch.zeros(num_classes + 1, 3, dtype=torch.long), dist_reduce_fx="sum")

    def update(
        self, pred: Int[Tensor, "b x y z"], gt: Int[Tensor, "b x y z"], valid: Bool[Tensor, "b"] | None = None
    ) -> None:
        """Add dense predicted and ground-truth grids; samples with ``valid`` False are skipped."""
        if pred.ndim != 4 or pred.shape != gt.shape:
            raise ValueError(
                f"OccupancyMetric.update: pred and gt must both be [b, X, Y, Z], got {tuple(pred.shape)}, {tuple(gt.shape)}"
            )
        keep = expand_sample_mask(valid, gt.shape[:1], gt.device, "OccupancyMetric.update")
        self.counts = update_occupancy_counts(self.counts, pred[keep], gt[keep])

    def compute(self) -> dict[str, object]:
        return occupancy_scores(self.counts, self.class_names)


__all__ = [
    "GRID_SHAPE",
    "IGNORE_LABEL",
    "VOXEL_SIZE",
    "OccupancyMetric",
    "occupancy_grid",
    "occupancy_scores",
    "update_occupancy_counts",
]
