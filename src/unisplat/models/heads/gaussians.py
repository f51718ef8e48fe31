"""Gaussian heads (paper §3.2–3.3, eq. 7–8; DESIGN §5.2–5.6): G_geo, anchors, and their children.

* :class:`CoarseGaussianHead` — G_geo(μ, σ, r, s, β) from the encoder's Gaussian tokens and C_coarse.
  Token i owns cell i of a g_h×g_w grid over its view; its centre is the cell centre plus a tanh pixel
  offset (at most one cell), unprojected at depth ``init_depth · exp(log-depth)`` with the view's camera.
* :class:`AnchorGaussianHead` — G_anchor(μ', ε, γ) from the decoder's Gaussian tokens:
  μ' = μ_geo + R(r_geo)(tanh(·) ⊙ s_geo), ε = (log-scale 3, quaternion 4, opacity logit 1, rgb 3), γ ∈ R^64.
* :class:`ChildGaussianHead` — K children per parent (the semantic head with K_s, the appearance head
  with K_a): offset tanh(·) × parent scale, rgb θ, opacity σ, rotation r, scale s, semantics γ.

All heads return :class:`~unisplat.types.Gaussians` flattened view-major (n = v·n_g, then parent-major
for children) plus a per-Gaussian latent ``[b n c]`` that the next head consumes.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor, nn

from unisplat.geometry.camera import unproject_pixels
from unisplat.models.heads.gaussian_params import (
    LatentMLP,
    ParamOutput,
    bounded_log,
    bounded_ratio,
    cell_centres,
    logit,
    offset_in_parent_frame,
    unit_quats,
)
from unisplat.composition import records_init
from unisplat.registry import HEADS
from unisplat.types import Gaussians

INIT_IMPORTANCE = 0.1  # β at init; the geometry-richness target (DESIGN §5.4) is small almost everywhere


def _check_tokens(name: str, tokens: Tensor, dim: int, ndim: int) -> None:
    if tokens.ndim != ndim or tokens.shape[-1] != dim:
        shape = "[b, v, n_g, c]" if ndim == 4 else "[b, n, c]"
        raise ValueError(f"{name}: tokens must be {shape} with c = {dim}, got {tuple(tokens.shape)}")


def _check_parent(name: str, parent: Gaussians, n: int) -> None:
    if parent.means.shape[1] != n:
        raise ValueError(f"{name}: parent has {parent.means.shape[1]} Gaussians, expected {n} (one per token)")
    if parent.view_ids is None or parent.source_px is None:
        raise ValueError(f"{name}: parent Gaussians must carry view_ids and source_px")


@HEADS.register("gaussian_coarse")
@records_init
class CoarseGaussianHead(nn.Module):
    """G_geo from Gaussian tokens tied to a pixel grid, unprojected with C_coarse (DESIGN §5.2–5.3).

    Args:
        dim: token width c.
        grid_hw: the (g_h, g_w) grid; each view has n_g = g_h·g_w Gaussian tokens.
        init_depth: depth of every centre at init (metres; exp(0) × this), e.g. 2.5 for indoor rooms.
        max_log_depth: |log(depth / init_depth)| is soft-clamped below this.
        init_scale_ratio: initial scale as a fraction of the cell footprint depth·cell/f.
        max_scale_ratio: scales stay below this many cell footprints.
        init_opacity: opacity σ at init.
        mlp_ratio: hidden width of the latent MLP relative to ``dim``.
    """

    def __init__(
        self,
        dim: int,
        grid_hw: tuple[int, int],
        init_depth: float = 2.5,
        max_log_depth: float = 4.0,
        init_scale_ratio: float = 0.6,
        max_scale_ratio: float = 4.0,
        init_opacity: float = 0.7,
        mlp_ratio: float = 2.0,
    ) -> None:
        super().__init__()
        if init_depth <= 0 or max_log_depth <= 0:
            raise ValueError(f"CoarseGaussianHead: init_depth ({init_depth}) and max_log_depth must be > 0")
        self.dim = dim
        self.grid_hw = (int(grid_hw[0]), int(grid_hw[1]))
        self.init_depth = float(init_depth)
        self.max_log_depth = float(max_log_depth)
        self.init_scale_ratio = float(init_scale_ratio)
        self.max_scale_ratio = float(max_scale_ratio)
        bounded_ratio(torch.zeros(()), self.init_scale_ratio, self.max_scale_ratio)  # validates the pair
        self.mlp = LatentMLP(dim, mlp_ratio)
        sizes = {"offset": 2, "log_depth": 1, "scale": 3, "quat": 4, "opacity": 1, "importance": 1}
        self.out = ParamOutput(dim, sizes)
        self.out.bias_slice("opacity").fill_(logit(init_opacity))
        self.out.bias_slice("importance").fill_(logit(INIT_IMPORTANCE))

    def forward(
        self,
        tokens: Float[Tensor, "b v n_g c"],
        viewmats: Float[Tensor, "b v 4 4"],
        Ks: Float[Tensor, "b v 3 3"],
        image_hw: tuple[int, int],
    ) -> tuple[Gaussians, Float[Tensor, "b n c"]]:
        """G_geo (features["importance"] = β) and the latent, n = v·n_g flattened view-major."""
        _check_tokens("CoarseGaussianHead", tokens, self.dim, 4)
        b, v, n_g, _ = tokens.shape
        gh, gw = self.grid_hw
        if n_g != gh * gw:
            raise ValueError(f"CoarseGaussianHead: expected n_g = {gh}×{gw} = {gh * gw} tokens per view, got {n_g}")
        if viewmats.shape != (b, v, 4, 4) or Ks.shape != (b, v, 3, 3):
            raise ValueError(
                f"CoarseGaussianHead: viewmats must be [{b}, {v}, 4, 4] and Ks [{b}, {v}, 3, 3], "
                f"got {tuple(viewmats.shape)} and {tuple(Ks.shape)}"
            )
        latent = self.mlp(tokens)
        p = {k: t.float() for k, t in self.out(latent).items()}  # geometry in fp32 under autocast
        h, w = int(image_hw[0]), int(image_hw[1])
        cell = p["offset"].new_tensor([w / gw, h / gh])
        px = cell_centres(self.grid_hw, (h, w), device=tokens.device) + torch.tanh(p["offset"]) * cell
        depth = self.init_depth * torch.exp(bounded_log(p["log_depth"], self.max_log_depth))  # [b, v, n_g, 1]
        Ks, viewmats = Ks.float(), viewmats.float()
        fx, fy = Ks[:, :, None, 0, 0:1], Ks[:, :, None, 1, 1:2]  # [b, v, 1, 1]
        means = unproject_pixels(px, depth[..., 0], Ks, viewmats)  # [b, v, n_g, 3], world frame
        footprint = depth * 0.5 * (cell[0] / fx + cell[1] / fy)  # one cell at this depth, world units
        scales = footprint * bounded_ratio(p["scale"], self.init_scale_ratio, self.max_scale_ratio)
        n = v * n_g
        view_ids = torch.arange(v, device=tokens.device).repeat_interleave(n_g).expand(b, n)
        gaussians = Gaussians(
            means=means.reshape(b, n, 3),
            quats=unit_quats(p["quat"]).reshape(b, n, 4),
            scales=scales.reshape(b, n, 3),
            opacities=torch.sigmoid(p["opacity"]).reshape(b, n),
            features={"importance": torch.sigmoid(p["importance"]).reshape(b, n, 1)},
            view_ids=view_ids,
            source_px=px.expand(b, v, n_g, 2).reshape(b, n, 2),
        )
        return gaussians, latent.reshape(b, n, self.dim)


@HEADS.register("gaussian_anchor")
@records_init
class AnchorGaussianHead(nn.Module):
    """G_anchor(μ', ε, γ) on the decoder's Gaussian tokens, refining each G_geo parent (eq. 7).

    Args:
        dim: token width c.
        sem_dim: size of the semantic feature γ (64 in the paper).
        init_scale_ratio: anchor scale at init as a fraction of its parent's scale.
        max_scale_ratio: anchor scales stay below this multiple of the parent's.
        init_opacity: opacity at init.
        mlp_ratio: hidden width of the latent MLP relative to ``dim``.
    """

    def __init__(
        self,
        dim: int,
        sem_dim: int = 64,
        init_scale_ratio: float = 1.0,
        max_scale_ratio: float = 2.0,
        init_opacity: float = 0.7,
        mlp_ratio: float = 2.0,
    ) -> None:
        super().__init__()
        self.dim, self.sem_dim = dim, sem_dim
        self.init_scale_ratio, self.max_scale_ratio = float(init_scale_ratio), float(max_scale_ratio)
        bounded_ratio(torch.zeros(()), self.init_scale_ratio, self.max_scale_ratio)
        self.mlp = LatentMLP(dim, mlp_ratio)
        # ε = (scale 3, quat 4, opacity 1, rgb 3) = 11, plus the 3-D offset and γ.
        sizes = {"offset": 3, "scale": 3, "quat": 4, "opacity": 1, "rgb": 3, "sem": sem_dim}
        self.out = ParamOutput(dim, sizes)
        self.out.bias_slice("opacity").fill_(logit(init_opacity))

    def forward(
        self, tokens: Float[Tensor, "b v n_g c"], parent: Gaussians
    ) -> tuple[Gaussians, Float[Tensor, "b n c"]]:
        """Anchors (features "rgb", "sem") and their latent, one per parent, same order."""
        _check_tokens("AnchorGaussianHead", tokens, self.dim, 4)
        b, v, n_g, _ = tokens.shape
        _check_parent("AnchorGaussianHead", parent, v * n_g)
        latent = self.mlp(tokens.reshape(b, v * n_g, self.dim))
        p = {k: t.float() for k, t in self.out(latent).items()}
        offset = offset_in_parent_frame(p["offset"][:, :, None], parent.quats, parent.scales)[:, :, 0]
        gaussians = Gaussians(
            means=parent.means + offset,
            quats=unit_quats(p["quat"]),
            scales=parent.scales * bounded_ratio(p["scale"], self.init_scale_ratio, self.max_scale_ratio),
            opacities=torch.sigmoid(p["opacity"][..., 0]),
            features={"rgb": torch.sigmoid(p["rgb"]), "sem": p["sem"]},
            view_ids=parent.view_ids,
            source_px=parent.source_px,
        )
        return gaussians, latent


@HEADS.register("gaussian_child")
@records_init
class ChildGaussianHead(nn.Module):
    """K children per parent Gaussian (eq. 8): the semantic head (K_s) and the appearance head (K_a).

    Child j of parent i is Gaussian i·K + j. At init the children sit at fixed, distinct offsets inside
    the parent (a scrambled Sobol pattern in ±``init_spread`` parent scales) so they do not coincide.

    Args:
        dim: latent width c (the parent head's latent).
        sem_dim: size of the semantic feature γ (the parent's; a composed model supplies its anchor head's).
        children: K, children per parent (K_s for G_sem, K_a for G_app).
        init_scale_ratio: child scale at init as a fraction of its parent's scale.
        max_scale_ratio: child scales stay below this multiple of the parent's.
        init_opacity: opacity at init.
        init_spread: initial offsets lie in ±init_spread parent scales along the parent's axes (< 1).
        mlp_ratio: hidden width of the latent MLP relative to ``dim``.
    """

    def __init__(
        self,
        dim: int,
        sem_dim: int = 64,
        children: int = 10,
        init_scale_ratio: float = 0.7,
        max_scale_ratio: float = 1.5,
        init_opacity: float = 0.4,
        init_spread: float = 0.6,
        mlp_ratio: float = 2.0,
    ) -> None:
        super().__init__()
        if children < 1:
            raise ValueError(f"ChildGaussianHead: children must be >= 1, got {children}")
        if not 0.0 <= init_spread < 1.0:
            raise ValueError(f"ChildGaussianHead: init_spread must be in [0, 1), got {init_spread}")
        self.dim, self.children_per_parent, self.sem_dim = dim, int(children), sem_dim
        self.init_scale_ratio, self.max_scale_ratio = float(init_scale_ratio), float(max_scale_ratio)
        bounded_ratio(torch.zeros(()), self.init_scale_ratio, self.max_scale_ratio)
        self.child_embed = nn.Parameter(torch.randn(self.children_per_parent, dim) * 0.02)
        self.mlp = LatentMLP(dim, mlp_ratio)
        sizes = {"offset": 3, "scale": 3, "quat": 4, "opacity": 1, "rgb": 3, "sem": sem_dim}
        self.out = ParamOutput(dim, sizes)
        self.out.bias_slice("opacity").fill_(logit(init_opacity))
        self.child_bias = nn.Parameter(self._initial_offsets(self.children_per_parent, init_spread, sizes))

    @staticmethod
    def _initial_offsets(k: int, spread: float, sizes: dict[str, int]) -> Tensor:
        """Per-child output bias [k, n_out]: atanh of a Sobol pattern in the offset slice, zero elsewhere."""
        bias = torch.zeros(k, sum(sizes.values()))
        if k > 1 and spread > 0:
            pattern = torch.quasirandom.SobolEngine(3, scramble=True, seed=0).draw(k) * 2 - 1  # [k, 3] in [-1, 1)
            bias[:, :3] = torch.atanh(pattern * spread)
        return bias

    def forward(
        self, parent: Gaussians, parent_latent: Float[Tensor, "b n c"]
    ) -> tuple[Gaussians, Float[Tensor, "b nk c"]]:
        """Children (features "rgb", "sem") and their latent ``[b, n·K, c]``; view_ids/source_px inherited."""
        _check_tokens("ChildGaussianHead", parent_latent, self.dim, 3)
        b, n, _ = parent_latent.shape
        _check_parent("ChildGaussianHead", parent, n)
        k = self.children_per_parent
        latent = self.mlp(parent_latent[:, :, None, :] + self.child_embed)  # [b, n, k, c]
        p = {key: t.float() for key, t in self.out(latent, self.child_bias).items()}
        offset = offset_in_parent_frame(p["offset"], parent.quats, parent.scales)  # [b, n, k, 3]
        scales = parent.scales[:, :, None] * bounded_ratio(p["scale"], self.init_scale_ratio, self.max_scale_ratio)
        gaussians = Gaussians(
            means=(parent.means[:, :, None] + offset).reshape(b, n * k, 3),
            quats=unit_quats(p["quat"]).reshape(b, n * k, 4),
            scales=scales.reshape(b, n * k, 3),
            opacities=torch.sigmoid(p["opacity"]).reshape(b, n * k),
            features={"rgb": torch.sigmoid(p["rgb"]).reshape(b, n * k, 3), "sem": p["sem"].reshape(b, n * k, -1)},
            view_ids=parent.view_ids.repeat_interleave(k, dim=1),
            source_px=parent.source_px.repeat_interleave(k, dim=1),
        )
        return gaussians, latent.reshape(b, n * k, self.dim)
