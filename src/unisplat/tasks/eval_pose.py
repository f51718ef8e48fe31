"""Pose sources of the relative-pose protocol (DESIGN §7, Tables 3 / A3): the predicted cameras C_final and
C_coarse, and PnP-RANSAC on the Gaussians (2-D = their ``source_px``, 3-D = their centres).

Every source gives world-to-camera poses of context views 0 and 1 in the model's frame; the protocol scores
their relative pose T₀→₁ = w2c₁ · w2c₀⁻¹ (view 0 is never assumed to be the identity). PnP needs OpenCV
(``opencv-python-headless``, the optional extra ``unisplat[pnp]``); without it the PnP rows are reported
unavailable. PnP on G_geo reproduces C_coarse by construction (its centres are its ``source_px`` unprojected
with C_coarse): a consistency check. A view whose PnP fails (too few Gaussians above the opacity threshold,
or no RANSAC consensus) gets a NaN pose, which the AUC counts as a failure.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from unisplat.types import Gaussians, ModelOutput

CAMERA_SOURCES = ("C_final", "C_coarse")
PNP_SOURCES = ("PnP G_geo", "PnP G_anchor", "PnP G_app")
POSE_SOURCES = CAMERA_SOURCES + PNP_SOURCES
PnPIntrinsics = Literal["predicted", "gt"]


def pnp_available() -> bool:
    """Whether OpenCV (``cv2``) can be imported, so PnP-RANSAC rows can be measured."""
    return importlib.util.find_spec("cv2") is not None


@dataclass(frozen=True)
class PnPSettings:
    """PnP-RANSAC options.

    Args:
        min_opacity: only Gaussians with opacity above this take part (the protocol's 0.3).
        reprojection_px: RANSAC inlier threshold in pixels at the model's input resolution.
        iterations: RANSAC iterations.
        confidence: RANSAC confidence.
        min_points: fewer usable Gaussians in a view than this is a failure.
        intrinsics: ``predicted`` (the decoded K of the source's cameras: C_coarse for G_geo, C_final for
            G_anchor / G_app) or ``gt`` (the ground-truth K).
    """

    min_opacity: float = 0.3
    reprojection_px: float = 2.0
    iterations: int = 1000
    confidence: float = 0.999
    min_points: int = 6
    intrinsics: PnPIntrinsics = "predicted"

    def __post_init__(self) -> None:
        if self.intrinsics not in ("predicted", "gt"):
            raise ValueError(f"PnPSettings: intrinsics must be 'predicted' or 'gt', got {self.intrinsics!r}")
        if self.reprojection_px <= 0 or self.iterations < 1 or self.min_points < 4:
            raise ValueError(
                f"PnPSettings: need reprojection_px > 0, iterations >= 1 and min_points >= 4, got "
                f"{self.reprojection_px}, {self.iterations}, {self.min_points}"
            )


def _solve_view(points: np.ndarray, pixels: np.ndarray, K: np.ndarray, settings: PnPSettings) -> np.ndarray:
    """One world-to-camera pose [4, 4] from 3-D/2-D correspondences; NaN when PnP-RANSAC fails."""
    import cv2

    failed = np.full((4, 4), np.nan)
    if len(points) < settings.min_points:
        return failed
    flags = getattr(cv2, "SOLVEPNP_SQPNP", cv2.SOLVEPNP_ITERATIVE)
    try:
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            points, pixels, K, None, iterationsCount=settings.iterations,
            reprojectionError=settings.reprojection_px, confidence=settings.confidence, flags=flags,
        )  # fmt: skip
    except cv2.error:
        return failed
    if not ok or inliers is None or len(inliers) < 4:
        return failed
    pose = np.eye(4)
    pose[:3, :3] = cv2.Rodrigues(rvec)[0]
    pose[:3, 3] = tvec[:, 0]
    return pose


def pnp_viewmats(
    gaussians: Gaussians, Ks: Float[Tensor, "b v 3 3"], settings: PnPSettings = PnPSettings()
) -> Float[Tensor, "b v 4 4"]:
    """World-to-camera poses of each view ``j`` by PnP-RANSAC on the Gaussians with ``view_ids == j`` and
    opacity > ``settings.min_opacity`` (their ``source_px`` against their centres), float64, NaN where it fails.

    Raises:
        ImportError: OpenCV is not installed (check :func:`pnp_available` first).
        ValueError: the Gaussians carry no ``view_ids`` / ``source_px``.
    """
    if not pnp_available():
        raise ImportError("pnp_viewmats needs OpenCV: pip install 'unisplat[pnp]' (opencv-python-headless)")
    if gaussians.view_ids is None or gaussians.source_px is None:
        raise ValueError("pnp_viewmats: the Gaussians must carry view_ids and source_px")
    b, v = Ks.shape[:2]
    means = gaussians.means.detach().double().cpu().numpy()
    pixels = gaussians.source_px.detach().double().cpu().numpy()
    view_ids = gaussians.view_ids.detach().cpu().numpy()
    keep = (gaussians.opacities.detach().float().cpu().numpy() > settings.min_opacity) & np.isfinite(means).all(-1)
    K = Ks.detach().double().cpu().numpy()
    poses = np.empty((b, v, 4, 4))
    for i in range(b):
        for j in range(v):
            sel = keep[i] & (view_ids[i] == j)
            points, px = np.ascontiguousarray(means[i, sel]), np.ascontiguousarray(pixels[i, sel])
            poses[i, j] = _solve_view(points, px, K[i, j], settings)
    return torch.from_numpy(poses).to(Ks.device)


def pose_sources(
    output: ModelOutput,
    image_hw: tuple[int, int],
    gt_Ks: Float[Tensor, "b v 3 3"] | None = None,
    pnp: PnPSettings | None = PnPSettings(),
) -> dict[str, Float[Tensor, "b 2 4 4"] | None]:
    """World-to-camera poses of context views 0 and 1 from every source of :data:`POSE_SOURCES`.

    The PnP entries are None when ``pnp`` is None (switched off) or OpenCV is missing.
    """
    final, coarse = output.cameras_final.select(slice(0, 2)), output.cameras_coarse.select(slice(0, 2))
    if final.hw != tuple(image_hw):
        raise ValueError(f"pose_sources: the cameras are decoded at {final.hw}, the images are {tuple(image_hw)}")
    poses: dict[str, Tensor | None] = {"C_final": final.viewmats, "C_coarse": coarse.viewmats}
    use_pnp = pnp is not None and pnp_available()
    for name, gaussians, cams in (
        ("PnP G_geo", output.g_geo, coarse),
        ("PnP G_anchor", output.g_anchor, final),
        ("PnP G_app", output.g_app, final),
    ):
        if not use_pnp:
            poses[name] = None
            continue
        if pnp.intrinsics == "gt":
            if gt_Ks is None:
                raise ValueError("pose_sources: PnP with intrinsics='gt' needs the ground-truth Ks")
            Ks = gt_Ks[:, :2]
        else:
            Ks = cams.Ks
        poses[name] = pnp_viewmats(gaussians, Ks, pnp)
    return poses


__all__ = [
    "CAMERA_SOURCES",
    "PNP_SOURCES",
    "POSE_SOURCES",
    "PnPSettings",
    "pnp_available",
    "pnp_viewmats",
    "pose_sources",
]
