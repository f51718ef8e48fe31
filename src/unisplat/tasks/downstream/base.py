"""The downstream task base (DESIGN §1.3): a pretrained UniSplat backbone, a task head, a loss, metrics.

A task starts from a pretraining checkpoint (``pretrained``; None = random initialisation, for comparisons),
freezes ``encoder``, ``encoder+decoder`` or nothing, and trains the rest with AdamW under layer-wise
learning-rate decay (a parameter of layer l gets lr · decay^(top − l); the head is the top layer), warm-up
and cosine. It reads the context views of each batch. Validation and test scores come from
:mod:`unisplat.metrics` — the functions the evaluation protocols use — and ``unisplat test`` writes them as
``results.json`` / ``results.md`` in the protocols' format (Table 1 layout). Subclasses say which metrics
and which table rows; the base holds no task math.

The pretraining checkpoint is read in ``setup("fit")`` (or by :meth:`DownstreamTask.load_pretrained`), so a
downstream checkpoint reloads — ``Task.load_downstream(path)``, ``unisplat test --ckpt_path`` — without it. Checkpoints carry
the encoder's constructor arguments so ``unisplat export`` can take the fine-tuned encoder out.
"""

from __future__ import annotations

import abc
import math
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Callable, Literal, Sequence

import lightning as L
import torch
from torch import Tensor, nn

from unisplat.export.encoder import CHECKPOINT_KEY, encoder_config
from unisplat.metrics import semantic_reconstruction_table, write_results
from unisplat.tasks.decay import decays
from unisplat.tasks.downstream.backbone import Backbone
from unisplat.tasks.downstream.heads import DownstreamHead
from unisplat.tasks.downstream.losses import DownstreamLoss
from unisplat.tasks.eval_results import git_revision
from unisplat.tasks.pretrain import warmup_cosine
from unisplat.types import Batch

FreezeKind = Literal["encoder", "encoder+decoder", "none"]
FREEZE_PARTS: dict[str, tuple[str, ...]] = {"encoder": ("encoder",), "encoder+decoder": ("encoder", "decoder"), "none": ()}
SCHEMA = "unisplat-downstream-results-v1"
_MODULE_ARGS = ("backbone", "head", "loss")


