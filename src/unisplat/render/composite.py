"""Front-to-back alpha compositing of binned 2-D Gaussians, chunk by chunk, with a recomputing backward.

Per pixel (centre p) and Gaussian i in depth order (gsplat 1.5.3): σ = ½ dᵀ·conic·d with d = μ2d − p,
α = min(0.999, o·exp(−σ)), skipped when σ < 0 or α < 1/255; T₀ = 1, w_i = α_i·T_i, T_{i+1} = T_i(1 − α_i);
the pixel stops before the first Gaussian whose T_{i+1} would be ≤ 1e-4 (that one excluded). Outputs are
Σ w_i c_i and T_final. Work is done on padded per-tile lists ([T tiles, P pixels, K Gaussians], see
``blocks``) in chunks of bounded size; N-d colours go through one batched matmul. The backward reuses the
forward's α and transmittance of each block while they fit ``ChunkSettings.keep`` and recomputes the rest,
so its memory stays bounded: beyond that only the per-pixel transmittance at each K-block start is kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor
from torch.autograd.function import once_differentiable

from unisplat.render import blocks
from unisplat.render.tiles import Binning, Chunk, TileGrid, plan_chunks


@dataclass(frozen=True)
class ChunkSettings:
    """Work per chunk: ``budget`` elements of [T, P, K_block]; K is split into blocks of ``max_block``.

    ``keep``: elements of the forward's α and transmittance [T, P, K_block (+1)] kept for the backward per
    composite call; blocks beyond it are recomputed in the backward (the same values either way).
    """

    budget: int
    max_block: int
    keep: int = 0

    @staticmethod
    def for_device(device: torch.device) -> "ChunkSettings":
        if device.type == "cuda":
            return ChunkSettings(budget=1 << 24, max_block=1024, keep=1 << 26)
        return ChunkSettings(budget=1 << 20, max_block=1024, keep=1 << 25)


@dataclass
class _Lists:
    """Per-intersection data in (tile, depth) order plus one padding row at the end (o = 0, id 0)."""

    params: Tensor  # [M+1, 6]: (μx, μy, a, b, c, o)
    ids: Tensor  # [M+1] flat Gaussian ids

    @staticmethod
    def build(means2d: Tensor, conics: Tensor, opacities: Tensor, binning: Binning) -> "_Lists":
        packed = torch.cat([means2d, conics, opacities.unsqueeze(-1)], dim=-1)
        params = torch.cat([packed.index_select(0, binning.flat_ids), packed.new_zeros(1, 6)])
        return _Lists(params, torch.cat([binning.flat_ids, binning.flat_ids.new_zeros(1)]))


class _ChunkView:
    """Padded list positions of one chunk and its tiles' origins; yields the blocks' gathered inputs."""

    def __init__(self, chunk: Chunk, binning: Binning, lists: _Lists) -> None:
        self.chunk, self.lists = chunk, lists
        arange = torch.arange(chunk.k, device=chunk.tiles.device)
        valid = arange < binning.tile_counts[chunk.tiles].unsqueeze(1)
        padding = lists.ids.numel() - 1
        self.pos = torch.where(valid, binning.tile_offsets[chunk.tiles].unsqueeze(1) + arange, padding)  # [T, K]
        local = chunk.tiles % (binning.tiles_h * binning.tiles_w)
        xy = torch.stack([local % binning.tiles_w, local // binning.tiles_w], dim=-1) * binning.tile_size
        self.shift = torch.zeros(chunk.tiles.numel(), 1, 6, dtype=lists.params.dtype, device=xy.device)
        self.shift[:, 0, :2] = xy.to(lists.params.dtype)

    def starts(self) -> range:
        return range(0, self.chunk.k, self.chunk.block)

    def block(self, k0: int, colors: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Entries k0 … k0 + block: tile-local params [T, Kb, 6], colours [T, Kb, D], list positions and
        Gaussian ids (both flat [T·Kb])."""
        pos = self.pos[:, k0 : k0 + self.chunk.block]
        flat = pos.reshape(-1)
        ids = self.lists.ids.index_select(0, flat)
        params = self.lists.params.index_select(0, flat).view(*pos.shape, 6).sub_(self.shift)
        return params, colors.index_select(0, ids).view(*pos.shape, -1), flat, ids


