"""Fabricated samples for the data tests: cameras above a textured plane with analytic depth (no generator needed)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from unisplat.data.schema import CLASSES
from unisplat.data.shards import ShardWriter
from unisplat.geometry.camera import encode_pose, relative_viewmats, unproject

PLANE_Z = 4.0  # world plane z = PLANE_Z, cameras near the origin looking along +z


def _rotation(yaw: float, pitch: float) -> np.ndarray:
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    return Rx @ Ry


def plane_sample(
    key: str = "plane_0",
    views: int = 4,
    hw: tuple[int, int] = (16, 24),
    seed: int = 0,
    pp_offset: tuple[float, float] = (0.0, 0.0),
    sem_dim: int = 8,
) -> dict:
    """A valid sample of every schema field; depth is exact for the plane, teacher = oracle relative to view 0."""
    rng = np.random.default_rng(seed)
    H, W = hw
    w2c = np.tile(np.eye(4), (views, 1, 1))
    for i in range(views):
        R = _rotation(*rng.uniform(-0.15, 0.15, size=2))
        c = np.array([0.3 * i, 0.1 * i, rng.uniform(-0.2, 0.2)])
        w2c[i, :3, :3], w2c[i, :3, 3] = R, -R @ c
    K = np.tile(np.array([[0.9 * W, 0, W / 2 + pp_offset[0]], [0, 0.9 * W, H / 2 + pp_offset[1]], [0, 0, 1]]), (views, 1, 1))
    viewmats, Ks = torch.from_numpy(w2c), torch.from_numpy(K)
    cam_dirs = unproject(torch.ones(views, H, W, dtype=torch.float64), Ks)  # z = 1 rays, camera frame
    R_t = viewmats[:, None, :3, :3].transpose(-1, -2)
    centres = -(viewmats[:, :3, :3].transpose(-1, -2) @ viewmats[:, :3, 3:])[..., 0]
    world_dirs = (R_t @ cam_dirs.reshape(views, -1, 3, 1))[..., 0].reshape(views, H, W, 3)
    depth = (PLANE_Z - centres[:, None, None, 2]) / world_dirs[..., 2]  # camera z of the plane hit
    hits = centres[:, None, None] + depth[..., None] * world_dirs
    x, y = hits[..., 0].numpy(), hits[..., 1].numpy()
    rgb = np.stack([128 + 120 * np.sin(3 * x), 128 + 120 * np.cos(2.5 * y), 128 + 100 * np.sin(2 * (x + y))], -1)
    label = (1 + np.floor(2 * x + 8).astype(np.int64) % len(CLASSES)).astype(np.uint8)
    depth16 = depth.numpy().astype(np.float16)
    rel = relative_viewmats(viewmats, 0)
    points = unproject(torch.from_numpy(depth16.astype(np.float64)), Ks, rel)
    table = rng.normal(size=(len(CLASSES) + 1, sem_dim))
    table[0] = 0
    sem = table[label].reshape(views, H // 2, 2, W // 2, 2, sem_dim).mean(axis=(2, 4)).transpose(0, 3, 1, 2)
    return {
        "__key__": key,
        "meta": {"scene": key, "dataset": "plane", "views": views, "height": H, "width": W},
        "rgb": np.clip(rgb, 0, 255).astype(np.uint8),
        "cams": w2c.astype(np.float32),
        "K": K.astype(np.float32),
        "depth": depth16,
        "label": label,
        "teacher": {
            "pose_enc": encode_pose(rel, Ks, hw).numpy().astype(np.float32),
            "points": points.numpy().astype(np.float16),
            "conf": np.ones((views, H, W), np.float16),
            "sem": sem.astype(np.float16),
            "names": "oracle",
            "versions": "test",
        },
        "boxes": np.array([[1, 2, 4, 0.5, 0.5, 1, 0.1, 0, 0, 4], [0, 0, 4, 1, 1, 1, 0, 0, 0, 5]], np.float32),
        "occ": np.array([[1, 2, 3, 4], [0, 0, 0, 1]], np.int16),
        "refer": [{"text": "the chair", "target": 0, "distractors": 1}],
    }


def write_set(out_dir, split: str, samples: list[dict], samples_per_shard: int = 2) -> list[str]:
    """Write ``samples`` as a shard set; return the shard paths."""
    with ShardWriter(out_dir, split, samples_per_shard=samples_per_shard, meta={"dataset": "plane"}) as writer:
        for sample in samples:
            writer.write(sample)
    return [str(out_dir / name) for name in writer.shards]


@pytest.fixture
def sample() -> dict:
    return plane_sample()
