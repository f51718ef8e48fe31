"""Depth metrics (LSM / RobustMVD protocol, DESIGN §7): per image, then averaged over images.

rel = 100·mean(|d̂ − d| / d) and τ = 100·fraction of pixels with max(d̂/d, d/d̂) < 1.03, over the valid
pixels (d > 0, finite, and the caller's mask). Alignment ``"median"`` scales each prediction by
median(d) / median(d̂) over its valid pixels (the true median: the mean of the two middle values for an
even count); ``"none"`` scores the prediction as is. A non-positive prediction is never an inlier.
"""

from __future__ import annotations

from typing import Literal

import torch
from jaxtyping import Bool, Float
from torch import Tensor
from torchmetrics import Metric

from unisplat.metrics._samples import expand_sample_mask

DEPTH_ALIGNMENTS = ("none", "median")
_QUANTILE_MAX_NUMEL = 2**24  # torch.quantile refuses larger inputs


def _masked_median(values: Float[Tensor, "n p"], mask: Bool[Tensor, "n p"]) -> Float[Tensor, "n"]:
    """Median of each row over its masked entries (NaN for a row with none)."""
    rows = max(1, _QUANTILE_MAX_NUMEL // max(1, values.shape[1]))
    masked = torch.where(mask, values, torch.nan)
    return torch.cat([chunk.nanquantile(0.5, dim=1) for chunk in masked.split(rows)]) if len(masked) else masked[:, 0]


def depth_metrics(
    pred: Float[Tensor, "*batch h w"],
    gt: Float[Tensor, "*batch h w"],
    valid: Bool[Tensor, "*batch h w"] | None = None,
    align: Literal["none", "median"] = "median",
    reduction: Literal["mean", "none"] = "mean",
    threshold: float = 1.03,
) -> dict[str, Tensor]:
    """Depth rel and τ (percent) of predicted against ground-truth depth maps.

    Args:
        pred, gt: depth maps; gt ≤ 0 or non-finite marks an invalid pixel.
        valid: extra per-pixel mask (True = scored).
        align: ``"median"`` (per-image median scale) or ``"none"``.
        reduction: ``"mean"`` — 0-d means over the images that have valid pixels; ``"none"`` — per-image
            values [*batch] (NaN for an image without valid pixels) plus ``"valid_pixels"`` counts.
        threshold: the τ inlier ratio.

    Returns:
        ``{"rel", "tau"}`` (and ``"valid_pixels"`` with ``reduction="none"``).
    """
    if pred.shape != gt.shape or pred.ndim < 2:
        raise ValueError(
            f"depth_metrics: pred and gt must both be [..., H, W], got {tuple(pred.shape)} and {tuple(gt.shape)}"
        )
    if valid is not None and (valid.shape != gt.shape or valid.dtype != torch.bool):
        raise ValueError(
            f"depth_metrics: valid must be a bool mask of shape {tuple(gt.shape)}, got {valid.dtype} "
            f"{tuple(valid.shape)}"
        )
    if align not in DEPTH_ALIGNMENTS or reduction not in ("mean", "none"):
        raise ValueError(
            f"depth_metrics: align must be one of {DEPTH_ALIGNMENTS} and reduction 'mean' or 'none', got "
            f"{align!r}, {reduction!r}"
        )
    lead = gt.shape[:-2]
    d_hat = pred.reshape(-1, gt.shape[-2] * gt.shape[-1]).double()  # [n, p]
    d = gt.reshape(d_hat.shape).double()
    mask = (d > 0) & d.isfinite()
    if valid is not None:
        mask &= valid.reshape(d.shape)
    if align == "median":
        d_hat = d_hat * (_masked_median(d, mask) / _masked_median(d_hat, mask))[:, None]
    count = mask.sum(dim=1)  # [n]
    safe_d = torch.where(mask, d, 1.0)
    abs_rel = torch.where(mask, (d_hat - d).abs() / safe_d, 0.0)
    ratio = torch.where(d_hat > 0, torch.maximum(d_hat / safe_d, safe_d / d_hat), torch.inf)
    inliers = (mask & (ratio < threshold)).sum(dim=1)
    rel = 100 * abs_rel.sum(dim=1) / count
    tau = 100 * inliers.double() / count
    if reduction == "none":
        return {"rel": rel.reshape(lead), "tau": tau.reshape(lead), "valid_pixels": count.reshape(lead)}
    scored = count > 0
    return {"rel": rel[scored].mean(), "tau": tau[scored].mean()}


class DepthMetric(Metric):
    """Mean per-image depth rel and τ over a set (sums and image count reduced across DDP ranks).

    Args:
        align: ``"median"`` or ``"none"`` (see :func:`depth_metrics`); reported by :meth:`compute`'s caller.
        threshold: the τ inlier ratio.
    """

    full_state_update = False
    is_differentiable = False
    higher_is_better = None

    def __init__(self, align: Literal["none", "median"] = "median", threshold: float = 1.03, **kwargs) -> None:
        super().__init__(**kwargs)
        if align not in DEPTH_ALIGNMENTS:
            raise ValueError(f"DepthMetric: align must be one of {DEPTH_ALIGNMENTS}, got {align!r}")
        self.align = align
        self.threshold = threshold
        for name in ("rel_sum", "tau_sum", "count"):
            self.add_state(name, default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")

    def update(
        self,
        pred: Float[Tensor, "*batch h w"],
        gt: Float[Tensor, "*batch h w"],
        mask: Bool[Tensor, "*batch h w"] | None = None,
        valid: Bool[Tensor, "..."] | None = None,
    ) -> None:
        """Add depth maps; ``mask`` is per pixel, ``valid`` per sample (a prefix of the leading dims; False
        skips it). Images without valid pixels are not counted."""
        scores = depth_metrics(pred, gt, mask, align=self.align, reduction="none", threshold=self.threshold)
        keep = expand_sample_mask(valid, gt.shape[:-2], gt.device, "DepthMetric.update") & (scores["valid_pixels"] > 0)
        self.rel_sum += scores["rel"][keep].sum()
        self.tau_sum += scores["tau"][keep].sum()
        self.count += keep.sum()

    def compute(self) -> dict[str, Tensor]:
        """``{"rel", "tau"}`` means over the counted images (NaN when there are none)."""
        count = torch.where(self.count > 0, self.count, torch.nan)
        return {"rel": self.rel_sum / count, "tau": self.tau_sum / count}
