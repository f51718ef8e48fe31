"""Gaussian heads: shapes, gradients, inheritance, bounds, and centres unprojected from their grid cells."""

from __future__ import annotations

import math

import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix, quaternion_to_rotation_matrix

from unisplat.geometry.camera import intrinsics_from_fov, scale_intrinsics, transform_points, unproject
from unisplat.models.heads.gaussians import AnchorGaussianHead, ChildGaussianHead, CoarseGaussianHead
from unisplat.registry import HEADS
from unisplat.render import render
from unisplat.types import Cameras, Gaussians

B, V, GH, GW, C, HW = 2, 2, 4, 6, 32, (32, 48)


def cameras(requires_grad: bool = False, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Random world-to-camera poses and pinhole intrinsics for B×V views."""
    g = torch.Generator().manual_seed(seed)
    R = axis_angle_to_rotation_matrix(0.4 * torch.randn(B * V, 3, generator=g)).reshape(B, V, 3, 3)
    viewmats = torch.eye(4).repeat(B, V, 1, 1)
    viewmats[..., :3, :3] = R
    viewmats[..., :3, 3] = torch.randn(B, V, 3, generator=g)
    Ks = intrinsics_from_fov(torch.full((B, V), 0.9), torch.full((B, V), 1.2), HW)
    return viewmats.requires_grad_(requires_grad), Ks.requires_grad_(requires_grad)


def tokens(seed: int = 1) -> torch.Tensor:
    return torch.randn(B, V, GH * GW, C, generator=torch.Generator().manual_seed(seed))


def chain(ks: int = 3, ka: int = 2) -> tuple[list[torch.nn.Module], list[tuple[Gaussians, torch.Tensor]], tuple]:
    """G_geo → anchors → K_s semantic children → K_a appearance children."""
    torch.manual_seed(0)
    heads = [CoarseGaussianHead(C, (GH, GW)), AnchorGaussianHead(C, sem_dim=16)]
    heads += [ChildGaussianHead(C, 16, ks), ChildGaussianHead(C, 16, ka)]
    cams = cameras(requires_grad=True)
    geo = heads[0](tokens(1), *cams, HW)
    anchor = heads[1](tokens(2), geo[0])
    sem = heads[2](*anchor)
    app = heads[3](*sem)
    return heads, [geo, anchor, sem, app], cams


def camera_depth(g: Gaussians, viewmats: torch.Tensor) -> torch.Tensor:
    """Camera-z of each view's Gaussians in its own camera, [b, v, n_g]."""
    return transform_points(viewmats, g.means.reshape(B, V, -1, 3))[..., 2]


def gaussian_tensors(g: Gaussians) -> list[torch.Tensor]:
    return [g.means, g.quats, g.scales, g.opacities, *g.features.values()]


def test_registered():
    assert HEADS.get("gaussian_coarse") is CoarseGaussianHead
    assert HEADS.get("gaussian_anchor") is AnchorGaussianHead
    assert HEADS.get("gaussian_child") is ChildGaussianHead


def test_shapes_features_and_no_nan():
    _, outs, _ = chain(ks=3, ka=2)
    n = V * GH * GW
    for (g, latent), count in zip(outs, [n, n, 3 * n, 6 * n]):
        assert g.means.shape == (B, count, 3) and g.quats.shape == (B, count, 4)
        assert g.scales.shape == (B, count, 3) and g.opacities.shape == (B, count)
        assert g.view_ids.shape == (B, count) and g.source_px.shape == (B, count, 2)
        assert latent.shape == (B, count, C)
        assert all(torch.isfinite(t).all() for t in [*gaussian_tensors(g), latent])
        assert (g.scales > 0).all() and ((g.opacities > 0) & (g.opacities < 1)).all()
        torch.testing.assert_close(g.quats.norm(dim=-1), torch.ones(B, count))
    assert set(outs[0][0].features) == {"importance"} and outs[0][0].features["importance"].shape == (B, n, 1)
    for g, _ in outs[1:]:
        assert set(g.features) == {"rgb", "sem"} and g.features["sem"].shape[-1] == 16
        assert ((g.features["rgb"] >= 0) & (g.features["rgb"] <= 1)).all()


def test_every_parameter_and_the_cameras_get_gradients():
    heads, outs, (viewmats, Ks) = chain()
    loss = sum(t.square().mean() for g, latent in outs for t in [*gaussian_tensors(g), latent])
    loss.backward()
    for head in heads:
        for name, p in head.named_parameters():
            assert p.grad is not None and p.grad.abs().sum() > 0, f"{type(head).__name__}.{name} got no gradient"
    assert viewmats.grad.abs().sum() > 0 and Ks.grad.abs().sum() > 0  # C_coarse trains through the centres


def test_views_are_flattened_view_major_and_children_inherit():
    _, outs, _ = chain(ks=3, ka=2)
    geo = outs[0][0]
    expected = torch.arange(V).repeat_interleave(GH * GW).expand(B, -1)
    assert torch.equal(geo.view_ids, expected)
    assert torch.equal(outs[1][0].view_ids, geo.view_ids) and torch.equal(outs[1][0].source_px, geo.source_px)
    for (parent, _), (child, _), k in [(outs[1], outs[2], 3), (outs[2], outs[3], 2)]:
        assert torch.equal(child.view_ids, parent.view_ids.repeat_interleave(k, dim=1))
        assert torch.equal(child.source_px, parent.source_px.repeat_interleave(k, dim=1))


def test_zero_offset_centre_is_the_unprojected_cell_centre():
    torch.manual_seed(0)
    head = CoarseGaussianHead(C, (GH, GW), init_depth=2.0)
    with torch.no_grad():  # zero pixel offsets only; depths stay predicted
        head.out.linear.weight[:2] = 0
        head.out.linear.bias[:2] = 0
    viewmats, Ks = cameras()
    g, _ = head(tokens(), viewmats, Ks, HW)
    depth = camera_depth(g, viewmats).reshape(B, V, GH, GW)  # the predicted depths
    assert depth.std() > 0
    # The grid's own pixel centres at intrinsics scaled to the grid are exactly the cell centres.
    grid_Ks = scale_intrinsics(Ks, GW / HW[1], GH / HW[0])
    expected = unproject(depth, grid_Ks, viewmats).reshape(B, V * GH * GW, 3)
    torch.testing.assert_close(g.means, expected, atol=1e-5, rtol=1e-5)
    cell_x = (torch.arange(GW) + 0.5) * HW[1] / GW
    cell_y = (torch.arange(GH) + 0.5) * HW[0] / GH
    centres = torch.stack(torch.meshgrid(cell_y, cell_x, indexing="ij")[::-1], dim=-1).reshape(-1, 2)
    torch.testing.assert_close(g.source_px, centres.repeat(V, 1).expand(B, -1, -1))


def test_initial_gaussians_cover_their_cells():
    torch.manual_seed(0)
    head = CoarseGaussianHead(C, (GH, GW), init_depth=3.0, init_scale_ratio=0.5, init_opacity=0.4)
    viewmats, Ks = cameras()
    g, _ = head(tokens(), viewmats, Ks, HW)
    depth = camera_depth(g, viewmats).reshape(B, -1)
    assert (depth / 3.0).log().abs().max() < 0.3  # raw outputs start small (std ~0.1)
    f = Ks[..., 0, 0].mean()
    footprint = depth * (HW[1] / GW) / f  # fx·cell_w = fy·cell_h here
    ratio = g.scales / footprint[..., None]
    assert ((ratio > 0.35) & (ratio < 0.65)).all()
    assert (g.opacities - 0.4).abs().max() < 0.1
    offsets = g.source_px - torch.stack([torch.full((1,), 4.0), torch.full((1,), 4.0)], -1)  # cell 0 centre
    assert offsets[:, 0].abs().max() < 0.3 * HW[1] / GW  # near the cell centre at init


@pytest.mark.parametrize("children", [4, 10])
def test_default_initial_renders_have_high_alpha_at_the_default_depth(children):
    """Every stage of the chain, rendered into the view that produced it, covers most pixels at init."""
    torch.manual_seed(0)
    hw, grid, dim = (48, 48), (6, 6), 32
    viewmats = torch.eye(4).reshape(1, 1, 4, 4)
    Ks = intrinsics_from_fov(torch.tensor([[1.2]]), torch.tensor([[1.2]]), hw)
    geo = CoarseGaussianHead(dim, grid, init_depth=2.5)(torch.randn(1, 1, 36, dim), viewmats, Ks, hw)
    anchor = AnchorGaussianHead(dim)(torch.randn(1, 1, 36, dim), geo[0])
    sem = ChildGaussianHead(dim, children=children)(*anchor)
    app = ChildGaussianHead(dim, children=children)(*sem)
    for (g, _), channel in zip((geo, anchor, sem, app), ("importance", "rgb", "rgb", "rgb")):
        out = render(g, Cameras(viewmats, Ks, hw), channels=(channel,), mode="RGB+ED")
        assert out.alpha.mean() > 0.8 and out.alpha.flatten().quantile(0.05) > 0.5
        assert (out.depth[out.alpha > 0.5] / 2.5).log().abs().max() < 0.3


def local_offsets(child: Gaussians, parent: Gaussians, k: int) -> torch.Tensor:
    """Child offsets along the parent's axes, [b, n, k, 3]."""
    b, n, _ = parent.means.shape
    delta = child.means.reshape(b, n, k, 3) - parent.means[:, :, None]
    R = quaternion_to_rotation_matrix(parent.quats)  # [b, n, 3, 3]
    return torch.einsum("bnji,bnkj->bnki", R, delta)


def within_parent_box(child: Gaussians, parent: Gaussians, k: int) -> bool:
    """Every child lies inside its parent's one-sigma box (per-axis scale), up to float error."""
    rounding = 1e-6 * (1 + parent.means.abs().amax(dim=-1))[:, :, None, None]  # float32 cancellation in μ' − μ
    bound = parent.scales[:, :, None] * (1 + 1e-4) + rounding
    return bool((local_offsets(child, parent, k).abs() <= bound).all())


def test_outputs_stay_bounded_for_large_weights():
    heads, _, _ = chain()
    with torch.no_grad():
        for head in heads:
            head.out.linear.weight.mul_(300.0)
    viewmats, Ks = cameras()
    geo, gl = heads[0](tokens(), viewmats, Ks, HW)
    cell = torch.tensor([HW[1] / GW, HW[0] / GH])
    cell_x = (torch.arange(GW) + 0.5) * cell[0]
    cell_y = (torch.arange(GH) + 0.5) * cell[1]
    centres = torch.stack(torch.meshgrid(cell_y, cell_x, indexing="ij")[::-1], dim=-1).reshape(-1, 2).repeat(V, 1)
    assert ((geo.source_px - centres).abs() <= cell + 1e-4).all()  # at most one cell
    depth = camera_depth(geo, viewmats).reshape(B, -1)
    assert (depth > 2.5 * math.exp(-4.0) * 0.999).all() and (depth < 2.5 * math.exp(4.0) * 1.001).all()
    pixel_angle = max(cell[0] / Ks[..., 0, 0].min(), cell[1] / Ks[..., 1, 1].min())  # one cell, radians-ish
    assert (geo.scales <= 4.0 * depth[..., None] * pixel_angle * 1.001).all()
    anchor, al = heads[1](tokens(2), geo)
    assert within_parent_box(anchor, geo, 1)
    assert (anchor.scales <= 2.0 * geo.scales * 1.001).all()
    sem, _ = heads[2](anchor, al)
    assert within_parent_box(sem, anchor, 3)
    assert (sem.scales.reshape(B, -1, 3, 3) <= 1.5 * anchor.scales[:, :, None] * 1.001).all()


def test_children_start_apart_inside_their_parent():
    torch.manual_seed(0)
    anchor, al = AnchorGaussianHead(C, sem_dim=8)(tokens(2), chain()[1][0][0])
    child_head = ChildGaussianHead(C, sem_dim=8, children=8, init_spread=0.6)
    children, _ = child_head(anchor, al)
    local = local_offsets(children, anchor, 8) / anchor.scales[:, :, None]  # in parent scales
    assert local.abs().max() < 0.75
    pairwise = torch.cdist(local[0, 0], local[0, 0]) + torch.eye(8) * 10
    assert pairwise.min() > 0.05  # no two children coincide at init


@pytest.mark.parametrize(
    "build, call, message",
    [
        (lambda: CoarseGaussianHead(C, (GH, GW)), lambda h: h(torch.zeros(1, 1, 5, C), *cameras(), HW), "n_g"),
        (lambda: CoarseGaussianHead(C, (GH, GW)), lambda h: h(torch.zeros(B, V, GH * GW, 7), *cameras(), HW), "c ="),
        (lambda: AnchorGaussianHead(C), lambda h: h(tokens(), chain()[1][2][0]), "parent has"),
        (lambda: ChildGaussianHead(C, children=2), lambda h: h(chain()[1][1][0], torch.zeros(B, 3, C)), "parent has"),
        (lambda: ChildGaussianHead(C, children=0), None, "children"),
        (lambda: CoarseGaussianHead(C, (GH, GW), init_scale_ratio=5.0), None, "max_ratio"),
    ],
)
def test_bad_input_raises_clearly(build, call, message):
    with pytest.raises(ValueError, match=message):
        head = build()
        call(head)
