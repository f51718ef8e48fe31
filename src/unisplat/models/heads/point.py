"""DPT point head (paper §3.4; DESIGN §5.7): several decoder layers → per-view point maps P in the
first-context-view frame and a confidence U ≥ 1.

DPT (Ranftl et al., 2021) as VGGT uses it: each chosen layer's patch tokens are reassembled into a
feature map at 4×, 2×, 1× and ½× the patch grid, fused coarse-to-fine by residual convolution units, and
upsampled to the image size. Points use VGGT's ``inv_log`` activation sign(x)(e^|x| − 1) as a residual on a
fixed prior — the pixel rays of the camera heads' starting camera (identity pose, ``prior_fov_deg``)
at ``prior_depth`` — so the points start where the coarse Gaussians start and the recalibration's depth
test (DESIGN §5.8) has valid pixels from the first step. The confidence is 1 + e^x (``expp1``).
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor, nn

from unisplat.geometry.camera import intrinsics_from_fov, unproject
from unisplat.composition import records_init
from unisplat.registry import HEADS

RESAMPLE_FACTORS = (4.0, 2.0, 1.0, 0.5)


def _resample(channels: int, factor: float) -> nn.Module:
    if factor > 1:
        k = int(factor)
        return nn.ConvTranspose2d(channels, channels, k, stride=k)
    if factor < 1:
        return nn.Conv2d(channels, channels, 3, stride=int(round(1 / factor)), padding=1)
    return nn.Identity()


class ResidualConvUnit(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FusionBlock(nn.Module):
    """Fuse the running path with one reassembled layer, refine, and upsample to the next layer's size."""

    def __init__(self, channels: int, fuse: bool = True) -> None:
        super().__init__()
        self.skip_unit = ResidualConvUnit(channels) if fuse else None
        self.unit = ResidualConvUnit(channels)
        self.out = nn.Conv2d(channels, channels, 1)

    def forward(self, path: Tensor | None, skip: Tensor, size: tuple[int, int]) -> Tensor:
        x = skip if path is None or self.skip_unit is None else self.skip_unit(skip) + path
        x = self.unit(x)
        return self.out(F.interpolate(x, size=size, mode="bilinear", align_corners=False))


def inverse_log(x: Tensor) -> Tensor:
    """VGGT's ``inv_log`` activation: sign(x)·(exp(|x|) − 1)."""
    return torch.sign(x) * torch.expm1(x.abs())


@HEADS.register("dpt_point")
@records_init
class DPTPointHead(nn.Module):
    """Dense point-map head over ``num_layers`` decoder layers.

    Args:
        dim: decoder token width.
        num_layers: decoder layers consumed (shallow first; a composed model supplies its decoder's count).
        prior_depth: depth of the prior point map (None or 0: no prior, points = inv_log(x) as in VGGT; a
            composed model supplies its ``init_depth``).
        features: width of the fusion path.
        layer_channels: channels of each reassembled layer (``num_layers`` entries); None = ``features`` ×
            (1, 2, 4, 4), cut to ``num_layers``.
        max_log_magnitude: |pre-activation| of the point coordinates is clamped here (keeps exp finite).
        prior_fov_deg: field of view of the prior's camera, degrees.
    """

    def __init__(
        self,
        dim: int,
        num_layers: int = 4,
        prior_depth: float | None = None,
        features: int = 256,
        layer_channels: Sequence[int] | None = None,
        max_log_magnitude: float = 10.0,
        prior_fov_deg: float = 60.0,
    ) -> None:
        super().__init__()
        if layer_channels is None:
            layer_channels = [features * m for m in (1, 2, 4, 4)][:num_layers]
        if len(layer_channels) != num_layers:
            raise ValueError(f"DPTPointHead: layer_channels {list(layer_channels)} must have num_layers = {num_layers} entries")
        self.prior_depth, self.prior_fov_deg = prior_depth, float(prior_fov_deg)
        if len(layer_channels) > len(RESAMPLE_FACTORS) or not layer_channels:
            raise ValueError(f"DPTPointHead: 1 to {len(RESAMPLE_FACTORS)} layers supported, got {len(layer_channels)}")
        self.n_layers = len(layer_channels)
        self.max_log_magnitude = max_log_magnitude
        self.factors = RESAMPLE_FACTORS[: self.n_layers]
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.project = nn.ModuleList(nn.Conv2d(dim, c, 1) for c in layer_channels)
        self.resize = nn.ModuleList(_resample(c, f) for c, f in zip(layer_channels, self.factors))
        self.layer_rn = nn.ModuleList(nn.Conv2d(c, features, 3, padding=1, bias=False) for c in layer_channels)
        # the deepest block starts the path, so only the others fuse a skip connection
        self.fusion = nn.ModuleList(FusionBlock(features, fuse=i < self.n_layers - 1) for i in range(self.n_layers))
        self.out_conv1 = nn.Conv2d(features, features // 2, 3, padding=1)
        self.out_conv2 = nn.Sequential(
            nn.Conv2d(features // 2, 32, 3, padding=1), nn.ReLU(), nn.Conv2d(32, 4, 1)
        )

    def forward(
        self,
        layers: Sequence[Float[Tensor, "b v p c"]],
        grid_hw: tuple[int, int],
        image_hw: tuple[int, int],
    ) -> tuple[Float[Tensor, "b v h w 3"], Float[Tensor, "b v h w"]]:
        """Point maps and confidences (≥ 1) at ``image_hw`` from patch-token layers on a ``grid_hw`` grid."""
        if len(layers) != self.n_layers:
            raise ValueError(f"DPTPointHead: expected {self.n_layers} layers, got {len(layers)}")
        b, v, p, _ = layers[0].shape
        gh, gw = grid_hw
        if p != gh * gw:
            raise ValueError(f"DPTPointHead: {p} patch tokens do not fill a {gh}x{gw} grid")
        maps = []
        for i, tokens in enumerate(layers):
            x = self.norm(tokens).reshape(b * v, gh, gw, -1).permute(0, 3, 1, 2)
            maps.append(self.layer_rn[i](self.resize[i](self.project[i](x))))
        path = None
        for i in reversed(range(self.n_layers)):  # deepest (coarsest) first
            target = maps[i - 1].shape[-2:] if i > 0 else tuple(2 * s for s in maps[0].shape[-2:])
            path = self.fusion[i](path, maps[i], tuple(target))
        x = self.out_conv1(path)
        x = F.interpolate(x, size=tuple(image_hw), mode="bilinear", align_corners=False)
        x = self.out_conv2(x).float()  # [b*v, 4, h, w]
        h, w = image_hw
        x = x.reshape(b, v, 4, h, w).permute(0, 1, 3, 4, 2)
        points = inverse_log(x[..., :3].clamp(-self.max_log_magnitude, self.max_log_magnitude))
        if self.prior_depth:
            points = points + self.prior_points(image_hw, x.device)
        conf = 1.0 + torch.exp(x[..., 3].clamp(max=self.max_log_magnitude))
        return points, conf

    def prior_points(self, image_hw: tuple[int, int], device: torch.device) -> Float[Tensor, "h w 3"]:
        """Pixel rays of an identity camera with ``prior_fov_deg`` FoV at ``prior_depth`` (camera = world frame)."""
        fov = torch.full((), math.radians(self.prior_fov_deg), dtype=torch.float32, device=device)
        K = intrinsics_from_fov(fov, fov, tuple(image_hw))
        depth = torch.full(tuple(image_hw), float(self.prior_depth), device=device)
        return unproject(depth, K)


__all__ = ["DPTPointHead", "inverse_log"]
