"""Multi-view ViT encoder (paper §3.2, eq. 1–2; DESIGN §5.1).

Per view the token sequence is ``[camera(1), register(R), gaussian(N_g), visible patches]``. The first view
takes its own camera/register/Gaussian token slot (VGGT's reference-view marking; no view-index
embeddings, so any number of views works). Blocks alternate frame and global attention. Masked
patches are dropped before the blocks (a fixed visible count per view is gathered in one batch; views
with fewer visible patches, as under CroCo masking, are padded and the padding is masked out of attention).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor, nn

from unisplat.models.attention import (
    AlternatingAttention,
    grid_sincos,
    init_weights,
    interpolate_pos_embed,
    patch_grid_hw,
)
from unisplat.composition import records_init
from unisplat.registry import ENCODERS
from unisplat.safeload import load_state_dict

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class EncoderOutput:
    """The encoder's last-layer tokens, split by kind (after the final LayerNorm).

    ``patches`` holds the visible patch tokens of each view, padded to the largest visible count;
    ``patch_index`` is each one's row-major position in the patch grid and ``patch_valid`` marks padding.
    """

    camera: Float[Tensor, "b v c"]
    registers: Float[Tensor, "b v r c"]
    gaussian: Float[Tensor, "b v g c"]
    patches: Float[Tensor, "b v n c"]
    patch_index: Int[Tensor, "b v n"]
    patch_valid: Bool[Tensor, "b v n"]
    grid_hw: tuple[int, int]

    @property
    def tokens(self) -> Float[Tensor, "b v t c"]:
        """``[camera, registers, gaussian, patches]`` concatenated per view."""
        return torch.cat([self.camera[:, :, None], self.registers, self.gaussian, self.patches], dim=2)

    def pooled(self) -> Float[Tensor, "b c"]:
        """Mean of the valid patch tokens over all views (the CLS/pooled output for downstream use)."""
        w = self.patch_valid[..., None].to(self.patches.dtype)
        return (self.patches * w).sum(dim=(1, 2)) / w.sum(dim=(1, 2)).clamp_min(1.0)


def gather_visible(
    mask: Bool[Tensor, "b v p"],
) -> tuple[Int[Tensor, "b v n"], Bool[Tensor, "b v n"]]:
    """Indices of each view's visible patches (ascending), padded to the largest visible count, and validity."""
    counts = (~mask).sum(dim=-1)  # [b, v]
    n = int(counts.max().item()) if mask.numel() else 0
    order = torch.sort(mask.to(torch.uint8), dim=-1, stable=True).indices  # visible first, in grid order
    index = order[..., :n]
    valid = torch.arange(n, device=mask.device) < counts[..., None]
    return index, valid


