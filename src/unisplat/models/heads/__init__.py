"""Prediction heads: camera (coarse and final) with the optional cross-view flow tokens, Gaussian (coarse, anchor,
children) and the DPT point head.

Importing this package registers every head in ``unisplat.registry.HEADS``.
"""

from unisplat.models.heads.camera import CameraHead, initial_pose_encoding
from unisplat.models.heads.gaussians import AnchorGaussianHead, ChildGaussianHead, CoarseGaussianHead
from unisplat.models.heads.point import DPTPointHead
from unisplat.models.heads.view_flow import ViewFlowTokens

__all__ = [
    "CameraHead",
    "initial_pose_encoding",
    "CoarseGaussianHead",
    "AnchorGaussianHead",
    "ChildGaussianHead",
    "DPTPointHead",
    "ViewFlowTokens",
]
