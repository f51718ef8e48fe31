"""Multi-head decoder (paper §3.3; DESIGN §5.5): the full patch grid with learnable mask tokens, plus camera,
register and Gaussian tokens, through alternating frame/global attention.

Every patch hidden from the decoder (encoder-masked, or dropped by the geometry-aware decoder mask)
becomes the learnable mask token; the fixed sin-cos positional embedding tells the mask tokens where they are.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
from jaxtyping import Bool, Float
from torch import Tensor, nn

from unisplat.models.attention import AlternatingAttention, grid_sincos, init_weights
from unisplat.composition import records_init
from unisplat.registry import DECODERS
from unisplat.models.encoder import EncoderOutput


@dataclass
class DecoderOutput:
    """Decoder tokens: last-layer camera and Gaussian tokens, the full patch grid, and intermediate patch layers."""

    camera: Float[Tensor, "b v c"]
    gaussian: Float[Tensor, "b v g c"]
    patches: Float[Tensor, "b v p c"]
    layers: list[Float[Tensor, "b v p c"]]
    grid_hw: tuple[int, int]


def default_out_layers(depth: int, n: int = 4) -> list[int]:
    """``n`` block indices spread evenly over ``depth`` blocks, ending at the last (repeats when depth < n)."""
    return [-(-(i + 1) * depth // n) - 1 for i in range(n)]


@DECODERS.register("multiview")
@records_init
class MultiViewDecoder(nn.Module):
    """Decoder over the full patch grid.

    Args:
        in_dim: encoder width.
        embed_dim: decoder width.
        depth: blocks, alternating frame (even) and global (odd) attention.
        num_heads: attention heads.
        mlp_ratio: MLP hidden width / embed_dim.
        out_layers: block indices whose patch tokens are returned for the DPT point head (default: 4 spread).
        grad_checkpointing: recompute blocks in the backward pass.
    """

    def __init__(
        self,
        in_dim: int,
        embed_dim: int = 512,
        depth: int = 8,
        num_heads: int = 8,
        mlp_ratio: float = 4.0,
        out_layers: Sequence[int] | None = None,
        grad_checkpointing: bool = False,
    ) -> None:
        super().__init__()
        self.embed_dim = embed_dim
        self.out_layers = list(out_layers) if out_layers is not None else default_out_layers(depth)
        if any(not (-depth <= i < depth) for i in self.out_layers):
            raise ValueError(f"MultiViewDecoder: out_layers {self.out_layers} outside the {depth} blocks")
        self.embed = nn.Linear(in_dim, embed_dim)
        self.mask_token = nn.Parameter(torch.randn(embed_dim) * 0.02)
        self.blocks = AlternatingAttention(embed_dim, depth, num_heads, mlp_ratio, None, grad_checkpointing)
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        self.apply(init_weights)

    def full_grid(
        self, enc: EncoderOutput, hidden: Bool[Tensor, "b v p"]
    ) -> Float[Tensor, "b v p c"]:
        """Scatter the embedded visible patch tokens into the grid; hidden positions get the mask token."""
        b, v, p = hidden.shape
        tokens = self.embed(enc.patches)  # [b, v, n, c]
        base = self.mask_token.to(tokens.dtype).expand(b, v, p, self.embed_dim)
        index = enc.patch_index[..., None].expand(-1, -1, -1, self.embed_dim)
        grid = base.scatter(2, index, tokens)
        shown = torch.zeros(b, v, p, dtype=torch.bool, device=hidden.device).scatter(2, enc.patch_index, enc.patch_valid)
        grid = torch.where((hidden | ~shown)[..., None], base, grid)
        pos = grid_sincos(enc.grid_hw, self.embed_dim).to(grid)
        return grid + pos

    def forward(self, enc: EncoderOutput, hidden: Bool[Tensor, "b v p"]) -> DecoderOutput:
        """Decode; ``hidden`` (True = replaced by the mask token) is the union of encoder and decoder masks."""
        p = enc.grid_hw[0] * enc.grid_hw[1]
        if hidden.shape != (*enc.camera.shape[:2], p):
            raise ValueError(
                f"MultiViewDecoder: hidden mask must be [{enc.camera.shape[0]}, {enc.camera.shape[1]}, {p}], "
                f"got {tuple(hidden.shape)}"
            )
        special = torch.cat([enc.camera[:, :, None], enc.registers, enc.gaussian], dim=2)
        n_special = special.shape[2]
        x = torch.cat([self.embed(special), self.full_grid(enc, hidden)], dim=2)
        x, layers = self.blocks(x, None, self.out_layers)
        x = self.norm(x)
        r = enc.registers.shape[2]
        return DecoderOutput(
            camera=x[:, :, 0],
            gaussian=x[:, :, 1 + r : n_special],
            patches=x[:, :, n_special:],
            layers=[layer[:, :, n_special:] for layer in layers],
            grid_hw=enc.grid_hw,
        )


__all__ = ["DecoderOutput", "MultiViewDecoder", "default_out_layers"]
