"""The renderer a model holds: ``render`` with one :class:`RasterSettings` (registered in ``RENDERERS``)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from torch import Tensor

from unisplat.composition import records_init
from unisplat.registry import RENDERERS
from unisplat.render.gsplat_backend import gsplat_status
from unisplat.render.render import render
from unisplat.render.settings import RasterSettings
from unisplat.types import Cameras, Gaussians, RenderOutput


@records_init
class SplatRenderer:
    """Renders Gaussians at cameras with fixed rasterizer settings (the backend is one of them).

    Args:
        settings: the rasterizer options (near/far plane, eps2d, rasterize mode, backend, tile size). With
            ``backend: gsplat`` construction raises a RuntimeError when gsplat or CUDA is missing.
    """

    def __init__(self, settings: RasterSettings = RasterSettings()) -> None:
        if not isinstance(settings, RasterSettings):
            raise TypeError(f"SplatRenderer: settings must be a RasterSettings, got {type(settings).__name__}")
        if settings.backend == "gsplat":
            problem = gsplat_status()
            if problem is not None:
                raise RuntimeError(f"SplatRenderer(backend='gsplat'): {problem}; use backend 'torch' instead")
        self.settings = settings

    def __call__(
        self,
        gaussians: Gaussians,
        cameras: Cameras,
        channels: Sequence[str] = ("rgb",),
        mode: str = "RGB+ED",
        backgrounds: Tensor | Mapping[str, Tensor] | None = None,
    ) -> RenderOutput:
        return render(gaussians, cameras, channels, mode, backgrounds, settings=self.settings)

    def __repr__(self) -> str:
        return f"SplatRenderer({self.settings})"


def _backend_entry(backend: str):
    def factory(**options) -> SplatRenderer:
        return SplatRenderer(RasterSettings(backend=backend, **options))

    factory.__name__ = factory.__qualname__ = f"{backend}_renderer"
    factory.__doc__ = f"A ``SplatRenderer`` on the ``{backend}`` backend; keyword arguments are RasterSettings fields."
    return factory


RENDERERS.register("torch")(_backend_entry("torch"))
RENDERERS.register("gsplat")(_backend_entry("gsplat"))

__all__ = ["SplatRenderer"]
