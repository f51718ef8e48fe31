"""Exact, vectorised ray casting of a box room and yaw-rotated boxes (analytic slab intersection).

All views × pixels × boxes are intersected at once. Ray directions have unit camera-z component
(``geometry.camera.camera_rays``), so the returned ray parameter ``t`` *is* the camera-z depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from jaxtyping import Float, Int
from torch import Tensor


@dataclass
class Boxes:
    """Yaw-rotated boxes: world centres, half extents in the box frame, and yaw about world z (any batch dims)."""

    centres: Float[Tensor, "... n 3"]
    half: Float[Tensor, "... n 3"]
    yaw: Float[Tensor, "... n"]

    def __post_init__(self) -> None:
        batch = self.yaw.shape
        if self.centres.shape != (*batch, 3) or self.half.shape != (*batch, 3):
            raise ValueError(
                f"Boxes: expected centres [..., 3], half [..., 3], yaw [...]; got {tuple(self.centres.shape)}, "
                f"{tuple(self.half.shape)}, {tuple(self.yaw.shape)}"
            )

    def to_local(self, vectors: Float[Tensor, "... n 3"]) -> Float[Tensor, "... n 3"]:
        """Rotate world vectors (one per box, or one broadcast over all: [..., 1, 3]) into each box's frame (Rᵀ v)."""
        c, s = torch.cos(self.yaw), torch.sin(self.yaw)
        x, y = vectors[..., 0], vectors[..., 1]
        x_local, y_local = c * x + s * y, -s * x + c * y
        return torch.stack([x_local, y_local, vectors[..., 2].expand_as(x_local)], dim=-1)

    def to_world(self, vectors: Float[Tensor, "... n 3"]) -> Float[Tensor, "... n 3"]:
        """Inverse of :meth:`to_local` (R v)."""
        c, s = torch.cos(self.yaw), torch.sin(self.yaw)
        x, y = vectors[..., 0], vectors[..., 1]
        return torch.stack([c * x - s * y, s * x + c * y, vectors[..., 2]], dim=-1)


@dataclass
class Hits:
    """Nearest hit per ray: depth ``t``, hit box (−1 = room shell), face axis and side, world point/normal."""

    t: Float[Tensor, "v p"]
    box: Int[Tensor, "v p"]
    axis: Int[Tensor, "v p"]  # 0, 1, 2: the face's normal axis (box frame, or world for the room)
    side: Int[Tensor, "v p"]  # −1 / +1: which of the two faces on that axis
    points: Float[Tensor, "v p 3"]  # world
    local: Float[Tensor, "v p 3"]  # hit point in the hit box's frame relative to its centre (world for room)
    normals: Float[Tensor, "v p 3"]  # world, facing the camera's side of the surface


def intersect_room(
    origins: Float[Tensor, "v 3"], dirs: Float[Tensor, "v p 3"], room: Float[Tensor, "3"]
) -> tuple[Float[Tensor, "v p"], Int[Tensor, "v p"], Int[Tensor, "v p"]]:
    """Exit distance of rays from inside the room box [−Lx/2, Lx/2] × [−Ly/2, Ly/2] × [0, Lz]."""
    lo = torch.stack([-room[0] / 2, -room[1] / 2, torch.zeros_like(room[0])])
    hi = torch.stack([room[0] / 2, room[1] / 2, room[2]])
    o = origins[:, None, :]  # [v, 1, 3]
    bound = torch.where(dirs > 0, hi, lo)  # the face each axis exits through
    t_axis = (bound - o) / dirs  # [v, p, 3]; inf/−inf where dir = 0
    t_axis = torch.where(t_axis > 0, t_axis, torch.full_like(t_axis, float("inf")))
    t, axis = t_axis.min(dim=-1)
    side = torch.where(dirs.gather(-1, axis[..., None])[..., 0] > 0, 1, -1)
    return t, axis, side


def ray_box_interval(
    origins: Float[Tensor, "... 3"], dirs: Float[Tensor, "... 3"], boxes: Boxes
) -> tuple[Float[Tensor, "... n"], Float[Tensor, "... n"]]:
    """Slab test of every ray against every box: entry and exit ray parameters (entry > exit = miss).

    ``origins`` broadcasts against ``dirs`` (e.g. [v, 1, 3] camera centres with [v, p, 3] directions).
    """
    o_local = boxes.to_local(origins[..., None, :] - boxes.centres)  # [..., n, 3]
    d_local = boxes.to_local(dirs[..., None, :])  # [..., n, 3]
    inv = 1.0 / d_local
    t1 = (-boxes.half - o_local) * inv
    t2 = (boxes.half - o_local) * inv
    return torch.minimum(t1, t2).amax(dim=-1), torch.maximum(t1, t2).amin(dim=-1)


