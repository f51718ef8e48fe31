"""Camera heads (paper eq. 3 and §3.4): camera tokens → the 9-d VGGT pose encoding, refined iteratively.

Each iteration embeds the current estimate (detached, as VGGT does), modulates the normalised camera
tokens with it (adaLN: shift, scale, gate), runs a small trunk of global attention over the views'
camera tokens and adds a predicted Δ to the estimate. The start is a plausible camera — identity pose
(t = 0, q = (0, 0, 0, 1) xyzw) with a ``init_fov_deg`` field of view — and the Δ layer starts small, so
the first estimates decode to finite, sensible cameras. Every iteration's estimate is returned.
"""

from __future__ import annotations

import math

import torch
from jaxtyping import Float
from torch import Tensor, nn

from unisplat.models.attention import Block, init_weights
from unisplat.composition import records_init
from unisplat.registry import HEADS

POSE_DIM = 9


def initial_pose_encoding(fov_deg: float = 60.0) -> Float[Tensor, "9"]:
    """Identity pose with equal horizontal and vertical FoV: [0, 0, 0, 0, 0, 0, 1, fov, fov]."""
    fov = math.radians(fov_deg)
    return torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, fov, fov])


def trunk_heads(dim: int) -> int:
    """Attention heads for a trunk of width ``dim``: 64-wide heads where possible, else the largest divisor ≤ 8."""
    if dim % 64 == 0:
        return dim // 64
    return next(h for h in range(8, 0, -1) if dim % h == 0)


@HEADS.register("camera")
@records_init
class CameraHead(nn.Module):
    """Iterative camera head on per-view camera tokens.

    Args:
        dim: camera-token width.
        trunk_depth: attention blocks (over the views' camera tokens) per iteration.
        num_heads: attention heads of the trunk; None = 64-wide heads where ``dim`` allows, else the largest
            divisor of ``dim`` up to 8.
        iterations: refinement iterations n (every one is returned; the last is the estimate).
        init_fov_deg: field of view of the starting estimate, degrees.
        delta_init_std: std of the Δ layer's initial weights (small: the first estimate stays near the start).
    """

    def __init__(
        self,
        dim: int,
        trunk_depth: int = 4,
        num_heads: int | None = None,
        iterations: int = 4,
        init_fov_deg: float = 60.0,
        delta_init_std: float = 1e-3,
    ) -> None:
        super().__init__()
        if iterations < 1:
            raise ValueError(f"CameraHead: iterations must be >= 1, got {iterations}")
        self.iterations = iterations
        num_heads = trunk_heads(dim) if num_heads is None else num_heads
        self.register_buffer("start", initial_pose_encoding(init_fov_deg), persistent=False)
        self.token_norm = nn.LayerNorm(dim, eps=1e-6)
        self.embed_pose = nn.Linear(POSE_DIM, dim)
        self.adaln = nn.Sequential(nn.SiLU(), nn.Linear(dim, 3 * dim))
        self.modulate_norm = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=False)
        self.trunk = nn.ModuleList(Block(dim, num_heads) for _ in range(trunk_depth))
        self.trunk_norm = nn.LayerNorm(dim, eps=1e-6)
        self.delta = nn.Sequential(nn.Linear(dim, dim // 2), nn.GELU(), nn.Linear(dim // 2, POSE_DIM))
        self.apply(init_weights)
        nn.init.normal_(self.delta[-1].weight, std=delta_init_std)
        nn.init.zeros_(self.delta[-1].bias)

    def forward(self, tokens: Float[Tensor, "b v c"]) -> list[Float[Tensor, "b v 9"]]:
        """Pose encodings of every iteration (float32), the last being the head's estimate."""
        if tokens.ndim != 3:
            raise ValueError(f"CameraHead: tokens must be [b, v, c], got {tuple(tokens.shape)}")
        x = self.token_norm(tokens)
        pred = self.start.to(device=tokens.device, dtype=torch.float32).expand(*tokens.shape[:2], POSE_DIM)
        out = []
        for _ in range(self.iterations):
            cond = self.embed_pose(pred.detach().to(x.dtype))
            shift, scale, gate = self.adaln(cond).chunk(3, dim=-1)
            h = x + gate * (self.modulate_norm(x) * (1 + scale) + shift)
            for block in self.trunk:
                h = block(h)
            pred = pred + self.delta(self.trunk_norm(h)).float()
            out.append(pred)
        return out


__all__ = ["CameraHead", "POSE_DIM", "initial_pose_encoding"]
