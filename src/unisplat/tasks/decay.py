"""Which parameters AdamW's weight decay applies to (pretraining and fine-tuning alike)."""

from __future__ import annotations

from torch import nn


def decays(name: str, param: nn.Parameter) -> bool:
    """True for a layer's weight matrix (``*.weight``, ≥ 2-D); norms, biases, tokens and learned embeddings do
    not decay whatever their shape (``pos_embed``, ``*_token``, the child heads' 2-D ``child_embed`` and
    ``child_bias``, whose Sobol offset pattern decay would pull towards 0)."""
    return param.ndim >= 2 and name.endswith(".weight")


__all__ = ["decays"]
