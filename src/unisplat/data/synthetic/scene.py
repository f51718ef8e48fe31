"""Procedural room layouts: a box room and furniture built as unions of oriented boxes (DESIGN §4.2).

World frame: z up, floor at z = 0, the room spans x ∈ [−Lx/2, Lx/2], y ∈ [−Ly/2, Ly/2], z ∈ [0, Lz].
Every object stands on the floor and is rotated about z only (``yaw``). In an object's own frame x runs
across it, +y is its front (a chair's back, a sofa's back and a bed's headboard are on the −y side) and
z is up from its base. Objects never interpenetrate (2-D separating-axis test on their footprints).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from unisplat.data.schema import CLASSES  # LSM order; label k >= 1 is CLASSES[k - 1]
from unisplat.data.synthetic.textures import Material, sample_material

CLASS_ID = {name: i + 1 for i, name in enumerate(CLASSES)}

ROOM_XY = (3.8, 6.0)  # room side range in metres (fits the 6.4 m occupancy grid with a voxel to spare)
ROOM_Z = (2.4, 2.5)  # ceiling height range (fits the 2.56 m grid)
GAP = 0.08  # minimum free space between object footprints and to the walls


@dataclass
class SceneObject:
    """One piece of furniture: parts (local centre, size) in its own frame, placed at ``position`` with ``yaw``."""

    cls: int  # class id (CLASS_ID)
    position: np.ndarray  # [3] world position of the object's base centre (z = 0)
    yaw: float  # rotation about world z, radians
    part_centres: np.ndarray  # [n, 3] in the object frame
    part_sizes: np.ndarray  # [n, 3] full edge lengths
    part_materials: list[int]  # material index per part (into Layout.materials)

    @cached_property
    def bbox_local(self) -> tuple[np.ndarray, np.ndarray]:
        """Centre and size of the axis-aligned (in the object frame) box around all parts."""
        lo = (self.part_centres - self.part_sizes / 2).min(0)
        hi = (self.part_centres + self.part_sizes / 2).max(0)
        return (lo + hi) / 2, hi - lo

    def to_world(self, local: np.ndarray) -> np.ndarray:
        """Object-frame points [..., 3] to world points."""
        return local @ self.rotation.T + self.position

    @cached_property
    def rotation(self) -> np.ndarray:
        """3×3 object-to-world rotation (about z by ``yaw``)."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    @cached_property
    def footprint(self) -> tuple[np.ndarray, np.ndarray, float]:
        """World xy centre, half extents and yaw of the object's floor footprint."""
        centre, size = self.bbox_local
        return self.to_world(centre)[:2], size[:2] / 2, self.yaw


@dataclass
class Layout:
    """A room (size [3]), its objects, its materials (0 walls, 1 floor, 2 ceiling, then objects') and light."""

    room: np.ndarray
    objects: list[SceneObject]
    materials: list[Material]
    light: np.ndarray  # [3] point light position
    light_rgb: np.ndarray  # [3] light colour × intensity
    ambient: float
    extras: dict = field(default_factory=dict)


def _box(centre, size) -> tuple[list[float], list[float]]:
    return list(map(float, centre)), list(map(float, size))


def _legs(w: float, d: float, h: float, t: float) -> list[tuple[list[float], list[float]]]:
    return [_box((sx * (w / 2 - t / 2), sy * (d / 2 - t / 2), h / 2), (t, t, h)) for sx in (-1, 1) for sy in (-1, 1)]


def chair_parts(rng: np.random.Generator) -> tuple[list, list[bool]]:
    """Four legs, a seat and a back on the −y side. Returns parts and an 'accent material' flag per part."""
    w, d = rng.uniform(0.42, 0.56), rng.uniform(0.42, 0.56)
    seat_h, back_h, t, leg = rng.uniform(0.42, 0.5), rng.uniform(0.35, 0.5), 0.06, 0.05
    parts = _legs(w, d, seat_h - t, leg)
    parts.append(_box((0, 0, seat_h - t / 2), (w, d, t)))
    parts.append(_box((0, -d / 2 + t / 2, seat_h + back_h / 2), (w, t, back_h)))
    return parts, [True] * 4 + [False, False]


def table_parts(rng: np.random.Generator) -> tuple[list, list[bool]]:
    """A top on four legs (a dining table, or a low coffee table)."""
    low = rng.random() < 0.3
    w, d = rng.uniform(0.8, 1.8), rng.uniform(0.6, 1.0)
    h = rng.uniform(0.4, 0.5) if low else rng.uniform(0.68, 0.78)
    t, leg = 0.05, rng.uniform(0.05, 0.08)
    parts = _legs(w, d, h - t, leg) + [_box((0, 0, h - t / 2), (w, d, t))]
    return parts, [True] * 4 + [False]


