"""``RasterSettings``: the rasterizer options in one frozen dataclass (defaults and checks live only here)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

RASTERIZE_MODES = ("classic", "antialiased")
BACKENDS = ("torch", "gsplat")
RasterizeMode = Literal["classic", "antialiased"]
Backend = Literal["torch", "gsplat"]


@dataclass(frozen=True)
class RasterSettings:
    """How Gaussians are rasterized (gsplat 1.5.3 semantics); checked on construction.

    Args:
        near_plane: Gaussians with camera z below this are culled.
        far_plane: Gaussians with camera z above this are culled.
        eps2d: screen-space dilation (pixels²) added to the 2-D covariance diagonal.
        rasterize_mode: ``classic``, or ``antialiased`` (opacity × sqrt(det Σ2d / det(Σ2d + eps2d·I))).
        backend: ``torch`` (the pure-torch tile renderer, CPU and CUDA) or ``gsplat`` (CUDA kernels; needs the
            gsplat package and a CUDA device).
        tile_size: tile edge in pixels; None picks the backend's fastest (torch: 8 on CPU, 16 on CUDA; gsplat:
            16). Every pixel a Gaussian can reach with α ≥ 1/255 lies inside its radius box, so the tile size
            changes the work split, never the image.
        check_finite: test every tensor input for NaN/Inf on each call and raise naming it (one device sync
            per call on CUDA; ~0.1% of a tiny-config CPU step). False skips only this test (shapes, dtypes
            and devices are still checked): non-finite Gaussians are then culled by the projection (radius
            0), and non-finite colours reach the image. Training runs have a per-step check anyway:
            ``unisplat fit`` adds ``NonFiniteGuard``, which tests the loss and gradients.
    """

    near_plane: float = 0.01
    far_plane: float = 1e10
    eps2d: float = 0.3
    rasterize_mode: RasterizeMode = "classic"
    backend: Backend = "torch"
    tile_size: int | None = None
    check_finite: bool = True

    def __post_init__(self) -> None:
        if not self.near_plane < self.far_plane:
            raise ValueError(f"rasterize: near_plane ({self.near_plane}) must be < far_plane ({self.far_plane})")
        if self.eps2d < 0:
            raise ValueError(f"rasterize: eps2d must be >= 0, got {self.eps2d}")
        if self.rasterize_mode not in RASTERIZE_MODES:
            raise ValueError(f"rasterize: rasterize_mode must be one of {RASTERIZE_MODES}, got {self.rasterize_mode!r}")
        if self.backend not in BACKENDS:
            raise ValueError(f"rasterize: backend must be one of {BACKENDS}, got {self.backend!r}")
        t = self.tile_size
        if t is not None and (isinstance(t, bool) or not isinstance(t, int) or t <= 0):
            raise ValueError(f"rasterize: tile_size must be a positive int, got {t!r}")
        if not isinstance(self.check_finite, bool):
            raise ValueError(f"rasterize: check_finite must be a bool, got {self.check_finite!r}")


__all__ = ["BACKENDS", "RASTERIZE_MODES", "RasterSettings"]
