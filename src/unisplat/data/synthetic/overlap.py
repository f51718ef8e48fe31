"""Context overlap of a clip (DESIGN §4.1) and its NoPoSplat-style tag.

overlap = mean over context views i of the fraction of view i's valid pixels that are visible in at
least one other context view j: the unprojected point lands inside view j, in front of it, and its
z in view j agrees with view j's depth at that (nearest) pixel within 5 %.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

from unisplat.geometry.camera import project, unproject

DEPTH_TOLERANCE = 0.05


def visible_mask(
    depth_i: Float[Tensor, "h w"], depth_j: Float[Tensor, "h w"], K_i, K_j, w2c_i, w2c_j, tol: float = DEPTH_TOLERANCE
) -> Float[Tensor, "h w"]:
    """Boolean map of view i's pixels visible in view j by the depth test (False where depth_i is 0)."""
    h, w = depth_j.shape
    world = unproject(depth_i, K_i, w2c_i).reshape(-1, 3)
    uv, z = project(world, K_j, w2c_j)
    col, row = torch.floor(uv[:, 0]).long(), torch.floor(uv[:, 1]).long()
    inside = (z > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    d_j = depth_j[row.clamp(0, h - 1), col.clamp(0, w - 1)]
    agree = (z - d_j).abs() <= tol * d_j
    valid = (depth_i.reshape(-1) > 0) & (d_j > 0)
    return (inside & agree & valid).reshape(depth_i.shape)


def context_overlap(
    depth: Float[Tensor, "v h w"], Ks: Float[Tensor, "v 3 3"], viewmats: Float[Tensor, "v 4 4"], context: list[int]
) -> float:
    """Mean fraction of each context view's valid pixels seen by another context view (5 % depth test)."""
    if len(context) < 2:
        raise ValueError(f"context_overlap: needs at least two context views, got {context}")
    fractions = []
    for i in context:
        seen = torch.zeros_like(depth[i], dtype=torch.bool)
        for j in context:
            if j != i:
                seen |= visible_mask(depth[i], depth[j], Ks[i], Ks[j], viewmats[i], viewmats[j])
        n_valid = (depth[i] > 0).sum().clamp_min(1)
        fractions.append(float(seen.sum()) / float(n_valid))
    return sum(fractions) / len(fractions)


def context_views(views: int, n_context: int = 2) -> tuple[list[int], list[int]]:
    """Context ids evenly spread over the clip (its two ends for two) and the remaining target ids."""
    if not 2 <= n_context <= views:
        raise ValueError(f"context_views: need 2 <= n_context <= views, got n_context={n_context}, views={views}")
    context = sorted({round(i * (views - 1) / (n_context - 1)) for i in range(n_context)})
    return context, [i for i in range(views) if i not in context]
