"""UniSplat pretraining as a LightningModule (DESIGN §5): model + objective, AdamW, warm-up + cosine schedule.

The task holds no math: it feeds the context views to the model, hands the output and the context
batch to the objective, and logs every term plus the context-view PSNR. Masking follows the model's
mode (on in ``training_step``, off in ``validation_step``). Visualisation lives in callbacks.
"""

from __future__ import annotations

import math
from typing import Any

import lightning as L
import torch
from jaxtyping import Float
from torch import Tensor

from unisplat.losses import UniSplatObjective
from unisplat.metrics.nvs import psnr
from unisplat.models.unisplat import UniSplat
from unisplat.tasks.agreement import check_model_data
from unisplat.tasks.decay import decays
from unisplat.types import Batch, ModelOutput


def warmup_cosine(step: int, warmup_steps: int, total_steps: int, min_lr_ratio: float) -> float:
    """Learning-rate factor: linear warm-up to 1 over ``warmup_steps``, then cosine to ``min_lr_ratio``."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    span = max(1, total_steps - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / span)
    return min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


class PretrainTask(L.LightningModule):
    """Pretrain :class:`UniSplat` with :class:`UniSplatObjective` on the context views of each batch.

    Args:
        model: the network (``class_path: unisplat.models.UniSplat``).
        objective: the loss (``class_path: unisplat.losses.UniSplatObjective``).
        lr: peak AdamW learning rate (paper: 1e-4).
        weight_decay: AdamW weight decay on weight matrices (not on norms, biases, tokens or embeddings).
        betas: AdamW betas.
        warmup_steps: linear warm-up steps.
        warmup_fraction: warm-up as a fraction of the schedule's steps (e.g. 0.1 = 30 of 300 epochs);
            overrides ``warmup_steps`` when set.
        total_steps: steps of the cosine schedule; None takes the trainer's estimated stepping batches.
        min_lr_ratio: the final learning rate as a fraction of ``lr``.
        fixed_mask_seed: draw the same training masks every step (overfitting checks); None = fresh masks.
        semantic_teacher: the ``TEACHERS`` name the shards' semantic features must come from (``index.json``
            ``teachers.semantics.name``, e.g. ``lseg`` for the paper's 512-d LSeg features); checked at set-up
            when the semantic loss is on. None accepts any.
    """

    def __init__(
        self,
        model: UniSplat,
        objective: UniSplatObjective,
        lr: float = 1e-4,
        weight_decay: float = 0.05,
        betas: tuple[float, float] = (0.9, 0.95),
        warmup_steps: int = 1000,
        total_steps: int | None = None,
        min_lr_ratio: float = 0.01,
        fixed_mask_seed: int | None = None,
        warmup_fraction: float | None = None,
        semantic_teacher: str | None = None,
    ) -> None:
        super().__init__()
        if lr <= 0 or warmup_steps < 0 or not 0.0 <= min_lr_ratio <= 1.0:
            raise ValueError(
                f"PretrainTask: need lr > 0, warmup_steps >= 0 and min_lr_ratio in [0, 1]; "
                f"got {lr}, {warmup_steps}, {min_lr_ratio}"
            )
        self.save_hyperparameters(ignore=["model", "objective"])
        # The network rebuilds from ``model_config`` (``unisplat.models.load_unisplat``); the task itself
        # reloads with ``load_from_checkpoint(path, model=..., objective=...)``, so LightningCLI's
        # re-instantiation keys (which would need the ignored modules) are dropped.
        for key in ("_instantiator", "_class_path"):
            self.hparams.pop(key, None)
        self.hparams["model_config"] = dict(model.config)
        if warmup_fraction is not None and not 0.0 <= warmup_fraction < 1.0:
            raise ValueError(f"PretrainTask: warmup_fraction must be in [0, 1), got {warmup_fraction}")
        self.model = model
        self.objective = objective

    def setup(self, stage: str) -> None:
        """Fail before the first step when a resource the objective needs is missing (LPIPS weights) or the
        model and the data disagree (image size, teacher feature width)."""
        self.objective.check_ready()
        datamodule = getattr(self._trainer, "datamodule", None) if self._trainer is not None else None
        if datamodule is not None and stage in ("fit", "validate"):
            split = "train" if stage == "fit" else "val"
            check_model_data(self.model, datamodule, split, needs_teacher_sem=self.objective.active["sem"])
            self._record_text_encoder(datamodule, split)

    def _record_text_encoder(self, datamodule: Any, split: str) -> None:
        """Keep the shards' matching text encoder (``index.json``) in the hyper-parameters (so the checkpoint
        says which query encoder its semantics need) and on the model; a resumed run's record must agree."""
        from unisplat.tasks.agreement import split_index
        from unisplat.text.record import index_record, same_encoder

        found = split_index(datamodule, split)
        if found is None or not self.objective.active["sem"]:
            return
        expected = self.hparams.get("semantic_teacher")
        teachers = found[0].get("teachers", {}).get("semantics")
        names = sorted({t["name"] for t in (teachers if isinstance(teachers, list) else [teachers]) if t})
        if expected is not None and names != [expected]:
            raise ValueError(
                f"PretrainTask: semantic_teacher is {expected!r} but the semantic features of {found[1]}/index.json "
                f"come from {names or 'no recorded teacher'}: teach the shards with `unisplat data teach --teacher "
                f"{expected}` (or set model.init_args.semantic_teacher)"
            )
        record = index_record(found[0])
        if record is None:
            return
        before = self.hparams.get("text_encoder")
        if before and not same_encoder(before, record):
            raise ValueError(
                f"PretrainTask: this run's semantics were distilled from features matching text encoder "
                f"{before['name']!r} ({before['version']}), {found[1]}/index.json holds features matching "
                f"{record['name']!r} ({record['version']}): use shards taught by the same semantic teacher"
            )
        self.hparams["text_encoder"] = record
        self.model.text_encoder_record = record

    def forward(self, batch: Batch, mask_seed: int | None = None) -> ModelOutput:
        """The model's output on the batch's images (the task never passes cameras or labels to the model)."""
        return self.model(batch.images, mask_seed=mask_seed)

    def _step(self, batch: Batch, stage: str) -> dict[str, Any]:
        context = batch.context()
        seed = self.hparams.fixed_mask_seed if stage == "train" else None
        output = self(context, mask_seed=seed)
        loss, logs = self.objective(output, context)
        metrics = {f"{stage}/{k}": v.detach() for k, v in logs.items()}
        metrics.setdefault(f"{stage}/loss/total", loss.detach())
        metrics[f"{stage}/psnr"] = psnr(output.render_rgb.detach().float().clamp(0, 1), context.images.float()).mean()
        train = stage == "train"
        opts = dict(batch_size=context.images.shape[0], on_step=train, on_epoch=not train, sync_dist=not train)
        for name, value in metrics.items():
            self.log(name, value, prog_bar=name in (f"{stage}/loss/total", f"{stage}/psnr"), **opts)
        return {"loss": loss, "output": output.detach(), "batch": context}

    def training_step(self, batch: Batch, batch_idx: int) -> dict[str, Any]:
        """``{"loss", "output", "batch"}``: callbacks read the step's (detached) output and context batch from
        their hooks' ``outputs`` argument (e.g. :class:`~unisplat.callbacks.RerunTrainingView`)."""
        return self._step(batch, "train")

    def validation_step(self, batch: Batch, batch_idx: int) -> dict[str, Any]:
        return self._step(batch, "val")

    def parameter_groups(self) -> list[dict[str, Any]]:
        """AdamW groups: layers' weight matrices decay; norms, biases, tokens and embeddings do not
        (:func:`~unisplat.tasks.decay.decays`)."""
        decay, no_decay = [], []
        for name, p in self.model.named_parameters():
            if not p.requires_grad:
                continue
            (decay if decays(name, p) else no_decay).append(p)
        return [
            {"params": decay, "weight_decay": self.hparams.weight_decay},
            {"params": no_decay, "weight_decay": 0.0},
        ]

    def configure_optimizers(self) -> dict[str, Any]:
        opt = torch.optim.AdamW(self.parameter_groups(), lr=self.hparams.lr, betas=tuple(self.hparams.betas))
        total = self.hparams.total_steps
        if total is None:
            total = self.trainer.estimated_stepping_batches
            if not math.isfinite(total):
                raise ValueError("PretrainTask: set total_steps (no trainer max_steps/max_epochs to infer it from)")
        warmup, floor = self.hparams.warmup_steps, self.hparams.min_lr_ratio
        if self.hparams.warmup_fraction is not None:
            warmup = int(round(self.hparams.warmup_fraction * total))
        schedule = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda step: warmup_cosine(step, warmup, int(total), floor)
        )
        return {"optimizer": opt, "lr_scheduler": {"scheduler": schedule, "interval": "step"}}


__all__ = ["PretrainTask", "warmup_cosine"]
