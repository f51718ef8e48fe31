"""The UniSplat encoder exported alone, for robot-policy benchmarks (paper Table 2; SPA / VC-1 convention).

``unisplat export CKPT --out DIR`` writes ``DIR/encoder.safetensors`` (the weights) and ``DIR/encoder.json``
(the constructor arguments and the input convention). ``unisplat.load_encoder(DIR)`` returns a
:class:`PolicyEncoder`: a plain ``nn.Module`` that takes images ``[B, 3, H, W]`` (or ``[B, V, 3, H, W]``,
V views of one scene) as floats in [0, 1], resizes them to the encoder's input size and
ImageNet-normalises them inside. ``forward`` gives the pooled embedding ``[B, D]`` (the mean of all patch
tokens of all views, the encoder's CLS-like output); ``forward_features`` gives the patch tokens and the
feature map. Loading imports only torch, safetensors and :mod:`unisplat.models.encoder` — never Lightning,
webdataset or Rerun — and runs no code from the files (safetensors + JSON).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor, nn

from unisplat.models.attention import LayerScale
from unisplat.models.encoder import IMAGENET_MEAN, IMAGENET_STD, MultiViewEncoder

FORMAT = "unisplat-encoder-v1"
WEIGHTS_FILE = "encoder.safetensors"
CONFIG_FILE = "encoder.json"
# Tolerance on the [0, 1] input range (resampling and float rounding can step a hair outside).
RANGE_TOLERANCE = 1e-3
# Where a downstream checkpoint (unisplat.tasks.downstream) keeps its encoder's constructor arguments.
CHECKPOINT_KEY = "unisplat_encoder"


def encoder_config(encoder: MultiViewEncoder) -> dict[str, Any]:
    """The constructor arguments that rebuild ``encoder`` (read from the module, so any way it was built works).

    ``layer_scale`` is recorded as on (1.0) or off (None): its value is a parameter, restored with the weights.
    """
    if not isinstance(encoder, MultiViewEncoder):
        raise TypeError(f"encoder_config: expected a MultiViewEncoder, got {type(encoder).__name__}")
    blocks = encoder.blocks.blocks
    first = blocks[0]
    return {
        "embed_dim": int(encoder.embed_dim),
        "depth": len(blocks),
        "num_heads": int(first.attn.num_heads),
        "patch_size": int(encoder.patch_size),
        "image_size": list(encoder.image_size),
        "gaussian_grid": list(encoder.gaussian_grid),
        "num_registers": int(encoder.num_registers),
        "mlp_ratio": first.mlp.fc1.out_features / encoder.embed_dim,
        "layer_scale": 1.0 if isinstance(first.ls1, LayerScale) else None,
    }


class EncoderFeatures(NamedTuple):
    """``forward_features`` output: last-layer patch tokens (after the final norm) and the same as a map.

    Single-view input gives ``tokens [B, N, D]`` and ``feature_map [B, D, h, w]``; multi-view input gives
    ``[B, V, N, D]`` and ``[B, V, D, h, w]``. N = h·w patches in row-major order.
    """

    tokens: Tensor
    feature_map: Tensor


class PolicyEncoder(nn.Module):
    """A UniSplat encoder as a frozen visual backbone (SPA / VC-1 convention).

    Args:
        encoder: the multi-view encoder (``load_encoder`` builds it from an export).
        input_size: (H, W) images are resized to; default the encoder's training resolution.
    """

    def __init__(self, encoder: MultiViewEncoder, input_size: tuple[int, int] | None = None) -> None:
        super().__init__()
        self.encoder = encoder
        self.input_size = tuple(int(s) for s in (input_size or encoder.image_size))
        self.embed_dim = encoder.embed_dim
        self.patch_size = encoder.patch_size
        if self.input_size[0] % self.patch_size or self.input_size[1] % self.patch_size:
            raise ValueError(f"PolicyEncoder: input_size {self.input_size} must be a multiple of patch {self.patch_size}")

    @property
    def grid_hw(self) -> tuple[int, int]:
        """The patch grid (h, w) of the feature map."""
        return self.input_size[0] // self.patch_size, self.input_size[1] // self.patch_size

    def freeze(self) -> "PolicyEncoder":
        """No gradients and eval mode (as SPA's ``freeze()``); returns self."""
        self.requires_grad_(False)
        return self.eval()

    def prepare(self, images: Tensor) -> tuple[Float[Tensor, "b v 3 h w"], bool]:
        """Check the input convention and resize to ``input_size``; returns ``[B, V, 3, H, W]`` and multi-view or not."""
        if not isinstance(images, Tensor):
            raise TypeError(f"PolicyEncoder: images must be a torch.Tensor, got {type(images).__name__}")
        if images.ndim not in (4, 5) or images.shape[-3] != 3:
            raise ValueError(
                f"PolicyEncoder: images must be [B, 3, H, W] or [B, V, 3, H, W] (RGB, channels first), "
                f"got shape {tuple(images.shape)}"
            )
        if not images.is_floating_point():
            raise ValueError(
                f"PolicyEncoder: images must be floats in [0, 1], got dtype {images.dtype} (divide uint8 images by 255)"
            )
        if images.numel() and images.device.type != "meta":
            lo, hi = float(images.min()), float(images.max())
            if not (lo >= -RANGE_TOLERANCE and hi <= 1 + RANGE_TOLERANCE):
                raise ValueError(
                    f"PolicyEncoder: images must be in [0, 1] (normalisation happens inside), got values in "
                    f"[{lo:.4g}, {hi:.4g}]"
                )
        multi = images.ndim == 5
        x = images if multi else images[:, None]
        b, v, _, h, w = x.shape
        x = x.reshape(b * v, 3, h, w).to(self.encoder.patch_embed.proj.weight.dtype)
        if (h, w) != self.input_size:
            x = F.interpolate(x, size=self.input_size, mode="bilinear", align_corners=False, antialias=True)
        return x.clamp(0, 1).reshape(b, v, 3, *self.input_size), multi

    def forward(self, images: Tensor) -> Float[Tensor, "b d"]:
        """The pooled embedding ``[B, D]``: mean of all patch tokens over all views."""
        x, _ = self.prepare(images)
        return self.encoder(x).pooled()

    def forward_features(self, images: Tensor) -> EncoderFeatures:
        """Patch tokens ``[B, (V,) N, D]`` and the feature map ``[B, (V,) D, h, w]`` of the last layer."""
        x, multi = self.prepare(images)
        out = self.encoder(x)
        b, v, n, d = out.patches.shape
        h, w = out.grid_hw
        tokens = out.patches  # no mask: every patch visible, in grid order
        fmap = tokens.transpose(-1, -2).reshape(b, v, d, h, w)
        if not multi:
            return EncoderFeatures(tokens[:, 0], fmap[:, 0])
        return EncoderFeatures(tokens, fmap)


def save_encoder(encoder: MultiViewEncoder, out_dir: str | os.PathLike, source: dict[str, Any] | None = None) -> Path:
    """Write ``encoder.safetensors`` and ``encoder.json`` into ``out_dir`` (each atomically); returns ``out_dir``."""
    from safetensors.torch import save

    from unisplat.files import write_bytes_atomic, write_text_atomic

    out = Path(out_dir)
    state = {k: t.detach().to("cpu").contiguous() for k, t in encoder.state_dict().items()}
    config = {
        "format": FORMAT,
        "encoder": encoder_config(encoder),
        "input": {
            "layout": "[B, 3, H, W] or [B, V, 3, H, W], RGB floats in [0, 1]",
            "size": list(encoder.image_size),
            "normalisation": {"mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD)},
        },
        "output": {"pooled": "[B, D] mean patch token", "embed_dim": int(encoder.embed_dim)},
        "source": dict(source or {}),
    }
    write_bytes_atomic(out / WEIGHTS_FILE, save(state, metadata={"format": FORMAT}))
    write_text_atomic(out / CONFIG_FILE, json.dumps(config, indent=2) + "\n")
    return out


def _read_config(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise FileNotFoundError(f"load_encoder: no {CONFIG_FILE} at {str(path)!r} (write one with `unisplat export`)")
    try:
        config = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"load_encoder: {str(path)!r} is not valid JSON ({err})") from None
    if not isinstance(config, dict) or config.get("format") != FORMAT:
        found = config.get("format") if isinstance(config, dict) else type(config).__name__
        raise ValueError(f"load_encoder: {str(path)!r} field 'format' must be {FORMAT!r}, got {found!r}")
    if not isinstance(config.get("encoder"), dict):
        raise ValueError(f"load_encoder: {str(path)!r} has no 'encoder' object (the encoder's constructor arguments)")
    return config


def load_encoder(
    path: str | os.PathLike, device: str | torch.device = "cpu", input_size: tuple[int, int] | None = None
) -> PolicyEncoder:
    """The exported encoder in ``path`` (a folder from ``unisplat export``) as a frozen :class:`PolicyEncoder`.

    Args:
        path: the export folder (holding ``encoder.json`` and ``encoder.safetensors``).
        device: where the weights go.
        input_size: (H, W) inputs are resized to; default the size the encoder was trained at.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    folder = Path(path)
    config = _read_config(folder / CONFIG_FILE)
    weights = folder / WEIGHTS_FILE
    if not weights.is_file():
        raise FileNotFoundError(f"load_encoder: no {WEIGHTS_FILE} at {str(weights)!r}")
    try:
        encoder = MultiViewEncoder(**config["encoder"])
    except TypeError as err:
        raise ValueError(f"load_encoder: {str(folder / CONFIG_FILE)!r} field 'encoder' is not valid: {err}") from None
    try:
        state = load_file(str(weights), device=str(device))
    except (SafetensorError, OSError) as err:
        raise ValueError(f"load_encoder: {str(weights)!r} is not a readable safetensors file ({err})") from None
    try:
        encoder.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise ValueError(f"load_encoder: {str(weights)!r} does not match {CONFIG_FILE}: {err}") from None
    return PolicyEncoder(encoder.to(device), input_size).freeze()


__all__ = [
    "CHECKPOINT_KEY",
    "EncoderFeatures",
    "PolicyEncoder",
    "encoder_config",
    "load_encoder",
    "save_encoder",
]
