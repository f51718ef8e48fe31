"""``backend="gsplat"``: the same ``rasterize`` call on gsplat's CUDA kernels (gsplat 1.5.3)."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from unisplat.render.settings import RasterSettings


def gsplat_status() -> str | None:
    """None when gsplat and a CUDA device are usable, else why not."""
    try:
        import gsplat  # noqa: F401
    except ImportError:
        return "the gsplat package is not installed (pip install gsplat==1.5.3)"
    if not torch.cuda.is_available():
        return "no CUDA device is available (gsplat rasterizes on CUDA only)"
    return None


def rasterize_gsplat(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, colors: Tensor,
                     viewmats: Tensor, Ks: Tensor, width: int, height: int, *, backgrounds: Tensor | None,
                     render_mode: str, settings: RasterSettings) -> tuple[Tensor, Tensor, dict[str, Any]]:  # fmt: skip
    """gsplat's ``rasterization`` (unpacked, fp32, autocast off) with ``rasterize``'s arguments."""
    problem = gsplat_status()
    if problem is not None:
        raise RuntimeError(f"rasterize(backend='gsplat'): {problem}; use backend='torch'")
    if means.device.type != "cuda":
        raise RuntimeError(f"rasterize(backend='gsplat') needs CUDA tensors, got tensors on {means.device}")
    from gsplat import rasterization

    s = settings
    f32 = [x.float() for x in (means, quats, scales, opacities, colors, viewmats, Ks)]
    with torch.autocast(device_type="cuda", enabled=False):
        return rasterization(
            *f32, width, height, near_plane=s.near_plane, far_plane=s.far_plane, eps2d=s.eps2d,
            backgrounds=None if backgrounds is None else backgrounds.float(), render_mode=render_mode,
            rasterize_mode=s.rasterize_mode, packed=False, tile_size=s.tile_size or 16,
        )  # fmt: skip
