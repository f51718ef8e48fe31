"""Multi-view 3-D detection on the pretrained encoder (the paper's EmbodiedScan experiment, RGB-only input).

``unisplat fit --config configs/downstream/det3d_tiny.yaml --model.pretrained CKPT`` fine-tunes a
:class:`~unisplat.tasks.downstream.det3d_head.VoxelDetectionHead` (features lifted into a voxel grid in the
dataset frame with the benchmark's cameras, anchor-free per-voxel 9-DoF boxes) with
:class:`~unisplat.tasks.downstream.det3d_loss.Det3DLoss` against ``batch.boxes``; ``unisplat test`` scores the
NMS'd detections with :class:`~unisplat.metrics.det3d.Detection3DMetric` (EmbodiedScan's AP / AR at IoU 0.25 and
0.5) and writes results.json / results.md.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Callable, Literal

import torch
from jaxtyping import Float
from torch import Tensor, nn

from unisplat.geometry.camera import camera_centres

from unisplat.metrics.det3d import IOU_THRESHOLDS, Detection3DMetric
from unisplat.metrics.results import detection_table
from unisplat.metrics.sync import synced_state
from unisplat.tasks.downstream.backbone import Backbone
from unisplat.tasks.downstream.base import DownstreamTask
from unisplat.tasks.downstream.det3d_head import VoxelDetectionHead, VoxelDetections
from unisplat.tasks.downstream.losses import DownstreamLoss
from unisplat.types import Batch


def camera_scale(predicted: Float[Tensor, "b v 4 4"], benchmark: Float[Tensor, "b v 4 4"]) -> Float[Tensor, "b"]:
    """Metric scale of the predicted cameras: the median over views ≥ 1 of |c_bench − c_bench,0| / |c_pred − c_pred,0|
    (camera-centre distances to the first view; 1 where no view has a baseline)."""
    cp, cb = camera_centres(predicted), camera_centres(benchmark)
    dp = (cp[:, 1:] - cp[:, :1]).norm(dim=-1)
    db = (cb[:, 1:] - cb[:, :1]).norm(dim=-1)
    ok = (dp > 1e-6) & (db > 1e-6)
    ratio = torch.where(ok, db / dp.clamp_min(1e-6), torch.nan)
    scale = ratio.nanmedian(dim=1).values if ratio.shape[1] else ratio.new_ones(len(ratio))
    return torch.where(torch.isfinite(scale), scale, torch.ones_like(scale))


def _class_set(name: str) -> tuple[list[str] | None, dict[str, list[int]] | None]:
    if name == "ids":
        return None, None
    if name == "synthetic":
        from unisplat.classes import CLASSES

        return list(CLASSES), None
    if name == "embodiedscan":
        from unisplat.data.converters.embodiedscan_classes import DETECTION_CLASSES, DETECTION_SPLITS

        return list(DETECTION_CLASSES), {k: list(v) for k, v in DETECTION_SPLITS.items()}
    raise ValueError(f"Det3DTask: class_set must be 'ids', 'synthetic' or 'embodiedscan', got {name!r}")


class Det3DTask(DownstreamTask):
    """3-D box detection from the context views (arguments of :class:`DownstreamTask`, plus):

    Args:
        backbone: the pretrained network (see :class:`DownstreamTask`).
        head: a :class:`VoxelDetectionHead` (``class_path`` + ``init_args``).
        loss: :class:`~unisplat.tasks.downstream.det3d_loss.Det3DLoss`.
        class_set: names of the box class ids 1..K in the results: ``synthetic`` (the 8 LSM classes of the
            synthetic rooms), ``embodiedscan`` (its 284 classes, with the head / common / tail means) or ``ids``.
        **kwargs: the remaining :class:`DownstreamTask` arguments (``pretrained``, ``freeze``, ``lr``, ...).
    """

    task_name = "det3d"

    def __init__(
        self,
        backbone: Backbone,
        head: Callable[[list[int]], VoxelDetectionHead],
        loss: DownstreamLoss,
        class_set: Literal["ids", "synthetic", "embodiedscan"] = "ids",
        **kwargs: Any,
    ) -> None:
        self.class_names, self.class_splits = _class_set(class_set)
        super().__init__(backbone, head, loss, **kwargs)

    def predict_context(self, context: Batch) -> VoxelDetections:
        """Dense voxel predictions: the head reads the views' features and their cameras (and, for
        ``depth: model``, the network's own depth)."""
        depth = self.model_depth(context) if self.head.depth == "model" else None
        return self.head(self.backbone(context.images), context, depth)

    @torch.no_grad()
    def model_depth(self, context: Batch) -> Tensor:
        """RGB-only depth of the views from the backbone's own UniSplat (eval mode, no gradient): G_app's rendered
        depth at its C_final cameras, times :func:`camera_scale` (UniSplat's scale is its teacher's)."""
        model = getattr(self.backbone, "model", None)
        if model is None or not hasattr(model, "render_views"):
            raise ValueError(f"Det3DTask: depth='model' needs a UniSplatBackbone, got {type(self.backbone).__name__}")
        training = self.training
        model.train(False)
        try:
            out = model(context.images)
        finally:
            self.train(training)
        scale = camera_scale(out.cameras_final.viewmats.float(), context.cameras.viewmats.float())
        return out.render_depth[:, :, 0].float() * scale[:, None, None, None]

    def make_metrics(self) -> nn.ModuleDict:
        if not isinstance(self.head, VoxelDetectionHead):
            raise TypeError(f"Det3DTask: head must be a VoxelDetectionHead, got {type(self.head).__name__}")
        k = self.head.num_classes
        if self.class_names is not None and len(self.class_names) != k:
            raise ValueError(f"Det3DTask: class_set has {len(self.class_names)} classes, the head {k} (num_classes)")
        return nn.ModuleDict({"det": Detection3DMetric(k, IOU_THRESHOLDS, self.class_names, self.class_splits)})

    def update_metrics(self, metrics: nn.ModuleDict, prediction: VoxelDetections, batch: Batch) -> None:
        if batch.boxes is None:
            raise ValueError("Det3DTask: the evaluation batch has no boxes (the shards need a 'boxes' field)")
        dets = self.head.decode(prediction)
        metrics["det"].update(
            [d[0] for d in dets], [d[1] for d in dets], [d[2] for d in dets], list(batch.boxes), valid=batch.valid
        )

    def scores(self, metrics: nn.ModuleDict) -> dict[str, Any]:
        det = metrics["det"].compute()
        return {"detection": det, "num_gt_boxes": int(synced_state(metrics["det"], "gt_counts").sum())}

    def table_rows(self, scores: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
        head = type(self.head).__name__
        return {f"UniSplat + {head}": {k: v for k, v in scores["detection"].items() if k != "per_class"}}

    def results_markdown(self, results: Mapping[str, Any]) -> str:
        p = results["protocol"]
        start = f"pretrained checkpoint {results['pretrained']}" if results["pretrained"] else "random initialisation"
        notes = [
            f"det3d: {p['head']} on {p['backbone']} (layers {p['layers']}), trained with {p['loss']}; frozen: "
            f"{p['freeze']}; from {start}.",
            f"EmbodiedScan's indoor_eval AP/AR (×100) over {results['num_gt_boxes']} ground-truth boxes, detections "
            f"after class-wise rotated NMS; checkpoint {results['checkpoint']} (git {results['git_revision'][:12]}).",
        ]
        table = detection_table(self.table_rows(results), IOU_THRESHOLDS, "UniSplat downstream 3-D detection", notes)
        return f"# UniSplat downstream: {self.task_name}\n\n{table}"

    def protocol(self) -> dict[str, Any]:
        out = super().protocol()
        out["views"] = "context views, unmasked; cameras as the benchmark provides them"
        out["grid"] = {"origin": list(self.head.grid.origin), "voxel_size": self.head.grid.voxel_size,
                       "dims": list(self.head.grid.dims), "centre_on_cameras": self.head.centre_on_cameras}
        out["input"] = {"none": "RGB only", "model": "RGB only (lifting weighted by the model's own depth)",
                        "sensor": "RGB-D (lifting weighted by sensor depth)"}[self.head.depth]
        return out


__all__ = ["Det3DTask"]
