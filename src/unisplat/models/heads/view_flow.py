"""Cross-view flow tokens for the camera heads: where each patch of a view is found in the reference view.

An optional aid for short training runs (``UniSplat(view_flow=...)``; off in the paper configuration).
A camera head that regresses the relative pose from camera tokens alone has to discover cross-view
matching first; on the tiny CPU budget it never gets there and predicts the mean (identity) rotation. The
flow descriptor hands it the matching directly: every view is cut into overlapping patches (side = an
eighth of the image, stride half of that), each patch is zero-mean / unit-norm normalised, and view v's
patches are soft-matched against view 0's by cosine similarity (softmax at ``temperature``). Per patch the
descriptor holds the expected displacement to its match in normalised image coordinates (x_n = 2u/W − 1)
and the match's probability; a linear layer + LayerNorm maps the ``n·3`` numbers to one token per view,
which the model adds to the camera tokens of both camera heads. The descriptor has no parameters and sees
only the input images (no pose, no ground truth); view 0 matched against itself gives ~zero displacement.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor, nn

from unisplat.composition import records_init
from unisplat.registry import HEADS


def patch_layout(image_hw: tuple[int, int]) -> tuple[int, int, tuple[int, int]]:
    """(patch side, stride, (rows, cols)) of the flow patches for an image: side = max(H, W) // 8, stride = side // 2."""
    h, w = int(image_hw[0]), int(image_hw[1])
    side = max(2, max(h, w) // 8)
    stride = max(1, side // 2)
    if h < side or w < side:
        raise ValueError(f"patch_layout: image {h}x{w} is smaller than a flow patch of {side} px")
    return side, stride, ((h - side) // stride + 1, (w - side) // stride + 1)


def patch_centres(image_hw: tuple[int, int], device: torch.device | None = None) -> Float[Tensor, "n 2"]:
    """Normalised (x_n, y_n) centres of the flow patches, row-major (x_n = 2u/W − 1 for a pixel coordinate u)."""
    h, w = image_hw
    side, stride, (rows, cols) = patch_layout(image_hw)
    ys = (torch.arange(rows, device=device, dtype=torch.float32) * stride + side / 2) * 2 / h - 1
    xs = (torch.arange(cols, device=device, dtype=torch.float32) * stride + side / 2) * 2 / w - 1
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx, gy], dim=-1).reshape(-1, 2)


def normalised_patches(images: Float[Tensor, "b v 3 h w"]) -> Float[Tensor, "b v n d"]:
    """Overlapping patches of every view, each zero-mean and unit-norm over its 3·side² values."""
    b, v, _, h, w = images.shape
    side, stride, _ = patch_layout((h, w))
    x = F.unfold(images.reshape(b * v, 3, h, w).float(), side, stride=stride).transpose(1, 2)  # [bv, n, d]
    x = x - x.mean(dim=-1, keepdim=True)
    return F.normalize(x, dim=-1, eps=1e-6).reshape(b, v, x.shape[1], x.shape[2])


def view_flow(
    images: Float[Tensor, "b v 3 h w"], temperature: float = 0.02
) -> tuple[Float[Tensor, "b v n 2"], Float[Tensor, "b v n"]]:
    """Soft matches of every view's patches in view 0: expected displacement (normalised coordinates) and the
    match probability, per patch."""
    if images.ndim != 5 or images.shape[2] != 3:
        raise ValueError(f"view_flow: images must be [b, v, 3, h, w], got {tuple(images.shape)}")
    if temperature <= 0:
        raise ValueError(f"view_flow: temperature must be > 0, got {temperature}")
    patches = normalised_patches(images)  # [b, v, n, d]
    similarity = torch.einsum("bvnd,bmd->bvnm", patches, patches[:, 0]) / temperature
    weights = similarity.softmax(dim=-1)  # [b, v, n (view v), n (view 0)]
    centres = patch_centres(tuple(images.shape[-2:]), device=images.device)  # [n, 2]
    displacement = weights @ centres - centres  # [b, v, n, 2]
    return displacement, weights.amax(dim=-1)


@HEADS.register("view_flow")
@records_init
class ViewFlowTokens(nn.Module):
    """One token per view from the cross-view flow descriptor (see the module docstring).

    Args:
        image_hw: (H, W) of the input views (fixes the number of flow patches).
        dims: widths of the tokens to produce (one projection each, e.g. encoder and decoder width).
        temperature: softmax temperature of the cosine matching.
    """

    def __init__(self, image_hw: tuple[int, int], dims: tuple[int, ...], temperature: float = 0.02) -> None:
        super().__init__()
        if temperature <= 0:
            raise ValueError(f"ViewFlowTokens: temperature must be > 0, got {temperature}")
        self.image_hw, self.temperature = (int(image_hw[0]), int(image_hw[1])), float(temperature)
        _, _, (rows, cols) = patch_layout(self.image_hw)
        self.num_patches = rows * cols
        self.projections = nn.ModuleList(
            nn.Sequential(nn.Linear(3 * self.num_patches, d), nn.LayerNorm(d, eps=1e-6)) for d in dims
        )

    def forward(self, images: Float[Tensor, "b v 3 h w"]) -> list[Float[Tensor, "b v c"]]:
        """Flow tokens for each width of ``dims``, in order."""
        if tuple(images.shape[-2:]) != self.image_hw:
            raise ValueError(f"ViewFlowTokens: images must be {self.image_hw}, got {tuple(images.shape[-2:])}")
        with torch.autocast(images.device.type, enabled=False):
            displacement, confidence = view_flow(images, self.temperature)
        descriptor = torch.cat([displacement, confidence[..., None]], dim=-1).flatten(2)  # [b, v, n·3]
        return [proj(descriptor.to(proj[0].weight.dtype)) for proj in self.projections]


__all__ = ["ViewFlowTokens", "normalised_patches", "patch_centres", "patch_layout", "view_flow"]
