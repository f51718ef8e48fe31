"""Per-sample validity flags (``Batch.valid``: padded repeats under DDP are False) for the stateful metrics."""

from __future__ import annotations

import torch
from jaxtyping import Bool
from torch import Tensor


def expand_sample_mask(
    valid: Bool[Tensor, "..."] | None, lead_shape: torch.Size, device: torch.device, name: str
) -> Bool[Tensor, "..."]:
    """Broadcast per-sample flags over ``lead_shape`` (their shape must be a prefix of it, e.g. [b] for [b, v]).

    ``None`` means every sample counts.
    """
    if valid is None:
        return torch.ones(lead_shape, dtype=torch.bool, device=device)
    if valid.dtype != torch.bool:
        raise ValueError(f"{name}: valid must be a bool tensor, got {valid.dtype}")
    if tuple(valid.shape) != tuple(lead_shape[: valid.ndim]):
        raise ValueError(
            f"{name}: valid {tuple(valid.shape)} must be a prefix of the leading dims {tuple(lead_shape)}"
        )
    return valid.to(device).reshape(*valid.shape, *([1] * (len(lead_shape) - valid.ndim))).expand(lead_shape)
