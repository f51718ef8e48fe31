"""Semantic distillation loss L_sem = 1 − cos(S_expanded, F_vlm) (eq. 14, DESIGN §5.8)."""

from __future__ import annotations

import torch
from jaxtyping import Bool, Float
from torch import Tensor

from unisplat.losses.reduction import masked_mean

ZERO_NORM_EPS = 1e-6  # teacher features with a smaller L2 norm carry no label and are masked


COSINE_EPS = 1e-8  # each norm is clamped at this (as ``F.cosine_similarity``)


def cosine_distance(a: Float[Tensor, "*batch c h w"], b: Float[Tensor, "*batch c h w"]) -> Float[Tensor, "*batch h w"]:
    """1 − cos over the channel axis (−3): 1 − a·b / (max(‖a‖, ε)·max(‖b‖, ε)), ``F.cosine_similarity``'s value.

    Three channel sums and per-pixel scalars: ``F.cosine_similarity`` divides both full inputs by their norms
    first, which makes forward + backward ~2.5× slower on the [b, pairs, 64, h, w] semantic renders (CPU).
    """
    dot = (a * b).sum(-3)
    inv_a = (a * a).sum(-3).clamp_min(COSINE_EPS**2).rsqrt()
    inv_b = (b * b).sum(-3).clamp_min(COSINE_EPS**2).rsqrt()
    return 1.0 - dot * inv_a * inv_b


def semantic_distillation(
    rendered: Float[Tensor, "b v c h w"], teacher: Float[Tensor, "b v c h w"]
) -> tuple[Float[Tensor, ""], Bool[Tensor, "b v h w"]]:
    """Mean 1 − cos over pixels whose teacher feature has non-zero norm; returns (loss, valid mask)."""
    if rendered.shape != teacher.shape or rendered.ndim != 5:
        raise ValueError(
            "semantic_distillation: the expanded semantic render and the teacher features must both be "
            f"[b, v, c, h/2, w/2] with equal shapes, got {tuple(rendered.shape)} and {tuple(teacher.shape)}"
        )
    teacher = teacher.to(rendered.dtype)
    valid = teacher.norm(dim=2) > ZERO_NORM_EPS  # [b, v, h, w]
    with torch.autocast(device_type=rendered.device.type, enabled=False):
        dist = cosine_distance(rendered.float(), teacher.float())
    return masked_mean(dist, valid), valid
