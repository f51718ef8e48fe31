"""Photometric reconstruction loss L_rgb = L1 + λ_LPIPS · LPIPS(VGG) (eq. 13, DESIGN §5.8).

LPIPS needs torchvision's VGG-16 ImageNet weights in ``$TORCH_HOME/hub/checkpoints``. Nothing here
loads them at construction: :class:`PerceptualLoss` builds its network on first use, and
:meth:`PerceptualLoss.check_ready` tells a task (in ``setup()``) before the first step whether it can.
"""

from __future__ import annotations

from pathlib import Path

import torch
from jaxtyping import Float
from torch import Tensor, nn

from unisplat.metrics.perceptual import build_lpips, lpips_distance, vgg_weights_path


def _check_pair(name: str, pred: Tensor, target: Tensor) -> None:
    if pred.shape != target.shape or pred.ndim != 5 or pred.shape[2] != 3:
        raise ValueError(
            f"{name}: rendered and target images must both be [b, v, 3, h, w], "
            f"got {tuple(pred.shape)} and {tuple(target.shape)}"
        )


def photometric_l1(
    rendered: Float[Tensor, "b v 3 h w"], images: Float[Tensor, "b v 3 h w"]
) -> Float[Tensor, ""]:
    """Mean absolute error over pixels, channels and views."""
    _check_pair("photometric_l1", rendered, images)
    return (rendered - images).abs().mean()


def lpips_loss(
    net: nn.Module, rendered: Float[Tensor, "b v 3 h w"], images: Float[Tensor, "b v 3 h w"]
) -> Float[Tensor, ""]:
    """Mean LPIPS over views, in fp32 (images in [0, 1])."""
    _check_pair("lpips_loss", rendered, images)
    with torch.autocast(device_type=rendered.device.type, enabled=False):
        return lpips_distance(net, rendered.float(), images.float()).mean()


def lpips_head_weights_path() -> Path:
    """The linear-head weights the ``lpips`` package ships for its VGG variant."""
    import lpips

    return Path(lpips.__file__).parent / "weights" / "v0.1" / "vgg.pth"


class PerceptualLoss:
    """LPIPS(VGG) built lazily on first call and kept out of any module's state dict.

    Args:
        random_backbone: build a randomly initialised VGG (lpips' ``pnet_rand``): offline, for tests of
            the loss path only.
    """

    def __init__(self, random_backbone: bool = False) -> None:
        self.random_backbone = random_backbone
        self._net: nn.Module | None = None

    def check_ready(self) -> None:
        """Raise ``FileNotFoundError`` naming ``$TORCH_HOME/hub/checkpoints`` when the weights are absent."""
        head = lpips_head_weights_path()
        if not head.is_file():
            raise FileNotFoundError(f"LPIPS: the lpips package's linear-head weights are missing at {head}")
        if self.random_backbone:
            return
        vgg = vgg_weights_path()
        if not vgg.is_file():
            raise FileNotFoundError(
                f"LPIPS(VGG) loss (λ_lpips > 0) needs the VGG-16 ImageNet weights {vgg.name} in "
                f"$TORCH_HOME/hub/checkpoints (here: {vgg.parent}); place the file there, or set "
                "lambda_lpips=0 (no download is attempted)"
            )

    def network(self, device: torch.device) -> nn.Module:
        """The frozen LPIPS network on ``device`` (built on the first call)."""
        if self._net is None:
            self.check_ready()
            self._net = build_lpips(random_backbone=self.random_backbone)
        if next(self._net.parameters()).device != device:
            self._net = self._net.to(device)
        return self._net

    def __call__(
        self, rendered: Float[Tensor, "b v 3 h w"], images: Float[Tensor, "b v 3 h w"]
    ) -> Float[Tensor, ""]:
        return lpips_loss(self.network(rendered.device), rendered, images)
