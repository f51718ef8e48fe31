"""Semantic segmentation by linear probe (closed-set classes) on a frozen UniSplat encoder.

The probe's mIoU / Acc. / mAcc. come from :class:`~unisplat.metrics.SegmentationMetric` — the confusion
matrix the OVSS protocol accumulates — so they sit in the Table 1 columns headed "OVSS" (stated below
the table: the classes are learned here, not queried by text).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from torch import Tensor, nn

from unisplat.metrics import SegmentationMetric, synced_state
from unisplat.tasks.downstream.base import DownstreamTask
from unisplat.types import Batch


class SegmentationTask(DownstreamTask):
    """Per-view class labels from a pretrained UniSplat backbone (arguments: :class:`DownstreamTask`); the head
    must give ``num_classes`` logits (class id k ≥ 1 = channel k − 1, label 0 ignored)."""

    task_name = "segmentation"

    @property
    def num_classes(self) -> int:
        n = getattr(self.head, "num_classes", None)
        if n is None:
            raise ValueError(f"SegmentationTask: head {type(self.head).__name__} has no num_classes")
        return int(n)

    def make_metrics(self) -> nn.ModuleDict:
        return nn.ModuleDict({"segmentation": SegmentationMetric(num_classes=self.num_classes)})

    def update_metrics(self, metrics: nn.ModuleDict, prediction: Tensor, batch: Batch) -> None:
        if batch.labels is None:
            raise ValueError("SegmentationTask: the evaluation batch has no labels (the shards need a 'label' field)")
        metrics["segmentation"].update(prediction.argmax(dim=2) + 1, batch.labels, valid=batch.valid)

    def scores(self, metrics: nn.ModuleDict) -> dict[str, Any]:
        metric = metrics["segmentation"]
        scores = {k: float(v) for k, v in metric.compute().items()}
        return {"source": {"segmentation": scores}, "num_pixels": int(synced_state(metric, "confusion").sum())}

    def table_rows(self, scores: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
        name = f"UniSplat + {type(self.head).__name__} (closed-set)"
        return {name: {"source": {"ovss": scores["source"]["segmentation"]}}}

    def extra_notes(self, results: Mapping[str, Any]) -> list[str]:
        return [
            f"Segmentation: a trained {self.num_classes}-class head, not text queries; the OVSS columns hold its "
            f"mIoU / Acc. (fractions, label 0 ignored) over {results['num_pixels']} pixels; "
            f"mAcc {results['source']['segmentation']['macc']:.4f}."
        ]


__all__ = ["SegmentationTask"]
