"""Small random scenes for the renderer tests: Gaussians around the origin seen by cameras looking at it."""

from __future__ import annotations

import math

import torch

NAMES = ("means", "quats", "scales", "opacities", "colors", "viewmats", "Ks")


def look_at_viewmat(eye: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """World-to-camera 4×4 of an OpenCV camera at ``eye`` looking at ``target`` (y down)."""
    forward = torch.nn.functional.normalize(target - eye, dim=0)
    right = torch.nn.functional.normalize(torch.linalg.cross(forward, torch.tensor([0.0, -1.0, 0.0]).to(eye)), dim=0)
    down = torch.linalg.cross(forward, right)
    rot = torch.stack([right, down, forward])  # rows: camera axes in world coordinates
    view = torch.eye(4, dtype=eye.dtype)
    view[:3, :3] = rot
    view[:3, 3] = -rot @ eye
    return view


def random_scene(batch=(), cams=1, n=16, width=23, height=19, d=3, seed=0, dtype=torch.float32, max_opacity=0.95):
    """Dict of gsplat-layout tensors: Gaussians in a unit-ish ball, cameras ~3.5 units away, 60° FoV."""
    g = torch.Generator().manual_seed(seed)
    shape = (*batch, n)
    means = torch.randn(*shape, 3, generator=g) * 0.6
    quats = torch.randn(*shape, 4, generator=g)
    scales = torch.exp(torch.rand(*shape, 3, generator=g) * 1.6 - 2.6)  # 0.07 .. 0.37
    opacities = 0.1 + (max_opacity - 0.1) * torch.rand(*shape, generator=g)
    colors = torch.rand(*shape, d, generator=g)
    f = 0.5 * width / math.tan(math.radians(30))
    K = torch.tensor([[f, 0, width / 2 + 0.3], [0, f * 1.05, height / 2 - 0.2], [0, 0, 1]])
    views = []
    for _ in range(math.prod(batch) * cams):
        direction = torch.nn.functional.normalize(torch.randn(3, generator=g) * 0.3 + torch.tensor([0, 0, -1.0]), dim=0)
        target = torch.randn(3, generator=g) * 0.1
        views.append(look_at_viewmat(direction * 3.5, target))
    viewmats = torch.stack(views).reshape(*batch, cams, 4, 4)
    Ks = K.expand(*batch, cams, 3, 3).clone()
    scene = dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors, viewmats=viewmats, Ks=Ks)
    return {k: v.to(dtype) for k, v in scene.items()}
