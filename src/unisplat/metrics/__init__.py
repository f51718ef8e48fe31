"""Evaluation metrics (DESIGN §7): functional cores and torchmetrics stateful classes that sync under DDP."""

from unisplat.metrics.box_iou import box3d_iou
from unisplat.metrics.depth import DepthMetric, depth_metrics
from unisplat.metrics.det3d import Detection3DMetric, average_precision, detection_scores, match_detections
from unisplat.metrics.grounding import GroundingMetric, grounding_hits, is_view_dependent, prompt_groups
from unisplat.metrics.nvs import NVSMetrics, psnr, ssim
from unisplat.metrics.occupancy import OccupancyMetric, occupancy_grid, occupancy_scores, update_occupancy_counts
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
from unisplat.metrics.sync import synced_state

__all__ = [
    "OVSS_CLASSES",
    "DepthMetric",
    "Detection3DMetric",
    "GroundingMetric",
    "NVSMetrics",
    "OccupancyMetric",
    "PoseAUC",
    "SegmentationMetric",
    "average_precision",
    "box3d_iou",
    "build_lpips",
    "depth_metrics",
    "detection_scores",
    "grounding_hits",
    "is_view_dependent",
    "lpips_available",
    "lpips_distance",
    "match_detections",
    "occupancy_grid",
    "occupancy_scores",
    "nvs_overlap_table",
    "ovss_predict",
    "pose_auc",
    "pose_auc_table",
    "pose_errors",
    "prompt_groups",
    "psnr",
    "relative_pose",
    "relative_pose_errors",
    "segmentation_scores",
    "semantic_reconstruction_table",
    "ssim",
    "synced_state",
    "to_jsonable",
    "update_confusion",
    "update_occupancy_counts",
    "vgg_weights_path",
    "write_results",
]
