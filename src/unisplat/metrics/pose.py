"""Relative pose metrics (SuperGlue / NoPoSplat protocol, DESIGN §7).

Rotation error: the angle of R_predᵀ·R_gt. Translation error: the angle between the translation
directions, folded to min(e, 180° − e). The pose error is the max of both. Degenerate translations
(SuperGlue's convention extended): a ground-truth translation shorter than ``eps`` has no direction to
miss (pure rotation), so its error is 0; a predicted one shorter than ``eps`` against a real ground-truth
direction gets 90°, the largest folded error. No NaN comes out of finite inputs.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from jaxtyping import Bool, Float
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

from unisplat.geometry.camera import relative_viewmats
from unisplat.metrics._samples import expand_sample_mask
from unisplat.overlap import OVERLAP_TAGS

AUC_THRESHOLDS = (5.0, 10.0, 20.0)


def _angle_deg(sin: Tensor, cos: Tensor) -> Tensor:
    """atan2 form of an angle in degrees: accurate near 0° and 180°, where arccos is not."""
    return torch.rad2deg(torch.atan2(sin, cos))


def pose_errors(
    R_pred: Float[Tensor, "*batch 3 3"],
    t_pred: Float[Tensor, "*batch 3"],
    R_gt: Float[Tensor, "*batch 3 3"],
    t_gt: Float[Tensor, "*batch 3"],
    eps: float = 1e-9,
) -> tuple[Float[Tensor, "*batch"], Float[Tensor, "*batch"]]:
    """Rotation and folded translation-direction errors in degrees (float64)."""
    if R_pred.shape != R_gt.shape or R_pred.shape[-2:] != (3, 3) or t_pred.shape != t_gt.shape:
        raise ValueError(
            f"pose_errors: R_pred/R_gt must be [..., 3, 3] and t_pred/t_gt [..., 3] alike, got {tuple(R_pred.shape)}, "
            f"{tuple(R_gt.shape)}, {tuple(t_pred.shape)}, {tuple(t_gt.shape)}"
        )
    if t_pred.shape != R_pred.shape[:-1]:
        raise ValueError(f"pose_errors: t must be [..., 3] matching R {tuple(R_pred.shape)}, got {tuple(t_pred.shape)}")
    R_delta = R_pred.double().transpose(-1, -2) @ R_gt.double()  # [..., 3, 3]
    cos_R = (R_delta.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    skew = R_delta - R_delta.transpose(-1, -2)
    sin_R = torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], dim=-1).norm(dim=-1) / 2
    err_R = _angle_deg(sin_R, cos_R)

    a, b = t_pred.double(), t_gt.double()
    err_t = _angle_deg(torch.linalg.cross(a, b).norm(dim=-1), (a * b).sum(-1))
    err_t = torch.minimum(err_t, 180 - err_t)
    err_t = torch.where(a.norm(dim=-1) < eps, 90.0, err_t)
    err_t = torch.where(b.norm(dim=-1) < eps, 0.0, err_t)
    return err_R, err_t


def relative_pose(viewmats: Float[Tensor, "*batch 2 4 4"]) -> Float[Tensor, "*batch 4 4"]:
    """T₀→₁ = w2c₁ · w2c₀⁻¹ of a pair of world-to-camera poses (view 0 need not be the identity)."""
    if viewmats.ndim < 3 or viewmats.shape[-3:] != (2, 4, 4):
        raise ValueError(f"relative_pose: viewmats must be [..., 2, 4, 4], got {tuple(viewmats.shape)}")
    return relative_viewmats(viewmats, ref_index=0)[..., 1, :, :]


def relative_pose_errors(
    viewmats_pred: Float[Tensor, "*batch 2 4 4"], viewmats_gt: Float[Tensor, "*batch 2 4 4"]
) -> tuple[Float[Tensor, "*batch"], Float[Tensor, "*batch"]]:
    """:func:`pose_errors` of the relative poses T₀→₁ of predicted and ground-truth view pairs."""
    T_pred, T_gt = relative_pose(viewmats_pred), relative_pose(viewmats_gt)
    return pose_errors(T_pred[..., :3, :3], T_pred[..., :3, 3], T_gt[..., :3, :3], T_gt[..., :3, 3])


def pose_auc(errors: Float[Tensor, "n"] | Sequence[float], thresholds: Sequence[float] = AUC_THRESHOLDS) -> list[float]:
    """Area under the recall-vs-error curve up to each threshold, divided by it (SuperGlue / NoPoSplat).

    The curve runs through (0, 0) and (e_i, i/n) for the sorted errors; it is cut at the threshold and
    extended flat to it at the recall of the last error *below* it (errors equal to the threshold do not
    count). NaN errors count as failures (+inf). An empty set gives NaN.
    """
    e = torch.as_tensor(errors, dtype=torch.float64).flatten()
    if e.numel() == 0:
        return [float("nan")] * len(thresholds)
    e = torch.cat([e.new_zeros(1), torch.nan_to_num(e, nan=torch.inf).sort().values])  # [n + 1]
    recall = torch.linspace(0, 1, len(e), dtype=torch.float64)
    aucs = []
    for threshold in thresholds:
        if threshold <= 0:
            raise ValueError(f"pose_auc: thresholds must be > 0, got {threshold}")
        last = int(torch.searchsorted(e, torch.tensor(float(threshold), dtype=torch.float64), side="left"))
        x = torch.cat([e[:last], e.new_tensor([threshold])])
        y = torch.cat([recall[:last], recall[last - 1 : last]])
        aucs.append(float(torch.trapezoid(y, x) / threshold))
    return aucs


class PoseAUC(Metric):
    """Relative pose errors of a set (concatenated across DDP ranks) and their AUC per overlap tag and overall.

    Args:
        thresholds: AUC thresholds in degrees.
        tags: the overlap tags samples may carry (NoPoSplat's small / medium / large).
    """

    full_state_update = False
    is_differentiable = False
    higher_is_better = True

    def __init__(
        self, thresholds: Sequence[float] = AUC_THRESHOLDS, tags: Sequence[str] = OVERLAP_TAGS, **kwargs
    ) -> None:
        super().__init__(**kwargs)
        self.thresholds = tuple(float(t) for t in thresholds)
        self.tags = tuple(tags)
        for name in ("err_R", "err_t", "tag_ids"):  # tag_ids: index into tags, −1 = untagged; float like the rest
            self.add_state(name, default=[], dist_reduce_fx="cat")
        self.set_dtype(torch.float64)  # errors as pose_errors gives them (also an idle rank's empty state)

    def update(
        self,
        err_R: Float[Tensor, "n"],
        err_t: Float[Tensor, "n"],
        tags: Sequence[str | None] | None = None,
        valid: Bool[Tensor, "n"] | None = None,
    ) -> None:
        """Add per-sample errors (degrees) with optional overlap tags; ``valid`` False skips a sample."""
        if err_R.ndim != 1 or err_R.shape != err_t.shape:
            raise ValueError(
                f"PoseAUC.update: err_R and err_t must both be [n], got {tuple(err_R.shape)}, {tuple(err_t.shape)}"
            )
        if tags is not None and len(tags) != len(err_R):
            raise ValueError(f"PoseAUC.update: {len(tags)} tags for {len(err_R)} errors")
        unknown = sorted({t for t in tags or () if t is not None and t not in self.tags})
        if unknown:
            raise ValueError(f"PoseAUC.update: unknown overlap tags {unknown}; known: {self.tags}")
        ids = [-1 if t is None else self.tags.index(t) for t in tags] if tags is not None else [-1] * len(err_R)
        keep = expand_sample_mask(valid, err_R.shape, err_R.device, "PoseAUC.update")
        self.err_R.append(err_R[keep].to(self.dtype))
        self.err_t.append(err_t[keep].to(self.dtype))
        self.tag_ids.append(torch.tensor(ids, dtype=self.dtype, device=err_R.device)[keep])

    def compute(self) -> dict[str, dict[str, object]]:
        """``{group: {"auc": [AUC@t ...], "count": n}}`` for ``"overall"`` and each tag."""
        err_R, err_t, tag_ids = (
            dim_zero_cat(s).cpu() if len(s) else torch.zeros(0) for s in (self.err_R, self.err_t, self.tag_ids)
        )
        errors = torch.maximum(err_R, err_t)  # the pose error of a sample
        groups = {"overall": torch.ones_like(errors, dtype=torch.bool)}
        groups.update({tag: tag_ids == i for i, tag in enumerate(self.tags)})
        return {
            name: {"auc": pose_auc(errors[sel], self.thresholds), "count": int(sel.sum())}
            for name, sel in groups.items()
        }
