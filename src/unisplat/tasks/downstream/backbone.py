"""The pretrained network seen by a downstream task: patch-token features of chosen encoder / decoder layers.

:class:`UniSplatBackbone` holds a whole :class:`~unisplat.models.UniSplat` (so a checkpoint of any downstream
task keeps the network it started from) and runs only its encoder and, when decoder layers are read, its
decoder — unmasked, on the context views. Parameters it never runs (the Gaussian, camera and point heads)
are frozen. Layer ids for layer-wise learning-rate decay count patch embedding = 0, encoder block i = i + 1,
the encoder's final norm and the decoder's input projection next, then the decoder blocks.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any, Sequence

import torch
from jaxtyping import Float
from torch import Tensor, nn

from unisplat.models.encoder import MultiViewEncoder
from unisplat.models.unisplat import UniSplat, load_unisplat


@dataclass
class BackboneFeatures:
    """Patch tokens of the selected layers (shallow first, each ``[b, v, p, c_i]`` on the ``grid_hw`` grid)."""

    layers: list[Float[Tensor, "b v p c"]]
    grid_hw: tuple[int, int]


def _check_layers(layers: Sequence[int], depth: int, name: str) -> list[int]:
    out = [i % depth if -depth <= i < depth else None for i in layers]
    if any(i is None for i in out):
        raise ValueError(f"UniSplatBackbone: {name} {list(layers)} outside the {depth} blocks")
    return [int(i) for i in out]


class Backbone(nn.Module, abc.ABC):
    """What a downstream task needs from the network under its head (:class:`UniSplatBackbone`, or a
    comparison encoder such as :class:`~unisplat.tasks.downstream.timm_backbone.TimmBackbone`)."""

    @property
    @abc.abstractmethod
    def out_dims(self) -> list[int]:
        """Channel width of each layer ``forward`` returns."""

    @property
    @abc.abstractmethod
    def config(self) -> dict[str, Any]:
        """What the backbone is (written to results.json)."""

    @abc.abstractmethod
    def read_layers(self) -> dict[str, list[int]]:
        """The blocks it reads, by part."""

    @abc.abstractmethod
    def parts(self) -> dict[str, nn.Module]:
        """The modules it runs, by the names ``freeze`` uses (``encoder``, ``decoder``)."""

    @abc.abstractmethod
    def layer_ids(self) -> tuple[dict[str, int], int]:
        """Layer id of every parameter it runs (names relative to it) and the head's (top) layer id."""

    @abc.abstractmethod
    def load_pretrained(self, path: str, who: str) -> None:
        """Load the task's ``pretrained`` checkpoint; errors name ``pretrained`` and the file."""

    @abc.abstractmethod
    def forward(self, images: Float[Tensor, "b v 3 h w"]) -> BackboneFeatures:
        """Patch-token features of the views."""

    def export_encoder(self) -> MultiViewEncoder | None:
        """The UniSplat encoder ``unisplat export`` takes out of a downstream checkpoint (None: not exportable)."""
        return None


