"""Pose-conditioned recalibration L_recalib (eq. 10–12, DESIGN §5.8), cross-view with an occlusion test.

For an ordered pair of context views (v, u) the point map P^v is projected with camera u to pixels q;
image u and the semantic render of u are sampled there (``grid_sample``, ``align_corners=False``,
x_n = 2u/W − 1) and compared with view v's RGB render (L1) and semantic render (1 − cos). A pair of
pixels counts where q lies inside image u, the point is in front of camera u, and
|z_u − D_u(q)| / D_u(q) < ``depth_tol`` with D_u the (detached) rendered depth of u, so points that u
sees occluded do not count.

``mode="cross"`` uses every ordered pair **including v = u**, so it contains the paper's same-view
eq. 10 and works with a single view; ``mode="same"`` uses v = u only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float, Int
from torch import Tensor

from unisplat.geometry.camera import project
from unisplat.losses.reduction import masked_mean
from unisplat.losses.semantic import cosine_distance

RecalibMode = Literal["cross", "same"]
RECALIB_MODES = ("cross", "same")
MIN_Z = 1e-6  # points closer than this to camera u's plane are "behind" it


@dataclass
class Reprojection:
    """Correspondences of ``p`` ordered view pairs: view ``src[k]``'s pixels seen in view ``dst[k]``."""

    src: Int[Tensor, "p"]
    dst: Int[Tensor, "p"]
    grid: Float[Tensor, "b p h w 2"]  # normalised grid_sample coordinates in view dst
    valid: Bool[Tensor, "b p h w"]
    mode: RecalibMode | None = None  # how the pairs were made (:func:`view_pairs`); None: any src, dst

    def sample(self, maps: Float[Tensor, "b v c h w"]) -> Float[Tensor, "b p c h w"]:
        """Bilinear samples of view dst[k]'s map at the projected pixels of view src[k]."""
        b, p, h, w, _ = self.grid.shape
        dst_maps = maps.index_select(1, self.dst).flatten(0, 1)  # [b·p, c, H, W]; index_select: 4× faster than [:, idx]
        grid = self.grid.flatten(0, 1).to(dst_maps.dtype)
        out = F.grid_sample(dst_maps, grid, mode="bilinear", padding_mode="border", align_corners=False)
        return out.reshape(b, p, -1, h, w)

    def at_source(self, maps: Float[Tensor, "b v c h w"]) -> Float[Tensor, "b p c h w"]:
        """View src[k]'s own map at its own pixels."""
        return maps.index_select(1, self.src)

    def compare(self, source: Float[Tensor, "b v c h w"], target: Float[Tensor, "b v c h w"], fn) -> Tensor:
        """``fn(view src[k]'s source map, view dst[k]'s target map sampled at src[k]'s projected pixels)`` for
        every pair, [b, p, ...]. ``fn`` works per pixel over the channel axis (−3) and broadcasts: the source
        maps are not copied per pair ("same": they are the pairs; "cross": they broadcast over the v
        destinations of each source, pairs being src-major)."""
        sampled = self.sample(target)
        v = source.shape[1]
        if self.mode == "same":
            return fn(source, sampled)
        if self.mode == "cross":
            return fn(source.unsqueeze(2), sampled.unflatten(1, (v, v))).flatten(1, 2)
        return fn(self.at_source(source), sampled)

    @property
    def valid_fraction(self) -> Float[Tensor, ""]:
        return self.valid.float().mean()


def view_pairs(num_views: int, mode: RecalibMode, device: torch.device | None = None) -> tuple[Tensor, Tensor]:
    """(src, dst) view indices: all ordered pairs incl. v = u for ``cross``, v = u only for ``same``."""
    if mode not in RECALIB_MODES:
        raise ValueError(f"recalibration mode must be one of {RECALIB_MODES}, got {mode!r}")
    idx = torch.arange(num_views, device=device)
    if mode == "same":
        return idx, idx
    src, dst = torch.meshgrid(idx, idx, indexing="ij")
    return src.reshape(-1), dst.reshape(-1)


