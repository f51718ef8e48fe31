"""Open-vocabulary semantic segmentation (OVSS) fine-tuning: the semantic Gaussian head and the 1×1 expansion
to the teacher's width train against teacher features, or against the labels through the text encoder.

``unisplat fit --config configs/downstream/ovss_tiny.yaml --model.pretrained CKPT``; ``unisplat test`` scores
mIoU / Acc. / mAcc. of the text-prompted labels (cosine of the expanded semantic render with each class
prompt, :func:`~unisplat.metrics.ovss_predict`, the OVSS protocol's rule) on the source (context) views at
C_final and on the target views at their ground-truth poses.

Losses (:class:`OVSSLoss`):

- ``teacher``: L_sem = 1 − cos(S_expanded, F_vlm) (eq. 14) on every view that has teacher features;
- ``labels``: cross-entropy of the prompt logits cos(S_expanded, E_k) / T against the labels at H/2
  (nearest-sampled, label 0 ignored) — training with the text encoder's prompts as class weights.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal, Sequence

import torch
import torch.nn.functional as F
from jaxtyping import Float, Int
from torch import Tensor, nn

from unisplat.losses.semantic import semantic_distillation
from unisplat.metrics import OVSS_CLASSES, SegmentationMetric, ovss_predict, synced_state
from unisplat.tasks.downstream.base import FreezeKind
from unisplat.tasks.downstream.losses import DownstreamLoss
from unisplat.tasks.downstream.model_task import ModelBackbone, ModelPrediction, ModelTask
from unisplat.text import build_text_encoder
from unisplat.types import Batch

OVSSTarget = Literal["teacher", "labels"]


def prompt_cross_entropy(
    features: Float[Tensor, "b v c h2 w2"],
    text_embeddings: Float[Tensor, "k c"],
    labels: Int[Tensor, "b v h w"],
    temperature: float,
) -> Float[Tensor, ""]:
    """Cross-entropy of cos(features, prompts) / T against ``labels`` sampled at the feature grid (0 ignored)."""
    b, v, c, h2, w2 = features.shape
    feats = F.normalize(features.float().reshape(b * v, c, h2, w2), dim=1)
    logits = torch.einsum("nchw,kc->nkhw", feats, F.normalize(text_embeddings.float(), dim=1)) / temperature
    target = F.interpolate(labels.reshape(b * v, 1, *labels.shape[-2:]).float(), size=(h2, w2), mode="nearest")
    target = target[:, 0].long() - 1  # class k -> channel k - 1; label 0 -> -1 (ignored)
    if not bool((target >= 0).any()):
        return logits.sum() * 0
    return F.cross_entropy(logits, target, ignore_index=-1)


class OVSSLoss(DownstreamLoss):
    """The semantic loss of the OVSS task.

    Args:
        target: ``teacher`` (cosine distance to the shards' teacher features, eq. 14) or ``labels``
            (cross-entropy of the text-prompt logits against the class labels).
        temperature: softmax temperature of the prompt logits (``labels``).
        lambda_target: weight of the target views (rendered at ground-truth poses) next to the context views.
    """

    def __init__(self, target: OVSSTarget = "teacher", temperature: float = 0.07, lambda_target: float = 1.0) -> None:
        super().__init__()
        if target not in ("teacher", "labels") or temperature <= 0 or lambda_target < 0:
            raise ValueError(
                f"OVSSLoss: need target 'teacher' or 'labels', temperature > 0, lambda_target >= 0; got "
                f"{target!r}, {temperature}, {lambda_target}"
            )
        self.target, self.temperature, self.lambda_target = target, float(temperature), float(lambda_target)
        self.text_embeddings: Tensor | None = None  # the task's prompts, handed over before each call

    def _view_loss(self, features: Tensor, views: Batch, which: str) -> Tensor:
        if self.target == "teacher":
            sem = None if views.teacher is None else views.teacher.sem
            if sem is None:
                raise ValueError(
                    f"OVSSLoss: target='teacher' needs teacher features (batch.teacher.sem) on the {which} views; "
                    "teach the shards (unisplat data teach) or use target='labels'"
                )
            return semantic_distillation(features, sem)[0]
        if views.labels is None:
            raise ValueError(f"OVSSLoss: target='labels' needs class labels on the {which} views (a 'label' field)")
        if self.text_embeddings is None:
            raise ValueError("OVSSLoss: target='labels' needs the task's prompt embeddings (use it inside OVSSTask)")
        return prompt_cross_entropy(features, self.text_embeddings, views.labels, self.temperature)

    def forward(self, prediction: ModelPrediction, batch: Batch) -> tuple[Tensor, dict[str, Tensor]]:
        logs = {"loss/sem_context": self._view_loss(prediction.output.sem_expanded, batch.context(), "context")}
        total = logs["loss/sem_context"]
        if prediction.target is not None and self.lambda_target > 0:
            logs["loss/sem_target"] = self._view_loss(prediction.target.features["sem_expanded"], batch.target(), "target")
            total = total + self.lambda_target * logs["loss/sem_target"]
        logs["loss/total"] = total
        return total, logs


class OVSSTask(ModelTask):
    """Fine-tune the semantic head for text-prompted segmentation.

    Args:
        backbone: the whole network with the heads that train (``ModelBackbone``; ``gaussian_sem`` and
            ``sem_expand``).
        loss: :class:`OVSSLoss`.
        text_encoder: ``TEXT_ENCODERS`` name for the class prompts (the teacher features' text encoder).
        classes: class names = prompts; label k >= 1 is ``classes[k - 1]`` (LSM's eight by default).
        pretrained, freeze, lr, layer_decay, weight_decay, betas, warmup_steps, total_steps, min_lr_ratio,
            results_dir, print_results: as :class:`~unisplat.tasks.downstream.base.DownstreamTask`.
    """

    task_name = "ovss"
    target_channels = ("sem_expanded",)

    def __init__(
        self,
        backbone: ModelBackbone,
        loss: OVSSLoss,
        text_encoder: str = "builtin",
        classes: Sequence[str] | None = None,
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
        self.__dict__["classes"] = tuple(classes) if classes is not None else OVSS_CLASSES
        super().__init__(
            backbone, loss, pretrained=pretrained, freeze=freeze, lr=lr, layer_decay=layer_decay,
            weight_decay=weight_decay, betas=betas, warmup_steps=warmup_steps, total_steps=total_steps,
            min_lr_ratio=min_lr_ratio, results_dir=results_dir, print_results=print_results,
        )  # fmt: skip
        self.register_buffer("text_embeddings", None, persistent=False)  # the prompts, embedded in setup()

    def setup(self, stage: str) -> None:
        """Embed the class prompts (once), then as the base (load ``pretrained`` when fitting starts)."""
        self.prompt_embeddings()
        super().setup(stage)

    def prompt_embeddings(self) -> Tensor:
        """The class prompts through ``text_encoder`` ``[K, C]``, checked against the model's semantic width."""
        if self.text_embeddings is None:
            name = self.hparams.text_encoder
            embeddings = build_text_encoder(name).encode(list(self.classes)).float()
            width = self.model.sem_expand.out_channels
            if embeddings.shape[-1] != width:
                raise ValueError(
                    f"OVSSTask: text_encoder={name!r} gives {embeddings.shape[-1]}-d prompts but the model expands "
                    f"semantics to {width} dims (teacher_sem_dim); use the teacher's text encoder"
                )
            self.text_embeddings = embeddings.to(self.model.sem_expand.weight.device)
        return self.text_embeddings

    def forward(self, batch: Batch) -> ModelPrediction:
        if isinstance(self.loss, OVSSLoss):
            self.loss.text_embeddings = self.prompt_embeddings()  # the loss's class weights are the prompts
        return super().forward(batch)

    def make_metrics(self) -> nn.ModuleDict:
        k = len(self.classes)
        return nn.ModuleDict({"source": SegmentationMetric(k), "target": SegmentationMetric(k)})

    def labels(self, features: Tensor, hw: tuple[int, int]) -> Tensor:
        """Class ids 1..K of expanded semantic features (the OVSS protocol's cosine rule)."""
        return ovss_predict(features, self.prompt_embeddings(), hw)

    def update_metrics(self, metrics: nn.ModuleDict, prediction: ModelPrediction, batch: Batch) -> None:
        valid, _ = self.valid_and_tags(batch)
        context = batch.context()
        if context.labels is None:
            raise ValueError("OVSSTask: the evaluation batch has no labels (the shards need a 'label' field)")
        metrics["source"].update(self.labels(prediction.output.sem_expanded, context.labels.shape[-2:]), context.labels, valid)
        target = batch.target()
        if prediction.target is not None and target.labels is not None:
            pred = self.labels(prediction.target.features["sem_expanded"], target.labels.shape[-2:])
            metrics["target"].update(pred, target.labels, valid)

    def scores(self, metrics: nn.ModuleDict) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for view in ("source", "target"):
            metric = metrics[view]
            pixels = int(synced_state(metric, "confusion").sum())  # every rank's: all compute, or none does
            values = {k: float(v) for k, v in metric.compute().items()} if pixels else {"miou": None, "acc": None, "macc": None}
            out[view] = {"ovss": {**values, "pixels": pixels}}
        return out

    def table_rows(self, scores: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
        return {"UniSplat, OVSS fine-tuned": {"source": {"ovss": scores["source"]["ovss"]}, "target": {"ovss": scores["target"]["ovss"]}}}

    def extra_notes(self, results: Mapping[str, Any]) -> list[str]:
        s, t = results["source"]["ovss"], results["target"]["ovss"]
        fmt = lambda v: "–" if v is None else f"{v:.4f}"  # noqa: E731
        return [
            f"OVSS: prompts {list(self.classes)} through text encoder {self.hparams.get('text_encoder', 'builtin')!r}; "
            f"cosine logits at H/2 upsampled bilinearly; label 0 ignored; fractions. mAcc: source {fmt(s['macc'])} "
            f"({s['pixels']} px), target {fmt(t['macc'])} ({t['pixels']} px, rendered at ground-truth poses)."
        ]


__all__ = ["OVSSLoss", "OVSSTask", "prompt_cross_entropy"]