def _nearest_entry(origins, dirs, boxes: Boxes, eps: float) -> tuple[Tensor, Tensor]:
    t_near, t_far = ray_box_interval(origins, dirs, boxes)
    t_hit = torch.where((t_far >= t_near) & (t_near > eps), t_near, torch.full_like(t_near, float("inf")))
    return t_hit.min(dim=-1)


def intersect_boxes(
    origins: Float[Tensor, "v 3"],
    dirs: Float[Tensor, "v p 3"],
    boxes: Boxes,
    groups: tuple[Boxes, Int[Tensor, "n"]] | None = None,
    eps: float = 1e-6,
) -> tuple[Float[Tensor, "v p"], Int[Tensor, "v p"]]:
    """Nearest entry distance over all boxes per ray (inf when none is hit) and the box index (−1).

    ``groups`` = (bounding boxes, group id per box) culls the test: a box is only tested against the
    rays that hit its group's bounding box, which must contain it (an object's parts in its bbox).
    Without groups every ray meets every box.
    """
    v, p = dirs.shape[:2]
    n = boxes.yaw.shape[0]
    best_t = torch.full((v * p,), float("inf"))
    best = torch.full((v * p,), -1, dtype=torch.long)
    if n == 0:
        return best_t.reshape(v, p), best.reshape(v, p)
    o_rays = origins[:, None, :].expand(v, p, 3).reshape(-1, 3)
    d_rays = dirs.reshape(-1, 3)
    if groups is None:
        best_t, idx = _nearest_entry(o_rays, d_rays, boxes, eps)
        best = torch.where(torch.isfinite(best_t), idx, -1)
        return best_t.reshape(v, p), best.reshape(v, p)
    bounds, group = groups
    g_near, g_far = (t.reshape(v * p, -1) for t in ray_box_interval(origins[:, None, :], dirs, bounds))  # [r, k]
    g_hit = (g_far >= g_near.clamp_min(0.0)) & (g_far > eps)
    for k in range(bounds.yaw.shape[0]):
        rays = g_hit[:, k].nonzero(as_tuple=True)[0]
        members = (group == k).nonzero(as_tuple=True)[0]
        if rays.numel() == 0 or members.numel() == 0:
            continue
        sub = Boxes(boxes.centres[members], boxes.half[members], boxes.yaw[members])
        t_k, arg = _nearest_entry(o_rays[rays], d_rays[rays], sub, eps)
        better = t_k < best_t[rays]
        best_t[rays] = torch.where(better, t_k, best_t[rays])
        best[rays] = torch.where(better, members[arg], best[rays])
    return best_t.reshape(v, p), best.reshape(v, p)


def cast_rays(
    origins: Float[Tensor, "v 3"],
    dirs: Float[Tensor, "v p 3"],
    room: Float[Tensor, "3"],
    boxes: Boxes,
    groups: tuple[Boxes, Int[Tensor, "n"]] | None = None,
) -> Hits:
    """Nearest surface along every ray: the boxes when hit before the room shell, otherwise the shell.

    Cameras must be inside the room and outside every box; ``groups`` as in :func:`intersect_boxes`.
    """
    t_room, axis_room, side_room = intersect_room(origins, dirs, room)
    t_box, box = intersect_boxes(origins, dirs, boxes, groups)
    on_box = t_box < t_room
    t = torch.where(on_box, t_box, t_room)
    points = origins[:, None, :] + t[..., None] * dirs  # [v, p, 3]
    box_safe = box.clamp_min(0)
    if boxes.centres.shape[0]:
        sel = Boxes(boxes.centres[box_safe], boxes.half[box_safe], boxes.yaw[box_safe])
        local = sel.to_local(points - sel.centres)  # [v, p, 3]
        axis_box = (local.abs() / sel.half).argmax(dim=-1)
        side_box = torch.where(local.gather(-1, axis_box[..., None])[..., 0] > 0, 1, -1)
        n_local = torch.nn.functional.one_hot(axis_box, 3).float() * side_box[..., None]
        n_box = sel.to_world(n_local)
    else:
        local = points
        axis_box, side_box, n_box = axis_room, side_room, points
    axis = torch.where(on_box, axis_box, axis_room)
    side = torch.where(on_box, side_box, side_room)
    n_room = -torch.nn.functional.one_hot(axis_room, 3).float() * side_room[..., None]  # inward
    normals = torch.where(on_box[..., None], n_box, n_room)
    local = torch.where(on_box[..., None], local, points)
    return Hits(t, torch.where(on_box, box, -1), axis, side, points, local, normals)
