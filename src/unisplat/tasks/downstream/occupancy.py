"""Semantic occupancy on a pretrained UniSplat (EmbodiedScan's multi-view occupancy task, DESIGN §7).

``unisplat fit --config configs/downstream/occupancy_tiny.yaml --model.pretrained CKPT`` lifts the context
views' patch tokens into the 40 × 40 × 16 grid (:class:`~unisplat.tasks.downstream.volume_neck.VolumeNeck`),
predicts K + 1 labels per voxel (:class:`~unisplat.tasks.downstream.occupancy_head.OccupancyHead`) and trains
with EmbodiedScan's loss (:class:`~unisplat.tasks.downstream.occupancy_head.OccupancyLoss`); ``unisplat test``
scores the per-class IoU, their mean and the geometry (occupied vs free) entry through
:class:`~unisplat.metrics.OccupancyMetric`, EmbodiedScan's metric.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from torch import Tensor, nn

from unisplat.metrics.occupancy import OccupancyMetric
from unisplat.metrics.results import _markdown, format_cell
from unisplat.metrics.sync import synced_state
from unisplat.tasks.downstream.base import DownstreamTask
from unisplat.types import Batch


def column_table(
    rows: Mapping[str, Mapping[str, Any]],
    columns: Sequence[tuple[str, str, int]],
    title: str,
    notes: Sequence[str],
    first: str = "Method",
) -> str:
    """A Markdown table: one row per name, one column per (header, dotted key, decimals); ``first`` heads the names."""
    header = [first] + [h for h, _, _ in columns]
    body = [[name] + [format_cell(row, key, dec) for _, key, dec in columns] for name, row in rows.items()]
    return _markdown(header, body, title, notes)


class OccupancyTask(DownstreamTask):
    """Per-voxel occupancy classes from a pretrained UniSplat backbone (arguments: :class:`DownstreamTask`; the
    head is an :class:`~unisplat.tasks.downstream.occupancy_head.OccupancyHead`, whose ``grid`` and classes
    the metric reads)."""

    task_name = "occupancy"

    def forward(self, batch: Batch) -> Tensor:
        """Logits ``[b, K + 1, X, Y, Z]`` of the batch's views (their images and cameras)."""
        return self.head(self.backbone(batch.images), batch)

    def predict_context(self, context: Batch) -> Tensor:
        return self(context)

    def make_metrics(self) -> nn.ModuleDict:
        head = self.head
        return nn.ModuleDict({"occupancy": OccupancyMetric(head.num_classes, head.class_names)})

    def update_metrics(self, metrics: nn.ModuleDict, prediction: Tensor, batch: Batch) -> None:
        metrics["occupancy"].update(prediction.argmax(dim=1), self.head.targets(batch), valid=batch.valid)

    def scores(self, metrics: nn.ModuleDict) -> dict[str, Any]:
        metric = metrics["occupancy"]
        counts = synced_state(metric, "counts")
        return {"occupancy": metric.compute(), "num_occupied_voxels": int(counts[1:, 1].sum())}

    def table_rows(self, scores: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
        return {f"UniSplat + {type(self.head).__name__}": dict(scores["occupancy"])}

    def protocol(self) -> dict[str, Any]:
        grid = self.head.grid
        return {**super().protocol(), "views": "context views, unmasked, lifted with the batch's cameras",
                "grid": {"origin": list(grid.origin), "voxel_size": grid.voxel_size, "dims": list(grid.dims)}}  # fmt: skip

    def results_markdown(self, results: Mapping[str, Any]) -> str:
        names = self.head.class_names or [str(k) for k in range(1, self.head.num_classes + 1)]
        columns = [("Geometry IoU ↑", "geometry_iou", 4), ("mIoU ↑", "miou", 4)]
        columns += [(name, f"per_class.{name}", 4) for name in names]
        p = results["protocol"]
        start = f"pretrained checkpoint {results['pretrained']}" if results["pretrained"] else "random initialisation"
        notes = [
            f"occupancy: {p['head']} on {p['backbone']} (layers {p['layers']}), trained with {p['loss']}; frozen: "
            f"{p['freeze']}; from {start}; grid {p['grid']['dims']} of {p['grid']['voxel_size']} m from {p['grid']['origin']}.",
            "IoU over the whole set (EmbodiedScan's OccupancyMetric): per class, the geometry entry (occupied vs free), "
            "and mIoU = mean over the classes with a non-empty union **and** the geometry entry; label 255 ignored; "
            f"{results['num_occupied_voxels']} occupied ground-truth voxels scored.",
        ]
        table = column_table(self.table_rows(results), columns, "UniSplat downstream occupancy", notes)
        return f"# UniSplat downstream: {self.task_name}\n\n{table}"


__all__ = ["OccupancyTask", "column_table"]
