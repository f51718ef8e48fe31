"""Vectorised tile binning: (Gaussian, tile) pairs sorted by tile then depth, and a chunk plan.

A Gaussian touches the tiles its per-axis radius box overlaps (as gsplat's ``isect_tiles``). Because the
box holds every pixel where its alpha can reach 1/255, the tile size changes the work, never the image.
Given conics and opacities, pairs whose Gaussian cannot reach α ≥ 1/255 at any pixel centre of the tile
are dropped too (an exact, conservative ellipse–rectangle test), which again leaves the image unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from jaxtyping import Float, Int
from torch import Tensor

# padded per-tile list lengths are rounded up to this ladder (about ×1.25 apart) so tiles group into chunks
_LADDER_STEP = 1.25


@dataclass
class Binning:
    """Sorted intersections of ``images`` images split into ``tiles_h × tiles_w`` tiles of ``tile_size`` px."""

    flat_ids: Int[Tensor, "m"]  # image·N + gaussian, sorted by (tile, depth)
    tile_offsets: Int[Tensor, "t"]  # start of each tile's run in flat_ids
    tile_counts: Int[Tensor, "t"]
    images: int
    tiles_h: int
    tiles_w: int
    tile_size: int

    @property
    def num_tiles(self) -> int:
        return self.images * self.tiles_h * self.tiles_w


@dataclass
class Chunk:
    """Tiles composited together: ``tiles`` [T] global tile ids, ``k`` the longest list, ``block`` its K step."""

    tiles: Int[Tensor, "t"]
    k: int
    block: int


def _min_sigma_on_rect(mxy: Tensor, conic: Tensor, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
    """min over p in the rectangle [lo, hi] of σ = ½ dᵀ·conic·d, d = μ − p, and a bound on the size of σ's terms.

    σ is convex with its minimum at μ, so over the rectangle it is 0 at μ if μ lies inside, else it lies on
    a side facing μ. Per axis, the candidate is the exact 1-D minimum along the side nearest μ (or along
    the line through μ when μ lies between the sides); each is σ at a point of the rectangle, and one of
    them is the minimum.
    """
    a, b, c = conic.unbind(-1)
    best, scale = None, None
    for axis, q_own, q_other in ((0, a, c), (1, c, a)):
        m_own, m_other = mxy[:, axis], mxy[:, 1 - axis]
        d_own = m_own - torch.minimum(torch.maximum(m_own, lo[:, axis]), hi[:, axis])
        lo_other, hi_other = m_other - hi[:, 1 - axis], m_other - lo[:, 1 - axis]  # range of d along the side
        d_other = torch.minimum(torch.maximum(-b * d_own / q_other, lo_other), hi_other)
        squares = 0.5 * (q_own * d_own * d_own + q_other * d_other * d_other)
        cross = b * d_own * d_other
        sigma, size = squares + cross, squares + cross.abs()
        best = sigma if best is None else torch.minimum(best, sigma)
        scale = size if scale is None else torch.maximum(scale, size)
    return best, scale


def _reaches_alpha_min(mxy, conic, opacity, tile_xy, tile_size: int) -> Tensor:
    """Whether α = o·exp(−σ) can reach 1/255 at a pixel centre of the tile; errs towards True.

    The margin covers the rounding of σ here and in the compositor (relative to the size of σ's terms).
    """
    lo = tile_xy.to(mxy.dtype) * tile_size + 0.5
    sigma, scale = _min_sigma_on_rect(mxy, conic, lo, lo + (tile_size - 1))
    limit = torch.log(opacity * 255.0)  # α ≥ 1/255 ⟺ σ ≤ ln(255·o)
    return sigma <= limit + 1e-3 + 1e-4 * scale


def _opacity_extents(radii: Tensor, conics: Tensor, opacities: Tensor) -> Tensor:
    """Per-axis box radii within which α can reach 1/255: min(radius, sqrt(2 ln(255·o)·Σ_ii)), 0 if never."""
    a, b, c = conics.unbind(-1)
    det = (a * c - b * b).clamp_min(1e-30)
    cov_diag = torch.stack([c / det, a / det], dim=-1)  # Σ2d diagonal from the conic
    reach = 2 * torch.log(opacities * 255.0).clamp_min(0).unsqueeze(-1) * cov_diag
    extent = torch.ceil(torch.sqrt(reach) * (1 + 1e-4) + 1e-3).clamp_max(2.0**30)
    return torch.where(opacities.unsqueeze(-1) * 255.0 >= 1.0, torch.minimum(radii.to(extent.dtype), extent), 0.0)


def _expand_pairs(lo: Tensor, span: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(Gaussian id, tile x, tile y) of every tile in each Gaussian's range lo + [0, span)."""
    per_gauss = span[:, 0] * span[:, 1]
    gid = torch.repeat_interleave(torch.arange(lo.shape[0], device=lo.device), per_gauss)
    start = torch.cumsum(per_gauss, 0) - per_gauss
    local = torch.arange(gid.numel(), device=lo.device) - start.index_select(0, gid)
    nx = span[:, 0].index_select(0, gid)
    lo_g = lo.index_select(0, gid)
    return gid, lo_g[:, 0] + local % nx, lo_g[:, 1] + local // nx


def bin_gaussians(
    means2d: Float[Tensor, "i n 2"],
    radii: Int[Tensor, "i n 2"],
    depths: Float[Tensor, "i n"],
    width: int,
    height: int,
    tile_size: int,
    conics: Float[Tensor, "i n 3"] | None = None,
    opacities: Float[Tensor, "i n"] | None = None,
) -> Binning:
    """All (Gaussian, tile) intersections, sorted by global tile id then depth (front to back).

    With ``conics`` and ``opacities`` (the composited, effective ones), boxes shrink to where α can reach
    1/255 and pairs that cannot reach it anywhere in their tile are left out.
    """
    images, n = depths.shape
    device = depths.device
    tiles_w, tiles_h = -(-width // tile_size), -(-height // tile_size)
    exact = conics is not None and opacities is not None
    with torch.no_grad():
        mxy = means2d.detach().reshape(-1, 2)
        r = radii.reshape(-1, 2).to(mxy.dtype)
        if exact:
            conics, opacities = conics.detach().reshape(-1, 3), opacities.detach().reshape(-1)
            r = _opacity_extents(r, conics, opacities)
        limit = torch.tensor([tiles_w, tiles_h], device=device, dtype=mxy.dtype)
        lo = torch.minimum(torch.floor((mxy - r) / tile_size).clamp_min(0), limit).long()
        hi = torch.minimum(torch.ceil((mxy + r) / tile_size).clamp_min(0), limit).long()
        span = torch.where((r > 0).all(-1, keepdim=True), hi - lo, 0)  # [I·N, 2] tiles along x, y
        gid, tx, ty = _expand_pairs(lo, span)
        if exact:
            keep = _reaches_alpha_min(mxy.index_select(0, gid), conics.index_select(0, gid),
                                      opacities.index_select(0, gid), torch.stack([tx, ty], -1), tile_size)  # fmt: skip
            kept = torch.nonzero(keep).squeeze(1)
            gid, tx, ty = gid.index_select(0, kept), tx.index_select(0, kept), ty.index_select(0, kept)
        tile = (gid // n) * (tiles_h * tiles_w) + ty * tiles_w + tx
        # one key sort: tile major, global depth rank minor (a stable rank, so ties keep Gaussian order)
        rank = torch.empty(images * n, dtype=torch.long, device=device)
        rank[torch.argsort(depths.detach().reshape(-1), stable=True)] = torch.arange(images * n, device=device)
        flat_ids = gid.index_select(0, torch.argsort(tile * (images * n) + rank.index_select(0, gid)))
        counts = torch.bincount(tile, minlength=images * tiles_h * tiles_w)
    return Binning(flat_ids, torch.cumsum(counts, 0) - counts, counts, images, tiles_h, tiles_w, tile_size)


def _ladder(max_count: int) -> list[int]:
    """List lengths 1, 2, … growing about ×1.25 up to ``max_count``: tiles are grouped by the step they fit."""
    steps = [1]
    while steps[-1] < max_count:
        steps.append(max(steps[-1] + 1, int(steps[-1] * _LADDER_STEP + 0.999)))
    return steps


def plan_chunks(binning: Binning, budget: int, max_block: int) -> list[Chunk]:
    """Group non-empty tiles of similar list length so that T·K_block·pixels stays within ``budget``."""
    counts = binning.tile_counts
    tiles = torch.nonzero(counts).squeeze(1)
    if tiles.numel() == 0:
        return []
    c = counts[tiles]
    order = torch.argsort(c, descending=True, stable=True)
    tiles, c = tiles[order], c[order]
    ladder = torch.tensor(_ladder(int(c[0])), device=c.device)
    bucket = torch.searchsorted(ladder, c)  # smallest ladder step ≥ count; non-increasing along tiles
    sizes = torch.unique_consecutive(bucket, return_counts=True)[1].tolist()
    lengths = c.tolist()
    pixels = binning.tile_size**2
    chunks = []
    start = 0
    for size in sizes:
        block = min(lengths[start], max_block)
        per_chunk = max(1, budget // (block * pixels))
        for first in range(start, start + size, per_chunk):
            k = lengths[first]  # tiles are sorted by count, so the first is the longest
            chunks.append(Chunk(tiles[first : min(first + per_chunk, start + size)], k, min(k, max_block)))
        start += size
    return chunks


class TileGrid:
    """Images padded to whole tiles, [I·th, S, tw, S, ...]: tile t is grid[t // tw, :, t % tw]."""

    def __init__(self, binning: Binning, height: int, width: int) -> None:
        self.s, self.tw, self.height, self.width = binning.tile_size, binning.tiles_w, height, width
        self.rows, self.shape = binning.images * binning.tiles_h, (binning.images, height, width)
        self.whole = height == binning.tiles_h * self.s and width == self.tw * self.s

    def new(self, like: Tensor, fill: float, *channels: int) -> Tensor:
        return torch.full((self.rows, self.s, self.tw, self.s, *channels), fill, dtype=like.dtype, device=like.device)

    def from_image(self, x: Tensor) -> Tensor:
        """[I, H, W, ...] → grid (a view when the image is whole tiles, else a zero-padded copy)."""
        if self.whole:
            return x.reshape(self.rows, self.s, self.tw, self.s, *x.shape[3:])
        grid = self.new(x, 0.0, *x.shape[3:])
        self.to_image(grid).copy_(x)
        return grid

    def to_image(self, grid: Tensor) -> Tensor:
        """grid → [I, H, W, ...] view (cropping the padding)."""
        full = grid.view(self.shape[0], -1, self.tw * self.s, *grid.shape[4:])
        return full[:, : self.height, : self.width]

    def take(self, grid: Tensor, tiles: Tensor) -> Tensor:
        """[T, P, ...] pixels of the given tiles."""
        return grid[tiles // self.tw, :, tiles % self.tw].flatten(1, 2)

    def put(self, grid: Tensor, tiles: Tensor, values: Tensor) -> None:
        grid[tiles // self.tw, :, tiles % self.tw] = values.view(values.shape[0], self.s, self.s, *values.shape[2:])
