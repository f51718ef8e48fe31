"""Downstream task heads on :class:`~unisplat.tasks.downstream.backbone.BackboneFeatures`.

Every head is built as ``Head(in_dims, **init_args)``: the task passes the backbone's layer widths, the
config gives the rest (``head: {class_path: ..., init_args: ...}``). ``forward(features, image_hw)`` returns
a per-view prediction at the image size.

- :class:`DPTDepthHead`: DPT (Ranftl et al., 2021) over up to four layers — each layer's patch tokens
  reassembled at 4×, 2×, 1×, ½× the patch grid, fused coarse-to-fine with the point head's fusion blocks,
  upsampled to the image — predicting log-depth around ``init_depth`` (depth = init_depth · e^x > 0).
- :class:`LinearDepthHead` / :class:`LinearSegmentationHead`: the linear probe, a 1×1 convolution on one
  layer's patch tokens, bilinearly upsampled to the image (log-depth, or class logits).
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor, nn

from unisplat.models.heads.point import RESAMPLE_FACTORS, FusionBlock
from unisplat.tasks.downstream.backbone import BackboneFeatures

MAX_LOG_DEPTH = 10.0  # |log-depth residual| is clamped here (keeps exp finite)


class DownstreamHead(nn.Module):
    """Base of the downstream heads: ``Head(in_dims, **init_args)``, ``forward(features, image_hw)`` -> per-view
    prediction ``[b, v, ...]`` at ``image_hw`` (what the task's loss and metrics read)."""


def _token_map(tokens: Float[Tensor, "b v p c"], grid_hw: tuple[int, int]) -> Float[Tensor, "bv c gh gw"]:
    b, v, p, c = tokens.shape
    if p != grid_hw[0] * grid_hw[1]:
        raise ValueError(f"downstream head: {p} patch tokens do not fill a {grid_hw[0]}x{grid_hw[1]} grid")
    return tokens.reshape(b * v, *grid_hw, c).permute(0, 3, 1, 2)


def _resample(channels: int, factor: float) -> nn.Module:
    if factor > 1:
        return nn.ConvTranspose2d(channels, channels, int(factor), stride=int(factor))
    if factor < 1:
        return nn.Conv2d(channels, channels, 3, stride=int(round(1 / factor)), padding=1)
    return nn.Identity()


def _depth_from_log(x: Tensor, init_depth: float) -> Tensor:
    return init_depth * torch.exp(x.float().clamp(-MAX_LOG_DEPTH, MAX_LOG_DEPTH))


class DPTDepthHead(DownstreamHead):
    """Dense depth from 1–4 backbone layers (shallow first), DPT style.

    Args:
        in_dims: width of each backbone layer (given by the task).
        features: width of the fusion path.
        layer_channels: channels of each reassembled layer; None = ``features`` · (1, 2, 4, 4)[: layers].
        init_depth: the depth every pixel starts at (the scene scale of the data).
    """

    def __init__(
        self,
        in_dims: Sequence[int],
        features: int = 256,
        layer_channels: Sequence[int] | None = None,
        init_depth: float = 2.0,
    ) -> None:
        super().__init__()
        n = len(in_dims)
        if not 1 <= n <= len(RESAMPLE_FACTORS):
            raise ValueError(f"DPTDepthHead: 1 to {len(RESAMPLE_FACTORS)} backbone layers supported, got {n}")
        channels = list(layer_channels) if layer_channels is not None else [features * m for m in (1, 2, 4, 4)][:n]
        if len(channels) != n:
            raise ValueError(f"DPTDepthHead: layer_channels has {len(channels)} entries for {n} backbone layers")
        if init_depth <= 0:
            raise ValueError(f"DPTDepthHead: init_depth must be > 0, got {init_depth}")
        self.init_depth = float(init_depth)
        self.norms = nn.ModuleList(nn.LayerNorm(d, eps=1e-6) for d in in_dims)
        self.project = nn.ModuleList(nn.Conv2d(d, c, 1) for d, c in zip(in_dims, channels))
        self.resize = nn.ModuleList(_resample(c, f) for c, f in zip(channels, RESAMPLE_FACTORS))
        self.layer_rn = nn.ModuleList(nn.Conv2d(c, features, 3, padding=1, bias=False) for c in channels)
        self.fusion = nn.ModuleList(FusionBlock(features, fuse=i < n - 1) for i in range(n))
        self.out = nn.Sequential(
            nn.Conv2d(features, max(features // 2, 8), 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(max(features // 2, 8), 1, 1),
        )
        nn.init.zeros_(self.out[-1].bias)  # starts near init_depth

    def forward(self, features: BackboneFeatures, image_hw: tuple[int, int]) -> Float[Tensor, "b v h w"]:
        """Per-view metric depth (> 0) at ``image_hw``."""
        if len(features.layers) != len(self.norms):
            raise ValueError(f"DPTDepthHead: expected {len(self.norms)} layers, got {len(features.layers)}")
        b, v = features.layers[0].shape[:2]
        maps = []
        for i, tokens in enumerate(features.layers):
            x = _token_map(self.norms[i](tokens), features.grid_hw)
            maps.append(self.layer_rn[i](self.resize[i](self.project[i](x))))
        path = None
        for i in reversed(range(len(maps))):  # deepest (coarsest) first
            size = maps[i - 1].shape[-2:] if i > 0 else tuple(2 * s for s in maps[0].shape[-2:])
            path = self.fusion[i](path, maps[i], tuple(size))
        x = F.interpolate(path, size=tuple(image_hw), mode="bilinear", align_corners=False)
        x = self.out(x)[:, 0]  # [b*v, h, w] log-depth residual
        return _depth_from_log(x, self.init_depth).reshape(b, v, *image_hw)


class _LinearProbe(DownstreamHead):
    def __init__(self, in_dims: Sequence[int], out_channels: int, layer: int) -> None:
        super().__init__()
        if not -len(in_dims) <= layer < len(in_dims):
            raise ValueError(f"linear probe: layer {layer} outside the backbone's {len(in_dims)} layers")
        self.layer = layer
        self.linear = nn.Conv2d(in_dims[layer], out_channels, 1)

    def logits(self, features: BackboneFeatures, image_hw: tuple[int, int]) -> Float[Tensor, "b v k h w"]:
        tokens = features.layers[self.layer]
        b, v = tokens.shape[:2]
        x = self.linear(_token_map(tokens, features.grid_hw))
        x = F.interpolate(x.float(), size=tuple(image_hw), mode="bilinear", align_corners=False)
        return x.reshape(b, v, -1, *image_hw)


class LinearDepthHead(_LinearProbe):
    """Linear depth probe: a 1×1 convolution of one layer's patch tokens to log-depth, upsampled bilinearly.

    Args:
        in_dims: width of each backbone layer (given by the task).
        layer: which backbone layer it reads (default the last).
        init_depth: the depth every pixel starts at.
    """

    def __init__(self, in_dims: Sequence[int], layer: int = -1, init_depth: float = 2.0) -> None:
        super().__init__(in_dims, 1, layer)
        if init_depth <= 0:
            raise ValueError(f"LinearDepthHead: init_depth must be > 0, got {init_depth}")
        self.init_depth = float(init_depth)
        nn.init.normal_(self.linear.weight, std=0.1 / math.sqrt(in_dims[layer]))
        nn.init.zeros_(self.linear.bias)

    def forward(self, features: BackboneFeatures, image_hw: tuple[int, int]) -> Float[Tensor, "b v h w"]:
        return _depth_from_log(self.logits(features, image_hw)[:, :, 0], self.init_depth)


class LinearSegmentationHead(_LinearProbe):
    """Linear segmentation probe: a 1×1 convolution of one layer's patch tokens to class logits (class id k ≥ 1
    is channel k − 1), upsampled bilinearly as the OVSS protocol upsamples its logits.

    Args:
        in_dims: width of each backbone layer (given by the task).
        num_classes: K (8 for the LSM classes).
        layer: which backbone layer it reads (default the last).
    """

    def __init__(self, in_dims: Sequence[int], num_classes: int = 8, layer: int = -1) -> None:
        super().__init__(in_dims, num_classes, layer)
        self.num_classes = num_classes
        nn.init.normal_(self.linear.weight, std=1.0 / math.sqrt(in_dims[layer]))
        nn.init.zeros_(self.linear.bias)

    def forward(self, features: BackboneFeatures, image_hw: tuple[int, int]) -> Float[Tensor, "b v k h w"]:
        return self.logits(features, image_hw)


__all__ = ["DownstreamHead", "DPTDepthHead", "LinearDepthHead", "LinearSegmentationHead"]
