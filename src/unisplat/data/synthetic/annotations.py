"""Scene-level labels of a layout: 9-DoF boxes, a semantic occupancy grid and referring expressions.

Occupancy grid (EmbodiedScan-style): 40 × 40 × 16 voxels of 0.16 m covering x, y ∈ [−3.2, 3.2) and
z ∈ [0, 2.56) of the room frame (the room is centred on the origin, floor at z = 0), so voxel
(i, j, k) spans [−3.2 + 0.16 i, −3.2 + 0.16 (i + 1)) × [−3.2 + 0.16 j, …) × [0.16 k, 0.16 (k + 1)).
A voxel is occupied by a wall / floor / ceiling when the surface passes through it inside the room,
and by an object when any part of the object does (parts are sampled at ≤ 8 cm = half a voxel, faces
included, so even thin legs and table tops mark their voxels); objects overwrite surfaces.
"""

from __future__ import annotations

import numpy as np

from unisplat.data.synthetic.scene import CLASS_ID, CLASSES, Layout, SceneObject

GRID_SHAPE = (40, 40, 16)
VOXEL = 0.16
GRID_ORIGIN = np.array([-3.2, -3.2, 0.0])
SAMPLE_SPACING = 0.08  # half a voxel


def object_boxes(layout: Layout) -> np.ndarray:
    """float32 [M, 10]: world centre (3), size (3) along the object's own x/y/z, euler ZXY (yaw, 0, 0), class."""
    rows = []
    for obj in layout.objects:
        centre, size = obj.bbox_local
        rows.append([*obj.to_world(centre), *size, obj.yaw, 0.0, 0.0, obj.cls])
    return np.array(rows, dtype=np.float32).reshape(-1, 10)


def _voxel_index(points: np.ndarray) -> np.ndarray:
    return np.floor((points - GRID_ORIGIN) / VOXEL).astype(np.int64)


def _object_points(obj: SceneObject) -> np.ndarray:
    """Points filling every part of an object at ≤ SAMPLE_SPACING, in world coordinates."""
    chunks = []
    for centre, size in zip(obj.part_centres, obj.part_sizes):
        axes = [np.linspace(-s / 2, s / 2, int(np.ceil(s / SAMPLE_SPACING)) + 1) for s in size]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        chunks.append(obj.to_world(grid + centre))
    return np.concatenate(chunks)


def occupancy(layout: Layout) -> np.ndarray:
    """int16 [K, 4] occupied voxels (i, j, k, label), sorted by (i, j, k)."""
    grid = np.zeros(GRID_SHAPE, dtype=np.int16)
    lx, ly, lz = layout.room
    lo = _voxel_index(np.array([-lx / 2, -ly / 2, 0.0]))
    hi = _voxel_index(np.array([lx / 2, ly / 2, lz]))
    if np.any(lo < 0) or np.any(hi >= np.array(GRID_SHAPE)):
        raise ValueError(f"occupancy: room {layout.room.tolist()} does not fit the {GRID_SHAPE} grid of {VOXEL} m")
    i0, j0, k0 = lo
    i1, j1, k1 = hi
    grid[i0 : i1 + 1, j0 : j1 + 1, k0] = CLASS_ID["floor"]
    grid[i0 : i1 + 1, j0 : j1 + 1, k1] = CLASS_ID["ceiling"]
    for i in (i0, i1):
        grid[i, j0 : j1 + 1, k0 + 1 : k1] = CLASS_ID["wall"]
    for j in (j0, j1):
        grid[i0 : i1 + 1, j, k0 + 1 : k1] = CLASS_ID["wall"]
    for obj in layout.objects:
        idx = _voxel_index(_object_points(obj))
        idx = np.clip(idx, 0, np.array(GRID_SHAPE) - 1)
        grid[idx[:, 0], idx[:, 1], idx[:, 2]] = obj.cls
    ijk = np.argwhere(grid > 0)
    return np.concatenate([ijk, grid[tuple(ijk.T)][:, None]], axis=1).astype(np.int16)


def _name(cls: int) -> str:
    """The class name as prompts say it ("other" reads as "other object")."""
    name = CLASSES[cls - 1]
    return "other object" if name == "other" else name


def referring_expressions(
    layout: Layout, view0_w2c: np.ndarray, rng: np.random.Generator, max_prompts: int = 8
) -> list[dict]:
    """Template grounding prompts ``{"text", "target", "distractors", "anchors"}`` that single out one box.

    EmbodiedScan's conventions: ``target`` indexes :func:`object_boxes`; ``distractors`` counts the other
    objects of the target's class (its ``distractor_ids``; more than 3 = Hard, 0 = Unique); ``anchors``
    lists the boxes the text refers to besides the target (objects whose class is unique in the room).
    "left"/"right" are as seen from view 0's camera, and exactly those prompts contain one of
    EmbodiedScan's view-dependent words (``metrics.grounding.is_view_dependent``).
    """
    boxes = object_boxes(layout)
    if len(boxes) == 0:
        return []
    cls = boxes[:, 9].astype(int)
    centres = boxes[:, :3].astype(np.float64)
    cam_x = centres @ view0_w2c[:3, :3].T[:, 0] + view0_w2c[0, 3]  # camera-frame x of each centre
    volume = boxes[:, 3:6].prod(1)
    counts = {c: int((cls == c).sum()) for c in set(cls.tolist())}
    anchors = [i for i in range(len(boxes)) if counts[cls[i]] == 1]
    prompts: list[dict] = []

    def add(text: str, target: int, anchor: int | None = None) -> None:
        anchors = [] if anchor is None else [int(anchor)]
        prompts.append({"text": text, "target": int(target), "distractors": counts[cls[target]] - 1, "anchors": anchors})

    for c, n in sorted(counts.items()):
        members = np.flatnonzero(cls == c)
        name = _name(c)
        if n == 1:
            add(f"the {name}", members[0])
            continue
        add(f"the largest {name}", members[np.argmax(volume[members])])
        add(f"the smallest {name}", members[np.argmin(volume[members])])
        for a in anchors:
            dist = np.linalg.norm(centres[members] - centres[a], axis=1)
            add(f"the {name} closest to the {_name(cls[a])}", members[np.argmin(dist)], a)
            add(f"the {name} farthest from the {_name(cls[a])}", members[np.argmax(dist)], a)
            left = members[cam_x[members] < cam_x[a]]
            right = members[cam_x[members] > cam_x[a]]
            if len(left) == 1:
                add(f"the {name} left of the {_name(cls[a])}", left[0], a)
            if len(right) == 1:
                add(f"the {name} right of the {_name(cls[a])}", right[0], a)
    unique = {p["text"]: p for p in prompts}
    prompts = list(unique.values())
    if len(prompts) > max_prompts:
        keep = np.sort(rng.choice(len(prompts), size=max_prompts, replace=False))
        prompts = [prompts[i] for i in keep]
    return prompts
