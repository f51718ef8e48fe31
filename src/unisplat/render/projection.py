"""EWA projection of 3-D Gaussians to image-space conics, with gsplat 1.5.3's rules.

Σ = R diag(s)² Rᵀ; Σ_cam = W Σ Wᵀ; Σ2d = J Σ_cam Jᵀ with the Jacobian's x/z, y/z clamped to the image
bounds ± 0.3·tan(fov/2); Σ2d += eps2d·I; radius = ceil(3.33·sqrt(diag Σ2d)) per axis. A Gaussian is
culled (radius 0) when z < near or z > far, det Σ2d ≤ 0, or its box lies outside the image.
Culled entries keep finite values and receive zero gradients.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from jaxtyping import Float, Int
from torch import Tensor

RADIUS_SIGMAS = 3.33


@dataclass
class Projection:
    """Per-camera 2-D footprints; ``conics`` are (a, b, c) of the inverse dilated covariance."""

    means2d: Float[Tensor, "... c n 2"]
    conics: Float[Tensor, "... c n 3"]
    depths: Float[Tensor, "... c n"]
    radii: Int[Tensor, "... c n 2"]
    compensations: Float[Tensor, "... c n"]


def quat_to_rotmat(quats: Float[Tensor, "... 4"]) -> Float[Tensor, "... 3 3"]:
    """Rotation matrices of wxyz quaternions (normalised first; a zero quaternion gives the identity)."""
    w, x, y, z = F.normalize(quats, p=2, dim=-1).unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )  # fmt: skip
    return torch.stack(rows, dim=-1).unflatten(-1, (3, 3))


def _matmul3(a: Tensor, b: Tensor) -> Tensor:
    """Broadcast product of small matrices as one multiply-sum (faster than batched GEMM for 3×3)."""
    return (a.unsqueeze(-1) * b.unsqueeze(-3)).sum(-2)


def _safe_sqrt(x: Tensor) -> Tensor:
    """sqrt that is 0 with zero gradient for x ≤ 0."""
    positive = x > 0
    return torch.where(positive, torch.sqrt(torch.where(positive, x, torch.ones_like(x))), torch.zeros_like(x))


def project_gaussians(
    means: Float[Tensor, "... n 3"],
    quats: Float[Tensor, "... n 4"],
    scales: Float[Tensor, "... n 3"],
    viewmats: Float[Tensor, "... c 4 4"],
    Ks: Float[Tensor, "... c 3 3"],
    width: int,
    height: int,
    near_plane: float,
    far_plane: float,
    eps2d: float,
) -> Projection:
    """Project Gaussians into every camera of the same batch element (EWA splatting, gsplat 1.5.3)."""
    rot = quat_to_rotmat(quats)  # [..., N, 3, 3]
    m = rot * scales.unsqueeze(-2)  # R diag(s): Σ = m mᵀ
    w_rot = viewmats[..., :3, :3].unsqueeze(-3)  # [..., C, 1, 3, 3]
    w_t = viewmats[..., :3, 3].unsqueeze(-2)  # [..., C, 1, 3]
    means_c = (w_rot * means.unsqueeze(-3).unsqueeze(-2)).sum(-1) + w_t  # [..., C, N, 3]
    wm = _matmul3(w_rot, m.unsqueeze(-4))  # [..., C, N, 3, 3]: W R diag(s)

    x, y, z = means_c.unbind(-1)
    in_depth = (z >= near_plane) & (z <= far_plane)
    z = torch.where(in_depth, z, torch.ones_like(z))  # culled: finite stand-in, no gradient
    fx, fy = Ks[..., 0, 0, None], Ks[..., 1, 1, None]  # [..., C, 1]
    cx, cy = Ks[..., 0, 2, None], Ks[..., 1, 2, None]
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    tx = z * torch.minimum(torch.maximum(x / z, -(cx / fx + 0.3 * tan_x)), (width - cx) / fx + 0.3 * tan_x)
    ty = z * torch.minimum(torch.maximum(y / z, -(cy / fy + 0.3 * tan_y)), (height - cy) / fy + 0.3 * tan_y)
    rz = 1.0 / z
    # rows of J·W·R·diag(s); Σ2d = A Aᵀ
    a0 = (fx * rz).unsqueeze(-1) * wm[..., 0, :] - (fx * tx * rz * rz).unsqueeze(-1) * wm[..., 2, :]
    a1 = (fy * rz).unsqueeze(-1) * wm[..., 1, :] - (fy * ty * rz * rz).unsqueeze(-1) * wm[..., 2, :]
    c00, c01, c11 = (a0 * a0).sum(-1), (a0 * a1).sum(-1), (a1 * a1).sum(-1)
    means2d = torch.stack([fx * x * rz + cx, fy * y * rz + cy], dim=-1)

    det_orig = c00 * c11 - c01 * c01
    c00, c11 = c00 + eps2d, c11 + eps2d
    det = c00 * c11 - c01 * c01
    valid = in_depth & (det > 0)
    det = torch.where(valid, det, torch.ones_like(det))
    compensations = _safe_sqrt(det_orig / det)
    conics = torch.stack([c11 / det, -c01 / det, c00 / det], dim=-1)

    with torch.no_grad():
        radius = torch.ceil(RADIUS_SIGMAS * torch.sqrt(torch.stack([c00, c11], dim=-1).clamp_min(0)))
        radius = radius.clamp_max(2.0**30)
        mx, my = means2d.unbind(-1)
        rx, ry = radius.unbind(-1)
        inside = (mx + rx > 0) & (mx - rx < width) & (my + ry > 0) & (my - ry < height)
        radii = torch.where((valid & inside).unsqueeze(-1), radius, torch.zeros_like(radius)).to(torch.int32)
    return Projection(means2d, conics, means_c[..., 2], radii, compensations)
