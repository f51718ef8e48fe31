"""Registered renderers: ``render`` with fixed options, as the object a model holds (``RENDERERS``)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from torch import Tensor

from unisplat.registry import RENDERERS
from unisplat.render.gsplat_backend import gsplat_status
from unisplat.render.render import render
from unisplat.render.validation import RASTERIZE_MODES
from unisplat.types import Cameras, Gaussians, RenderOutput


class SplatRenderer:
    """Calls ``render`` with this renderer's backend and rasterization options.

    Args:
        near_plane: Gaussians closer than this camera z are culled.
        far_plane: Gaussians farther than this camera z are culled.
        eps2d: screen-space dilation (pixels²) added to every 2-D covariance.
        rasterize_mode: "classic", or "antialiased" (opacity compensation for the dilation).
        tile_size: tile edge in pixels (None: the backend's default); it never changes the image.
    """

    backend = "torch"

    def __init__(self, near_plane: float = 0.01, far_plane: float = 1e10, eps2d: float = 0.3,
                 rasterize_mode: str = "classic", tile_size: int | None = None) -> None:  # fmt: skip
        if rasterize_mode not in RASTERIZE_MODES:
            raise ValueError(
                f"{type(self).__name__}: rasterize_mode must be one of {RASTERIZE_MODES}, got {rasterize_mode!r}"
            )
        self.options = dict(near_plane=near_plane, far_plane=far_plane, eps2d=eps2d,
                            rasterize_mode=rasterize_mode, tile_size=tile_size)  # fmt: skip

    def __call__(
        self,
        gaussians: Gaussians,
        cameras: Cameras,
        channels: Sequence[str] = ("rgb",),
        mode: str = "RGB+ED",
        backgrounds: Tensor | Mapping[str, Tensor] | None = None,
    ) -> RenderOutput:
        return render(gaussians, cameras, channels, mode, backgrounds, backend=self.backend, **self.options)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.options})"


@RENDERERS.register("torch")
class TorchSplatRenderer(SplatRenderer):
    """The pure-torch tile renderer (CPU and CUDA)."""

    backend = "torch"


@RENDERERS.register("gsplat")
class GsplatRenderer(SplatRenderer):
    """gsplat's CUDA kernels; constructing it without gsplat or CUDA raises a RuntimeError saying which."""

    backend = "gsplat"

    def __init__(self, near_plane: float = 0.01, far_plane: float = 1e10, eps2d: float = 0.3,
                 rasterize_mode: str = "classic", tile_size: int | None = None) -> None:  # fmt: skip
        problem = gsplat_status()
        if problem is not None:
            raise RuntimeError(f"GsplatRenderer: {problem}; use the 'torch' renderer instead")
        super().__init__(near_plane, far_plane, eps2d, rasterize_mode, tile_size)