@records_init
class MultiViewEncoder(nn.Module):
    """Multi-view ViT with camera, register and Gaussian latent tokens and alternating attention.

    Args:
        image_size: (H, W) the positional embedding is made for (other sizes interpolate it); a composed
            model supplies its own.
        embed_dim: token width D.
        depth: number of blocks, alternating frame (even) and global (odd) attention.
        num_heads: attention heads.
        patch_size: patch side in pixels.
        gaussian_grid: (g_h, g_w); N_g = g_h·g_w Gaussian latent tokens per view, token i tied to cell i.
        num_registers: register tokens per view.
        mlp_ratio: MLP hidden width / D.
        layer_scale: LayerScale init value (None = off).
        grad_checkpointing: recompute blocks in the backward pass (activation checkpointing).
        pretrained: path to a local ViT checkpoint (timm/MAE naming) loaded at construction.
    """

    def __init__(
        self,
        image_size: tuple[int, int] = (256, 256),
        embed_dim: int = 1024,
        depth: int = 24,
        num_heads: int = 16,
        patch_size: int = 16,
        gaussian_grid: tuple[int, int] = (16, 16),
        num_registers: int = 4,
        mlp_ratio: float = 4.0,
        layer_scale: float | None = None,
        grad_checkpointing: bool = False,
        pretrained: str | None = None,
    ) -> None:
        super().__init__()
        self.embed_dim, self.patch_size = embed_dim, patch_size
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.grid_hw = patch_grid_hw(self.image_size, patch_size, "MultiViewEncoder")
        self.gaussian_grid = (int(gaussian_grid[0]), int(gaussian_grid[1]))
        n_g = self.gaussian_grid[0] * self.gaussian_grid[1]
        self.patch_embed = nn.Module()
        self.patch_embed.proj = nn.Conv2d(3, embed_dim, patch_size, stride=patch_size)
        self.pos_embed = nn.Parameter(grid_sincos(self.grid_hw, embed_dim)[None])
        # slot 0 = the reference (first) view, slot 1 = every other view
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, embed_dim) * 0.02)
        self.register_token = nn.Parameter(torch.randn(1, 2, num_registers, embed_dim) * 0.02)
        self.gaussian_token = nn.Parameter(torch.randn(1, 2, n_g, embed_dim) * 0.02)
        cell = (self.grid_hw[0] / self.gaussian_grid[0], self.grid_hw[1] / self.gaussian_grid[1])
        self.register_buffer("gaussian_pos", grid_sincos(self.gaussian_grid, embed_dim, cell)[None], persistent=False)
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.blocks = AlternatingAttention(embed_dim, depth, num_heads, mlp_ratio, layer_scale, grad_checkpointing)
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        self.blocks.apply(init_weights)
        if pretrained:
            load_pretrained_vit(self, pretrained)

    @property
    def num_registers(self) -> int:
        return self.register_token.shape[2]

    @property
    def num_gaussian_tokens(self) -> int:
        return self.gaussian_token.shape[2]

    def set_grad_checkpointing(self, enabled: bool = True) -> None:
        self.blocks.grad_checkpointing = enabled

    def _slots(self, token: Tensor, b: int, v: int) -> Tensor:
        """Expand a [1, 2, k, c] slot parameter to [b, v, k, c]: slot 0 for view 0, slot 1 for the rest."""
        first = token[:, :1].expand(b, 1, -1, -1)
        rest = token[:, 1:].expand(b, v - 1, -1, -1)
        return torch.cat([first, rest], dim=1)

    def embed_patches(self, images: Float[Tensor, "b v 3 h w"]) -> Float[Tensor, "b v p c"]:
        """ImageNet-normalise, patchify and add the (interpolated) positional embedding."""
        b, v, _, h, w = images.shape
        grid = patch_grid_hw((h, w), self.patch_size, "MultiViewEncoder")
        x = (images.reshape(b * v, 3, h, w) - self.pixel_mean) / self.pixel_std
        x = self.patch_embed.proj(x.to(self.patch_embed.proj.weight.dtype)).flatten(2).transpose(1, 2)
        x = x + interpolate_pos_embed(self.pos_embed, self.grid_hw, grid)
        return x.reshape(b, v, grid[0] * grid[1], self.embed_dim)

    def forward(
        self, images: Float[Tensor, "b v 3 h w"], mask: Bool[Tensor, "b v p"] | None = None
    ) -> EncoderOutput:
        """Encode the visible patches (``mask`` True = dropped; None = all visible) with the special tokens."""
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"MultiViewEncoder: images must be [b, v, 3, h, w], got {tuple(images.shape)}")
        b, v = images.shape[:2]
        patches = self.embed_patches(images)
        p = patches.shape[2]
        if mask is None:
            mask = torch.zeros(b, v, p, dtype=torch.bool, device=images.device)
        if mask.shape != (b, v, p):
            raise ValueError(f"MultiViewEncoder: mask must be [{b}, {v}, {p}], got {tuple(mask.shape)}")
        index, valid = gather_visible(mask)
        visible = patches.gather(2, index[..., None].expand(-1, -1, -1, self.embed_dim))
        special = [
            self._slots(self.camera_token, b, v),
            self._slots(self.register_token, b, v),
            self._slots(self.gaussian_token, b, v) + self.gaussian_pos[:, None],
        ]
        x = torch.cat([*(s.to(visible.dtype) for s in special), visible], dim=2)
        n_special = x.shape[2] - visible.shape[2]
        key_valid = None
        if not bool(valid.all()):
            key_valid = torch.cat([valid.new_ones(b, v, n_special), valid], dim=2)
        x, _ = self.blocks(x, key_valid)
        x = self.norm(x)
        r, g = self.num_registers, self.num_gaussian_tokens
        return EncoderOutput(
            camera=x[:, :, 0],
            registers=x[:, :, 1 : 1 + r],
            gaussian=x[:, :, 1 + r : 1 + r + g],
            patches=x[:, :, n_special:],
            patch_index=index,
            patch_valid=valid,
            grid_hw=(images.shape[-2] // self.patch_size, images.shape[-1] // self.patch_size),
        )

    def forward_features(self, images: Float[Tensor, "b v 3 h w"]) -> Float[Tensor, "b v t c"]:
        """All last-layer tokens of unmasked views: ``[camera, registers, gaussian, patches]`` per view."""
        return self(images).tokens

    def forward_pooled(self, images: Float[Tensor, "b v 3 h w"]) -> Float[Tensor, "b c"]:
        """The pooled (CLS-like) embedding of unmasked views: mean of all patch tokens."""
        return self(images).pooled()


def _read_state_dict(path: str) -> dict[str, Tensor]:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"load_pretrained_vit: no checkpoint file at {path!r}")
    obj = load_state_dict(path)  # .safetensors, or torch.load(weights_only=True); unwraps state_dict/model/module
    out = {}
    for k, t in obj.items():
        for prefix in ("module.", "encoder.", "backbone."):
            k = k.removeprefix(prefix)
        out[k] = t
    return out


