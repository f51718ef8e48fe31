"""Feature maps to colours: the first three principal components of all pixels of all views, jointly."""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

FIT_SAMPLES = 200_000  # pixels (a regular stride) used to fit the components and the colour range


def pca_colors(features: Float[Tensor, "v c h w"], quantile: float = 0.01) -> Float[Tensor, "v h w 3"]:
    """RGB in [0, 1] from the top-3 principal components of ``features``, shared across views.

    Components come from an eigen-decomposition of the channel covariance of up to ``FIT_SAMPLES`` pixels
    (deterministic; each component's sign is fixed so its largest loading is positive), and each is
    stretched between its ``quantile`` and ``1 − quantile`` values. With fewer than three channels the
    missing colour channels stay at 0.5.
    """
    if features.ndim != 4:
        raise ValueError(f"pca_colors: expected features [v, c, h, w], got shape {tuple(features.shape)}")
    v, c, h, w = features.shape
    x = torch.nan_to_num(features.detach().float()).permute(0, 2, 3, 1).reshape(-1, c)  # [v*h*w, c]
    fit = x[:: max(1, x.shape[0] // FIT_SAMPLES)].double()
    mean = fit.mean(0, keepdim=True)
    fit = fit - mean
    cov = fit.T @ fit / max(fit.shape[0] - 1, 1)
    _, vecs = torch.linalg.eigh(cov)  # ascending eigenvalues
    k = min(3, c)
    basis = vecs[:, -k:].flip(-1)  # [c, k], largest first
    sign = torch.sign(basis.gather(0, basis.abs().argmax(0, keepdim=True)))
    basis = basis * torch.where(sign == 0, 1.0, sign).to(basis)
    lo = torch.quantile(fit @ basis, quantile, dim=0)
    hi = torch.quantile(fit @ basis, 1.0 - quantile, dim=0)
    proj = (x - mean.float()) @ basis.float()  # [v*h*w, k]
    rgb = torch.full((x.shape[0], 3), 0.5, dtype=torch.float32, device=x.device)
    rgb[:, :k] = ((proj - lo.float()) / (hi - lo).clamp_min(1e-12).float()).clamp(0.0, 1.0)
    return rgb.reshape(v, h, w, 3)
