"""Target-view cameras of the evaluation protocols (DESIGN §7): ground-truth poses carried into the
predicted frame, and NoPoSplat's optional test-time pose alignment.

The model reconstructs a scene in its own frame and scale (C_final of the context views). A target view's
ground-truth pose relative to the first context view, T₀→t = w2c_t · w2c₀⁻¹, has its translation scaled by
s (predicted / ground-truth scale) and is composed with the predicted view-0 camera:

    w2c_t(pred frame) = T₀→t(s·t) · w2c(C_final⁰)

With a perfect prediction (ground truth up to a similarity transform of the world) this is exactly the
target's ground-truth pose in the predicted frame. Intrinsics are the target's ground-truth ones.
"""

from __future__ import annotations

from typing import Callable, Literal

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from torch import Tensor, nn

from unisplat.geometry.camera import camera_centres, compose_target_viewmats
from unisplat.geometry.rotation import so3_exp
from unisplat.types import Cameras

ScaleMode = Literal["baseline", "depth"]
SCALE_MODES = ("baseline", "depth")


def context_baseline(viewmats: Float[Tensor, "b v 4 4"]) -> Float[Tensor, "b"]:
    """Mean distance of the camera centres of views 1..v−1 from view 0's (the context baseline)."""
    if viewmats.ndim != 4 or viewmats.shape[1] < 2 or viewmats.shape[-2:] != (4, 4):
        raise ValueError(f"context_baseline: viewmats must be [b, v >= 2, 4, 4], got {tuple(viewmats.shape)}")
    centres = camera_centres(viewmats)  # [b, v, 3]
    return (centres[:, 1:] - centres[:, :1]).norm(dim=-1).mean(dim=1)


def baseline_scale(
    pred_viewmats: Float[Tensor, "b v 4 4"], gt_viewmats: Float[Tensor, "b v 4 4"], eps: float = 1e-8
) -> Float[Tensor, "b"]:
    """Predicted-to-ground-truth ratio of the context baselines (1 where the ground truth has none)."""
    pred, gt = context_baseline(pred_viewmats), context_baseline(gt_viewmats)
    return torch.where(gt > eps, pred / gt.clamp_min(eps), torch.ones_like(gt))


def depth_scale(
    pred_depth: Float[Tensor, "b v h w"],
    gt_depth: Float[Tensor, "b v h w"],
    valid: Bool[Tensor, "b v h w"] | None = None,
) -> Float[Tensor, "b"]:
    """Robust scale from depth: the median over a scene's valid context pixels of predicted / ground-truth
    depth (pixels with both depths positive and finite); 1 for a scene without such pixels."""
    if pred_depth.shape != gt_depth.shape or pred_depth.ndim != 4:
        raise ValueError(
            f"depth_scale: pred_depth and gt_depth must both be [b, v, h, w], got {tuple(pred_depth.shape)} "
            f"and {tuple(gt_depth.shape)}"
        )
    pred, gt = pred_depth.double().flatten(1), gt_depth.double().flatten(1)
    mask = (gt > 0) & (pred > 0) & gt.isfinite() & pred.isfinite()
    if valid is not None:
        mask &= valid.flatten(1)
    ratio = torch.where(mask, pred / torch.where(mask, gt, 1.0), torch.nan)
    scale = ratio.nanquantile(0.5, dim=1)
    return torch.where(mask.any(dim=1), scale, torch.ones_like(scale)).to(pred_depth.dtype)


def target_scale(
    mode: ScaleMode,
    pred_context: Cameras,
    gt_context: Cameras,
    pred_depth: Float[Tensor, "b v h w"] | None = None,
    gt_depth: Float[Tensor, "b v h w"] | None = None,
) -> Float[Tensor, "b"]:
    """The scale s of :func:`compose_target_viewmats`: ``baseline`` (camera baselines) or ``depth`` (rendered
    context depth against ground-truth depth, :func:`depth_scale`)."""
    if mode == "baseline":
        return baseline_scale(pred_context.viewmats.double(), gt_context.viewmats.double()).float()
    if mode == "depth":
        if pred_depth is None or gt_depth is None:
            raise ValueError(
                "target_scale: mode 'depth' needs predicted and ground-truth context depth (the data has none)"
            )
        return depth_scale(pred_depth, gt_depth).float()
    raise ValueError(f"target_scale: mode must be one of {SCALE_MODES}, got {mode!r}")