def load_pretrained_vit(encoder: MultiViewEncoder, path: str) -> dict[str, list[str]]:
    """Load a timm/MAE ViT state dict into ``encoder`` (patch embedding, positional embedding, blocks, norm).

    ``blocks.{i}.*`` maps to the i-th alternating block; a class-token position is dropped and the grid
    interpolated. Returns the loaded and the skipped checkpoint keys; raises when nothing matches or a
    shape disagrees.
    """
    src = _read_state_dict(path)
    own = encoder.state_dict()
    loaded, skipped, new = [], [], {}
    for k, t in src.items():
        name = ("blocks." + k) if k.startswith("blocks.") else k
        if name == "pos_embed":
            n = t.shape[1]
            side = int(round((n - 1) ** 0.5))
            if side * side == n - 1:  # leading class-token position
                t = t[:, 1:]
                n -= 1
            side = int(round(n**0.5))
            if side * side != n:
                raise ValueError(f"load_pretrained_vit: pos_embed of {n} positions is not a square grid")
            t = interpolate_pos_embed(t, (side, side), encoder.grid_hw)
        if name not in own:
            skipped.append(k)
            continue
        if own[name].shape != t.shape:
            raise ValueError(
                f"load_pretrained_vit: {k} has shape {tuple(t.shape)} in {path!r}, "
                f"the encoder expects {tuple(own[name].shape)}"
            )
        new[name] = t.to(own[name].dtype)
        loaded.append(k)
    if not loaded:
        example = next(iter(src), None)
        raise ValueError(f"load_pretrained_vit: no key of {path!r} matches the encoder (e.g. {example!r})")
    encoder.load_state_dict(new, strict=False)
    return {"loaded": loaded, "skipped": skipped}


# Registered sizes (timm-style presets); keyword arguments of the factory override any entry (e.g. ``gaussian_grid``).
ENCODER_SIZES: dict[str, dict] = {
    "vit_tiny_test": dict(embed_dim=96, depth=4, num_heads=4, patch_size=8, gaussian_grid=(8, 8), num_registers=2),
    "vit_small": dict(embed_dim=384, depth=12, num_heads=6, patch_size=16),
    "vit_base": dict(embed_dim=768, depth=12, num_heads=12, patch_size=16),
    "vit_large": dict(embed_dim=1024, depth=24, num_heads=16, patch_size=16),
}


def _register_size(name: str) -> None:
    def factory(image_size: tuple[int, int] = (256, 256), **overrides) -> MultiViewEncoder:
        return MultiViewEncoder(image_size, **{**ENCODER_SIZES[name], **overrides})

    factory.__name__ = factory.__qualname__ = name
    factory.__doc__ = f"The ``{name}`` encoder: {ENCODER_SIZES[name]} (keyword arguments override)."
    ENCODERS.register(name)(factory)


for _name in ENCODER_SIZES:
    _register_size(_name)


__all__ = ["EncoderOutput", "MultiViewEncoder", "ENCODER_SIZES", "gather_visible", "load_pretrained_vit"]
