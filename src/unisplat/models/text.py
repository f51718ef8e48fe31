"""Moved to :mod:`unisplat.text`; this old import path re-exports it."""

from unisplat.text import BuiltinTextEncoder, MiniLMTextEncoder, TextEncoder, build_text_encoder, normalise_text

__all__ = ["TextEncoder", "BuiltinTextEncoder", "MiniLMTextEncoder", "build_text_encoder", "normalise_text"]
