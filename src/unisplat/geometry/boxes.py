"""9-DoF boxes as EmbodiedScan defines them, as pure torch functions.

A box row is ``(x, y, z, x_size, y_size, z_size, α, β, γ)`` — centre, full extents along the box's own
axes, and Euler angles in the ``ZXY`` convention: the box-to-world rotation is R = R_z(α)·R_x(β)·R_y(γ)
(pytorch3d's ``euler_angles_to_matrix(angles, "ZXY")``, which EmbodiedScan's ``EulerInstance3DBoxes``
uses). Columns after the ninth (e.g. a class id) ride along unchanged through every transform.

Boxes and occupancy stay in the dataset's gravity-aligned world frame; the model works in the first
context view's camera frame. ``Batch.world_from_model`` relates the two and :func:`boxes_to_model` /
:func:`boxes_to_world` carry boxes across.
"""

from __future__ import annotations

import torch
from jaxtyping import Bool, Float
from torch import Tensor

from unisplat.geometry.camera import closed_form_inverse_se3, transform_points

BOX_DIM = 9
# Unit-cube corners in EmbodiedScan's order: (x0y0z0, x0y0z1, x0y1z1, x0y1z0, x1y0z0, x1y0z1, x1y1z1, x1y1z0).
_CORNER_SIGNS = ((0, 0, 0), (0, 0, 1), (0, 1, 1), (0, 1, 0), (1, 0, 0), (1, 0, 1), (1, 1, 1), (1, 1, 0))


def _axis_rotation(axis: str, angle: Float[Tensor, "..."]) -> Float[Tensor, "... 3 3"]:
    """Right-handed rotation by ``angle`` about one coordinate axis."""
    c, s = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(angle), torch.zeros_like(angle)
    rows = {
        "X": ((one, zero, zero), (zero, c, -s), (zero, s, c)),
        "Y": ((c, zero, s), (zero, one, zero), (-s, zero, c)),
        "Z": ((c, -s, zero), (s, c, zero), (zero, zero, one)),
    }[axis]
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def euler_zxy_to_matrix(angles: Float[Tensor, "... 3"]) -> Float[Tensor, "... 3 3"]:
    """R = R_z(α)·R_x(β)·R_y(γ) for angles (α, β, γ)."""
    return _axis_rotation("Z", angles[..., 0]) @ _axis_rotation("X", angles[..., 1]) @ _axis_rotation("Y", angles[..., 2])


def matrix_to_euler_zxy(R: Float[Tensor, "... 3 3"], eps: float = 1e-6) -> Float[Tensor, "... 3"]:
    """Angles (α, β, γ) with β ∈ [−π/2, π/2] such that :func:`euler_zxy_to_matrix` gives ``R`` back.

    From R = R_z R_x R_y: R[2,1] = sin β, R[0,1] = −sin α cos β, R[1,1] = cos α cos β, R[2,0] = −cos β sin γ,
    R[2,2] = cos β cos γ. At gimbal lock (cos β ≈ 0) only α ± γ is defined: γ = 0 and α = atan2(R[1,0], R[0,0]).
    """
    beta = torch.asin(R[..., 2, 1].clamp(-1.0, 1.0))
    locked = torch.sqrt(R[..., 0, 1] ** 2 + R[..., 1, 1] ** 2) < eps
    alpha = torch.where(locked, torch.atan2(R[..., 1, 0], R[..., 0, 0]), torch.atan2(-R[..., 0, 1], R[..., 1, 1]))
    gamma = torch.where(locked, torch.zeros_like(beta), torch.atan2(-R[..., 2, 0], R[..., 2, 2]))
    return torch.stack([alpha, beta, gamma], dim=-1)


def _check_boxes(boxes: Tensor, name: str = "boxes") -> None:
    if boxes.ndim < 1 or boxes.shape[-1] < BOX_DIM:
        raise ValueError(f"{name}: expected [..., >= {BOX_DIM}] (centre, size, euler ZXY[, extra]), got {tuple(boxes.shape)}")


