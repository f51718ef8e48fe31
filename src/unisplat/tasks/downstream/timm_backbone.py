"""A timm ViT (e.g. MAE or DINOv2 weights from a local file) as a comparison backbone in the same probes.

The transfer claims are relative: the same head, loss, data and metrics on a frozen UniSplat encoder and
on a frozen single-view ViT. Each view is encoded on its own (these models have no cross-view attention);
images are normalised with the model's own mean / std (its ``pretrained_cfg``). Needs the optional
``timm`` package (``pip install unisplat[probes]``); weights come from ``weights`` only, never the network.
"""

from __future__ import annotations

from typing import Any, Sequence

import torch
from jaxtyping import Float
from torch import Tensor, nn

from unisplat.tasks.downstream.backbone import Backbone, BackboneFeatures, _check_layers


def _timm():
    try:
        import timm
    except ImportError:
        raise ImportError("TimmBackbone needs the optional 'timm' package: pip install 'unisplat[probes]'") from None
    return timm


class TimmBackbone(Backbone):
    """A timm Vision Transformer's patch tokens at chosen blocks, per view.

    Args:
        model_name: the timm architecture (``vit_base_patch16_224``, ``vit_large_patch16_224``,
            ``vit_base_patch14_dinov2``, ...).
        weights: local checkpoint (timm naming; ``.safetensors`` or a torch file) or None (random, for tests).
        layers: blocks whose patch tokens are read (negative = from the end); the last after the final norm.
        image_size: (H, W) the model is built for (the positional embedding is resampled by timm on load).
    """

    def __init__(
        self,
        model_name: str = "vit_base_patch16_224",
        weights: str | None = None,
        layers: Sequence[int] = (-1,),
        image_size: tuple[int, int] = (224, 224),
    ) -> None:
        super().__init__()
        timm = _timm()
        self.model_name, self.weights = model_name, weights
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.model = timm.create_model(model_name, pretrained=False, num_classes=0, img_size=tuple(image_size))
        self.depth = len(self.model.blocks)
        self.layers = _check_layers(layers, self.depth, "layers")
        if not self.layers:
            raise ValueError("TimmBackbone: read at least one layer")
        cfg = self.model.pretrained_cfg
        self.register_buffer("pixel_mean", torch.tensor(cfg.get("mean", (0.485, 0.456, 0.406))).view(1, 3, 1, 1), False)
        self.register_buffer("pixel_std", torch.tensor(cfg.get("std", (0.229, 0.224, 0.225))).view(1, 3, 1, 1), False)
        if weights is not None:
            self.load_weights(weights)

    def load_weights(self, path: str) -> None:
        """Load a local timm checkpoint (the classifier head is dropped); a shape mismatch names the key."""
        from unisplat.safeload import load_state_dict

        try:
            weights = load_state_dict(path)
        except FileNotFoundError:
            raise FileNotFoundError(f"TimmBackbone: no weights file at {path!r} (backbone.weights)") from None
        state = {k: t for k, t in weights.items() if not k.startswith("head.")}
        own = self.model.state_dict()
        if "pos_embed" in state and state["pos_embed"].shape != own["pos_embed"].shape:
            from timm.layers import resample_abs_pos_embed

            prefix = 0 if getattr(self.model, "no_embed_class", False) else self.model.num_prefix_tokens
            state["pos_embed"] = resample_abs_pos_embed(
                state["pos_embed"], list(self.model.patch_embed.grid_size), num_prefix_tokens=prefix
            )
        missing, unexpected = self.model.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise ValueError(
                f"TimmBackbone: {path!r} does not fit {self.model_name!r}: missing {missing[:5]}, unexpected {unexpected[:5]}"
            )

    @property
    def out_dims(self) -> list[int]:
        return [int(self.model.embed_dim)] * len(self.layers)

    @property
    def config(self) -> dict[str, Any]:
        return {"timm_model": self.model_name, "weights": self.weights, "image_size": list(self.image_size)}

    def read_layers(self) -> dict[str, list[int]]:
        return {"encoder": list(self.layers)}

    def parts(self) -> dict[str, nn.Module]:
        return {"encoder": self.model}

    def layer_ids(self) -> tuple[dict[str, int], int]:
        ids = {}
        for name, _ in self.model.named_parameters():
            if name.startswith("blocks."):
                ids[f"model.{name}"] = int(name.split(".")[1]) + 1
            elif name.startswith(("norm.", "fc_norm.", "head.")):
                ids[f"model.{name}"] = self.depth + 1
            else:  # patch / position embeddings, class and register tokens
                ids[f"model.{name}"] = 0
        return ids, self.depth + 2

    def load_pretrained(self, path: str, who: str) -> None:
        raise ValueError(
            f"{who}: pretrained={path!r} is a UniSplat pretraining checkpoint argument; a TimmBackbone takes its "
            f"weights from backbone.weights"
        )

    def forward(self, images: Float[Tensor, "b v 3 h w"]) -> BackboneFeatures:
        b, v, _, h, w = images.shape
        if (h, w) != self.image_size:
            raise ValueError(f"TimmBackbone: images are {h}x{w}, the model is built for {self.image_size} (image_size)")
        x = (images.reshape(b * v, 3, h, w) - self.pixel_mean) / self.pixel_std
        last = self.depth - 1
        raw = [i for i in self.layers if i != last]
        inter = self.model.forward_intermediates(x, indices=raw, output_fmt="NLC", intermediates_only=True) if raw else []
        by_index = dict(zip(raw, inter))
        if last in self.layers:
            tokens = self.model.forward_features(x)[:, self.model.num_prefix_tokens :]  # after the final norm
            by_index[last] = tokens
        grid = tuple(int(s) for s in self.model.patch_embed.grid_size)
        layers = [by_index[i].reshape(b, v, -1, by_index[i].shape[-1]) for i in self.layers]
        return BackboneFeatures(layers, grid)


__all__ = ["TimmBackbone"]