def reproject(
    points: Float[Tensor, "b v h w 3"],
    viewmats: Float[Tensor, "b v 4 4"],
    Ks: Float[Tensor, "b v 3 3"],
    rendered_depth: Float[Tensor, "b v 1 h w"],
    mode: RecalibMode = "cross",
    depth_tol: float = 0.05,
) -> Reprojection:
    """Project every view's point map into the paired views and apply the bounds/front/occlusion tests."""
    b, v, h, w, _ = points.shape
    if viewmats.shape != (b, v, 4, 4) or Ks.shape != (b, v, 3, 3) or rendered_depth.shape != (b, v, 1, h, w):
        raise ValueError(
            f"reproject: for points {tuple(points.shape)} expected viewmats [{b}, {v}, 4, 4], Ks [{b}, {v}, 3, 3] "
            f"and rendered_depth [{b}, {v}, 1, {h}, {w}], got {tuple(viewmats.shape)}, {tuple(Ks.shape)}, "
            f"{tuple(rendered_depth.shape)}"
        )
    src, dst = view_pairs(v, mode, device=points.device)
    uv, z = project(points[:, src].float(), Ks[:, dst].float(), viewmats[:, dst].float())  # [b, p, h, w, 2|·]
    grid = torch.stack([2.0 * uv[..., 0] / w - 1.0, 2.0 * uv[..., 1] / h - 1.0], dim=-1)
    in_bounds = (uv[..., 0] >= 0) & (uv[..., 0] <= w) & (uv[..., 1] >= 0) & (uv[..., 1] <= h)
    reproj = Reprojection(src=src, dst=dst, grid=grid, valid=in_bounds, mode=mode)
    with torch.no_grad():
        depth_u = reproj.sample(rendered_depth.detach().float())[:, :, 0]  # D_u(q), [b, p, h, w]
        z_d = z.detach()
        visible = (z_d > MIN_Z) & (depth_u > 0) & ((z_d - depth_u).abs() < depth_tol * depth_u)
    reproj.valid = in_bounds & visible & torch.isfinite(grid).all(dim=-1)
    return reproj


def recalibration_geo_from(
    reproj: Reprojection, rendered_rgb: Float[Tensor, "b v 3 h w"], images: Float[Tensor, "b v 3 h w"]
) -> Float[Tensor, ""]:
    """Eq. 10 over pairs: mean |I_rend^v − I^u(q)| over valid pixels (channel-mean L1)."""
    error = reproj.compare(rendered_rgb.float(), images.float(), lambda own, seen: (own - seen).abs().mean(dim=-3))
    return masked_mean(error, reproj.valid)


def recalibration_sem_from(reproj: Reprojection, rendered_sem: Float[Tensor, "b v c h w"]) -> Float[Tensor, ""]:
    """Eq. 11 over pairs: mean 1 − cos(F_rend^v, F_rend^u(q)) over valid pixels."""
    sem = rendered_sem.float()
    return masked_mean(reproj.compare(sem, sem, cosine_distance), reproj.valid)


def recalibration_geo(
    points: Float[Tensor, "b v h w 3"],
    viewmats: Float[Tensor, "b v 4 4"],
    Ks: Float[Tensor, "b v 3 3"],
    rendered_rgb: Float[Tensor, "b v 3 h w"],
    images: Float[Tensor, "b v 3 h w"],
    rendered_depth: Float[Tensor, "b v 1 h w"],
    mode: RecalibMode = "cross",
    depth_tol: float = 0.05,
) -> tuple[Float[Tensor, ""], Float[Tensor, ""]]:
    """Geometric recalibration L_recalib_geo (eq. 10) and the fraction of valid pixel pairs."""
    reproj = reproject(points, viewmats, Ks, rendered_depth, mode, depth_tol)
    return recalibration_geo_from(reproj, rendered_rgb, images), reproj.valid_fraction


def recalibration_sem(
    points: Float[Tensor, "b v h w 3"],
    viewmats: Float[Tensor, "b v 4 4"],
    Ks: Float[Tensor, "b v 3 3"],
    rendered_sem: Float[Tensor, "b v c h w"],
    rendered_depth: Float[Tensor, "b v 1 h w"],
    mode: RecalibMode = "cross",
    depth_tol: float = 0.05,
) -> tuple[Float[Tensor, ""], Float[Tensor, ""]]:
    """Semantic recalibration L_recalib_sem (eq. 11) and the fraction of valid pixel pairs."""
    reproj = reproject(points, viewmats, Ks, rendered_depth, mode, depth_tol)
    return recalibration_sem_from(reproj, rendered_sem), reproj.valid_fraction


def recalibration_depth(
    points: Float[Tensor, "b v h w 3"],
    viewmats: Float[Tensor, "b v 4 4"],
    Ks: Float[Tensor, "b v 3 3"],
    rendered_depth: Float[Tensor, "b v 1 h w"],
) -> Float[Tensor, ""]:
    """Optional point-map/Gaussian depth agreement: mean |z_v(P^v) − D_v| / D_v where D_v > 0, z > 0.

    This is the term the paper's config weighs with λ_recalib_geom (0.001); it is off by default.
    """
    b, v, h, w, _ = points.shape
    _, z = project(points.float(), Ks.float(), viewmats.float())  # camera-v depth of P^v, [b, v, h, w]
    depth = rendered_depth[:, :, 0].float()
    valid = (depth > 0) & (z.detach() > MIN_Z)
    return masked_mean((z - depth).abs() / depth.clamp_min(MIN_Z), valid)