def box_rotation(boxes: Float[Tensor, "... 9"]) -> Float[Tensor, "... 3 3"]:
    """Box-to-world rotation of each box (columns = the box's x, y, z axes in the world)."""
    _check_boxes(boxes)
    return euler_zxy_to_matrix(boxes[..., 6:9])


def box_corners(boxes: Float[Tensor, "... m 9"]) -> Float[Tensor, "... m 8 3"]:
    """The 8 corners of each box, in EmbodiedScan's corner order (see ``_CORNER_SIGNS``)."""
    _check_boxes(boxes)
    unit = torch.tensor(_CORNER_SIGNS, dtype=boxes.dtype, device=boxes.device) - 0.5  # [8, 3]
    local = unit * boxes[..., None, 3:6]  # [..., m, 8, 3]
    return local @ box_rotation(boxes).transpose(-1, -2) + boxes[..., None, :3]


def points_in_boxes(
    points: Float[Tensor, "p 3"], boxes: Float[Tensor, "m 9"], margin: float = 0.0
) -> Bool[Tensor, "p m"]:
    """Whether each point lies inside each box grown by ``margin`` (metres) on every side."""
    _check_boxes(boxes)
    R = box_rotation(boxes)  # [m, 3, 3]
    local = torch.einsum("mji,pmj->pmi", R, points[:, None, :] - boxes[None, :, :3])  # Rᵀ (p − c), [p, m, 3]
    return (local.abs() <= boxes[None, :, 3:6] / 2 + margin).all(dim=-1)


def _check_rigid(T: Tensor, name: str, tol: float = 1e-4) -> None:
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"{name}: expected a [..., 4, 4] transform, got {tuple(T.shape)}")
    R = T[..., :3, :3].double()
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    err = (R.transpose(-1, -2) @ R - eye).abs().amax() if R.numel() else R.new_zeros(())
    det = torch.linalg.det(R) if R.numel() else R.new_ones(1)
    if err > tol or (det < 0).any():
        raise ValueError(
            f"{name}: expected a rigid transform (orthonormal rotation, det +1) so that box sizes are kept, "
            f"got |RᵀR − I| = {float(err):.2e}, det {det.flatten()[:4].tolist()}"
        )


def transform_boxes(boxes: Float[Tensor, "... m c"], T: Float[Tensor, "... 4 4"]) -> Float[Tensor, "... m c"]:
    """Boxes moved by the rigid transform ``T`` (centre mapped, rotation composed, sizes kept, extra columns kept)."""
    _check_boxes(boxes)
    _check_rigid(T, "transform_boxes: T")
    T = T.to(boxes.dtype)
    centres = transform_points(T, boxes[..., :3])
    R = T[..., None, :3, :3] @ box_rotation(boxes)
    return torch.cat([centres, boxes[..., 3:6], matrix_to_euler_zxy(R), boxes[..., 9:]], dim=-1)


def boxes_to_model(
    boxes: Float[Tensor, "... m c"], world_from_model: Float[Tensor, "... 4 4"]
) -> Float[Tensor, "... m c"]:
    """Dataset-frame boxes expressed in the model frame (the first context camera's)."""
    return transform_boxes(boxes, closed_form_inverse_se3(world_from_model.to(boxes.dtype)))


def boxes_to_world(
    boxes: Float[Tensor, "... m c"], world_from_model: Float[Tensor, "... 4 4"]
) -> Float[Tensor, "... m c"]:
    """Model-frame boxes (e.g. predictions) expressed in the dataset's gravity-aligned frame."""
    return transform_boxes(boxes, world_from_model)


__all__ = [
    "BOX_DIM",
    "box_corners",
    "box_rotation",
    "boxes_to_model",
    "boxes_to_world",
    "euler_zxy_to_matrix",
    "matrix_to_euler_zxy",
    "points_in_boxes",
    "transform_boxes",
]
