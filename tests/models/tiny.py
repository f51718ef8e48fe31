"""A tiny UniSplat and a small, geometrically consistent batch for the model and task tests.

The batch is a textured plane seen by ``v`` cameras (view 0 = identity, the others turned and shifted
a little); the teacher fields are exact: pose encodings, points in view 0's frame, unit confidence and
smooth semantic features of the plane position.
"""

from __future__ import annotations

import functools
import math

import torch

from unisplat.geometry.camera import camera_rays, encode_pose, intrinsics_from_fov
from unisplat.models.decoder import MultiViewDecoder
from unisplat.models.encoder import ENCODER_SIZES, MultiViewEncoder
from unisplat.models.heads.camera import CameraHead
from unisplat.models.heads.gaussians import ChildGaussianHead
from unisplat.models.heads.point import DPTPointHead
from unisplat.models.unisplat import UniSplat
from unisplat.types import Batch, Cameras, Teacher

P = functools.partial
TINY_GRID = (4, 4)
# the tiny network as injected parts (the unit tests' size; configs/pretrain/tiny.yaml is the CPU demo's)
TINY_MODEL = dict(
    image_size=(32, 32),
    encoder=P(MultiViewEncoder, **{**ENCODER_SIZES["vit_tiny_test"], "gaussian_grid": TINY_GRID}),
    decoder=P(MultiViewDecoder, embed_dim=64, depth=2, num_heads=4),
    camera_coarse=P(CameraHead, trunk_depth=1, iterations=2),
    gaussian_sem=P(ChildGaussianHead, children=2),
    gaussian_app=P(ChildGaussianHead, children=2),
    point_head=P(DPTPointHead, features=16),
    teacher_sem_dim=16,
)


def tiny_model(seed: int = 0, **overrides) -> UniSplat:
    """The tiny UniSplat; ``overrides`` are UniSplat arguments (e.g. ``view_flow="view_flow"``)."""
    torch.manual_seed(seed)
    return UniSplat(**{**TINY_MODEL, **overrides})


def _rotation_y(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def tiny_batch(b: int = 2, v: int = 2, hw: tuple[int, int] = (32, 32), sem_dim: int = 16, seed: int = 0) -> Batch:
    gen = torch.Generator().manual_seed(seed)
    h, w = hw
    viewmats = torch.eye(4).repeat(b, v, 1, 1)
    for i in range(b):
        for j in range(1, v):
            viewmats[i, j, :3, :3] = _rotation_y(math.radians(4.0 * j + i))
            viewmats[i, j, :3, 3] = torch.tensor([-0.25 * j, 0.05 * i, 0.0])
    fov = torch.full((b, v), math.radians(55.0))
    Ks = intrinsics_from_fov(fov, fov, hw)
    origins, dirs = camera_rays(Ks, viewmats, h, w)  # dirs have unit camera z
    plane_z = (2.5 + 0.3 * torch.rand(b, generator=gen)).view(b, 1, 1, 1)
    depth = (plane_z - origins[..., None, None, 2]) / dirs[..., 2]  # [b, v, h, w]
    points = origins[..., None, None, :] + depth[..., None] * dirs  # [b, v, h, w, 3]
    x, y = points[..., 0], points[..., 1]
    images = torch.stack([0.5 + 0.4 * torch.sin(4 * x), 0.5 + 0.4 * torch.cos(3 * y), 0.5 + 0.3 * torch.sin(2 * (x + y))], 2)
    basis = torch.randn(6, sem_dim, generator=gen)
    feats = torch.stack([torch.sin(2 * x), torch.cos(2 * x), torch.sin(2 * y), torch.cos(2 * y), x, y], -1) @ basis
    sem = torch.nn.functional.avg_pool2d(feats.permute(0, 1, 4, 2, 3).reshape(b * v, sem_dim, h, w), 2)
    teacher = Teacher(
        pose_enc=encode_pose(viewmats, Ks, hw),
        points=points,
        conf=torch.ones(b, v, h, w),
        sem=sem.reshape(b, v, sem_dim, h // 2, w // 2),
    )
    return Batch(
        images=images.clamp(0, 1),
        cameras=Cameras(viewmats, Ks, hw),
        n_context=v,
        view_ids=torch.arange(v).expand(b, v),
        keys=[f"plane{i}" for i in range(b)],
        depth=depth,
        teacher=teacher,
    )
