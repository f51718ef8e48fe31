"""Differentiable Gaussian splatting (DESIGN §6): ``rasterize`` (gsplat layout) and ``render`` (shared types).

Importing this package registers the renderers ``torch`` and ``gsplat`` in ``unisplat.registry.RENDERERS``.
"""

from unisplat.render.rasterize import rasterize
from unisplat.render.render import render
from unisplat.render.renderers import SplatRenderer
from unisplat.render.settings import RasterSettings

__all__ = ["rasterize", "render", "RasterSettings", "SplatRenderer"]
