"""Camera clips inside a room, looking at its content, with a controllable overlap between views.

A clip is a short camera path: view 0 looks at a target (an object's centre or a point in the room);
later views orbit the target by up to ``alpha`` and turn away from it by up to ``beta``, both growing
with ``motion = 1 − overlap`` (overlap 1 ≈ a near-static clip, overlap 0 ≈ views that share little).
The views in between lie on the path with a little jitter, so context views at the two ends bracket
the targets, as in NoPoSplat's evaluation clips.
"""

from __future__ import annotations

import numpy as np

from unisplat.data.synthetic.scene import Layout

WALL_MARGIN = 0.35  # camera centres stay this far from the walls
OBJECT_MARGIN = 0.25  # ... and this far outside every object's bounding box
HEIGHT = (0.9, 1.8)
FOV_W_DEG = (55.0, 75.0)


def look_at(position: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """World-to-camera 4×4 (OpenCV axes) of a camera at ``position`` looking at ``target``, world z up."""
    forward = target - position
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    if roll:
        c, s = np.cos(roll), np.sin(roll)
        right, down = c * right + s * down, -s * right + c * down
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([right, down, forward], axis=1)
    c2w[:3, 3] = position
    w2c = np.eye(4)
    w2c[:3, :3] = c2w[:3, :3].T
    w2c[:3, 3] = -c2w[:3, :3].T @ position
    return w2c


def intrinsics(fov_w: float, hw: tuple[int, int]) -> np.ndarray:
    """Square-pixel pinhole intrinsics with the principal point at the image centre."""
    h, w = hw
    f = (w / 2) / np.tan(fov_w / 2)
    return np.array([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])


def position_is_free(p: np.ndarray, layout: Layout) -> bool:
    """Inside the room away from the walls, within the height band and outside every (inflated) object."""
    half = layout.room[:2] / 2 - WALL_MARGIN
    if np.any(np.abs(p[:2]) > half) or not (HEIGHT[0] - 0.2 <= p[2] <= min(HEIGHT[1] + 0.2, layout.room[2] - 0.3)):
        return False
    for obj in layout.objects:
        centre, size = obj.bbox_local
        c, s = np.cos(obj.yaw), np.sin(obj.yaw)
        d = p - obj.position
        local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]]) - centre
        if np.all(np.abs(local) <= size / 2 + OBJECT_MARGIN):
            return False
    return True


def _target(rng: np.random.Generator, layout: Layout) -> np.ndarray:
    if layout.objects and rng.random() < 0.8:
        obj = layout.objects[rng.integers(len(layout.objects))]
        centre, _ = obj.bbox_local
        return obj.to_world(centre)
    half = layout.room[:2] / 2
    return np.array([rng.uniform(-0.5, 0.5) * half[0], rng.uniform(-0.5, 0.5) * half[1], rng.uniform(0.3, 1.0)])


def _rotate_xy(v: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


def _path(rng, layout: Layout, views: int, motion: float) -> list[np.ndarray] | None:
    """One try at a clip's world-to-camera matrices; None when a camera would leave the free space."""
    target = _target(rng, layout)
    start = np.array([0.0, 0.0, rng.uniform(*HEIGHT)])
    for _ in range(30):
        start[:2] = [rng.uniform(-1, 1) * layout.room[0] / 2, rng.uniform(-1, 1) * layout.room[1] / 2]
        if 1.0 <= np.linalg.norm(start[:2] - target[:2]) <= 4.0 and position_is_free(start, layout):
            break
    else:
        return None
    alpha = rng.choice([-1, 1]) * (0.1 + 0.6 * motion) * rng.uniform(0.7, 1.0)  # orbit angle, radians
    beta = rng.choice([-1, 1]) * np.deg2rad(62.0) * motion * rng.uniform(0.8, 1.0)  # turn away from target
    radius_scale = 1.0 + rng.uniform(-0.25, 0.25) * motion
    dz = rng.uniform(-0.25, 0.25) * motion
    fractions = np.linspace(0.0, 1.0, views)
    if views > 2:
        fractions[1:-1] += rng.uniform(-0.3, 0.3, views - 2) / (views - 1)
    mats = []
    for f in fractions:
        offset = _rotate_xy(start - target, alpha * f)
        offset[:2] *= 1.0 + (radius_scale - 1.0) * f
        position = target + offset
        position[2] = start[2] + dz * f
        if not position_is_free(position, layout):
            return None
        aim = target - position
        aim = _rotate_xy(aim, beta * f)
        aim[2] += rng.normal(0.0, 0.1) * np.linalg.norm(aim[:2])
        mats.append(look_at(position, position + aim, roll=rng.normal(0.0, 0.03)))
    return mats


def sample_cameras(
    rng: np.random.Generator, layout: Layout, views: int, hw: tuple[int, int], overlap: float
) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera matrices [v, 4, 4] and intrinsics [v, 3, 3] (float64) of one clip.

    ``overlap`` in [0, 1] sets how far the clip moves (1 = nearly static); when no path of that size
    fits in the room the motion is reduced step by step.
    """
    if not 0.0 <= overlap <= 1.0:
        raise ValueError(f"sample_cameras: overlap must be in [0, 1], got {overlap}")
    if views < 1:
        raise ValueError(f"sample_cameras: views must be >= 1, got {views}")
    fov_w = np.deg2rad(rng.uniform(*FOV_W_DEG))
    motion = 1.0 - overlap
    for attempt in range(40):
        mats = _path(rng, layout, views, motion)
        if mats is not None:
            K = intrinsics(fov_w, hw)
            return np.stack(mats), np.repeat(K[None], views, axis=0)
        if attempt % 8 == 7:
            motion *= 0.7
    raise RuntimeError("sample_cameras: no free camera path found in this room (layout too crowded)")