class DownstreamTask(L.LightningModule, abc.ABC):
    """Fine-tune (or probe) a head on a pretrained UniSplat backbone.

    Args:
        backbone: the network and which of its layers the head reads
            (``class_path: unisplat.tasks.downstream.UniSplatBackbone``, or a comparison encoder such as
            ``unisplat.tasks.downstream.timm_backbone.TimmBackbone``).
        head: the task head, built as ``head(backbone.out_dims)`` (``class_path`` + ``init_args`` in YAML);
            None for tasks that fine-tune the network's own heads (NVS, OVSS, pose: ``model_task.ModelTask``).
        loss: ``(prediction, batch) -> (scalar, logs)`` (``class_path``).
        pretrained: a UniSplat pretraining checkpoint loaded into ``backbone.model`` when fitting starts (not when
            resuming, validating or testing: the task's own checkpoint holds the weights); None = random init.
        freeze: ``encoder`` | ``encoder+decoder`` | ``none``: parts that get no gradient and stay in eval mode.
        lr: peak AdamW learning rate of the head (the top layer).
        layer_decay: layer-wise learning-rate decay (1 = none; BEiT/MAE fine-tuning use 0.65–0.75).
        weight_decay: AdamW weight decay on weight matrices (not on norms, biases, tokens or embeddings).
        betas: AdamW betas.
        warmup_steps: linear warm-up steps.
        total_steps: steps of the cosine schedule; None takes the trainer's estimated stepping batches.
        min_lr_ratio: the final learning rate as a fraction of the peak.
        results_dir: where ``unisplat test`` writes results.json / results.md; default the trainer's log dir.
        print_results: print the Markdown table when a test run ends.
    """

    task_name = "downstream"

    def __init__(
        self,
        backbone: Backbone,
        head: Callable[[list[int]], DownstreamHead] | None,
        loss: DownstreamLoss,
        pretrained: str | None = None,
        freeze: FreezeKind = "encoder",
        lr: float = 1e-4,
        layer_decay: float = 0.75,
        weight_decay: float = 0.05,
        betas: tuple[float, float] = (0.9, 0.999),
        warmup_steps: int = 100,
        total_steps: int | None = None,
        min_lr_ratio: float = 0.01,
        results_dir: str | None = None,
        print_results: bool = True,
    ) -> None:
        super().__init__()
        who = type(self).__name__
        if freeze not in FREEZE_PARTS:
            raise ValueError(f"{who}: freeze must be one of {tuple(FREEZE_PARTS)}, got {freeze!r}")
        if lr <= 0 or not 0 < layer_decay <= 1 or warmup_steps < 0 or not 0 <= min_lr_ratio <= 1:
            raise ValueError(
                f"{who}: need lr > 0, layer_decay in (0, 1], warmup_steps >= 0, min_lr_ratio in [0, 1]; got "
                f"{lr}, {layer_decay}, {warmup_steps}, {min_lr_ratio}"
            )
        if not isinstance(backbone, Backbone):
            raise TypeError(f"{who}: backbone must be a downstream Backbone, got {type(backbone).__name__}")
        with warnings.catch_warnings():  # the parts are dropped just below unless they are configs
            warnings.filterwarnings("ignore", message="Attribute '(backbone|loss)' is an instance of `nn.Module`")
            self.save_hyperparameters()
        # Under LightningCLI the parts arrive as their class_path configs (kept: the checkpoint rebuilds them);
        # built by hand they are objects, which a checkpoint cannot hold.
        for key in _MODULE_ARGS:
            if not isinstance(self.hparams.get(key), Mapping):
                self.hparams.pop(key, None)
        # Where results go is a property of the test run, not of the checkpoint (LightningCLI would otherwise
        # replace a test-time --model.results_dir by the fit-time value stored in the checkpoint).
        self.results_dir, self.print_results = results_dir, print_results
        for key in ("results_dir", "print_results"):
            self.hparams.pop(key, None)
        self.backbone = backbone
        self.pretrained_loaded = False
        self.head = head(backbone.out_dims) if head is not None else None
        self.loss = loss
        parts = backbone.parts()
        self.frozen = tuple(p for p in FREEZE_PARTS[freeze] if p in parts)
        for name in self.frozen:
            parts[name].requires_grad_(False)
        self.val_metrics = self.make_metrics()
        self.test_metrics = self.make_metrics()
        self.results_path: Path | None = None
        self.results: dict[str, Any] | None = None

    # ---- set-up -------------------------------------------------------------------------------------------
    def setup(self, stage: str) -> None:
        """Before fitting from scratch (not when resuming, validating or testing): load ``pretrained``."""
        resuming = self._trainer is not None and self.trainer.ckpt_path is not None
        if stage == "fit" and not resuming:
            self.load_pretrained()

    def load_pretrained(self) -> None:
        """Load the ``pretrained`` checkpoint into the backbone once (no-op for None = random initialisation);
        a file that is not a UniSplat pretraining checkpoint fails with an error naming ``pretrained``."""
        if self.hparams.pretrained is not None and not self.pretrained_loaded:
            self.backbone.load_pretrained(self.hparams.pretrained, type(self).__name__)
            self.pretrained_loaded = True

    # ---- what a task says --------------------------------------------------------------------------------
    @abc.abstractmethod
    def make_metrics(self) -> nn.ModuleDict:
        """Fresh stateful metrics (``unisplat.metrics``) for one stage."""

    @abc.abstractmethod
    def update_metrics(self, metrics: nn.ModuleDict, prediction: Tensor, batch: Batch) -> None:
        """Add one batch's prediction for its (context) views."""

    @abc.abstractmethod
    def scores(self, metrics: nn.ModuleDict) -> dict[str, Any]:
        """The set's numbers, nested as in the protocols' results.json (e.g. ``{"source": {"depth": ...}}``)."""

    @abc.abstractmethod
    def table_rows(self, scores: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
        """Rows of the Table 1 layout (``semantic_reconstruction_table``), by method name."""

    def protocol(self) -> dict[str, Any]:
        """How the numbers were made (results.json ``protocol``)."""
        return {
            "task": self.task_name,
            "backbone": type(self.backbone).__name__,
            "freeze": self.hparams.freeze,
            "layers": self.backbone.read_layers(),
            "head": type(self.head).__name__,
            "loss": type(self.loss).__name__,
            "views": "context views, unmasked",
        }

    # ---- training -----------------------------------------------------------------------------------------
    def train(self, mode: bool = True) -> "DownstreamTask":
        """Frozen parts stay in eval mode."""
        super().train(mode)
        parts = self.backbone.parts()
        for name in self.frozen:
            parts[name].eval()
        return self

    def forward(self, images: Tensor) -> Tensor:
        """The head's prediction for every view of ``images [b, v, 3, h, w]``."""
        return self.head(self.backbone(images), tuple(images.shape[-2:]))

    def predict_context(self, context: Batch) -> Any:
        """The prediction the loss and metrics read for a batch's context views (default: :meth:`forward` of the
        images; tasks whose head needs the cameras, e.g. 3-D detection, override it)."""
        return self(context.images)

    def _loss(self, batch: Batch, stage: str) -> tuple[Tensor, Any, Batch]:
        context = batch.context()
        prediction = self.predict_context(context)
        loss, logs = self.loss(prediction, context)
        train = stage == "train"
        opts = dict(batch_size=context.images.shape[0], on_step=train, on_epoch=not train, sync_dist=not train)
        for name, value in logs.items():
            self.log(f"{stage}/{name}", value, prog_bar=name == "loss/total", **opts)
        return loss, prediction, context

    def training_step(self, batch: Batch, batch_idx: int) -> dict[str, Any]:
        """``{"loss", "prediction", "batch"}``: callbacks (e.g. :class:`~unisplat.callbacks.task_view.RerunTaskView`)
        read the step's detached prediction and the batch the loss saw from their hooks' ``outputs``."""
        loss, prediction, seen = self._loss(batch, "train")
        detached = prediction.detach() if hasattr(prediction, "detach") else prediction
        return {"loss": loss, "prediction": detached, "batch": seen}

    def validation_step(self, batch: Batch, batch_idx: int) -> dict[str, Any]:
        """Scores the batch; returns ``{"prediction", "batch"}`` (detached, the context views) for callbacks."""
        _, prediction, context = self._loss(batch, "val")
        prediction = prediction.detach()
        self.update_metrics(self.val_metrics, prediction, context)
        return {"prediction": prediction, "batch": context}

    def test_step(self, batch: Batch, batch_idx: int) -> None:
        _, prediction, context = self._loss(batch, "test")
        self.update_metrics(self.test_metrics, prediction.detach(), context)

    def on_validation_epoch_end(self) -> None:
        self._log_scores("val", self.scores(self.val_metrics))
        for metric in self.val_metrics.values():
            metric.reset()

    def on_test_epoch_start(self) -> None:
        for metric in self.test_metrics.values():
            metric.reset()

    def on_test_epoch_end(self) -> None:
        scores = self.scores(self.test_metrics)
        self._log_scores("test", scores)
        self.results = self.build_results(scores)
        out = self.results_dir
        if out is None and self._trainer is not None:
            out = self.trainer.log_dir or self.trainer.default_root_dir
        self.results_path = Path(out if out is not None else "downstream_results")
        if self._trainer is None or self.trainer.is_global_zero:
            write_results(self.results_path, self.results, self.results_markdown(self.results))
            if self.print_results:
                print(self.results_markdown(self.results), flush=True)

    def _log_scores(self, stage: str, scores: Mapping[str, Any], prefix: str = "") -> None:
        for key, value in scores.items():
            if isinstance(value, Mapping):
                self._log_scores(stage, value, f"{prefix}{key}/")
            elif isinstance(value, (float, int, Tensor)) and not isinstance(value, bool):
                v = torch.as_tensor(value, dtype=torch.float32)
                if v.numel() == 1 and bool(torch.isfinite(v)):
                    self.log(f"{stage}/{prefix}{key}", v, on_epoch=True, sync_dist=False)

    # ---- results ------------------------------------------------------------------------------------------
    def build_results(self, scores: Mapping[str, Any]) -> dict[str, Any]:
        """results.json: the scores next to the checkpoint, the pretraining checkpoint, data and git revision."""
        trainer = self._trainer
        dm = getattr(trainer, "datamodule", None) if trainer is not None else None
        data = {k: str(getattr(dm, k)) for k in ("root", "test_urls") if getattr(dm, k, None) is not None}
        if trainer is not None:
            data["device"] = str(self.device)
        return {
            "schema": SCHEMA,
            "checkpoint": str(trainer.ckpt_path) if trainer is not None and trainer.ckpt_path else None,
            "pretrained": self.hparams.pretrained,
            "git_revision": git_revision(),
            "protocol": self.protocol(),
            "data": data,
            "model_config": self.backbone.config,
            **scores,
        }

    def results_markdown(self, results: Mapping[str, Any]) -> str:
        p = results["protocol"]
        start = f"pretrained checkpoint {results['pretrained']}" if results["pretrained"] else "random initialisation"
        layers = ", ".join(f"{part} blocks {ids}" for part, ids in p["layers"].items() if ids)
        notes = [
            f"{p['task']}: {p['head']} on {p['backbone']} ({layers}), trained with {p['loss']}; "
            f"frozen: {p['freeze']}; from {start}.",
            f"Scored on the {p['views']}; checkpoint {results['checkpoint']} (git {results['git_revision'][:12]}).",
            *self.extra_notes(results),
        ]
        table = semantic_reconstruction_table(
            self.table_rows(results), title=f"UniSplat downstream {self.task_name} (Table 1 layout)", notes=notes
        )
        return f"# UniSplat downstream: {self.task_name}\n\n{table}"

    def extra_notes(self, results: Mapping[str, Any]) -> list[str]:
        """Task-specific statements below the table."""
        return []

    # ---- optimisation -------------------------------------------------------------------------------------
    def parameter_groups(self) -> list[dict[str, Any]]:
        """AdamW groups per (layer, decays or not): lr · layer_decay^(top − layer); frozen parameters left out."""
        ids, top = self.backbone.layer_ids()
        decay, lr, wd = self.hparams.layer_decay, self.hparams.lr, self.hparams.weight_decay
        groups: dict[tuple[int, bool], dict[str, Any]] = {}
        for name, p in self.named_parameters():
            if not p.requires_grad:
                continue
            layer = ids[name.removeprefix("backbone.")] if name.startswith("backbone.") else top
            decaying = decays(name, p)
            group = groups.setdefault(
                (layer, decaying),
                {"params": [], "lr": lr * decay ** (top - layer), "weight_decay": wd if decaying else 0.0, "layer": layer},
            )
            group["params"].append(p)
        return [groups[k] for k in sorted(groups)]

    def configure_optimizers(self) -> dict[str, Any]:
        opt = torch.optim.AdamW(self.parameter_groups(), lr=self.hparams.lr, betas=tuple(self.hparams.betas))
        total = self.hparams.total_steps
        if total is None:
            total = self.trainer.estimated_stepping_batches
            if not math.isfinite(total):
                raise ValueError(f"{type(self).__name__}: set total_steps (no trainer max_steps/max_epochs to infer it)")
        warmup, floor = self.hparams.warmup_steps, self.hparams.min_lr_ratio
        schedule = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: warmup_cosine(step, warmup, int(total), floor))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": schedule, "interval": "step"}}

    # ---- checkpoints --------------------------------------------------------------------------------------
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Record the encoder's constructor arguments and weight prefix for ``unisplat export``."""
        encoder = self.backbone.export_encoder()
        if encoder is None:
            return
        prefix = next(name for name, module in self.named_modules() if module is encoder)
        checkpoint[CHECKPOINT_KEY] = {"config": encoder_config(encoder), "prefix": f"{prefix}."}

    @classmethod
    def load_downstream(cls, checkpoint: str, map_location: str | torch.device = "cpu") -> "DownstreamTask":
        """Reload a downstream checkpoint written by ``unisplat fit`` (its weights; ``pretrained`` is not re-read)."""
        return cls.load_from_checkpoint(checkpoint, map_location=map_location, weights_only=True)


def layer_scales(groups: Sequence[Mapping[str, Any]], lr: float) -> dict[int, float]:
    """Each layer's learning rate as a fraction of ``lr`` (for inspection and tests)."""
    return {int(g["layer"]): g["lr"] / lr for g in groups}


__all__ = ["DownstreamTask", "FREEZE_PARTS", "FreezeKind", "layer_scales"]