class _Kept:
    """What the backward needs of each forward block: the T at its start and, while ``room`` (elements)
    lasts, its α, clamp flag and transmittance buffer (else None: the backward recomputes them)."""

    def __init__(self, room: int) -> None:
        self.room = room

    def block(self, t_start: Tensor, a: Tensor, clamps: bool, buf: Tensor) -> tuple[Tensor, tuple | None]:
        size = a.numel() + buf.numel()
        if size > self.room:
            return t_start, None
        self.room -= size
        return t_start, (a, clamps, buf)


def _forward_chunk(view: _ChunkView, tile_size: int, colors: Tensor, kept: _Kept | None):
    """Composite one chunk: acc [T, P, D], T_final [T, P] and, with ``kept``, what the backward needs of each
    block (its start T, and its α and transmittance while they fit)."""
    tiles, pixels = view.chunk.tiles.numel(), tile_size**2
    acc = colors.new_zeros(tiles, pixels, colors.shape[-1])
    t_run = colors.new_ones(tiles, pixels)  # T so far; 0 once the pixel has stopped
    t_final = colors.new_ones(tiles, pixels)
    starts = []
    for k0 in view.starts():
        params, cols, _, _ = view.block(k0, colors)
        a, clamps = blocks.alpha(params, tile_size)
        buf = blocks.transmittance(a, t_run)
        saved = None if kept is None else kept.block(t_run, a, clamps, buf)
        if kept is not None:
            starts.append(saved)
        weights = a.mul_(buf[..., :-1]) if saved is None or saved[1] is None else a * buf[..., :-1]
        if blocks.stops_in_block(buf):
            weights.mul_(blocks.included(buf))
            # T at the stop = the smallest T above 1e-4 (T only falls)
            t_stop = F.threshold(buf, blocks.T_MIN, float("inf")).amin(dim=-1)
            t_final = torch.where((t_run > 0) & (buf[..., -1] <= blocks.T_MIN), t_stop, t_final)
            t_run = F.threshold(buf[..., -1], blocks.T_MIN, 0.0)
        else:
            t_run = buf[..., -1]
        acc.baddbmm_(weights, cols)
        if k0 + view.chunk.block < view.chunk.k and not bool(t_run.max() > 0):
            break  # every pixel of the chunk has stopped
    return acc, torch.where(t_run > 0, t_run, t_final), starts


def _backward_chunk(view: _ChunkView, tile_size: int, colors: Tensor, g_acc, g_t, t_final, starts, grads, basis):
    """Accumulate one chunk's gradients (blocks last to first) into ``grads`` = (∂L/∂params or None when the
    geometry needs none, ∂L/∂colours); ``basis``: the pixel moments."""
    g_params, g_colors = grads
    geometry = g_params is not None
    r = g_t * t_final if geometry else None
    s_after = torch.zeros_like(t_final) if geometry else None
    for index in reversed(range(len(starts))):
        params, cols, flat, ids = view.block(index * view.chunk.block, colors)
        t_start, saved = starts[index]
        d_params, d_cols, block_total = blocks.block_backward(
            params, cols, g_acc, t_start, r, s_after, tile_size, basis, saved, geometry
        )
        if geometry:
            s_after = s_after + block_total
            g_params.index_add_(0, flat, d_params.flatten(0, 1))  # list positions are unique (padding aside)
        g_colors.index_add_(0, ids, d_cols.flatten(0, 1))


