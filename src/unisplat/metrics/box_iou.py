"""Exact IoU of oriented 9-DoF boxes (EmbodiedScan's ``EulerInstance3DBoxes.overlaps``) without pytorch3d.

The intersection of two boxes A and B is a convex polyhedron whose boundary is (∂A ∩ B) ∪ (∂B ∩ A): each
face of A clipped by B's six half-spaces and each face of B clipped by A's (Sutherland–Hodgman, batched
over box pairs). Its volume follows from the divergence theorem, V = ⅓ Σ_f area_f · (n_f · (q_f − o)),
with n_f the outward normal of face f, q_f a point on it and o any origin (B's centre, for precision).
Where faces of A and B (nearly) share a plane and face the same way, each part of that boundary must be
counted once: A's faces keep what lies within ``_PLANE_EPS`` outside B's planes, B's faces only what
lies more than ``_PLANE_EPS`` inside A's same-facing planes, so the two clipped faces tile the shared
plane whatever the tilt or offset between them (exactly coplanar: A's face alone; slightly tilted: each
keeps its side). Faces in the same plane with opposite normals (touching boxes) both stay and cancel.
Zero-size boxes have zero volume and IoU 0, also with themselves (the union is empty). Computed in float64.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

from unisplat.geometry.boxes import BOX_DIM, box_rotation

_PAIR_CHUNK = 2048
_PLANE_EPS = 1e-12  # metres: how far outside a plane of B a point of A's faces still counts as inside it


def _planes(centre: Tensor, R: Tensor, half: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The six face planes of boxes [..., 3]: outward normals [..., 6, 3], offsets n·x = d [..., 6], centres."""
    axes = R.transpose(-1, -2)  # [..., 3 (axis), 3 (xyz)]: row k = the box's k-th axis in the world
    normals = torch.cat([axes, -axes], dim=-2)  # [..., 6, 3]: +x, +y, +z, −x, −y, −z
    h = torch.cat([half, half], dim=-1)  # [..., 6]
    face_centres = centre[..., None, :] + normals * h[..., None]
    d = (normals * face_centres).sum(-1)
    return normals, d, face_centres


def _face_quads(centre: Tensor, R: Tensor, half: Tensor) -> Tensor:
    """[..., 6, 4, 3] corner loops of the six faces, in the order of :func:`_planes`."""
    axes = R.transpose(-1, -2) * half[..., None]  # [..., 3, 3]: half-extent vectors
    loops = []
    for sign in (1.0, -1.0):
        for k in range(3):
            u, v = axes[..., (k + 1) % 3, :], axes[..., (k + 2) % 3, :]
            c = centre + sign * axes[..., k, :]
            loops.append(torch.stack([c + u + v, c - u + v, c - u - v, c + u - v], dim=-2))
    return torch.stack(loops, dim=-3)


