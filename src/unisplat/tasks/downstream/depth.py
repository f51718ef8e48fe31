"""Depth fine-tuning and the linear depth probe (DESIGN §7 depth metrics on the context views).

``unisplat fit --config configs/downstream/depth_tiny.yaml --model.pretrained CKPT`` trains a DPT head (or,
with ``configs/downstream/probe_depth_tiny.yaml``, a 1×1 linear probe on the frozen encoder) against the
shards' metric depth; ``unisplat test`` with the same config scores rel / τ per image — with and without
per-image median alignment — through :class:`~unisplat.metrics.DepthMetric`, the class the depth protocol uses.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from torch import Tensor, nn

from unisplat.metrics import DepthMetric, synced_state
from unisplat.tasks.downstream.base import DownstreamTask
from unisplat.types import Batch

ALIGNMENTS = ("median", "none")
ROW_NAMES = {"median": "median-aligned", "none": "unaligned"}


class DepthTask(DownstreamTask):
    """Per-view metric depth from a pretrained UniSplat backbone (arguments: :class:`DownstreamTask`)."""

    task_name = "depth"

    def make_metrics(self) -> nn.ModuleDict:
        return nn.ModuleDict({align: DepthMetric(align=align) for align in ALIGNMENTS})

    def update_metrics(self, metrics: nn.ModuleDict, prediction: Tensor, batch: Batch) -> None:
        if batch.depth is None:
            raise ValueError("DepthTask: the evaluation batch has no depth (the shards need a 'depth' field)")
        for metric in metrics.values():
            metric.update(prediction.float(), batch.depth.float(), valid=batch.valid)

    def scores(self, metrics: nn.ModuleDict) -> dict[str, Any]:
        depth = {align: {k: float(v) for k, v in metrics[align].compute().items()} for align in ALIGNMENTS}
        return {"source": {"depth": depth}, "num_images": int(synced_state(metrics["median"], "count"))}

    def table_rows(self, scores: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
        head = type(self.head).__name__
        return {
            f"UniSplat + {head} ({ROW_NAMES[align]})": {"source": {"depth": scores["source"]["depth"][align]}}
            for align in ALIGNMENTS
        }

    def extra_notes(self, results: Mapping[str, Any]) -> list[str]:
        return [
            f"Depth: rel = 100·mean(|d̂ − d| / d), τ = 100·fraction with max(d̂/d, d/d̂) < 1.03, per image over "
            f"valid pixels, then averaged over {results['num_images']} images; rows with per-image median scale "
            "alignment and without (metric depth)."
        ]


__all__ = ["DepthTask"]
