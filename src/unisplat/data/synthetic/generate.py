"""One synthetic scene clip as an in-memory sample dict (DESIGN §4.1–4.2).

Ray casting gives exact RGB, camera-z depth and labels; the teacher fields come from the ``oracle``
teacher (:mod:`unisplat.data.teachers.oracle`), written as a real teacher would write them: pose encoding
and points relative to view 0, conf = 1, and text-embedding semantics at H/2 × W/2.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor

from unisplat.data.synthetic.annotations import GRID_ORIGIN, GRID_SHAPE, VOXEL, object_boxes, occupancy
from unisplat.data.synthetic.annotations import referring_expressions
from unisplat.data.synthetic.cameras import sample_cameras
from unisplat.data.synthetic.raycast import Boxes, Hits, cast_rays
from unisplat.data.synthetic.scene import CLASS_ID, CLASSES, Layout, sample_layout
from unisplat.data.synthetic.textures import albedo, lambertian, material_table
from unisplat.data.threads import single_thread
from unisplat.data.teachers.base import merge_teacher_fields
from unisplat.data.teachers.oracle import OracleTeacher, resolve_text_encoder
from unisplat.geometry.camera import camera_rays

GENERATOR_VERSION = "unisplat-synthetic-1"
OVERLAP_RANGE = (0.05, 0.92)  # overlap parameters drawn per scene: measured overlaps span all three tags


def _as_hw(res: int | Sequence[int]) -> tuple[int, int]:
    h, w = (res, res) if isinstance(res, (int, np.integer)) else tuple(res)
    if h < 2 or w < 2 or h % 2 or w % 2:
        raise ValueError(f"synthetic: resolution must be even and >= 2 (semantics are at half size), got {res}")
    return int(h), int(w)


def part_boxes(layout: Layout) -> tuple[Boxes, tuple[Boxes, Tensor], np.ndarray, np.ndarray, np.ndarray]:
    """Every object part as a box; the objects' bounding boxes with each part's object index (for culling);
    per-part class id, material index and centre in the object frame."""
    centres, half, yaw, group, cls, mats, offsets = [], [], [], [], [], [], []
    b_centres, b_half, b_yaw = [], [], []
    for k, obj in enumerate(layout.objects):
        n = len(obj.part_centres)
        centres.append(obj.to_world(obj.part_centres))
        half.append(obj.part_sizes / 2)
        yaw += [obj.yaw] * n
        group += [k] * n
        cls += [obj.cls] * n
        mats += list(obj.part_materials)
        offsets.append(obj.part_centres)
        b_centre, b_size = obj.bbox_local
        b_centres.append(obj.to_world(b_centre))
        b_half.append(b_size / 2 + 1e-4)  # a hair larger: parts on the bbox faces stay strictly inside
        b_yaw.append(obj.yaw)

    def as_boxes(c, h, y) -> Boxes:
        return Boxes(torch.tensor(np.reshape(c, (-1, 3)), dtype=torch.float32),
                     torch.tensor(np.reshape(h, (-1, 3)), dtype=torch.float32), torch.tensor(y, dtype=torch.float32))

    if not centres:
        empty = as_boxes([], [], [])
        return empty, (empty, torch.zeros(0, dtype=torch.long)), np.zeros(0, int), np.zeros(0, int), np.zeros((0, 3))
    boxes = as_boxes(np.concatenate(centres), np.concatenate(half), yaw)
    groups = (as_boxes(b_centres, b_half, b_yaw), torch.tensor(group, dtype=torch.long))
    return boxes, groups, np.array(cls), np.array(mats), np.concatenate(offsets)


def trace(
    layout: Layout, viewmats: Float[Tensor, "v 4 4"], Ks: Float[Tensor, "v 3 3"], hw: tuple[int, int]
) -> tuple[Hits, Int[Tensor, "v p"], Int[Tensor, "v p"], Float[Tensor, "v p 2"]]:
    """Cast one ray per pixel centre: the hits, class label, material index and surface (u, v) in metres."""
    h, w = hw
    v = viewmats.shape[0]
    origins, dirs = camera_rays(Ks, viewmats, h, w)  # [v, 3], [v, h, w, 3] with unit camera z
    boxes, groups, box_cls, box_mat, box_offset = part_boxes(layout)
    hits = cast_rays(origins, dirs.reshape(v, h * w, 3), torch.tensor(layout.room, dtype=torch.float32), boxes, groups)
    on_box = hits.box >= 0
    box_idx = hits.box.clamp_min(0)
    is_floor = (hits.axis == 2) & (hits.side < 0)
    is_ceiling = (hits.axis == 2) & (hits.side > 0)
    label = torch.where(is_floor, CLASS_ID["floor"], torch.where(is_ceiling, CLASS_ID["ceiling"], CLASS_ID["wall"]))
    material = torch.where(is_floor, 1, torch.where(is_ceiling, 2, 0))  # room materials: walls, floor, ceiling
    surface = hits.points
    if len(box_cls):
        label = torch.where(on_box, torch.from_numpy(box_cls)[box_idx], label)
        material = torch.where(on_box, torch.from_numpy(box_mat)[box_idx], material)
        offset = torch.tensor(box_offset, dtype=torch.float32)[box_idx]  # object-frame coordinates on parts
        surface = torch.where(on_box[..., None], hits.local + offset, hits.points)
    ax = hits.axis[..., None]
    uv = torch.cat([surface.gather(-1, (ax + 1) % 3), surface.gather(-1, (ax + 2) % 3)], dim=-1)  # in-face coords
    return hits, label, material, uv


def render_views(
    layout: Layout, viewmats: Float[Tensor, "v 4 4"], Ks: Float[Tensor, "v 3 3"], hw: tuple[int, int]
) -> tuple[Float[Tensor, "v h w 3"], Float[Tensor, "v h w"], Int[Tensor, "v h w"]]:
    """Ray-cast RGB in [0, 1] (textured albedo, Lambertian point light), camera-z depth and class labels."""
    v, (h, w) = viewmats.shape[0], hw
    hits, label, material, uv = trace(layout, viewmats, Ks, hw)
    colour = albedo(material_table(layout.materials), material.reshape(-1), uv.reshape(-1, 2))
    light = torch.tensor(layout.light, dtype=torch.float32)
    light_rgb = torch.tensor(layout.light_rgb, dtype=torch.float32)
    rgb = lambertian(colour, hits.points.reshape(-1, 3), hits.normals.reshape(-1, 3), light, light_rgb, layout.ambient)
    return rgb.reshape(v, h, w, 3), hits.t.reshape(v, h, w), label.reshape(v, h, w)


def teacher_fields(depth16: np.ndarray, viewmats: Tensor, Ks: Tensor, labels: Tensor, encoder) -> dict:
    """The ``oracle`` teacher's fields (pose encoding and points relative to view 0, conf = 1, text-embedding
    semantics), with its provenance strings; the generator is the ground truth's source."""
    teacher = OracleTeacher(text_encoder=encoder, source=GENERATOR_VERSION)
    fields = teacher(None, {"cams": viewmats, "K": Ks, "depth": depth16, "label": labels})
    return merge_teacher_fields(None, fields, teacher.provenance())


