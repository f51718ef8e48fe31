"""Text encoders for open-vocabulary semantics (``TEXT_ENCODERS``): below both ``data/`` (the synthetic
teacher's features) and ``models/`` / ``tasks/`` (the OVSS prompts), so neither imports the other for them."""

from unisplat.text.encoders import (
    BuiltinTextEncoder,
    MiniLMTextEncoder,
    TextEncoder,
    build_text_encoder,
    normalise_text,
)

__all__ = ["TextEncoder", "BuiltinTextEncoder", "MiniLMTextEncoder", "build_text_encoder", "normalise_text"]
