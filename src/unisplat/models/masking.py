"""Dual masking (paper §3.2): encoder masks ``random(ρ_e)`` / ``croco`` and the geometry-aware decoder mask.

Every mask is ``Bool[b v p]`` over the row-major patch grid with True = masked. Counts are exact: a
random mask hides ``round(ρ·p)`` patches of every view, and the geometry-aware mask hides
``round(ρ_d·n_vis)`` of the ``n_vis`` patches the encoder saw in each view.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from torch import Tensor

EncoderMaskKind = Literal["random", "croco", "none"]
DecoderMaskKind = Literal["geometry", "none"]
ENCODER_MASKS = ("random", "croco", "none")
DECODER_MASKS = ("geometry", "none")
CROCO_RATIO = 0.9


def _check_ratio(ratio: float, who: str, allow_one: bool = False) -> None:
    top_ok = ratio <= 1.0 if allow_one else ratio < 1.0
    if not (0.0 <= ratio and top_ok):
        bound = "[0, 1]" if allow_one else "[0, 1)"
        raise ValueError(f"{who}: masking ratio must be in {bound}, got {ratio}")


def random_mask(
    b: int,
    v: int,
    p: int,
    ratio: float,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> Bool[Tensor, "b v p"]:
    """Mask ``round(ratio·p)`` uniformly chosen patches in every view (MAE's argsort-of-noise trick)."""
    _check_ratio(ratio, "random_mask")
    n_masked = int(round(ratio * p))
    noise = torch.rand(b, v, p, generator=generator, device=generator.device if generator else device)
    rank = noise.argsort(dim=-1).argsort(dim=-1)  # rank of each patch's noise within its view
    return (rank < n_masked).to(device or noise.device)


def croco_mask(
    b: int,
    v: int,
    p: int,
    ratio: float = CROCO_RATIO,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> Bool[Tensor, "b v p"]:
    """CroCo masking: view 0 whole, every other view masked at ``ratio`` (0.9 in CroCo)."""
    mask = random_mask(b, v, p, ratio, generator, device)
    mask[:, 0] = False
    return mask


def encoder_mask(
    kind: EncoderMaskKind,
    b: int,
    v: int,
    p: int,
    ratio: float,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> Bool[Tensor, "b v p"]:
    """The encoder mask of ``kind`` (``random``, ``croco`` or ``none``) at masking ratio ``ratio``."""
    if kind == "random":
        return random_mask(b, v, p, ratio, generator, device)
    if kind == "croco":
        return croco_mask(b, v, p, ratio, generator, device)
    if kind == "none":
        return torch.zeros(b, v, p, dtype=torch.bool, device=device)
    raise ValueError(f"encoder_mask: kind must be one of {ENCODER_MASKS}, got {kind!r}")


def patch_importance(importance: Float[Tensor, "b v 1 h w"], patch_size: int) -> Float[Tensor, "b v p"]:
    """Average-pool the rendered importance map J (eq. 5) over each patch, row-major."""
    b, v, c, h, w = importance.shape
    if c != 1 or h % patch_size or w % patch_size:
        raise ValueError(
            f"patch_importance: expected [b, v, 1, h, w] with h, w multiples of {patch_size}, "
            f"got {tuple(importance.shape)}"
        )
    pooled = F.avg_pool2d(importance.reshape(b * v, 1, h, w).float(), patch_size)
    return pooled.reshape(b, v, -1)


def geometry_aware_mask(
    scores: Float[Tensor, "b v p"], enc_mask: Bool[Tensor, "b v p"], ratio: float
) -> Bool[Tensor, "b v p"]:
    """Mask the top ``ratio`` fraction (by score) of each view's encoder-visible patches (paper §3.2, stage 2).

    Ties break towards the lower patch index; encoder-masked patches are never selected.
    """
    _check_ratio(ratio, "geometry_aware_mask", allow_one=True)
    if scores.shape != enc_mask.shape:
        raise ValueError(
            f"geometry_aware_mask: scores {tuple(scores.shape)} and enc_mask {tuple(enc_mask.shape)} must match"
        )
    n_visible = (~enc_mask).sum(dim=-1, keepdim=True)  # [b, v, 1]
    n_masked = torch.floor(n_visible.to(torch.float64) * ratio + 0.5).long()
    keyed = scores.detach().float().masked_fill(enc_mask, float("-inf"))
    order = torch.sort(keyed, dim=-1, descending=True, stable=True).indices
    rank = order.argsort(dim=-1)  # 0 = most important visible patch
    return (rank < n_masked) & ~enc_mask


def mask_generator(seed: int | None) -> torch.Generator | None:
    """A seeded CPU generator for reproducible masks (``None`` draws from the global RNG)."""
    if seed is None:
        return None
    generator = torch.Generator(device="cpu")
    generator.manual_seed(int(seed))
    return generator


__all__ = [
    "EncoderMaskKind",
    "DecoderMaskKind",
    "ENCODER_MASKS",
    "DECODER_MASKS",
    "random_mask",
    "croco_mask",
    "encoder_mask",
    "patch_importance",
    "geometry_aware_mask",
    "mask_generator",
]
