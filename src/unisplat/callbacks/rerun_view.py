"""The Rerun training view: every N steps (rank 0 only) log what the model sees and makes to an ``.rrd``.

Contract with the task (the ``PretrainTask``; any LightningModule may take part): ``training_step`` returns
``{"loss": loss, "output": ModelOutput, "batch": Batch}`` — the step's detached output and the batch the losses
saw (the context views) — and the callback reads them from the ``outputs`` argument of ``on_train_batch_end``
(Lightning's hook argument; no state on the task). Logging happens in callback hooks, never inside
``training_step`` (STYLE.md).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from lightning.pytorch import Callback, LightningModule, Trainer

from unisplat.types import Batch, Gaussians, ModelOutput

if TYPE_CHECKING:
    from unisplat.viz.recording import RecordingFile

COARSE_COLOR = (255, 150, 30)
FINAL_COLOR = (40, 200, 80)
GT_COLOR = (160, 160, 160)

CONTRACT = (
    'return {"loss": loss, "output": output.detach(), "batch": batch} from training_step (the ModelOutput and '
    "the Batch the losses saw)"
)


class RerunTrainingView(Callback):
    """Write a Rerun recording of training: inputs, renders, masks, point maps, Gaussians, cameras, curves.

    Args:
        every_n_steps: log the model's views every this many optimizer steps (step 0 included).
        path: the ``.rrd`` file; default ``<trainer.log_dir>/training_view.rrd``.
        scalars_every_n_steps: log the loss curves (``trainer.callback_metrics``) every this many steps.
        max_gaussians: at most this many ellipsoids per Gaussian set (a fixed random subset).
        max_points: at most this many point-map points over all views.
        sample_index: which element of the batch to show.
    """

    def __init__(
        self,
        every_n_steps: int = 100,
        path: str | None = None,
        scalars_every_n_steps: int = 1,
        max_gaussians: int = 5_000,
        max_points: int = 50_000,
        sample_index: int = 0,
    ) -> None:
        if every_n_steps < 1 or scalars_every_n_steps < 1:
            raise ValueError(
                f"RerunTrainingView: every_n_steps and scalars_every_n_steps must be >= 1, "
                f"got {every_n_steps} and {scalars_every_n_steps}"
            )
        self.every_n_steps = every_n_steps
        self.path = path
        self.scalars_every_n_steps = scalars_every_n_steps
        self.max_gaussians = max_gaussians
        self.max_points = max_points
        self.sample_index = sample_index
        self._target: Path | None = None
        self._file: RecordingFile | None = None
        self._step: int | None = None
        self._viewed_step: int | None = None  # under gradient accumulation several batches share a step
        self._last_scalars: dict[str, float] = {}

    @property
    def recording_path(self) -> str | None:
        """The finished ``.rrd`` file (None until it has been written)."""
        return str(self._target) if self._target is not None and self._target.is_file() else None

    def setup(self, trainer: Trainer, pl_module: LightningModule, stage: str) -> None:
        if stage != "fit":
            return
        # trainer.log_dir broadcasts from rank 0: every rank must ask
        self._target = Path(self.path or os.path.join(trainer.log_dir or trainer.default_root_dir, "training_view.rrd"))

    def on_fit_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if trainer.is_global_zero and self._file is None:
            from unisplat.viz.recording import RecordingFile

            self._file = RecordingFile(self._target, application_id="unisplat_training")

    def on_train_batch_start(self, trainer: Trainer, pl_module: LightningModule, batch: Any, batch_idx: int) -> None:
        self._step = trainer.global_step

    def on_train_batch_end(
        self, trainer: Trainer, pl_module: LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        if not trainer.is_global_zero or self._file is None or self._step is None:
            return
        rec = self._file.stream
        rec.set_time("step", sequence=self._step)
        if self._step % self.scalars_every_n_steps == 0:
            # automatic optimisation hands callbacks the loss divided by accumulate_grad_batches: undo it
            scale = trainer.accumulate_grad_batches if pl_module.automatic_optimization else 1
            self._log_curves(trainer.callback_metrics, outputs, scale)
        if self._step % self.every_n_steps == 0 and self._step != self._viewed_step:
            self._viewed_step = self._step
            output, view_batch = _step_output(pl_module, outputs)
            log_training_view(rec, output, view_batch, self.sample_index, self.max_gaussians, self.max_points)

    def on_validation_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if trainer.is_global_zero and self._file is not None and not trainer.sanity_checking:
            self._file.stream.set_time("step", sequence=trainer.global_step)
            self._log_curves(trainer.callback_metrics, None)

    def _log_curves(self, metrics: dict[str, Any], outputs: Any, loss_scale: float = 1) -> None:
        """Single-number ``callback_metrics`` (plus the step's loss, times ``loss_scale``) under ``curves/``, each
        when its value changes.

        ``callback_metrics`` keeps the last validation values between evaluations; logging only changed
        values puts each validation result once on the timeline instead of as a flat line.
        """
        from unisplat.viz.rerun_log import log_scalars

        values = {k: float(v) for k, v in metrics.items() if _is_number(v)}
        loss = outputs.get("loss") if isinstance(outputs, dict) else outputs
        if _is_number(loss) and "loss" not in values:
            values["loss"] = float(loss) * loss_scale
        changed = {k: v for k, v in values.items() if self._last_scalars.get(k) != v}
        self._last_scalars.update(changed)
        log_scalars(self._file.stream, "curves", changed)

    def on_fit_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._close(publish=True)
        if trainer.is_global_zero and self.recording_path:
            print(f"Rerun training view: {self.recording_path}   (view with: rerun {self.recording_path})", flush=True)

    def on_exception(self, trainer: Trainer, pl_module: LightningModule, exception: BaseException) -> None:
        self._close(publish=True)  # a crashed run's recording is worth keeping

    def teardown(self, trainer: Trainer, pl_module: LightningModule, stage: str) -> None:
        self._close(publish=True)

    def _close(self, publish: bool) -> None:
        if self._file is not None:
            self._file.close(publish=publish)
            self._file: RecordingFile | None = None


def _step_output(pl_module: LightningModule, outputs: Any) -> tuple[ModelOutput, Batch]:
    """The step's output and batch from ``training_step``'s return value, or a clear error naming the contract."""
    output = outputs.get("output") if isinstance(outputs, dict) else None
    batch = outputs.get("batch") if isinstance(outputs, dict) else None
    if not isinstance(output, ModelOutput) or not isinstance(batch, Batch):
        raise RuntimeError(
            f"RerunTrainingView: {type(pl_module).__name__}.training_step returned output="
            f"{type(output).__name__} and batch={type(batch).__name__} (expected ModelOutput and Batch); {CONTRACT}"
        )
    return output.detach(), batch


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) or (torch.is_tensor(v) and v.numel() == 1)


def log_training_view(
    rec,
    output: ModelOutput,
    batch: Batch,
    sample_index: int = 0,
    max_gaussians: int = 5_000,
    max_points: int = 50_000,
) -> None:
    """Log one batch element of a forward pass: 2-D maps under ``views/``, 3-D content under ``world/``.

    Entities (view ``i``): ``views/input/i/{rgb,enc_mask}``, ``views/render/i/rgb``, ``views/depth/i/depth``,
    ``views/semantic/i/pca``, ``views/importance/i/{J,geometry_mask}``, ``world/points/i``,
    ``world/gaussians/{app,sem}``, ``world/cams/{coarse,final,gt}/i``.
    """
    from unisplat.viz import rerun_log as rl

    b = min(sample_index, batch.images.shape[0] - 1)
    hw = tuple(output.render_rgb.shape[-2:])
    images = batch.images[b]
    rl.log_views(rec, "views/input", images)
    rl.log_mask(rec, "views/input", output.enc_mask[b], hw, name="enc_mask")
    rl.log_views(rec, "views/render", output.render_rgb[b].float().clamp(0, 1))
    rl.log_depth(rec, "views/depth", output.render_depth[b])
    rl.log_pca_features(rec, "views/semantic", output.render_sem[b], name="pca")
    if output.importance is not None:
        rl.log_scalar_map(rec, "views/importance", output.importance[b], name="J")
    rl.log_mask(rec, "views/importance", output.dec_mask[b], hw, name="geometry_mask")
    point_colors = images if tuple(images.shape[-2:]) == tuple(output.points.shape[-3:-1]) else None
    rl.log_points(rec, "world/points", output.points[b], point_colors, max_points=max_points)
    for name, gaussians in (("app", output.g_app), ("sem", output.g_sem)):
        _log_gaussian_set(rec, f"world/gaussians/{name}", gaussians, b, max_gaussians)
    depth = output.render_depth[b].float()
    median = float(depth[depth > 0].median()) if (depth > 0).any() else float("nan")
    plane = 0.1 * median if median == median and median > 0 else None
    for name, cams, color in (("coarse", output.cameras_coarse, COARSE_COLOR), ("final", output.cameras_final, FINAL_COLOR)):
        viewmats, Ks = cams.viewmats[b].detach().float(), cams.Ks[b].detach().float()
        rl.log_cameras(rec, f"world/cams/{name}", viewmats, Ks, cams.hw, color=color, label=name, plane_distance=plane)
    gt = batch.cameras
    rl.log_cameras(
        rec, "world/cams/gt", gt.viewmats[b], gt.Ks[b], gt.hw, color=GT_COLOR, label="gt", plane_distance=plane
    )


def _log_gaussian_set(rec, entity: str, g: Gaussians, b: int, max_count: int) -> None:
    from unisplat.viz.rerun_log import log_gaussians

    rgb = g.features.get("rgb")
    log_gaussians(
        rec,
        entity,
        g.means[b],
        g.quats[b],
        g.scales[b],
        colors=None if rgb is None else rgb[b],
        opacities=g.opacities[b],
        max_count=max_count,
    )