def target_cameras(pred_context: Cameras, gt_cameras: Cameras, n_context: int, scale: Float[Tensor, "b"]) -> Cameras:
    """Cameras of views ``n_context..`` of ``gt_cameras`` in the predicted frame, with their ground-truth Ks.

    ``gt_cameras`` holds context then target views (a ``Batch``'s cameras); passing ``n_context = 0`` carries
    every view over (e.g. the ground-truth context cameras, to draw them next to the predicted ones).
    """
    gt = gt_cameras.viewmats.double()
    pred_ref = pred_context.viewmats[:, 0].double()
    viewmats = compose_target_viewmats(gt[:, n_context:], gt[:, 0], pred_ref, scale.double())
    return Cameras(viewmats.to(pred_context.viewmats.dtype), gt_cameras.Ks[:, n_context:], gt_cameras.hw)


def align_target_poses(
    render_rgb: Callable[[Cameras], Float[Tensor, "b t 3 h w"]],
    cameras: Cameras,
    images: Float[Tensor, "b t 3 h w"],
    steps: int = 100,
    lr: float = 5e-3,
    lpips_net: nn.Module | None = None,
    lpips_weight: float = 0.05,
) -> Cameras:
    """NoPoSplat's test-time pose alignment: with the Gaussians frozen, refine each target pose by ``steps``
    Adam steps (lr ``lr``) on a left-multiplied SE(3) update, minimising MSE (+ ``lpips_weight``·LPIPS when
    ``lpips_net`` is given) between ``render_rgb(cameras)`` (the G_app render, ``UniSplat.render_views``) and
    the target image. Runs with gradients also under ``torch.inference_mode`` (Lightning's test loop):
    ``render_rgb`` is called with inference mode off and must render tensors made there."""
    if steps < 0 or lr <= 0:
        raise ValueError(f"align_target_poses: need steps >= 0 and lr > 0, got {steps}, {lr}")
    if images.shape[:2] != cameras.viewmats.shape[:2]:
        raise ValueError(
            f"align_target_poses: images {tuple(images.shape)} and cameras {tuple(cameras.viewmats.shape)} disagree"
        )
    with torch.inference_mode(False), torch.enable_grad():
        base = cameras.viewmats.detach().clone().float()
        Ks, target = cameras.Ks.detach().clone().float(), images.detach().clone().float()
        omega = torch.zeros(*base.shape[:2], 3, device=base.device, requires_grad=True)
        tau = torch.zeros(*base.shape[:2], 3, device=base.device, requires_grad=True)
        optimizer = torch.optim.Adam([omega, tau], lr=lr)

        def current() -> Tensor:
            delta = torch.cat([so3_exp(omega), tau[..., None]], dim=-1)
            delta = torch.cat([delta, base.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(*base.shape[:2], 1, 4)], dim=-2)
            return delta @ base

        for _ in range(steps):
            optimizer.zero_grad(set_to_none=True)
            rgb = render_rgb(Cameras(current(), Ks, cameras.hw))
            loss = F.mse_loss(rgb, target, reduction="none").mean(dim=(-3, -2, -1)).sum()
            if lpips_net is not None and lpips_weight > 0:
                from unisplat.metrics.perceptual import lpips_distance

                loss = loss + lpips_weight * lpips_distance(lpips_net, rgb.clamp(0, 1), target).sum()
            loss.backward()
            optimizer.step()
        viewmats = current().detach()
    return Cameras(viewmats.to(cameras.viewmats.dtype).clone(), cameras.Ks, cameras.hw)


__all__ = [
    "SCALE_MODES",
    "align_target_poses",
    "baseline_scale",
    "camera_centres",
    "compose_target_viewmats",
    "context_baseline",
    "depth_scale",
    "so3_exp",
    "target_cameras",
    "target_scale",
]
