"""``rasterize``: gsplat-compatible differentiable Gaussian splatting (pure torch, CPU and CUDA)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import torch
from jaxtyping import Float
from torch import Tensor

from unisplat.render.composite import composite
from unisplat.render.projection import project_gaussians
from unisplat.render.settings import RasterSettings
from unisplat.render.tiles import bin_gaussians
from unisplat.render.validation import check_options, check_tensors


def rasterize(
    means: Float[Tensor, "... n 3"],
    quats: Float[Tensor, "... n 4"],
    scales: Float[Tensor, "... n 3"],
    opacities: Float[Tensor, "... n"],
    colors: Float[Tensor, "... n d"],
    viewmats: Float[Tensor, "... c 4 4"],
    Ks: Float[Tensor, "... c 3 3"],
    width: int,
    height: int,
    *,
    backgrounds: Float[Tensor, "... c d"] | None = None,
    render_mode: str = "RGB",
    settings: RasterSettings | None = None,
    **options: Any,
) -> tuple[Float[Tensor, "... c h w x"], Float[Tensor, "... c h w 1"], dict[str, Any]]:
    """Render Gaussians into every camera of their batch element (gsplat 1.5.3 ``rasterization`` semantics).

    Args:
        means: world-space centres. quats: wxyz rotations (normalised here). scales: activated std-devs.
        opacities: activated opacities. colors: any number D of channels, shared by the cameras
            ([..., N, D]) or per camera ([..., C, N, D]).
        viewmats: world-to-camera extrinsics. Ks: pixel intrinsics (pixel centres at +0.5).
        width, height: image size in pixels.
        backgrounds: [..., C, D] colour behind the Gaussians (depth channels always get 0).
        render_mode: "RGB" (the D channels), "D" (accumulated depth), "ED" (expected depth = D / alpha),
            "RGB+D" or "RGB+ED" (depth appended as the last channel).
        settings: the rasterizer options (:class:`~unisplat.render.settings.RasterSettings`; default its defaults).
        **options: single ``RasterSettings`` fields overriding ``settings`` (``near_plane``, ``far_plane``,
            ``eps2d``, ``rasterize_mode``, ``backend``, ``tile_size``, ``check_finite``), as gsplat's
            ``rasterization`` takes them.

    Returns:
        render_colors [..., C, H, W, X], render_alphas [..., C, H, W, 1] and meta (radii, means2d, depths,
        conics, opacities, tile sizes, ...). Computation runs in fp32 (fp64 inputs stay fp64), even under
        autocast.
    """
    try:
        settings = dataclasses.replace(settings or RasterSettings(), **options)
    except TypeError as err:
        known = [f.name for f in dataclasses.fields(RasterSettings)]
        raise ValueError(f"rasterize: unknown option(s) {sorted(options)}; RasterSettings has {known}") from err
    check_options(width, height, render_mode)
    check_tensors(means, quats, scales, opacities, colors, viewmats, Ks, backgrounds, render_mode,
                  finite=settings.check_finite)  # fmt: skip
    if settings.backend == "gsplat":
        from unisplat.render.gsplat_backend import rasterize_gsplat

        return rasterize_gsplat(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                                backgrounds=backgrounds, render_mode=render_mode, settings=settings)  # fmt: skip
    dtype = torch.float64 if means.dtype == torch.float64 else torch.float32
    cast = [x.to(dtype) for x in (means, quats, scales, opacities, colors, viewmats, Ks)]
    bg = None if backgrounds is None else backgrounds.to(dtype)
    tile_size = settings.tile_size or (16 if means.device.type == "cuda" else 8)
    with torch.autocast(device_type=means.device.type, enabled=False):
        return _rasterize_torch(*cast, width, height, backgrounds=bg, render_mode=render_mode,
                                settings=settings, tile_size=tile_size)  # fmt: skip


def composited_channels(colors: Tensor, depths: Tensor, backgrounds: Tensor | None, render_mode: str):
    """The composited channels per camera [..., C, N, X] and their backgrounds [..., C, X] (gsplat rules)."""
    if colors.dim() == depths.dim():  # [..., N, D]: shared by every camera
        colors = colors.unsqueeze(-3).expand(*depths.shape, colors.shape[-1])
    if render_mode in ("D", "ED"):
        return depths.unsqueeze(-1), None
    if render_mode in ("RGB+D", "RGB+ED"):
        colors = torch.cat([colors, depths.unsqueeze(-1)], dim=-1)
        if backgrounds is not None:
            backgrounds = torch.cat([backgrounds, backgrounds.new_zeros(*backgrounds.shape[:-1], 1)], dim=-1)
    return colors, backgrounds


def _rasterize_torch(means, quats, scales, opacities, colors, viewmats, Ks, width, height, *, backgrounds,
                     render_mode, settings: RasterSettings, tile_size: int):  # fmt: skip
    batch, n, n_cams = means.shape[:-2], means.shape[-2], viewmats.shape[-3]
    s = settings
    proj = project_gaussians(means, quats, scales, viewmats, Ks, width, height, s.near_plane, s.far_plane, s.eps2d)
    opac = opacities.unsqueeze(-2).expand(*proj.depths.shape)
    if s.rasterize_mode == "antialiased":
        opac = opac * proj.compensations
    channels, bg = composited_channels(colors, proj.depths, backgrounds, render_mode)
    images = math.prod(batch) * n_cams
    binning = bin_gaussians(
        proj.means2d.reshape(images, n, 2), proj.radii.reshape(images, n, 2), proj.depths.reshape(images, n),
        width, height, tile_size, conics=proj.conics.reshape(images, n, 3), opacities=opac.reshape(images, n),
    )  # fmt: skip
    image, alpha = composite(
        proj.means2d.reshape(images, n, 2), proj.conics.reshape(images, n, 3), opac.reshape(images, n),
        channels.reshape(images, n, channels.shape[-1]), binning, height, width,
        backgrounds=None if bg is None else bg.reshape(images, -1), expected_depth=render_mode.endswith("ED"),
    )  # fmt: skip
    meta = {
        "radii": proj.radii, "means2d": proj.means2d, "depths": proj.depths, "conics": proj.conics,
        "opacities": opac, "compensations": proj.compensations,
        "tile_width": binning.tiles_w, "tile_height": binning.tiles_h,
        "tile_size": tile_size, "width": width, "height": height, "n_cameras": n_cams,
        "n_intersections": int(binning.flat_ids.numel()),
    }  # fmt: skip
    return image.reshape(*batch, n_cams, height, width, -1), alpha.reshape(*batch, n_cams, height, width, 1), meta
