"""Downstream tasks on a pretrained UniSplat: the shared base, depth fine-tuning, linear probes.

The timm comparison backbone (optional ``timm``) is :mod:`unisplat.tasks.downstream.timm_backbone`.
"""

from unisplat.tasks.downstream.backbone import Backbone, BackboneFeatures, UniSplatBackbone
from unisplat.tasks.downstream.base import DownstreamTask
from unisplat.tasks.downstream.depth import DepthTask
from unisplat.tasks.downstream.heads import DownstreamHead, DPTDepthHead, LinearDepthHead, LinearSegmentationHead
from unisplat.tasks.downstream.losses import DepthLoss, DownstreamLoss, SegmentationLoss
from unisplat.tasks.downstream.segmentation import SegmentationTask

__all__ = [
    "Backbone",
    "BackboneFeatures",
    "DPTDepthHead",
    "DepthLoss",
    "DepthTask",
    "DownstreamHead",
    "DownstreamLoss",
    "DownstreamTask",
    "LinearDepthHead",
    "LinearSegmentationHead",
    "SegmentationLoss",
    "SegmentationTask",
    "UniSplatBackbone",
]
