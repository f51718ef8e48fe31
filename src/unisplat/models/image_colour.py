"""Colour from the input images: the appearance shortcut and the render background (model options).

* :func:`image_shortcut` — each appearance Gaussian's colour starts from the input pixel it lands on in its own
  view: rgb = σ(logit(I_src(π(μ))) + θ), θ the appearance head's colour logit. pixelSplat, MVSplat and NoPoSplat
  feed the image into their Gaussian heads for the same reason; the paper's G_app predicts θ alone.
* :func:`context_mean_background` — the mean colour of a scene's input views, shown where no Gaussian covers a
  pixel (instead of black).
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor

from unisplat.geometry.camera import project
from unisplat.types import Cameras, Gaussians

BACKGROUNDS = ("black", "context_mean")
COLOUR_EPS = 1e-3  # image colours are clamped to [eps, 1 − eps] before the logit


def source_colours(
    images: Float[Tensor, "b v 3 h w"], means: Float[Tensor, "b n 3"], cameras: Cameras
) -> Float[Tensor, "b n 3"]:
    """The image colour at each Gaussian centre's projection into its own view (bilinear, border-clamped).

    The n Gaussians are flattened view-major (``n = v · m``, as every head returns them), so Gaussian j belongs
    to view ``j // m``. Pixel centres sit at +0.5 (DESIGN §3); a centre on or behind the camera plane (z ≤ 0)
    takes the border colour on its side (its direction from the principal point, pushed out of the image: the
    division by a negative z would mirror it onto an interior pixel).
    """
    b, v, _, h, w = images.shape
    n = means.shape[1]
    if n % v or cameras.viewmats.shape[:2] != (b, v):
        raise ValueError(
            f"source_colours: {n} Gaussians do not split view-major over {v} views, or cameras "
            f"{tuple(cameras.viewmats.shape)} do not match images {tuple(images.shape)}"
        )
    per_view = means.reshape(b, v, n // v, 3)
    px, z = project(per_view, cameras.Ks, cameras.viewmats)  # [b, v, m, 2], [b, v, m]
    principal = cameras.Ks[..., None, :2, 2]  # [b, v, 1, 2]
    behind = (z <= 0)[..., None]
    px = torch.where(behind, principal - (px - principal) * 1e6, px)  # un-mirrored, far outside: the border
    scale = px.new_tensor([2.0 / w, 2.0 / h])
    grid = (px * scale - 1.0).reshape(b * v, 1, n // v, 2)
    sampled = F.grid_sample(
        images.reshape(b * v, 3, h, w).to(grid.dtype), grid, mode="bilinear", padding_mode="border",
        align_corners=False,
    )  # [b·v, 3, 1, m]
    return sampled[:, :, 0].transpose(1, 2).reshape(b, n, 3)


def image_shortcut(g_app: Gaussians, images: Float[Tensor, "b v 3 h w"], cameras: Cameras) -> Gaussians:
    """G_app with rgb = σ(logit(c_src) + logit(rgb_head)): the head's colour becomes a residual on the source
    colour c_src (:func:`source_colours`, sampled where the centre projects at ``cameras``; the sample position
    carries no gradient, so the shortcut never moves the geometry). A head colour of 0.5 keeps c_src."""
    with torch.no_grad():
        colour = source_colours(images, g_app.means.detach(), Cameras(cameras.viewmats.detach(), cameras.Ks.detach(), cameras.hw))
    rgb = g_app.features["rgb"]
    residual = torch.logit(rgb.float().clamp(COLOUR_EPS, 1 - COLOUR_EPS))
    base = torch.logit(colour.float().clamp(COLOUR_EPS, 1 - COLOUR_EPS))
    return dataclasses.replace(g_app, features={**g_app.features, "rgb": torch.sigmoid(base + residual).to(rgb.dtype)})


def context_mean_background(images: Float[Tensor, "b v 3 h w"]) -> Float[Tensor, "b 3"]:
    """The mean colour over a scene's input views."""
    return images.float().mean(dim=(1, 3, 4))


__all__ = ["BACKGROUNDS", "context_mean_background", "image_shortcut", "source_colours"]
