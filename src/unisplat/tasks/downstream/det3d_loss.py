"""Losses of the voxel detection head: target assignment, focal classification, box regression.

**Assignment** (FCAF3D's centre sampling, on one level): for each ground-truth box, the ``positives_per_box``
voxels whose centres lie inside the box and are nearest to its centre are its positives; a box that contains
no voxel centre takes the single nearest voxel. A voxel claimed by several boxes goes to the smallest box.

**Losses** (each normalised by the number of positives P, at least 1):

- L_cls = Σ_q Σ_k FL(p_qk, y_qk) / P — sigmoid focal loss (Lin et al., 2017, eq. 5; α = 0.25, γ = 2) over every
  voxel and class, y_qk = 1 for the assigned class of a positive voxel;
- L_centre = Σ_pos SmoothL1(o_q − (c_box − c_q)/s) / P — centre offset in voxel units (β = 1/9);
- L_size = Σ_pos |log ŝ − log s_box|₁ / P — log-size;
- L_angle = Σ_pos min(‖C(c, s, θ̂) − C(c, s, θ)‖₁, ‖C(c, s, θ̂) − C(c, s, θ')‖₁) / (8 P) — the corner loss
  (Qi et al., Frustum PointNets, 2018) of the ground-truth box with the predicted ZXY angles, the minimum over
  the box turned by π about its own z axis (the same box), in metres. With R = R_z(α)R_x(β)R_y(γ) that box is
  R·R_z(π) = R_z(α + π)R_x(−β)R_y(−γ), so θ' = (α + π, −β, −γ) (α + π alone turns a tilted box about the
  world's z: another box);

L = λ_cls·L_cls + λ_centre·L_centre + λ_size·L_size + λ_angle·L_angle.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float, Int
from torch import Tensor

from unisplat.geometry.boxes import BOX_DIM, box_corners, points_in_boxes
from unisplat.tasks.downstream.det3d_head import VoxelDetections
from unisplat.tasks.downstream.losses import DownstreamLoss
from unisplat.types import Batch


def assign_targets(
    centres: Float[Tensor, "n 3"], gt: Float[Tensor, "m 10"], positives_per_box: int
) -> Int[Tensor, "n"]:
    """Index of the ground-truth box each voxel is a positive of (−1 = negative); see the module docstring."""
    n = len(centres)
    if len(gt) == 0:
        return torch.full((n,), -1, dtype=torch.long, device=centres.device)
    boxes = gt[:, :BOX_DIM].to(centres.dtype)
    inside = points_in_boxes(centres, boxes)  # [n m]
    dist = torch.cdist(centres, boxes[:, :3])  # [n m]
    k = min(positives_per_box, n)
    near = torch.topk(torch.where(inside, dist, torch.inf), k, dim=0, largest=False)  # per box: k nearest inside
    chosen = torch.zeros(n, len(gt), dtype=torch.bool, device=centres.device)
    chosen.scatter_(0, near.indices, torch.isfinite(near.values))
    empty = ~chosen.any(0)  # boxes with no voxel centre inside: their nearest voxel
    if bool(empty.any()):
        nearest = dist.argmin(0)
        cols = torch.nonzero(empty).flatten()
        chosen[nearest[cols], cols] = True
    volume = boxes[:, 3:6].prod(-1)
    claim = torch.where(chosen, volume[None, :], torch.inf)
    best = claim.argmin(1)
    return torch.where(chosen.any(1), best, torch.full_like(best, -1))


def sigmoid_focal_loss(
    logits: Float[Tensor, "..."], targets: Float[Tensor, "..."], alpha: float = 0.25, gamma: float = 2.0
) -> Float[Tensor, "..."]:
    """Elementwise FL = −α_t (1 − p_t)^γ log p_t (Lin et al., 2017)."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return alpha_t * (1 - p_t) ** gamma * ce


def corner_angle_loss(
    angles: Float[Tensor, "p 3"], gt: Float[Tensor, "p 9"]
) -> Float[Tensor, "p"]:
    """Mean corner distance of the GT box with predicted angles vs the GT box (min over its twin turned by π
    about its own z axis: angles (α + π, −β, −γ), module docstring)."""
    pred_box = torch.cat([gt[:, :6], angles], dim=-1)
    corners = box_corners(pred_box)
    flipped = gt.clone()
    flipped[:, 6] = flipped[:, 6] + math.pi
    flipped[:, 7:9] = -flipped[:, 7:9]
    d0 = (corners - box_corners(gt)).abs().sum(-1).mean(-1)
    d1 = (corners - box_corners(flipped)).abs().sum(-1).mean(-1)
    return torch.minimum(d0, d1)