def sofa_parts(rng: np.random.Generator) -> tuple[list, list[bool]]:
    """Seat block, back on the −y side and two arms."""
    w, d = rng.uniform(1.5, 2.3), rng.uniform(0.8, 0.95)
    seat_h, back_h = rng.uniform(0.38, 0.45), rng.uniform(0.75, 0.9)
    back_t, arm_w, arm_h = rng.uniform(0.18, 0.25), rng.uniform(0.12, 0.22), rng.uniform(0.55, 0.65)
    yc, dd = back_t / 2, d - back_t
    parts = [
        _box((0, yc, seat_h / 2), (w - 2 * arm_w, dd, seat_h)),
        _box((0, -d / 2 + back_t / 2, back_h / 2), (w, back_t, back_h)),
        _box((-(w / 2 - arm_w / 2), yc, arm_h / 2), (arm_w, dd, arm_h)),
        _box((w / 2 - arm_w / 2, yc, arm_h / 2), (arm_w, dd, arm_h)),
    ]
    return parts, [False, False, True, True]


def bed_parts(rng: np.random.Generator) -> tuple[list, list[bool]]:
    """Mattress block, headboard on the −y side and a pillow."""
    w, length, h = rng.uniform(1.0, 1.8), rng.uniform(1.9, 2.15), rng.uniform(0.45, 0.6)
    hb_t, hb_h = 0.08, rng.uniform(0.9, 1.2)
    d = length + hb_t
    parts = [
        _box((0, hb_t / 2, h / 2), (w, length, h)),
        _box((0, -d / 2 + hb_t / 2, hb_h / 2), (w, hb_t, hb_h)),
        _box((0, -d / 2 + hb_t + 0.25, h + 0.06), (0.7 * w, 0.35, 0.12)),
    ]
    return parts, [False, True, True]


def other_parts(rng: np.random.Generator) -> tuple[list, list[bool]]:
    """A cabinet, a floor lamp (base, pole, shade) or an open shelf."""
    kind = rng.integers(3)
    if kind == 0:
        size = (rng.uniform(0.4, 1.2), rng.uniform(0.35, 0.6), rng.uniform(0.5, 1.9))
        return [_box((0, 0, size[2] / 2), size)], [False]
    if kind == 1:
        h, s = rng.uniform(1.2, 1.6), rng.uniform(0.3, 0.45)
        parts = [_box((0, 0, 0.02), (0.3, 0.3, 0.04)), _box((0, 0, h / 2), (0.04, 0.04, h)),
                 _box((0, 0, h + 0.15), (s, s, 0.3))]
        return parts, [True, True, False]
    w, d, h, t = rng.uniform(0.6, 1.2), rng.uniform(0.3, 0.45), rng.uniform(0.9, 1.9), 0.04
    parts = [_box((sx * (w / 2 - t / 2), 0, h / 2), (t, d, h)) for sx in (-1, 1)]
    n_boards = int(rng.integers(3, 6))
    for z in np.linspace(t / 2, h - t / 2, n_boards):
        parts.append(_box((0, 0, z), (w - 2 * t, d, t)))
    return parts, [False, False] + [True] * n_boards


PART_BUILDERS = {"chair": chair_parts, "table": table_parts, "sofa": sofa_parts, "bed": bed_parts,
                 "other": other_parts}


def footprints_overlap(a: tuple, b: tuple, gap: float = GAP) -> bool:
    """Separating-axis test for two oriented rectangles (centre [2], half extents [2], yaw), grown by gap/2."""
    (ca, ha, ya), (cb, hb, yb) = a, b
    axes_a = np.array([[np.cos(ya), np.sin(ya)], [-np.sin(ya), np.cos(ya)]])
    axes_b = np.array([[np.cos(yb), np.sin(yb)], [-np.sin(yb), np.cos(yb)]])
    delta = cb - ca
    for axis in np.concatenate([axes_a, axes_b]):
        ra = np.abs(axes_a @ axis) @ (ha + gap / 2)
        rb = np.abs(axes_b @ axis) @ (hb + gap / 2)
        if abs(delta @ axis) > ra + rb:
            return False
    return True


def inside_room(fp: tuple, room: np.ndarray, gap: float = GAP) -> bool:
    """Whether an oriented footprint lies inside the room's floor, ``gap`` away from the walls."""
    c, h, yaw = fp
    ext = np.abs(np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])) @ h
    return bool(np.all(np.abs(c) + ext <= room[:2] / 2 - gap))


