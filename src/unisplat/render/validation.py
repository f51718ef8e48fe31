"""Argument checks of ``rasterize``: shapes, devices, finiteness, option names — clear errors up front."""

from __future__ import annotations

import torch
from torch import Tensor

RENDER_MODES = ("RGB", "D", "ED", "RGB+D", "RGB+ED")


def _expect_shape(name: str, x: object, shape: tuple[int, ...], layout: str) -> None:
    if not isinstance(x, Tensor):
        raise ValueError(f"rasterize: {name} must be a tensor {layout}, got {type(x).__name__}")
    if tuple(x.shape) != shape:
        raise ValueError(f"rasterize: {name} must be {layout} = {shape}, got {tuple(x.shape)}")


def _expect_finite(named: dict[str, Tensor], finite: bool) -> None:
    """Every tensor is floating point and, when ``finite``, finite (one device sync for all of them)."""
    for name, x in named.items():
        if not x.is_floating_point():
            raise ValueError(f"rasterize: {name} must be a floating-point tensor, got {x.dtype}")
    if not finite:
        return
    finite = torch.stack([torch.isfinite(x).all() for x in named.values()]).tolist()
    for name, ok in zip(named, finite):
        if not ok:
            raise ValueError(f"rasterize: {name} contains NaN or Inf values")


def check_options(width, height, render_mode) -> None:
    """Validate the image size and render mode (the other options are checked by ``RasterSettings``)."""
    for name, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise ValueError(f"rasterize: {name} must be a positive int, got {value!r}")
    if render_mode not in RENDER_MODES:
        raise ValueError(f"rasterize: render_mode must be one of {RENDER_MODES}, got {render_mode!r}")


def check_tensors(means, quats, scales, opacities, colors, viewmats, Ks, backgrounds, render_mode,
                  finite: bool = True) -> None:  # fmt: skip
    """Validate shapes (gsplat layout, batch dims equal), dtypes, devices and (``finite``) finiteness of the
    tensor inputs."""
    if not isinstance(means, Tensor) or means.dim() < 2 or means.shape[-1] != 3:
        got = tuple(means.shape) if isinstance(means, Tensor) else type(means).__name__
        raise ValueError(f"rasterize: means must be [..., N, 3], got {got}")
    batch, n = tuple(means.shape[:-2]), means.shape[-2]
    if not isinstance(viewmats, Tensor) or viewmats.dim() < 3:
        raise ValueError("rasterize: viewmats must be a tensor [..., C, 4, 4]")
    c = viewmats.shape[-3]
    _expect_shape("quats", quats, (*batch, n, 4), "[..., N, 4]")
    _expect_shape("scales", scales, (*batch, n, 3), "[..., N, 3]")
    _expect_shape("opacities", opacities, (*batch, n), "[..., N]")
    _expect_shape("viewmats", viewmats, (*batch, c, 4, 4), "[..., C, 4, 4]")
    _expect_shape("Ks", Ks, (*batch, c, 3, 3), "[..., C, 3, 3]")
    if not isinstance(colors, Tensor) or colors.dim() < 2:
        raise ValueError("rasterize: colors must be a tensor [..., N, D] or [..., C, N, D]")
    d = colors.shape[-1]
    if tuple(colors.shape) not in ((*batch, n, d), (*batch, c, n, d)):
        raise ValueError(
            f"rasterize: colors must be [..., N, D] = {(*batch, n, d)} or [..., C, N, D] = {(*batch, c, n, d)}, "
            f"got {tuple(colors.shape)}"
        )
    named = {"means": means, "quats": quats, "scales": scales, "opacities": opacities, "colors": colors,
             "viewmats": viewmats, "Ks": Ks}  # fmt: skip
    if backgrounds is not None and render_mode.startswith("RGB"):
        _expect_shape("backgrounds", backgrounds, (*batch, c, d), "[..., C, D]")
        named["backgrounds"] = backgrounds
    for name, x in named.items():
        if x.device != means.device:
            raise ValueError(f"rasterize: {name} is on {x.device} but means is on {means.device}")
    _expect_finite(named, finite)