class UniSplatBackbone(Backbone):
    """The UniSplat encoder (and decoder) as a feature extractor for downstream heads.

    Args:
        model: the network (``class_path: unisplat.models.UniSplat``); its architecture must be that of the
            pretraining checkpoint the task loads (``pretrained``), or it stays randomly initialised.
        encoder_layers: encoder blocks whose patch tokens are read (negative = from the end); the last
            block's are read after the encoder's final LayerNorm.
        decoder_layers: decoder blocks read after the encoder's (empty = the decoder is not run); the last
            block's after the decoder's final LayerNorm.
    """

    def __init__(
        self, model: UniSplat, encoder_layers: Sequence[int] = (-1,), decoder_layers: Sequence[int] = ()
    ) -> None:
        super().__init__()
        self.model = model
        self.encoder_depth = len(model.encoder.blocks.blocks)
        self.decoder_depth = len(model.decoder.blocks.blocks)
        self.encoder_layers = _check_layers(encoder_layers, self.encoder_depth, "encoder_layers")
        self.decoder_layers = _check_layers(decoder_layers, self.decoder_depth, "decoder_layers")
        if not self.encoder_layers and not self.decoder_layers:
            raise ValueError("UniSplatBackbone: read at least one layer (encoder_layers or decoder_layers)")
        used = self.parts()
        for name, module in model.named_children():
            if name not in used:
                module.requires_grad_(False)  # never run by a downstream task

    @property
    def out_dims(self) -> list[int]:
        """Channel width of each returned layer."""
        enc, dec = self.model.encoder.embed_dim, self.model.decoder.embed_dim
        return [enc] * len(self.encoder_layers) + [dec] * len(self.decoder_layers)

    @property
    def config(self) -> dict[str, Any]:
        return dict(self.model.config)

    def read_layers(self) -> dict[str, list[int]]:
        return {"encoder": list(self.encoder_layers), "decoder": list(self.decoder_layers)}

    def export_encoder(self) -> MultiViewEncoder:
        return self.model.encoder

    def parts(self) -> dict[str, nn.Module]:
        """The modules this backbone runs, by the names ``freeze`` uses."""
        parts = {"encoder": self.model.encoder}
        if self.decoder_layers:
            parts["decoder"] = self.model.decoder
        return parts

    def layer_ids(self) -> tuple[dict[str, int], int]:
        """Layer id of every parameter this backbone runs (names relative to this module) and the id of the
        layer above the last, which the task head takes."""
        e = self.encoder_depth
        ids: dict[str, int] = {}
        for name, _ in self.model.encoder.named_parameters():
            if name.startswith("blocks.blocks."):
                layer = int(name.split(".")[2]) + 1
            elif name.startswith("norm."):
                layer = e + 1
            else:  # patch embedding, positional embedding, camera/register/Gaussian tokens
                layer = 0
            ids[f"model.encoder.{name}"] = layer
        top = e + 2
        if self.decoder_layers:
            for name, _ in self.model.decoder.named_parameters():
                if name.startswith("blocks.blocks."):
                    layer = e + 2 + int(name.split(".")[2])
                elif name.startswith("norm."):
                    layer = e + 2 + self.decoder_depth
                else:  # input projection and mask token
                    layer = e + 1
                ids[f"model.decoder.{name}"] = layer
            top = e + 3 + self.decoder_depth
        return ids, top

    def load_pretrained(self, path: str, who: str) -> None:
        """Load a UniSplat pretraining checkpoint into ``model``; errors name ``pretrained`` and the file."""
        from unisplat.export.command import read_checkpoint

        ckpt = read_checkpoint(path, f"{who}: pretrained")
        hparams = ckpt.get("hyper_parameters")
        if not isinstance(hparams, dict) or "model_config" not in hparams:
            raise ValueError(
                f"{who}: pretrained={path!r} is not a UniSplat pretraining checkpoint "
                f"(no hyper_parameters['model_config']; expected a PretrainTask checkpoint)"
            )
        del ckpt
        source = load_unisplat(path, map_location="cpu")
        try:
            self.model.load_state_dict(source.state_dict(), strict=True)
        except RuntimeError as err:
            raise ValueError(
                f"{who}: pretrained={path!r} does not fit backbone.model (give the pretraining config's "
                f"architecture): {str(err)[:600]}"
            ) from None

    def forward(self, images: Float[Tensor, "b v 3 h w"]) -> BackboneFeatures:
        """Unmasked features of the views (the blocks' patch tokens; special tokens dropped)."""
        model = self.model
        enc_blocks, dec_blocks = model.encoder.blocks.blocks, model.decoder.blocks.blocks
        captured: dict[tuple[str, int], Tensor] = {}
        hooks = [
            blocks[i].register_forward_hook(lambda m, args, out, key=(kind, i): captured.__setitem__(key, out))
            for kind, blocks, layers, depth in (
                ("enc", enc_blocks, self.encoder_layers, self.encoder_depth),
                ("dec", dec_blocks, self.decoder_layers, self.decoder_depth),
            )
            for i in layers
            if i != depth - 1
        ]
        b, v = images.shape[:2]
        try:
            enc = model.encoder(images, None)
            dec = None
            if self.decoder_layers:
                p = enc.grid_hw[0] * enc.grid_hw[1]
                dec = model.decoder(enc, torch.zeros(b, v, p, dtype=torch.bool, device=images.device))
        finally:
            for hook in hooks:
                hook.remove()
        n_special = 1 + enc.registers.shape[2] + enc.gaussian.shape[2]
        layers = []
        for kind, chosen, depth, last in (
            ("enc", self.encoder_layers, self.encoder_depth, enc.patches),
            ("dec", self.decoder_layers, self.decoder_depth, None if dec is None else dec.patches),
        ):
            for i in chosen:
                if i == depth - 1:
                    layers.append(last)
                else:
                    out = captured[(kind, i)]
                    layers.append(out.reshape(b, v, -1, out.shape[-1])[:, :, n_special:])
        return BackboneFeatures(layers, enc.grid_hw)


__all__ = ["Backbone", "BackboneFeatures", "UniSplatBackbone"]