class Det3DLoss(DownstreamLoss):
    """Focal classification + centre / log-size / corner-angle regression of :class:`VoxelDetectionHead`
    predictions against ``batch.boxes`` (dataset frame; see the module docstring for the terms).

    Args:
        positives_per_box: voxels inside a box, nearest its centre, that are its positives.
        focal_alpha: α of the focal loss.
        focal_gamma: γ of the focal loss.
        lambda_cls: weight of the classification term.
        lambda_centre: weight of the centre-offset term.
        lambda_size: weight of the log-size term.
        lambda_angle: weight of the corner-angle term.
    """

    def __init__(
        self,
        positives_per_box: int = 8,
        focal_alpha: float = 0.25,
        focal_gamma: float = 2.0,
        lambda_cls: float = 1.0,
        lambda_centre: float = 1.0,
        lambda_size: float = 1.0,
        lambda_angle: float = 1.0,
    ) -> None:
        super().__init__()
        weights = (lambda_cls, lambda_centre, lambda_size, lambda_angle)
        if positives_per_box < 1 or not 0 <= focal_alpha <= 1 or focal_gamma < 0 or min(weights) < 0:
            raise ValueError(
                f"Det3DLoss: need positives_per_box >= 1, focal_alpha in [0, 1], focal_gamma >= 0, weights >= 0; got "
                f"{positives_per_box}, {focal_alpha}, {focal_gamma}, {weights}"
            )
        self.positives_per_box, self.focal_alpha, self.focal_gamma = positives_per_box, focal_alpha, focal_gamma
        self.lambdas = dict(zip(("cls", "centre", "size", "angle"), weights))

    def targets(self, pred: VoxelDetections, batch: Batch) -> tuple[Int[Tensor, "b n"], list[Tensor]]:
        """Assigned box index per voxel (−1 = negative) and each scene's GT boxes [m 10]."""
        if batch.boxes is None:
            raise ValueError("Det3DLoss: the batch has no boxes (the shards need a 'boxes' field)")
        if len(batch.boxes) != pred.logits.shape[0]:
            raise ValueError(f"Det3DLoss: {len(batch.boxes)} box lists for {pred.logits.shape[0]} predictions")
        centres = pred.voxel_centres()
        gts, assigned = [], []
        k = pred.logits.shape[1]
        for i, gt in enumerate(batch.boxes):
            gt = gt.to(centres.device, centres.dtype)
            if gt.ndim != 2 or gt.shape[1] != BOX_DIM + 1:
                raise ValueError(f"Det3DLoss: batch.boxes[{i}] must be [m, 10] (9-DoF + class id), got {tuple(gt.shape)}")
            cls = gt[:, BOX_DIM].round()
            if len(gt) and (cls.min() < 1 or cls.max() > k):
                raise ValueError(f"Det3DLoss: batch.boxes[{i}] class ids must be in 1..{k} (the head's classes), got "
                                 f"[{int(cls.min())}, {int(cls.max())}]")
            assigned.append(assign_targets(centres[i], gt, self.positives_per_box))
            gts.append(gt)
        return torch.stack(assigned), gts

    def forward(self, pred: VoxelDetections, batch: Batch) -> tuple[Tensor, dict[str, Tensor]]:
        assigned, gts = self.targets(pred, batch)
        b, k, n = pred.logits.shape
        labels = torch.zeros(b, k, n, dtype=pred.logits.dtype, device=pred.logits.device)
        pos: Bool[Tensor, "b n"] = assigned >= 0
        rows = []
        for i in range(b):
            idx = torch.nonzero(pos[i]).flatten()
            box = gts[i][assigned[i, idx]]
            labels[i, box[:, BOX_DIM].round().long() - 1, idx] = 1.0
            rows.append((i, idx, box))
        num_pos = max(int(pos.sum()), 1)
        l_cls = sigmoid_focal_loss(pred.logits.float(), labels.float(), self.focal_alpha, self.focal_gamma).sum() / num_pos
        centres = pred.voxel_centres()
        s = pred.grid.voxel_size
        offs, sizes, angs, tgt = [], [], [], []
        for i, idx, box in rows:
            offs.append(pred.offset[i][:, idx].T)
            sizes.append(pred.log_size[i][:, idx].T)
            angs.append(pred.angles[i][:, idx].T)
            tgt.append(torch.cat([box[:, :BOX_DIM], (box[:, :3] - centres[i, idx]) / s], dim=-1))
        offs, sizes, angs, tgt = (torch.cat(x).float() for x in (offs, sizes, angs, tgt))
        if len(tgt):
            l_centre = F.smooth_l1_loss(offs, tgt[:, 9:12], beta=1 / 9, reduction="sum") / num_pos
            l_size = (sizes - torch.log(tgt[:, 3:6].clamp_min(1e-3))).abs().sum() / num_pos
            l_angle = corner_angle_loss(angs, tgt[:, :BOX_DIM]).sum() / num_pos
        else:
            zero = pred.offset.sum() * 0 + pred.log_size.sum() * 0 + pred.angles.sum() * 0
            l_centre = l_size = l_angle = zero
        terms = {"cls": l_cls, "centre": l_centre, "size": l_size, "angle": l_angle}
        loss = sum(self.lambdas[name] * value for name, value in terms.items())
        logs = {f"loss/{name}": value.detach() for name, value in terms.items()}
        logs["loss/total"] = loss.detach()
        logs["positives"] = torch.tensor(float(pos.sum()))
        return loss, logs


__all__ = ["Det3DLoss", "assign_targets", "corner_angle_loss", "sigmoid_focal_loss"]
