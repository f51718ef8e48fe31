"""Downstream losses, each ``(prediction, batch) -> (scalar, logs)`` over the batch's (context) views.

- Depth: the scale-invariant log loss of Eigen et al. (2014, eq. 4) per image,
  L_si = mean(g²) − λ·mean(g)² with g = log d̂ − log d over the valid pixels (λ = 0.5 as Eigen's training; λ = 1
  is fully scale-invariant), plus the multi-scale gradient-matching term of MegaDepth (Li & Snavely, 2018,
  eq. 4) on the same log-difference, L_grad = mean over scales s of mean(|∇_x g_s| + |∇_y g_s|) where both
  pixels of a difference are valid (g_s: g subsampled by 2^s). Means over pixels, then over images.
- Segmentation: cross-entropy over class ids k ≥ 1 (channel k − 1); label 0 is ignored.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float, Int
from torch import Tensor, nn

from unisplat.types import Batch


class DownstreamLoss(nn.Module):
    """Base of the downstream losses: ``forward(prediction, batch) -> (scalar, logs)``; logs are named
    ``loss/<term>`` and include ``loss/total``."""


def _valid_depth(gt: Tensor) -> Tensor:
    return (gt > 0) & gt.isfinite()


def scale_invariant_log_loss(
    pred: Float[Tensor, "*b h w"], gt: Float[Tensor, "*b h w"], valid: Bool[Tensor, "*b h w"], lam: float = 0.5
) -> Float[Tensor, ""]:
    """Eigen's L_si per image, averaged over the images that have valid pixels (0 when none has)."""
    g = torch.where(valid, torch.log(pred.clamp_min(1e-8)) - torch.log(torch.where(valid, gt, 1.0)), 0.0)
    g, m = g.flatten(-2), valid.flatten(-2).to(g.dtype)
    n = m.sum(-1)
    mean_g = g.sum(-1) / n.clamp_min(1)
    per_image = g.square().sum(-1) / n.clamp_min(1) - lam * mean_g.square()
    keep = n > 0
    return per_image[keep].mean() if bool(keep.any()) else pred.sum() * 0


def gradient_matching_loss(
    pred: Float[Tensor, "*b h w"], gt: Float[Tensor, "*b h w"], valid: Bool[Tensor, "*b h w"], scales: int = 4
) -> Float[Tensor, ""]:
    """MegaDepth's multi-scale gradient term on g = log d̂ − log d (mean over scales of the mean |∇g|)."""
    g = torch.where(valid, torch.log(pred.clamp_min(1e-8)) - torch.log(torch.where(valid, gt, 1.0)), 0.0)
    terms = []
    for s in range(scales):
        step = 2**s
        gs, ms = g[..., ::step, ::step], valid[..., ::step, ::step]
        if gs.shape[-1] < 2 and gs.shape[-2] < 2:
            break
        dx = (gs[..., :, 1:] - gs[..., :, :-1]).abs()
        mx = ms[..., :, 1:] & ms[..., :, :-1]
        dy = (gs[..., 1:, :] - gs[..., :-1, :]).abs()
        my = ms[..., 1:, :] & ms[..., :-1, :]
        count = mx.sum() + my.sum()
        if count > 0:
            terms.append(((dx * mx).sum() + (dy * my).sum()) / count)
    return torch.stack(terms).mean() if terms else pred.sum() * 0


class DepthLoss(DownstreamLoss):
    """λ_si·L_si + λ_grad·L_grad against ``batch.depth`` (0 = invalid).

    Args:
        variance_focus: λ of L_si (0.5 as Eigen et al.; 1 = fully scale-invariant, 0 = plain log-MSE).
        lambda_si: weight of the scale-invariant log term.
        lambda_grad: weight of the gradient-matching term (0 = off).
        grad_scales: scales of the gradient term (each halves the resolution).
    """

    def __init__(
        self, variance_focus: float = 0.5, lambda_si: float = 1.0, lambda_grad: float = 0.5, grad_scales: int = 4
    ) -> None:
        super().__init__()
        if not 0.0 <= variance_focus <= 1.0 or lambda_si < 0 or lambda_grad < 0 or grad_scales < 1:
            raise ValueError(
                f"DepthLoss: need variance_focus in [0, 1], lambda_si, lambda_grad >= 0 and grad_scales >= 1; got "
                f"{variance_focus}, {lambda_si}, {lambda_grad}, {grad_scales}"
            )
        self.variance_focus, self.lambda_si, self.lambda_grad = variance_focus, lambda_si, lambda_grad
        self.grad_scales = grad_scales

    def forward(self, pred: Float[Tensor, "b v h w"], batch: Batch) -> tuple[Tensor, dict[str, Tensor]]:
        if batch.depth is None:
            raise ValueError("DepthLoss: the batch has no depth (the shards need a 'depth' field)")
        gt = batch.depth.to(pred.dtype)
        if gt.shape != pred.shape:
            raise ValueError(f"DepthLoss: prediction {tuple(pred.shape)} and batch.depth {tuple(gt.shape)} differ")
        valid = _valid_depth(gt)
        si = scale_invariant_log_loss(pred, gt, valid, self.variance_focus)
        logs = {"loss/silog": si.detach()}
        loss = self.lambda_si * si
        if self.lambda_grad > 0:
            grad = gradient_matching_loss(pred, gt, valid, self.grad_scales)
            logs["loss/grad"] = grad.detach()
            loss = loss + self.lambda_grad * grad
        logs["loss/total"] = loss.detach()
        return loss, logs


class SegmentationLoss(DownstreamLoss):
    """Cross-entropy of class logits against ``batch.labels`` (k ≥ 1 is channel k − 1; 0 is ignored).

    Args:
        label_smoothing: cross-entropy label smoothing.
    """

    def __init__(self, label_smoothing: float = 0.0) -> None:
        super().__init__()
        self.label_smoothing = label_smoothing

    def forward(self, logits: Float[Tensor, "b v k h w"], batch: Batch) -> tuple[Tensor, dict[str, Tensor]]:
        labels: Int[Tensor, "b v h w"] | None = batch.labels
        if labels is None:
            raise ValueError("SegmentationLoss: the batch has no labels (the shards need a 'label' field)")
        if labels.shape != logits.shape[:2] + logits.shape[3:]:
            raise ValueError(f"SegmentationLoss: logits {tuple(logits.shape)} do not match labels {tuple(labels.shape)}")
        k = logits.shape[2]
        if labels.numel() and int(labels.max()) > k:
            raise ValueError(f"SegmentationLoss: label {int(labels.max())} > the head's {k} classes")
        target = labels.long() - 1  # 0 (ignore) -> -1
        if not bool((target >= 0).any()):
            loss = logits.sum() * 0
        else:
            loss = F.cross_entropy(
                logits.flatten(0, 1), target.flatten(0, 1), ignore_index=-1, label_smoothing=self.label_smoothing
            )
        return loss, {"loss/ce": loss.detach(), "loss/total": loss.detach()}


__all__ = ["DepthLoss", "DownstreamLoss", "SegmentationLoss", "gradient_matching_loss", "scale_invariant_log_loss"]
