"""Tile binning and the chunk plan: sorted lists, exact pair culling, bounded chunks."""

from __future__ import annotations

import torch
from render_scenes import random_scene

from unisplat.render.composite import composite
from unisplat.render.projection import project_gaussians
from unisplat.render.tiles import _min_sigma_on_rect, bin_gaussians, plan_chunks


def _projected(n=40, width=45, height=37, seed=0):
    scene = random_scene(cams=2, n=n, width=width, height=height, seed=seed)
    proj = project_gaussians(scene["means"], scene["quats"], scene["scales"], scene["viewmats"], scene["Ks"],
                             width, height, 0.01, 1e10, 0.3)  # fmt: skip
    return proj, scene["opacities"].expand(2, n), scene["colors"].expand(2, n, 3)


def test_min_sigma_on_rectangle_matches_a_dense_search():
    g = torch.Generator().manual_seed(0)
    n = 200
    mxy = torch.randn(n, 2, generator=g, dtype=torch.float64) * 6
    lo = torch.randn(n, 2, generator=g, dtype=torch.float64) * 3
    hi = lo + 1 + 4 * torch.rand(n, 2, generator=g, dtype=torch.float64)
    l = torch.randn(n, 2, 2, generator=g, dtype=torch.float64)
    q = l @ l.transpose(-1, -2) + 0.05 * torch.eye(2, dtype=torch.float64)
    conic = torch.stack([q[:, 0, 0], q[:, 0, 1], q[:, 1, 1]], -1)
    got, _ = _min_sigma_on_rect(mxy, conic, lo, hi)
    t = torch.linspace(0, 1, 301, dtype=torch.float64)
    px = lo[:, None, 0] + t * (hi - lo)[:, None, 0]  # [n, 301]
    py = lo[:, None, 1] + t * (hi - lo)[:, None, 1]
    dx, dy = mxy[:, 0, None, None] - px[:, :, None], mxy[:, 1, None, None] - py[:, None, :]
    a, b, c = conic[:, 0, None, None], conic[:, 1, None, None], conic[:, 2, None, None]
    dense = (0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy).flatten(1).amin(1)
    assert (got <= dense + 1e-9).all()  # never above the true minimum (culling stays conservative)
    torch.testing.assert_close(got, dense, rtol=1e-3, atol=1e-3)


def test_binning_is_sorted_by_tile_then_depth():
    proj, opac, _ = _projected()
    b = bin_gaussians(proj.means2d, proj.radii, proj.depths, 45, 37, 8, proj.conics, opac)
    tiles = torch.repeat_interleave(torch.arange(b.num_tiles), b.tile_counts)
    depth = proj.depths.reshape(-1)[b.flat_ids]
    same_tile = tiles[1:] == tiles[:-1]
    assert (depth[1:][same_tile] >= depth[:-1][same_tile]).all()
    assert ((b.flat_ids // 40) == tiles // (b.tiles_h * b.tiles_w)).all()  # pairs stay in their image


def test_pair_culling_drops_pairs_but_not_pixels():
    proj, opac, colors = _projected(n=60, seed=3)
    args = (proj.means2d, proj.radii, proj.depths, 45, 37, 4)
    boxes = bin_gaussians(*args)
    exact = bin_gaussians(*args, proj.conics, opac)
    assert exact.flat_ids.numel() < 0.9 * boxes.flat_ids.numel()
    inputs = (proj.means2d, proj.conics, opac, colors)
    for got, want in zip(composite(*inputs, exact, 37, 45), composite(*inputs, boxes, 37, 45)):
        torch.testing.assert_close(got, want, rtol=0, atol=1e-6)


def test_chunk_plan_covers_each_tile_once_within_budget():
    proj, opac, _ = _projected(n=300, seed=4)
    b = bin_gaussians(proj.means2d, proj.radii, proj.depths, 45, 37, 8, proj.conics, opac)
    budget, max_block = 4096, 16
    chunks = plan_chunks(b, budget, max_block)
    seen = torch.cat([c.tiles for c in chunks])
    assert torch.equal(seen.sort().values, torch.nonzero(b.tile_counts).squeeze(1))
    for c in chunks:
        assert c.k >= int(b.tile_counts[c.tiles].max()) and c.block == min(c.k, max_block)
        assert c.tiles.numel() == 1 or c.tiles.numel() * c.block * 64 <= budget
    assert max(c.k for c in chunks) > max_block  # some lists are split into several K-blocks
