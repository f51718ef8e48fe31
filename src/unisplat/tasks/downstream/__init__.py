"""Downstream tasks on a pretrained UniSplat: the shared base, depth fine-tuning, linear probes."""

from unisplat.tasks.downstream.backbone import BackboneFeatures, UniSplatBackbone
from unisplat.tasks.downstream.base import DownstreamTask
from unisplat.tasks.downstream.depth import DepthTask
from unisplat.tasks.downstream.heads import DPTDepthHead, LinearDepthHead, LinearSegmentationHead
from unisplat.tasks.downstream.losses import DepthLoss, SegmentationLoss
from unisplat.tasks.downstream.segmentation import SegmentationTask

__all__ = [
    "BackboneFeatures",
    "DPTDepthHead",
    "DepthLoss",
    "DepthTask",
    "DownstreamTask",
    "LinearDepthHead",
    "LinearSegmentationHead",
    "SegmentationLoss",
    "SegmentationTask",
    "UniSplatBackbone",
]
