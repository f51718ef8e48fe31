"""3-D visual grounding accuracy as EmbodiedScan's ``GroundingMetric`` computes it (DESIGN §7).

A prompt is a hit at IoU threshold t when any of its 10 highest-scoring predicted boxes has IoU strictly
above t with any of its target boxes (a prompt may name several targets); top-1 accuracy (the single
highest-scoring box) is reported beside it. Prompts are grouped as EmbodiedScan groups them:

- Hard: more than 3 distractors (objects of the target's class besides it), else Easy;
- Unique: no distractor, else Multiple;
- View-Dependent: the text, split on whitespace, contains one of the words ``VIEW_DEPENDENT_WORDS``
  (its sr3d keyword rule, case- and punctuation-sensitive like the original), else View-Independent.

A group without prompts reports NaN (EmbodiedScan prints 0) next to its count of 0.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from jaxtyping import Bool, Float
from torch import Tensor
from torchmetrics import Metric

from unisplat.geometry.boxes import BOX_DIM
from unisplat.metrics.box_iou import box3d_iou

IOU_THRESHOLDS = (0.25, 0.5)
TOP_K = 10
VIEW_DEPENDENT_WORDS = frozenset(
    ("front", "behind", "back", "left", "right", "facing", "leftmost", "rightmost", "looking", "across")
)
GROUPS = ("overall", "easy", "hard", "view_dep", "view_indep", "unique", "multiple")
HARD_DISTRACTORS = 3


def is_view_dependent(text: str) -> bool:
    """EmbodiedScan's rule: one of :data:`VIEW_DEPENDENT_WORDS` among the whitespace-split words."""
    return not VIEW_DEPENDENT_WORDS.isdisjoint(text.split())


def prompt_groups(text: str, num_distractors: int) -> tuple[str, ...]:
    """The groups a prompt counts in: overall, easy/hard, view_dep/view_indep, unique/multiple."""
    if num_distractors < 0:
        raise ValueError(f"prompt_groups: num_distractors must be >= 0, got {num_distractors}")
    return (
        "overall",
        "hard" if num_distractors > HARD_DISTRACTORS else "easy",
        "view_dep" if is_view_dependent(text) else "view_indep",
        "unique" if num_distractors == 0 else "multiple",
    )


def grounding_hits(
    pred_boxes: Float[Tensor, "q 9"],
    pred_scores: Float[Tensor, "q"],
    target_boxes: Float[Tensor, "g 9"],
    thresholds: Sequence[float] = IOU_THRESHOLDS,
    top_k: int = TOP_K,
) -> tuple[Bool[Tensor, "t"], Bool[Tensor, "t"]]:
    """(top-k hit, top-1 hit) per threshold for one prompt."""
    t = len(thresholds)
    if len(pred_boxes) == 0 or len(target_boxes) == 0:
        return torch.zeros(t, dtype=torch.bool), torch.zeros(t, dtype=torch.bool)
    order = torch.sort(-pred_scores.double().cpu(), stable=True).indices[:top_k]
    iou = box3d_iou(pred_boxes[order.to(pred_boxes.device)], target_boxes).cpu()  # [min(q, k), g]
    thr = torch.tensor(thresholds, dtype=torch.float64)
    best = iou.amax(dim=1)  # best target IoU of each ranked box
    return (best[:, None] > thr).any(0), best[0] > thr


class GroundingMetric(Metric):
    """Grounding accuracy per group at each IoU threshold, hit counts summed over a set and DDP ranks.

    Args:
        thresholds: IoU thresholds (strictly above counts).
        top_k: how many of the highest-scoring boxes may hit (EmbodiedScan: 10).
    """

    full_state_update = False
    is_differentiable = False
    higher_is_better = True

    def __init__(self, thresholds: Sequence[float] = IOU_THRESHOLDS, top_k: int = TOP_K, **kwargs) -> None:
        super().__init__(**kwargs)
        if top_k < 1 or not thresholds:
            raise ValueError(f"GroundingMetric: need top_k >= 1 and thresholds, got {top_k}, {thresholds}")
        self.thresholds, self.top_k = tuple(float(t) for t in thresholds), int(top_k)
        t = len(self.thresholds)
        self.add_state("hits_topk", default=torch.zeros(len(GROUPS), t, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("hits_top1", default=torch.zeros(len(GROUPS), t, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("counts", default=torch.zeros(len(GROUPS), dtype=torch.long), dist_reduce_fx="sum")

    def update(
        self,
        pred_boxes: Sequence[Float[Tensor, "q 9"]],
        pred_scores: Sequence[Float[Tensor, "q"]],
        target_boxes: Sequence[Float[Tensor, "g 9"]],
        texts: Sequence[str],
        num_distractors: Sequence[int],
        valid: Bool[Tensor, "p"] | None = None,
    ) -> None:
        """Add prompts: per prompt the ranked predictions, its target box(es), its text and distractor count."""
        n = len(pred_boxes)
        if not n == len(pred_scores) == len(target_boxes) == len(texts) == len(num_distractors):
            raise ValueError(
                f"GroundingMetric.update: {n} pred_boxes, {len(pred_scores)} pred_scores, {len(target_boxes)} "
                f"target_boxes, {len(texts)} texts and {len(num_distractors)} num_distractors: one of each per prompt"
            )
        for i in range(n):
            if valid is not None and not bool(valid[i]):
                continue
            boxes, scores, targets = pred_boxes[i], pred_scores[i], target_boxes[i]
            if boxes.ndim != 2 or boxes.shape[1] < BOX_DIM or scores.shape != (len(boxes),):
                raise ValueError(
                    f"GroundingMetric.update: prompt {i}: pred_boxes must be [q, 9] and pred_scores [q], got "
                    f"{tuple(boxes.shape)}, {tuple(scores.shape)}"
                )
            if targets.ndim != 2 or targets.shape[1] < BOX_DIM or len(targets) == 0:
                raise ValueError(f"GroundingMetric.update: prompt {i}: target_boxes must be [g >= 1, 9], got {tuple(targets.shape)}")
            topk, top1 = grounding_hits(boxes, scores, targets, self.thresholds, self.top_k)
            rows = [GROUPS.index(g) for g in prompt_groups(texts[i], int(num_distractors[i]))]
            self.counts[rows] += 1
            self.hits_topk[rows] += topk.to(self.hits_topk)
            self.hits_top1[rows] += top1.to(self.hits_top1)

    def compute(self) -> dict[str, dict[str, object]]:
        """``{group: {"acc_0.25": .., "acc_0.50": .., "top1_0.25": .., "top1_0.50": .., "count": n}}``."""
        out: dict[str, dict[str, object]] = {}
        for g, name in enumerate(GROUPS):
            n = int(self.counts[g])
            row: dict[str, object] = {"count": n}
            for k, thr in enumerate(self.thresholds):
                row[f"acc_{thr:.2f}"] = float(self.hits_topk[g, k]) / n if n else float("nan")
                row[f"top1_{thr:.2f}"] = float(self.hits_top1[g, k]) / n if n else float("nan")
            out[name] = row
        return out


__all__ = [
    "GROUPS",
    "IOU_THRESHOLDS",
    "TOP_K",
    "VIEW_DEPENDENT_WORDS",
    "GroundingMetric",
    "grounding_hits",
    "is_view_dependent",
    "prompt_groups",
]
