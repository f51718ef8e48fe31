"""The metric path of the evaluation protocols (DESIGN §7): predictions in, every protocol number out.

:class:`ProtocolScores` holds the stateful metrics (they sync under DDP) of one evaluation run — source-view
OVSS / depth (ED of G_app and point-head depth) / NVS, target-view NVS (overall and per overlap tag) / OVSS,
relative-pose AUC per pose source, reconstruction time — plus per-scene records. It takes plain tensors, so
tests can feed ground truth through exactly the path the protocol task uses.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any

import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor, nn
from torchmetrics import MeanMetric, Metric

from unisplat.metrics import (
    OVSS_CLASSES,
    DepthMetric,
    NVSMetrics,
    PoseAUC,
    SegmentationMetric,
    build_lpips,
    lpips_available,
    relative_pose_errors,
    synced_state,
)
from unisplat.overlap import OVERLAP_TAGS, overlap_tag
from unisplat.tasks.eval_pose import POSE_SOURCES

NVS_GROUPS = ("average", *OVERLAP_TAGS)
def _key(source: str) -> str:
    """The ModuleDict key of a pose source ("PnP G_geo" -> "PnP_G_geo": state-dict-friendly names)."""
    return source.replace(" ", "_")


def _number(value: Tensor | None) -> float | None:
    """A float (±inf kept, e.g. the PSNR of an exact render), or None for NaN (not measured)."""
    if value is None:
        return None
    value = float(value)
    return None if math.isnan(value) else value


def _scores(metric: Metric, count: str | None = None) -> dict[str, Any]:
    """A metric's values as floats (None where not measured), plus its synced ``count`` state when named."""
    values = {k: _number(v) for k, v in metric.compute().items()}
    if count is not None:
        values["count"] = int(synced_state(metric, count))
    return values


def shared_lpips(use_lpips: bool | None) -> nn.Module | None:
    """One LPIPS(VGG) network for every NVS metric: ``None`` — when its weights exist; ``True`` — required;
    ``False`` — off."""
    if use_lpips is False or (use_lpips is None and not lpips_available()):
        return None
    return build_lpips()