def _clip(poly: Tensor, count: Tensor, normal: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
    """Clip convex polygons [n, k, 3] (``count`` valid vertices each) to n·x ≤ d + eps -> [n, k + 1, 3]."""
    n, k, _ = poly.shape
    s = (poly * normal[:, None, :]).sum(-1) - d[:, None] - _PLANE_EPS  # [n, k], ≤ 0 inside
    idx = torch.arange(k, device=poly.device)
    valid = idx[None, :] < count[:, None]
    nxt = torch.where(idx[None, :] + 1 < count[:, None], idx[None, :] + 1, torch.zeros_like(idx[None, :]))
    p_next = poly.gather(1, nxt[..., None].expand(-1, -1, 3))
    s_next = s.gather(1, nxt)
    inside, inside_next = s <= 0, s_next <= 0
    crosses = valid & (inside != inside_next)
    t = torch.where(crosses, s / torch.where(crosses, s - s_next, torch.ones_like(s)), torch.zeros_like(s))
    hit = poly + t[..., None] * (p_next - poly)
    # each edge i -> i+1 emits its start vertex when inside, then the crossing point when it crosses
    cand = torch.stack([poly, hit], dim=2).reshape(n, 2 * k, 3)
    keep = torch.stack([valid & inside, crosses], dim=2).reshape(n, 2 * k)
    order = torch.sort((~keep).to(torch.uint8), dim=1, stable=True).indices[:, : k + 1]
    new_count = keep.sum(1).clamp_max(k + 1)
    return cand.gather(1, order[..., None].expand(-1, -1, 3)), new_count


def _polygon_area(poly: Tensor, count: Tensor, normal: Tensor) -> Tensor:
    """Areas [n] of planar polygons [n, k, 3] with ``count`` vertices lying in planes of unit ``normal``."""
    k = poly.shape[1]
    rel = poly - poly[:, :1]
    cross = torch.linalg.cross(rel[:, :-1], rel[:, 1:], dim=-1)  # fan triangles (0, i, i + 1), [n, k − 1, 3]
    i = torch.arange(k - 1, device=poly.device)  # cross[:, i] is the triangle (0, i, i + 1)
    use = i[None, :] + 1 < count[:, None]
    vec = (cross * use[..., None]).sum(1) / 2
    return (vec * normal).sum(-1).abs()


def _intersection_volume(a: Tensor, b: Tensor) -> Tensor:
    """Exact intersection volumes [p] of box pairs a[i], b[i] ([p, 9], float64)."""
    p = a.shape[0]
    origin = b[:, :3]
    boxes = []
    for box in (a, b):
        centre, R, half = box[:, :3] - origin, box_rotation(box), box[:, 3:6] / 2
        boxes.append((_planes(centre, R, half), _face_quads(centre, R, half)))
    (na, da, qa), faces_a = boxes[0]
    (nb, db, qb), faces_b = boxes[1]
    # faces of A clipped by B, faces of B clipped by A: [p, 12, 4, 3] and the clipping planes [p, 12, 6, ...]
    faces = torch.cat([faces_a, faces_b], dim=1).reshape(p * 12, 4, 3)
    clip_n = torch.cat([nb[:, None].expand(-1, 6, -1, -1), na[:, None].expand(-1, 6, -1, -1)], dim=1).reshape(p * 12, 6, 3)
    # B's faces stop _PLANE_EPS inside A's planes that face their way (``_clip`` adds +_PLANE_EPS to every offset),
    # so near a shared plane the part A's face keeps is not counted again (module docstring)
    same_way = (nb[:, :, None, :] * na[:, None, :, :]).sum(-1) > 0  # [p, 6 (face of b), 6 (plane of a)]
    db_faces = db[:, None].expand(-1, 6, -1)
    da_faces = da[:, None, :] - 2 * _PLANE_EPS * same_way.to(da.dtype)
    clip_d = torch.cat([db_faces, da_faces], dim=1).reshape(p * 12, 6)
    count = torch.full((p * 12,), 4, dtype=torch.long, device=a.device)
    for j in range(6):
        faces, count = _clip(faces, count, clip_n[:, j], clip_d[:, j])
    face_n = torch.cat([na, nb], dim=1)  # [p, 12, 3]
    face_d = torch.cat([da, db], dim=1)  # [p, 12]: n · q_f relative to the origin
    area = _polygon_area(faces, count, face_n.reshape(-1, 3)).reshape(p, 12)
    return (area * face_d).sum(1) / 3


def box3d_iou(a: Float[Tensor, "n 9"], b: Float[Tensor, "m 9"]) -> Float[Tensor, "n m"]:
    """Exact IoU of every pair of oriented boxes (centre, size, euler ZXY; extra columns are ignored).

    Pairs whose bounding spheres do not meet are 0 without clipping. Returns float64.
    """
    for name, boxes in (("a", a), ("b", b)):
        if boxes.ndim != 2 or boxes.shape[-1] < BOX_DIM:
            raise ValueError(f"box3d_iou: {name} must be [N, >= 9] (centre, size, euler ZXY), got {tuple(boxes.shape)}")
        if not torch.isfinite(boxes[:, :BOX_DIM]).all() or (boxes[:, 3:6] < 0).any():
            raise ValueError(f"box3d_iou: {name} must be finite with sizes >= 0")
    a, b = a[:, :BOX_DIM].double(), b[:, :BOX_DIM].double()
    out = torch.zeros(len(a), len(b), dtype=torch.float64, device=a.device)
    if out.numel() == 0:
        return out
    vol_a, vol_b = a[:, 3:6].prod(-1), b[:, 3:6].prod(-1)
    radius_a, radius_b = a[:, 3:6].norm(dim=-1) / 2, b[:, 3:6].norm(dim=-1) / 2
    dist = torch.cdist(a[:, :3], b[:, :3])
    pairs = torch.nonzero(dist <= radius_a[:, None] + radius_b[None, :] + 1e-9)
    for chunk in pairs.split(_PAIR_CHUNK):
        i, j = chunk[:, 0], chunk[:, 1]
        inter = _intersection_volume(a[i], b[j]).clamp_min(0)
        inter = torch.minimum(inter, torch.minimum(vol_a[i], vol_b[j]))
        union = vol_a[i] + vol_b[j] - inter
        out[i, j] = torch.where(union > 0, inter / torch.where(union > 0, union, torch.ones_like(union)), 0.0)
    return out


__all__ = ["box3d_iou"]
