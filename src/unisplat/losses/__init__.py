"""UniSplat losses (paper §3.5, DESIGN §5.8): functional cores on plain tensors and the full objective.

The objective is given by class_path (``unisplat.losses.UniSplatObjective``); the cores are plain functions.
"""

from unisplat.losses.geometric import iterative_pose_loss, normalised_confidence, point_loss
from unisplat.losses.importance import geometry_richness, importance_loss, teacher_depth
from unisplat.losses.objective import UniSplatObjective
from unisplat.losses.photometric import PerceptualLoss, lpips_loss, photometric_l1
from unisplat.losses.recalibration import (
    Reprojection,
    recalibration_depth,
    recalibration_geo,
    recalibration_geo_from,
    recalibration_sem,
    recalibration_sem_from,
    reproject,
    view_pairs,
)
from unisplat.losses.reduction import masked_mean
from unisplat.losses.semantic import cosine_distance, semantic_distillation

__all__ = [
    "PerceptualLoss",
    "Reprojection",
    "UniSplatObjective",
    "cosine_distance",
    "geometry_richness",
    "importance_loss",
    "iterative_pose_loss",
    "lpips_loss",
    "masked_mean",
    "normalised_confidence",
    "photometric_l1",
    "point_loss",
    "recalibration_depth",
    "recalibration_geo",
    "recalibration_geo_from",
    "recalibration_sem",
    "recalibration_sem_from",
    "reproject",
    "semantic_distillation",
    "teacher_depth",
    "view_pairs",
]