class ProtocolScores(nn.Module):
    """Every metric of one evaluation run.

    Args:
        classes: OVSS class names (the prompts); labels k >= 1 are ``classes[k - 1]``, 0 = ignore.
        depth_align: depth alignment, ``median`` (per image) or ``none``.
        lpips_net: the LPIPS network shared by the NVS metrics (None: LPIPS reported unavailable).
        pose_sources: names of the pose sources scored.
    """

    def __init__(
        self,
        classes: Sequence[str] = OVSS_CLASSES,
        depth_align: str = "median",
        lpips_net: nn.Module | None = None,
        pose_sources: Sequence[str] = POSE_SOURCES,
    ) -> None:
        super().__init__()
        self.classes, self.depth_align = tuple(classes), depth_align
        lpips_kw = {"use_lpips": None if lpips_net is not None else False, "lpips_net": lpips_net}
        self.source_ovss = SegmentationMetric(len(self.classes))
        self.target_ovss = SegmentationMetric(len(self.classes))
        self.depth_rendered = DepthMetric(align=depth_align)
        self.depth_point = DepthMetric(align=depth_align)
        self.source_nvs = NVSMetrics(**lpips_kw)
        self.target_nvs = nn.ModuleDict({group: NVSMetrics(**lpips_kw) for group in NVS_GROUPS})
        self.pose_sources = tuple(pose_sources)
        self.pose = nn.ModuleDict({_key(s): PoseAUC(tags=OVERLAP_TAGS) for s in self.pose_sources})
        self.pose_measured = {s: False for s in self.pose_sources}
        self.recon_time = MeanMetric()
        self.records: list[dict[str, Any]] = []

    @property
    def lpips_status(self) -> str:
        return self.source_nvs.lpips_status

    def update_source(
        self,
        valid: Bool[Tensor, "b"],
        rgb: Float[Tensor, "b v 3 h w"] | None = None,
        gt_rgb: Float[Tensor, "b v 3 h w"] | None = None,
        labels: Int[Tensor, "b v h w"] | None = None,
        gt_labels: Int[Tensor, "b v h w"] | None = None,
        rendered_depth: Float[Tensor, "b v h w"] | None = None,
        point_depth: Float[Tensor, "b v h w"] | None = None,
        gt_depth: Float[Tensor, "b v h w"] | None = None,
    ) -> None:
        """Source (context) views: NVS of the renders, OVSS of predicted labels, both depths (skipped where
        the ground truth is None)."""
        if rgb is not None and gt_rgb is not None:
            self.source_nvs.update(rgb, gt_rgb, valid)
        if labels is not None and gt_labels is not None:
            self.source_ovss.update(labels, gt_labels, valid)
        if gt_depth is not None:
            for metric, pred in ((self.depth_rendered, rendered_depth), (self.depth_point, point_depth)):
                if pred is not None:
                    metric.update(pred, gt_depth, valid=valid)

    def update_target(
        self,
        valid: Bool[Tensor, "b"],
        tags: Sequence[str | None],
        rgb: Float[Tensor, "b t 3 h w"],
        gt_rgb: Float[Tensor, "b t 3 h w"],
        labels: Int[Tensor, "b t h w"] | None = None,
        gt_labels: Int[Tensor, "b t h w"] | None = None,
    ) -> None:
        """Target views: NVS overall and per overlap tag, OVSS of predicted labels (when labelled)."""
        for group, metric in self.target_nvs.items():
            in_group = valid if group == "average" else valid & valid.new_tensor([t == group for t in tags])
            metric.update(rgb, gt_rgb, in_group)
        if labels is not None and gt_labels is not None:
            self.target_ovss.update(labels, gt_labels, valid)

    def update_pose(
        self,
        source: str,
        valid: Bool[Tensor, "b"],
        tags: Sequence[str | None],
        pred_viewmats: Float[Tensor, "b 2 4 4"] | None,
        gt_viewmats: Float[Tensor, "b 2 4 4"],
    ) -> tuple[Tensor, Tensor] | None:
        """Relative-pose errors (degrees) of one source against the ground truth, added to its AUC; None
        (nothing added) when the source is unavailable."""
        if source not in self.pose_measured:
            raise KeyError(f"ProtocolScores.update_pose: unknown pose source {source!r}; known: {self.pose_sources}")
        if pred_viewmats is None:
            return None
        err_R, err_t = relative_pose_errors(pred_viewmats.double(), gt_viewmats.double())
        self.pose[_key(source)].update(err_R, err_t, list(tags), valid)
        self.pose_measured[source] = True
        return err_R, err_t

    def update_time(self, seconds_per_scene: float, scenes: int) -> None:
        """Feed-forward seconds per scene of one batch of ``scenes`` scenes."""
        if scenes > 0:
            self.recon_time.update(torch.tensor(float(seconds_per_scene), dtype=torch.float64), weight=scenes)

    def add_record(self, record: dict[str, Any]) -> None:
        """One scene's own numbers (key, tag, scale, per-view PSNR, pose errors, ...) for results.json."""
        self.records.append(record)

    def compute(self) -> dict[str, Any]:
        """Every number (None where not measured or unavailable); call on every rank (metrics sync)."""
        with warnings.catch_warnings():  # a metric the data never fed (e.g. no labels) is reported as None
            warnings.filterwarnings("ignore", message=".*compute.*before.*update.*")
            pose = {}
            for source in self.pose_sources:
                measured = self._measured_anywhere(self.pose_measured[source], self.pose[_key(source)])
                pose[source] = self.pose[_key(source)].compute() if measured else None
            return {
                "recon_time_s": _number(self.recon_time.compute()),
                "source": {
                    "ovss": _scores(self.source_ovss),
                    "depth": {
                        "align": self.depth_align,
                        "rendered": _scores(self.depth_rendered, "count"),
                        "point_head": _scores(self.depth_point, "count"),
                    },
                    "nvs": _scores(self.source_nvs, "count"),
                },
                "target": {
                    "ovss": _scores(self.target_ovss),
                    "nvs": _scores(self.target_nvs["average"], "count"),
                    "nvs_by_overlap": {group: _scores(self.target_nvs[group], "count") for group in OVERLAP_TAGS},
                },
                "pose": pose,
                "lpips": self.lpips_status,
            }

    @staticmethod
    def _measured_anywhere(local: bool, metric: PoseAUC) -> bool:
        """Whether any rank measured a source (a rank may have only padding, so ask them all)."""
        if not (torch.distributed.is_available() and torch.distributed.is_initialized()):
            return local
        flag = torch.tensor([float(local)], device=metric.device)
        torch.distributed.all_reduce(flag)
        return bool(flag.item() > 0)

    def gathered_records(self) -> list[dict[str, Any]]:
        """Per-scene records of every rank (rank order), padding repeats excluded by the caller."""
        if not (torch.distributed.is_available() and torch.distributed.is_initialized()):
            return list(self.records)
        gathered: list[list[dict[str, Any]] | None] = [None] * torch.distributed.get_world_size()
        torch.distributed.all_gather_object(gathered, self.records)
        return [r for part in gathered for r in (part or [])]

    def reset(self) -> None:
        """Clear every metric and record (a new evaluation run)."""
        for module in self.modules():
            if isinstance(module, Metric):
                module.reset()
        self.pose_measured = {s: False for s in self.pose_sources}
        self.records = []


__all__ = ["NVS_GROUPS", "ProtocolScores", "overlap_tag", "shared_lpips"]
