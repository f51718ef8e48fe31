"""LPIPS(VGG): the real backbone for reported numbers, a random one only when a caller asks for it.

The ``lpips`` package builds torchvision's VGG-16 and loads its ImageNet weights from
``torch.hub.get_dir()/checkpoints/vgg16-397923af.pth`` (``$TORCH_HOME/hub/checkpoints``), downloading
them when absent. This module never downloads: the metric is *available* only when that file exists,
and :func:`build_lpips` refuses to build a pretrained network without it. ``random_backbone=True``
(lpips' ``pnet_rand``: random VGG, real linear heads) is for loss-path tests and never for metrics.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import torch
from jaxtyping import Float
from torch import Tensor, nn

VGG16_WEIGHTS_FILE = "vgg16-397923af.pth"


def vgg_weights_path() -> Path:
    """Where torchvision looks for the VGG-16 ImageNet weights (``$TORCH_HOME/hub/checkpoints``)."""
    return Path(torch.hub.get_dir()) / "checkpoints" / VGG16_WEIGHTS_FILE


def lpips_available() -> bool:
    """True when the real VGG-16 backbone weights are present, so LPIPS can be reported."""
    return vgg_weights_path().is_file()


def build_lpips(*, random_backbone: bool = False) -> nn.Module:
    """An ``lpips.LPIPS(net="vgg")`` network in eval mode with frozen parameters.

    Args:
        random_backbone: build with a randomly initialised VGG (lpips' ``pnet_rand=True``) — offline,
            for tests of the loss path only; its values are not LPIPS.

    Raises:
        FileNotFoundError: ``random_backbone`` is False and the VGG-16 weights are not in
            ``$TORCH_HOME/hub/checkpoints``.
    """
    import lpips

    if not random_backbone and not lpips_available():
        raise FileNotFoundError(
            f"LPIPS(VGG) needs the VGG-16 ImageNet weights at {vgg_weights_path()} "
            f"($TORCH_HOME/hub/checkpoints/{VGG16_WEIGHTS_FILE}); place them there (no download is attempted)"
        )
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=UserWarning, module="torchvision")
        net = lpips.LPIPS(net="vgg", pnet_rand=random_backbone, verbose=False)
    net.eval()
    for param in net.parameters():
        param.requires_grad_(False)
    return net


def lpips_distance(
    net: nn.Module, pred: Float[Tensor, "*batch 3 h w"], gt: Float[Tensor, "*batch 3 h w"]
) -> Float[Tensor, "*batch"]:
    """Per-image LPIPS of images in [0, 1]; they are mapped to [−1, 1] (the range lpips expects)."""
    if pred.shape != gt.shape or pred.ndim < 3 or pred.shape[-3] != 3:
        raise ValueError(
            f"lpips_distance: pred and gt must both be [..., 3, H, W], got {tuple(pred.shape)} and {tuple(gt.shape)}"
        )
    lead = pred.shape[:-3]
    flat_pred = pred.reshape(-1, *pred.shape[-3:]) * 2 - 1  # [n, 3, h, w] in [-1, 1]
    flat_gt = gt.reshape(-1, *gt.shape[-3:]) * 2 - 1
    return net(flat_pred, flat_gt).reshape(lead)
