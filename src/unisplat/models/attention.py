"""Transformer blocks and the alternating frame/global attention stack (VGGT-style) shared by encoder and decoder.

Parameter names follow timm's ``VisionTransformer`` blocks (``norm1``, ``attn.qkv``, ``attn.proj``, ``norm2``,
``mlp.fc1``, ``mlp.fc2``, ``ls1.gamma``) so pretrained ViT weights load one-to-one.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint


class Attention(nn.Module):
    """Multi-head self-attention through ``F.scaled_dot_product_attention`` with an optional key-padding mask."""

    def __init__(self, dim: int, num_heads: int, qkv_bias: bool = True) -> None:
        super().__init__()
        if dim % num_heads != 0:
            raise ValueError(f"Attention: dim {dim} must be divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Float[Tensor, "b n c"], key_valid: Bool[Tensor, "b n"] | None = None) -> Float[Tensor, "b n c"]:
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        mask = None if key_valid is None else key_valid[:, None, None, :]  # [b, 1, 1, n], True = attend
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2], attn_mask=mask)
        return self.proj(out.transpose(1, 2).reshape(b, n, c))


class LayerScale(nn.Module):
    """Per-channel residual scale (CaiT); ``gamma`` as timm names it."""

    def __init__(self, dim: int, init_value: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_value)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class Block(nn.Module):
    """Pre-norm transformer block: x + ls1(attn(norm1 x)), then x + ls2(mlp(norm2 x))."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, layer_scale: float | None = None) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls1 = LayerScale(dim, layer_scale) if layer_scale else nn.Identity()
        self.ls2 = LayerScale(dim, layer_scale) if layer_scale else nn.Identity()

    def forward(self, x: Float[Tensor, "b n c"], key_valid: Bool[Tensor, "b n"] | None = None) -> Float[Tensor, "b n c"]:
        x = x + self.ls1(self.attn(self.norm1(x), key_valid))
        return x + self.ls2(self.mlp(self.norm2(x)))


class AlternatingAttention(nn.Module):
    """``depth`` blocks alternating frame attention (within each view) and global attention (across views).

    Block ``i`` attends within each view when ``i`` is even and over all views' tokens when ``i`` is odd.
    """

    def __init__(
        self,
        dim: int,
        depth: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        layer_scale: float | None = None,
        grad_checkpointing: bool = False,
    ) -> None:
        super().__init__()
        if depth < 1:
            raise ValueError(f"AlternatingAttention: depth must be >= 1, got {depth}")
        self.blocks = nn.ModuleList(Block(dim, num_heads, mlp_ratio, layer_scale) for _ in range(depth))
        self.grad_checkpointing = grad_checkpointing

    def forward(
        self,
        x: Float[Tensor, "b v n c"],
        valid: Bool[Tensor, "b v n"] | None = None,
        return_layers: Sequence[int] = (),
    ) -> tuple[Float[Tensor, "b v n c"], list[Float[Tensor, "b v n c"]]]:
        """Run the stack; returns the output and the outputs of the blocks listed in ``return_layers``."""
        b, v, n, c = x.shape
        wanted = {i % len(self.blocks) for i in return_layers}
        layers: dict[int, Tensor] = {}
        for i, block in enumerate(self.blocks):
            if i % 2 == 0:  # frame attention
                shape, mask = (b * v, n, c), None if valid is None else valid.reshape(b * v, n)
            else:  # global attention
                shape, mask = (b, v * n, c), None if valid is None else valid.reshape(b, v * n)
            h = x.reshape(shape)
            if self.grad_checkpointing and self.training and torch.is_grad_enabled():
                h = checkpoint(block, h, mask, use_reentrant=False)
            else:
                h = block(h, mask)
            x = h.reshape(b, v, n, c)
            if i in wanted:
                layers[i] = x
        return x, [layers[i % len(self.blocks)] for i in return_layers]


def sincos_embedding_2d(
    ys: Float[Tensor, "n"], xs: Float[Tensor, "n"], dim: int, temperature: float = 10000.0
) -> Float[Tensor, "n c"]:
    """MAE-style fixed 2-D sin-cos embedding of (possibly fractional) grid coordinates; half the channels per axis."""
    if dim % 4 != 0:
        raise ValueError(f"sincos_embedding_2d: dim must be divisible by 4, got {dim}")
    omega = 1.0 / temperature ** (torch.arange(dim // 4, dtype=torch.float64, device=ys.device) / (dim // 4))
    out = []
    for coord in (ys, xs):
        arg = coord.to(torch.float64)[:, None] * omega[None]
        out += [torch.sin(arg), torch.cos(arg)]
    return torch.cat(out, dim=-1).float()


def grid_sincos(grid_hw: tuple[int, int], dim: int, cell_hw: tuple[float, float] = (1.0, 1.0)) -> Float[Tensor, "n c"]:
    """Sin-cos embedding of the centres of a ``grid_hw`` grid whose cells span ``cell_hw`` patch units, row-major."""
    gh, gw = grid_hw
    ys = (torch.arange(gh, dtype=torch.float64) + 0.5) * cell_hw[0] - 0.5
    xs = (torch.arange(gw, dtype=torch.float64) + 0.5) * cell_hw[1] - 0.5
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    return sincos_embedding_2d(yy.reshape(-1), xx.reshape(-1), dim)


def init_weights(module: nn.Module) -> None:
    """ViT initialisation: truncated-normal (std 0.02) linears with zero bias, unit LayerNorms."""
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm) and module.weight is not None:
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)


def interpolate_pos_embed(pos: Float[Tensor, "1 n c"], src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> Tensor:
    """Bicubically resize a row-major patch position embedding from ``src_hw`` to ``dst_hw``."""
    if tuple(src_hw) == tuple(dst_hw):
        return pos
    if pos.shape[1] != src_hw[0] * src_hw[1]:
        raise ValueError(f"interpolate_pos_embed: {pos.shape[1]} positions do not form a {src_hw} grid")
    grid = pos.reshape(1, src_hw[0], src_hw[1], -1).permute(0, 3, 1, 2)
    grid = F.interpolate(grid.float(), size=dst_hw, mode="bicubic", align_corners=False).to(pos.dtype)
    return grid.permute(0, 2, 3, 1).reshape(1, dst_hw[0] * dst_hw[1], -1)


def patch_grid_hw(image_hw: tuple[int, int], patch_size: int, who: str = "model") -> tuple[int, int]:
    """The patch grid of an image; raises when the image size is not a multiple of the patch size."""
    h, w = image_hw
    if h % patch_size or w % patch_size:
        raise ValueError(f"{who}: image size {h}x{w} must be a multiple of the patch size {patch_size}")
    return h // patch_size, w // patch_size


__all__ = [
    "Attention",
    "Block",
    "AlternatingAttention",
    "sincos_embedding_2d",
    "grid_sincos",
    "init_weights",
    "interpolate_pos_embed",
    "patch_grid_hw",
]
