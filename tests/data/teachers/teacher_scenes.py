"""Synthetic rooms rendered at a shard's resolution and at VGGT's input resolution, for the teacher tests."""

from __future__ import annotations

import numpy as np
import torch

from unisplat.data.synthetic.cameras import sample_cameras
from unisplat.data.synthetic.generate import render_views, single_thread
from unisplat.data.synthetic.scene import sample_layout
from unisplat.data.teachers.vggt_convert import VGGTFrame
from unisplat.geometry.camera import encode_pose


def room(seed: int, views: int, hw: tuple[int, int], overlap: float = 0.6):
    """(layout, world-to-camera float32 [v, 4, 4], K float32 [v, 3, 3]) of one procedural room."""
    layout = sample_layout(np.random.default_rng(seed))
    w2c, K = sample_cameras(np.random.default_rng(seed + 1000), layout, views, hw, overlap)
    return layout, torch.tensor(w2c, dtype=torch.float32), torch.tensor(K, dtype=torch.float32)


def vggt_intrinsics(Ks: torch.Tensor, frame: VGGTFrame) -> torch.Tensor:
    """The shard cameras' intrinsics on VGGT's input image (resize, then crop/pad offset)."""
    sx, sy = frame.scale
    ox, oy = frame.offset
    K = Ks.clone()
    K[:, 0, 0], K[:, 0, 2] = Ks[:, 0, 0] * sx, Ks[:, 0, 2] * sx + ox
    K[:, 1, 1], K[:, 1, 2] = Ks[:, 1, 1] * sy, Ks[:, 1, 2] * sy + oy
    return K


def similarity_world(viewmats: torch.Tensor, scale: float, seed: int = 0) -> torch.Tensor:
    """The same cameras in another world frame: rotated, shifted and scaled by ``scale`` (as VGGT's own frame)."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    G = torch.eye(4, dtype=torch.float64)
    G[:3, :3], G[:3, 3] = torch.from_numpy(R), torch.from_numpy(rng.normal(size=3))
    scaled = viewmats.double().clone()
    scaled[:, :3, 3] *= scale  # camera-frame coordinates scale by `scale`
    world_scaled = scaled.clone()  # world X' = scale · X, so w2c' = [R | scale · t]
    return world_scaled @ torch.linalg.inv(G)  # then X'' = G X'


def perfect_vggt_outputs(layout, viewmats, Ks, frame: VGGTFrame, scale: float, conf=None, seed: int = 0):
    """What an exact VGGT would output for these cameras: pose_enc [1, S, 9], depth [1, S, Hv, Wv, 1],
    depth_conf [1, S, Hv, Wv], in a world frame of its own and a scale of ``scale``."""
    Kv = vggt_intrinsics(Ks, frame)
    with single_thread():
        _, depth, _ = render_views(layout, viewmats, Kv, frame.input_hw)
    pose_enc = encode_pose(similarity_world(viewmats, scale, seed), Kv.double(), frame.input_hw).float()
    conf = torch.ones(depth.shape) if conf is None else conf
    return pose_enc[None], (scale * depth)[None, ..., None], conf[None]