def _seed_tuple(seed: int | Sequence[int]) -> tuple[int, ...]:
    seq = (seed,) if isinstance(seed, (int, np.integer)) else tuple(seed)
    if not seq or any(not isinstance(s, (int, np.integer)) or s < 0 for s in seq):
        raise ValueError(f"synthetic: seed must be a non-negative int or a sequence of them, got {seed!r}")
    return tuple(int(s) for s in seq)


def generate_scene(
    seed: int | Sequence[int],
    views: int = 4,
    res: int | Sequence[int] = 64,
    sem_encoder="builtin",
    overlap: float | None = None,
    key: str | None = None,
    max_prompts: int = 8,
) -> dict:
    """A scene clip as a sample dict (sample format of DESIGN §4.1), deterministic in ``seed``.

    Args:
        seed: an int or a tuple of ints (e.g. ``(seed, split_id, index)``); equal seeds give equal samples.
        views: views per clip.
        res: image size, an int or (H, W); both even.
        sem_encoder: text encoder name (``TEXT_ENCODERS``) or object for the ``teacher.sem`` features.
        overlap: in [0, 1], how much the clip's views overlap (1 = nearly static camera); None draws it
            uniformly from OVERLAP_RANGE per scene, so a set spans small to large overlaps.
        key: sample key (no dots); default ``synth_<seed parts>``.
        max_prompts: at most this many referring expressions.
    """
    seeds = _seed_tuple(seed)
    hw = _as_hw(res)
    key = key or "synth_" + "_".join(map(str, seeds))
    if "." in key:
        raise ValueError(f"synthetic: sample key {key!r} must not contain dots (webdataset splits on them)")
    encoder = resolve_text_encoder(sem_encoder)
    with single_thread():
        return _generate(seeds, views, hw, encoder, overlap, key, max_prompts)


def _generate(seeds: tuple[int, ...], views: int, hw: tuple[int, int], encoder, overlap, key: str,
              max_prompts: int) -> dict:
    layout_rng, camera_rng, misc_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seeds).spawn(3))
    layout = sample_layout(layout_rng)
    overlap = float(misc_rng.uniform(*OVERLAP_RANGE)) if overlap is None else float(overlap)
    w2c, K = sample_cameras(camera_rng, layout, views, hw, overlap)
    viewmats = torch.tensor(w2c, dtype=torch.float32)
    Ks = torch.tensor(K, dtype=torch.float32)
    rgb, depth, label = render_views(layout, viewmats, Ks, hw)
    depth16 = depth.numpy().astype(np.float16)
    meta = {
        "scene": key, "dataset": "synthetic", "views": views, "height": hw[0], "width": hw[1],
        "seed": list(seeds), "overlap_param": overlap, "generator": GENERATOR_VERSION,
        "classes": list(CLASSES), "room_size": [float(x) for x in layout.room],
        "world": "z up, floor z = 0, room centred on the origin",
        "boxes_format": "centre xyz, size xyz (object frame), euler ZXY angles (about z, x, y), class id",
        "occupancy_grid": {"shape": list(GRID_SHAPE), "voxel": VOXEL, "origin": GRID_ORIGIN.tolist()},
    }
    return {
        "__key__": key,
        "meta": meta,
        "rgb": (rgb * 255.0 + 0.5).clamp(0, 255).to(torch.uint8).numpy(),
        "cams": w2c.astype(np.float32),
        "K": K.astype(np.float32),
        "depth": depth16,
        "label": label.to(torch.uint8).numpy(),
        "teacher": teacher_fields(depth16, viewmats, Ks, label, encoder),
        "boxes": object_boxes(layout),
        "occ": occupancy(layout),
        "refer": referring_expressions(layout, w2c[0], misc_rng, max_prompts),
    }