class _Composite(torch.autograd.Function):
    """(means2d, conics, opacities, colours, backgrounds) → (image [I, H, W, D], alpha [I, H, W]).

    image = Σ w_i c_i + T_final·background, alpha = 1 − T_final; with ``expected_depth`` the last channel
    is divided by max(alpha, 1e-10) (gsplat's ED).
    """

    @staticmethod
    def forward(ctx, means2d, conics, opacities, colors, backgrounds, binning, chunks, settings, height, width,
                expected_depth):  # fmt: skip
        keep = any(ctx.needs_input_grad[:5])
        kept = _Kept(settings.keep) if keep else None
        lists = _Lists.build(means2d, conics, opacities, binning)
        grid = TileGrid(binning, height, width)
        acc, t_final = grid.new(colors, 0.0, colors.shape[-1]), grid.new(colors, 1.0)
        all_starts, views = [], []  # per chunk, for the backward (its list positions are built once)
        for chunk in chunks:
            view = _ChunkView(chunk, binning, lists)
            acc_c, t_c, starts = _forward_chunk(view, grid.s, colors, kept)
            grid.put(acc, chunk.tiles, acc_c)
            grid.put(t_final, chunk.tiles, t_c)
            all_starts.append(starts)
            views.append(view)
        image, t_image = grid.to_image(acc), grid.to_image(t_final)
        if not grid.whole:
            image, t_image = image.contiguous(), t_image.contiguous()
        alpha = 1.0 - t_image
        depth_acc = image[..., -1].clone() if expected_depth else None
        if backgrounds is not None:
            image.addcmul_(t_image.unsqueeze(-1), backgrounds[:, None, None, :])
        if expected_depth:
            image[..., -1].div_(alpha.clamp(min=1e-10))
        if keep:
            ctx.save_for_backward(colors, t_final, t_image, backgrounds, depth_acc)
            ctx.binning, ctx.views, ctx.starts, ctx.lists, ctx.grid = binning, views, all_starts, lists, grid
        return image, alpha

    @staticmethod
    @once_differentiable
    def backward(ctx, g_image, g_alpha):
        # the recompute runs in the forward's dtype even when backward() is called inside an autocast region
        with torch.autocast(device_type=g_image.device.type, enabled=False):
            return _Composite._backward(ctx, g_image.to(ctx.saved_tensors[0].dtype), g_alpha.to(ctx.saved_tensors[0].dtype))

    @staticmethod
    def _backward(ctx, g_image, g_alpha):
        colors, t_final, t_image, backgrounds, depth_acc = ctx.saved_tensors
        binning, lists, grid = ctx.binning, ctx.lists, ctx.grid
        g_t = -g_alpha  # [I, H, W] ∂L/∂T_final
        g_bg = None
        if backgrounds is not None:
            g_t = g_t + (g_image * backgrounds[:, None, None, :]).sum(-1)
            g_bg = (g_image * t_image.unsqueeze(-1)).sum((1, 2))
        depth_scale = None
        if depth_acc is not None:  # out = acc / max(1 − T, ε)
            alpha = 1.0 - t_image
            inv = 1.0 / alpha.clamp(min=1e-10)
            g_t = g_t + torch.where(alpha > 1e-10, g_image[..., -1] * depth_acc * inv * inv, 0.0)
            depth_scale = grid.from_image(inv)
        g_grid, g_t_grid = grid.from_image(g_image.contiguous()), grid.from_image(g_t.contiguous())
        geometry = any(ctx.needs_input_grad[:3])  # else only the colours (and backgrounds) need a gradient
        g_params = torch.zeros_like(lists.params) if geometry else None
        g_colors = torch.zeros_like(colors)
        basis = blocks.moment_basis(grid.s, colors.dtype, colors.device)
        for view, starts in zip(ctx.views, ctx.starts):
            tiles = view.chunk.tiles
            g_acc = grid.take(g_grid, tiles)
            if depth_scale is not None:
                g_acc[..., -1] *= grid.take(depth_scale, tiles)
            _backward_chunk(
                view, grid.s, colors, g_acc, grid.take(g_t_grid, tiles), grid.take(t_final, tiles), starts,
                (g_params, g_colors), basis,
            )  # fmt: skip
        if not geometry:
            return None, None, None, g_colors, g_bg, None, None, None, None, None, None
        g_packed = colors.new_zeros(colors.shape[0], 6)
        g_packed.index_add_(0, binning.flat_ids, g_params[:-1])
        g_means2d, g_conics, g_opac = g_packed.split([2, 3, 1], dim=-1)
        return g_means2d, g_conics, g_opac.squeeze(-1), g_colors, g_bg, None, None, None, None, None, None


def composite(
    means2d: Float[Tensor, "i n 2"],
    conics: Float[Tensor, "i n 3"],
    opacities: Float[Tensor, "i n"],
    colors: Float[Tensor, "i n d"],
    binning: Binning,
    height: int,
    width: int,
    backgrounds: Float[Tensor, "i d"] | None = None,
    expected_depth: bool = False,
    settings: ChunkSettings | None = None,
) -> tuple[Float[Tensor, "i h w d"], Float[Tensor, "i h w"]]:
    """Composited images Σ w_i c_i (+ T_final·background) [I, H, W, D] and alphas 1 − T_final [I, H, W].

    With ``expected_depth`` the last channel is divided by the alpha (clamped at 1e-10).
    """
    settings = settings or ChunkSettings.for_device(means2d.device)
    chunks = plan_chunks(binning, settings.budget, settings.max_block)
    return _Composite.apply(
        means2d.reshape(-1, 2), conics.reshape(-1, 3), opacities.reshape(-1), colors.reshape(-1, colors.shape[-1]),
        backgrounds, binning, chunks, settings, height, width, expected_depth,
    )  # fmt: skip
