"""Rotations as pure torch functions."""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor


def so3_exp(omega: Float[Tensor, "... 3"]) -> Float[Tensor, "... 3 3"]:
    """Rotation matrices exp([ω]×) (matrix exponential: exact, smooth gradients at ω = 0)."""
    zero = torch.zeros_like(omega[..., 0])
    skew = torch.stack(
        [zero, -omega[..., 2], omega[..., 1], omega[..., 2], zero, -omega[..., 0], -omega[..., 1], omega[..., 0], zero],
        dim=-1,
    ).reshape(*omega.shape, 3)
    return torch.linalg.matrix_exp(skew)


__all__ = ["so3_exp"]
