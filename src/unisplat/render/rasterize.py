"""``rasterize``: gsplat-compatible differentiable Gaussian splatting (pure torch, CPU and CUDA)."""

from __future__ import annotations

import math
from typing import Any

import torch
from jaxtyping import Float
from torch import Tensor

from unisplat.render.composite import composite
from unisplat.render.projection import project_gaussians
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
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    backgrounds: Float[Tensor, "... c d"] | None = None,
    render_mode: str = "RGB",
    rasterize_mode: str = "classic",
    backend: str = "torch",
    tile_size: int | None = None,
) -> tuple[Float[Tensor, "... c h w x"], Float[Tensor, "... c h w 1"], dict[str, Any]]:
    """Render Gaussians into every camera of their batch element (gsplat 1.5.3 ``rasterization`` semantics).

    Args:
        means: world-space centres. quats: wxyz rotations (normalised here). scales: activated std-devs.
        opacities: activated opacities. colors: any number D of channels, shared by the cameras
            ([..., N, D]) or per camera ([..., C, N, D]).
        viewmats: world-to-camera extrinsics. Ks: pixel intrinsics (pixel centres at +0.5).
        width, height: image size in pixels.
        near_plane, far_plane: depth range; Gaussians with camera z outside it are culled.
        eps2d: screen-space dilation added to the 2-D covariance diagonal.
        backgrounds: [..., C, D] colour behind the Gaussians (depth channels always get 0).
        render_mode: "RGB" (the D channels), "D" (accumulated depth), "ED" (expected depth = D / alpha),
            "RGB+D" or "RGB+ED" (depth appended as the last channel).
        rasterize_mode: "classic", or "antialiased" (opacity × sqrt(det Σ2d / det(Σ2d + eps2d·I))).
        backend: "torch" (this module) or "gsplat" (CUDA kernels; needs the gsplat package and CUDA).
        tile_size: tile edge in pixels; None picks the backend's fastest (torch: 8 on CPU, 16 on CUDA;
            gsplat: 16). Every pixel a Gaussian can reach with α ≥ 1/255 lies inside its radius box, so the
            tile size changes the work split, never the image.

    Returns:
        render_colors [..., C, H, W, X], render_alphas [..., C, H, W, 1] and meta (radii, means2d, depths,
        conics, opacities, tile sizes, ...). Computation runs in fp32 (fp64 inputs stay fp64), even under
        autocast.
    """
    check_options(width, height, near_plane, far_plane, eps2d, render_mode, rasterize_mode, backend, tile_size)
    check_tensors(means, quats, scales, opacities, colors, viewmats, Ks, backgrounds, render_mode)
    options = dict(near_plane=near_plane, far_plane=far_plane, eps2d=eps2d, render_mode=render_mode,
                   rasterize_mode=rasterize_mode)  # fmt: skip
    if backend == "gsplat":
        from unisplat.render.gsplat_backend import rasterize_gsplat

        return rasterize_gsplat(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                                backgrounds=backgrounds, tile_size=tile_size, **options)  # fmt: skip
    dtype = torch.float64 if means.dtype == torch.float64 else torch.float32
    cast = [x.to(dtype) for x in (means, quats, scales, opacities, colors, viewmats, Ks)]
    bg = None if backgrounds is None else backgrounds.to(dtype)
    if tile_size is None:
        tile_size = 16 if means.device.type == "cuda" else 8
    with torch.autocast(device_type=means.device.type, enabled=False):
        return _rasterize_torch(*cast, width, height, backgrounds=bg, tile_size=tile_size, **options)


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


def _rasterize_torch(means, quats, scales, opacities, colors, viewmats, Ks, width, height, *, near_plane,
                     far_plane, eps2d, backgrounds, render_mode, rasterize_mode, tile_size):  # fmt: skip
    batch, n, n_cams = means.shape[:-2], means.shape[-2], viewmats.shape[-3]
    proj = project_gaussians(means, quats, scales, viewmats, Ks, width, height, near_plane, far_plane, eps2d)
    opac = opacities.unsqueeze(-2).expand(*proj.depths.shape)
    if rasterize_mode == "antialiased":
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