def _candidate_pose(rng, cls: str, room, size, anchor: SceneObject | None) -> tuple[np.ndarray, float]:
    """A position and yaw: chairs around a table facing it, big pieces often backed against a wall."""
    if cls == "chair" and anchor is not None:
        a_centre, a_size = anchor.bbox_local
        side = rng.integers(4)
        along = rng.uniform(-0.35, 0.35)
        local_dirs = [(0, 1), (0, -1), (1, 0), (-1, 0)]
        nx, ny = local_dirs[side]
        reach = (a_size[1] if ny else a_size[0]) / 2 + size[1] / 2 + rng.uniform(0.02, 0.25)
        across = along * (a_size[0] if ny else a_size[1])
        local = np.array([nx * reach + ny * across, ny * reach + nx * across, 0.0])
        pos = anchor.to_world(local + np.array([a_centre[0], a_centre[1], 0.0]))
        facing = np.arctan2(-(pos[1] - anchor.position[1]), -(pos[0] - anchor.position[0]))
        return np.array([pos[0], pos[1], 0.0]), facing - np.pi / 2 + rng.normal(0, 0.15)
    half = room[:2] / 2
    if cls in ("sofa", "bed", "other") and rng.random() < 0.6:
        wall = rng.integers(4)
        normal = [np.array([1.0, 0]), np.array([-1.0, 0]), np.array([0, 1.0]), np.array([0, -1.0])][wall]
        yaw = np.arctan2(normal[1], normal[0]) - np.pi / 2  # local +y (front) along the inward normal
        depth = size[1] / 2 + GAP + 0.01
        along_axis = 1 - int(np.argmax(np.abs(normal)))
        pos = np.zeros(3)
        pos[:2] = -normal * (half - depth)
        pos[along_axis] = rng.uniform(-half[along_axis] + size[0] / 2, half[along_axis] - size[0] / 2)
        return pos, float(yaw + rng.normal(0, 0.03))
    pos = np.array([rng.uniform(-half[0], half[0]), rng.uniform(-half[1], half[1]), 0.0])
    return pos, float(rng.uniform(-np.pi, np.pi))


def _place(rng, cls: str, room, placed: list[SceneObject], mat: tuple[int, int], anchor=None, tries=40):
    """Try to place one object of class ``cls`` without interpenetration; None when no pose fits."""
    parts, accent = PART_BUILDERS[cls](rng)
    centres = np.array([p[0] for p in parts])
    sizes = np.array([p[1] for p in parts])
    mats = [mat[1] if a else mat[0] for a in accent]
    for _ in range(tries):
        size = (centres + sizes / 2).max(0) - (centres - sizes / 2).min(0)
        pos, yaw = _candidate_pose(rng, cls, room, size, anchor)
        obj = SceneObject(CLASS_ID[cls], pos, float(np.arctan2(np.sin(yaw), np.cos(yaw))), centres, sizes, mats)
        fp = obj.footprint
        if inside_room(fp, room) and not any(footprints_overlap(fp, o.footprint) for o in placed):
            return obj
    return None


def sample_layout(rng: np.random.Generator) -> Layout:
    """A random room with 3–10 objects (1–2 tables with chairs, maybe a sofa and a bed, 1–3 others)."""
    room = np.array([rng.uniform(*ROOM_XY), rng.uniform(*ROOM_XY), rng.uniform(*ROOM_Z)])
    materials = [sample_material(rng, "wall"), sample_material(rng, "floor"), sample_material(rng, "ceiling")]
    plan: list[str] = []
    if rng.random() < 0.5:
        plan.append("bed")
    if rng.random() < 0.55:
        plan.append("sofa")
    plan += ["table"] * (1 + int(rng.random() < 0.2)) + ["other"] * int(rng.integers(1, 4))
    objects: list[SceneObject] = []
    tables: list[SceneObject] = []
    for cls in plan:
        mat = (len(materials), len(materials) + 1)
        obj = _place(rng, cls, room, objects, mat)
        if obj is None:
            continue
        materials += [sample_material(rng, cls), sample_material(rng, cls)]
        objects.append(obj)
        if cls == "table":
            tables.append(obj)
    for table in tables:
        mat = (len(materials), len(materials) + 1)
        n_new = 0
        for _ in range(int(rng.integers(1, 5))):
            chair = _place(rng, "chair", room, objects, mat, anchor=table, tries=12)
            if chair is not None:
                objects.append(chair)
                n_new += 1
        if n_new:
            materials += [sample_material(rng, "chair"), sample_material(rng, "chair")]
    light = np.array([rng.uniform(-0.3, 0.3) * room[0], rng.uniform(-0.3, 0.3) * room[1], room[2] - 0.25])
    light_rgb = rng.uniform(0.85, 1.0, 3) * rng.uniform(2.2, 3.2)
    return Layout(room, objects, materials, light, light_rgb, float(rng.uniform(0.3, 0.42)))
