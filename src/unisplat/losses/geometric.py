"""Geometric prior loss L_geo = λ_pose·L_pose + λ_point·L_point (eq. 14–16, DESIGN §5.8)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from torch import Tensor

from unisplat.losses.reduction import masked_mean


def iterative_pose_loss(
    iterations: Sequence[Float[Tensor, "b v 9"]],
    target: Float[Tensor, "b v 9"],
    gamma: float = 0.6,
    delta: float = 1.0,
) -> Float[Tensor, ""]:
    """L_pose of one iterative camera head: (1/n) Σ_i γ^(n−i−1) · mean Huber_δ(C_i − C̃) (eq. 14).

    The Huber term is averaged over the 9 encoding entries, views and batch; the iteration weights follow
    VGGT's camera loss (the last iteration weighs 1), normalised by the iteration count n as VGGT does.
    """
    if len(iterations) == 0:
        raise ValueError("iterative_pose_loss: needs at least one camera-head iteration, got none")
    n = len(iterations)
    total = target.new_zeros(())
    for i, pred in enumerate(iterations):
        if pred.shape != target.shape or pred.shape[-1] != 9:
            raise ValueError(
                f"iterative_pose_loss: iteration {i} is {tuple(pred.shape)}, the teacher pose_enc "
                f"{tuple(target.shape)}; both must be [b, v, 9]"
            )
        huber = F.huber_loss(pred.float(), target.float(), delta=delta, reduction="mean")
        total = total + gamma ** (n - i - 1) * huber
    return total / n


def normalised_confidence(
    conf: Float[Tensor, "b v h w"], valid: Bool[Tensor, "b v h w"]
) -> Float[Tensor, "b v h w"]:
    """Teacher confidence Ũ divided by its mean over each view's valid pixels (mean 1 per view)."""
    mask = valid.to(conf.dtype)
    mean = (conf * mask).sum(dim=(-2, -1), keepdim=True) / mask.sum(dim=(-2, -1), keepdim=True).clamp_min(1.0)
    return conf / mean.clamp_min(1e-12) * mask


def point_loss(
    points: Float[Tensor, "b v h w 3"],
    conf: Float[Tensor, "b v h w"],
    teacher_points: Float[Tensor, "b v h w 3"],
    teacher_conf: Float[Tensor, "b v h w"],
) -> Float[Tensor, ""]:
    """L_point = mean(Ũ·‖P̃ − P‖₁) + mean|log U − log max(C̃, 1)| over valid pixels (eq. 15, DESIGN §5.8).

    C̃ is the teacher's raw confidence and Ũ = C̃ / mean(C̃) per view (mean 1) weighs only the distance term.
    The predicted U = 1 + eˣ ≥ 1 regresses C̃ in log space: VGGT's raw confidence is itself ≥ 1 and
    heavy-tailed, so the log keeps the far tail from dominating, and targets below 1 (teachers on another
    scale) are clamped to 1, so the minimum of the term is always reachable. Valid pixels have finite
    teacher points and positive teacher confidence.
    """
    if points.shape != teacher_points.shape or points.shape[-1] != 3 or points.ndim != 5:
        raise ValueError(
            f"point_loss: points {tuple(points.shape)} and teacher points {tuple(teacher_points.shape)} "
            "must both be [b, v, h, w, 3]"
        )
    if conf.shape != points.shape[:-1] or teacher_conf.shape != points.shape[:-1]:
        raise ValueError(
            f"point_loss: confidences must be {tuple(points.shape[:-1])}, got {tuple(conf.shape)} "
            f"(predicted) and {tuple(teacher_conf.shape)} (teacher)"
        )
    teacher_points, teacher_conf = teacher_points.float(), teacher_conf.float()
    valid = torch.isfinite(teacher_points).all(dim=-1) & torch.isfinite(teacher_conf) & (teacher_conf > 0)
    raw = torch.where(valid, teacher_conf, 1.0)
    u_tilde = normalised_confidence(torch.where(valid, teacher_conf, 0.0), valid)
    safe_points = torch.where(valid[..., None], teacher_points, 0.0)
    distance = (safe_points - points.float()).abs().sum(dim=-1)  # ‖P̃ − P‖₁, [b, v, h, w]
    log_error = (torch.log(conf.float().clamp_min(1e-6)) - torch.log(raw.clamp_min(1.0))).abs()
    return masked_mean(u_tilde * distance, valid) + masked_mean(log_error, valid)
