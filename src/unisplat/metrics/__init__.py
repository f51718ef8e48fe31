"""Evaluation metrics (DESIGN §7): functional cores and torchmetrics stateful classes that sync under DDP."""

from unisplat.metrics.depth import DepthMetric, depth_metrics
from unisplat.metrics.nvs import NVSMetrics, psnr, ssim
from unisplat.metrics.perceptual import build_lpips, lpips_available, lpips_distance, vgg_weights_path
from unisplat.metrics.pose import PoseAUC, pose_auc, pose_errors, relative_pose, relative_pose_errors
from unisplat.metrics.results import (
    nvs_overlap_table,
    pose_auc_table,
    semantic_reconstruction_table,
    to_jsonable,
    write_results,
)
from unisplat.metrics.segmentation import (
    OVSS_CLASSES,
    SegmentationMetric,
    ovss_predict,
    segmentation_scores,
    update_confusion,
)

__all__ = [
    "OVSS_CLASSES",
    "DepthMetric",
    "NVSMetrics",
    "PoseAUC",
    "SegmentationMetric",
    "build_lpips",
    "depth_metrics",
    "lpips_available",
    "lpips_distance",
    "nvs_overlap_table",
    "ovss_predict",
    "pose_auc",
    "pose_auc_table",
    "pose_errors",
    "psnr",
    "relative_pose",
    "relative_pose_errors",
    "segmentation_scores",
    "semantic_reconstruction_table",
    "ssim",
    "to_jsonable",
    "update_confusion",
    "vgg_weights_path",
    "write_results",
]
