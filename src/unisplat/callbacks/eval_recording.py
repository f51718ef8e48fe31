"""The Rerun recording of an evaluation run (rank 0): per scene, the inputs, target renders next to the
ground truth, error maps, predicted vs ground-truth cameras and semantic predictions vs labels.

Contract with the task (:class:`~unisplat.tasks.eval_protocol.EvalProtocolTask`; any LightningModule may take
part): ``test_step`` returns an :class:`~unisplat.tasks.eval_protocol.EvalStep`, which the callback reads from
the ``outputs`` argument of ``on_test_batch_end`` (no state on the task). Scenes are logged on
the ``scene`` timeline (one step per scene) under fixed entity paths, so the viewer scrubs through them.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

from lightning.pytorch import Callback, LightningModule, Trainer

PRED_COLOR = (40, 200, 80)
TARGET_COLOR = (60, 140, 255)
GT_COLOR = (160, 160, 160)
RECORDING_FILE = "eval_recording.rrd"

CONTRACT = "return an EvalStep (unisplat.tasks.eval_protocol) from test_step"


class EvalRecording(Callback):
    """Write ``<results dir>/eval_recording.rrd`` (or ``path``) with the first ``max_scenes`` scenes.

    Args:
        max_scenes: scenes to record (the first ones of rank 0).
        path: the ``.rrd`` file; default ``eval_recording.rrd`` in the task's ``results_path`` (else the
            trainer's log dir).
        max_gaussians: at most this many G_app ellipsoids per scene.
    """

    def __init__(self, max_scenes: int = 8, path: str | None = None, max_gaussians: int = 2_000) -> None:
        if max_scenes < 0:
            raise ValueError(f"EvalRecording: max_scenes must be >= 0, got {max_scenes}")
        self.max_scenes, self.path, self.max_gaussians = max_scenes, path, max_gaussians
        self.scenes = 0
        self._file = None
        self._target: Path | None = None

    @property
    def recording_path(self) -> str | None:
        """The finished ``.rrd`` file (None until written)."""
        return str(self._target) if self._target is not None and self._target.is_file() else None

    def on_test_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self.scenes = 0
        default_dir = getattr(pl_module, "results_path", None) or trainer.log_dir or trainer.default_root_dir
        self._target = Path(self.path or os.path.join(default_dir, RECORDING_FILE))
        if trainer.is_global_zero and self.max_scenes > 0:
            from unisplat.viz.recording import RecordingFile

            self._file = RecordingFile(self._target, application_id="unisplat_eval")

    def on_test_batch_end(
        self,
        trainer: Trainer,
        pl_module: LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        if self._file is None or self.scenes >= self.max_scenes:
            return
        if not (dataclasses.is_dataclass(outputs) and hasattr(outputs, "batch") and hasattr(outputs, "output")):
            raise RuntimeError(
                f"EvalRecording: {type(pl_module).__name__}.test_step returned {type(outputs).__name__}; {CONTRACT}"
            )
        step = _to_cpu(outputs)
        for i in range(step.batch.images.shape[0]):
            if self.scenes >= self.max_scenes:
                break
            if step.batch.valid is not None and not bool(step.batch.valid[i]):
                continue
            self._file.stream.set_time("scene", sequence=self.scenes)
            log_eval_scene(self._file.stream, step, i, getattr(pl_module, "classes", None), self.max_gaussians)
            self.scenes += 1

    def on_test_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._close(publish=True)
        if trainer.is_global_zero and self.recording_path:
            path = self.recording_path
            print(f"Rerun evaluation recording: {path}   (view with: rerun {path})", flush=True)

    def on_exception(self, trainer: Trainer, pl_module: LightningModule, exception: BaseException) -> None:
        self._close(publish=True)

    def teardown(self, trainer: Trainer, pl_module: LightningModule, stage: str) -> None:
        self._close(publish=True)

    def _close(self, publish: bool) -> None:
        if self._file is not None:
            self._file.close(publish=publish)
            self._file = None


def _to_cpu(step):
    """The step with every tensor field (and dataclass of tensors) detached on CPU."""
    moved = {
        f.name: value.detach().cpu() if hasattr(value, "detach") and hasattr(value, "cpu") else value
        for f in dataclasses.fields(step)
        for value in (getattr(step, f.name),)
    }
    return dataclasses.replace(step, **moved)


def log_eval_scene(rec, step, i: int, classes=None, max_gaussians: int = 2_000) -> None:
    """Log scene ``i`` of an :class:`~unisplat.tasks.eval_protocol.EvalStep`.

    Entities: ``views/context/j/{rgb,render,depth,gt_depth,labels,gt_labels}``,
    ``views/target/j/{gt,render,error,depth,labels,gt_labels}``, ``world/cams/{pred,target,gt}/j``,
    ``world/points/j``, ``world/gaussians/app``, ``scene/info``.
    """
    import rerun as rr

    from unisplat.viz import rerun_log as rl

    batch, out = step.batch, step.output
    ctx, tgt = batch.context(), batch.target()
    classes = tuple(classes) if classes is not None else rl.LSM_CLASSES
    rl.log_views(rec, "views/context", ctx.images[i])
    rl.log_views(rec, "views/context", out.render_rgb[i].float().clamp(0, 1), name="render")
    rl.log_depth(rec, "views/context", out.render_depth[i].float())
    if ctx.depth is not None:
        rl.log_depth(rec, "views/context", ctx.depth[i], name="gt_depth")
    _log_label_pair(rec, "views/context", step.source_labels, ctx.labels, i, classes)
    if step.target_rgb is not None:
        render = step.target_rgb[i].float().clamp(0, 1)
        rl.log_views(rec, "views/target", tgt.images[i], name="gt")
        rl.log_views(rec, "views/target", render, name="render")
        rl.log_scalar_map(rec, "views/target", (render - tgt.images[i]).abs().mean(dim=1), name="error")
        if step.target_depth is not None:
            rl.log_depth(rec, "views/target", step.target_depth[i].float())
        _log_label_pair(rec, "views/target", step.target_labels, tgt.labels, i, classes)
    hw = step.context_cameras.hw
    depth = out.render_depth[i].float()
    plane = 0.1 * float(depth[depth > 0].median()) if (depth > 0).any() else None
    cams = step.context_cameras
    rl.log_cameras(rec, "world/cams/pred", cams.viewmats[i], cams.Ks[i], hw, PRED_COLOR, "pred", plane)
    if step.target_cameras is not None:
        t = step.target_cameras
        rl.log_cameras(rec, "world/cams/target", t.viewmats[i], t.Ks[i], hw, TARGET_COLOR, "target", plane)
    gt = step.gt_cameras
    rl.log_cameras(rec, "world/cams/gt", gt.viewmats[i], gt.Ks[i], hw, GT_COLOR, "gt", plane)
    rl.log_points(rec, "world/points", out.points[i].float(), ctx.images[i], max_points=20_000)
    g = out.g_app
    rgb = g.features.get("rgb")
    rl.log_gaussians(
        rec, "world/gaussians/app", g.means[i], g.quats[i], g.scales[i], None if rgb is None else rgb[i],
        g.opacities[i], max_count=max_gaussians,
    )  # fmt: skip
    text = f"scene {batch.keys[i]} · overlap {batch.overlap[i] if batch.overlap else None} ({step.tags[i]}) · "
    text += f"target scale {float(step.scale[i]):.4f}"
    rec.log("scene/info", rr.TextDocument(text))


def _log_label_pair(rec, prefix: str, pred, gt, i: int, classes) -> None:
    from unisplat.viz import rerun_log as rl

    if pred is not None:
        rl.log_labels(rec, prefix, pred[i], name="labels", classes=classes)
    if gt is not None:
        rl.log_labels(rec, prefix, gt[i], name="gt_labels", classes=classes)


__all__ = ["EvalRecording", "log_eval_scene"]
