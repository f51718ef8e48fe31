"""The UniSplat network and its parts. Importing it registers the encoders and heads.

``UniSplat``, ``load_unisplat`` and ``decode_cameras`` load on first access, so light users of the
package do not import the renderer.
"""

from typing import Any

from unisplat.models import heads
from unisplat.models.decoder import DecoderOutput, MultiViewDecoder
from unisplat.models.encoder import ENCODER_SIZES, EncoderOutput, MultiViewEncoder, load_pretrained_vit
from unisplat.models.masking import croco_mask, encoder_mask, geometry_aware_mask, random_mask

_LAZY = ("UniSplat", "load_unisplat", "decode_cameras")


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        from unisplat.models import unisplat

        return getattr(unisplat, name)
    raise AttributeError(f"module 'unisplat.models' has no attribute {name!r}")


__all__ = [
    "heads",
    "MultiViewEncoder",
    "EncoderOutput",
    "ENCODER_SIZES",
    "load_pretrained_vit",
    "MultiViewDecoder",
    "DecoderOutput",
    "random_mask",
    "croco_mask",
    "encoder_mask",
    "geometry_aware_mask",
    *_LAZY,
]
