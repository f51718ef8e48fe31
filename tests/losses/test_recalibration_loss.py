"""Recalibration (eq. 10–12) on ground-truth synthetic clips: ≈ 0 when consistent, grows with pose error."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from unisplat.losses.recalibration import (
    recalibration_depth,
    recalibration_geo,
    recalibration_sem,
    reproject,
    view_pairs,
)

DEGREES = (0.0, 0.5, 1.0, 2.0, 4.0)


def rotate_cameras(viewmats: torch.Tensor, degrees: float, seed: int) -> torch.Tensor:
    """Every camera turned by ``degrees`` about a random axis (seeded), in its own frame."""
    g = torch.Generator().manual_seed(seed)
    axis = F.normalize(torch.randn(*viewmats.shape[:-2], 3, generator=g), dim=-1)
    R = axis_angle_to_rotation_matrix((axis * math.radians(degrees)).reshape(-1, 3)).reshape(*axis.shape, 3)
    delta = torch.eye(4).repeat(*viewmats.shape[:-2], 1, 1)
    delta[..., :3, :3] = R
    return delta @ viewmats


def one_hot_semantics(labels: torch.Tensor) -> torch.Tensor:
    """[b, v, h, w] class ids → [b, v, 9, h, w] one-hot "semantic renders"."""
    return F.one_hot(labels, 9).permute(0, 1, 4, 2, 3).float()


def geo(clip, viewmats=None, mode="cross", depth_tol=0.05):
    vm = clip.viewmats if viewmats is None else viewmats
    return recalibration_geo(clip.points, vm, clip.Ks, clip.images, clip.images, clip.depth, mode, depth_tol)


def test_view_pairs_cross_includes_same_view():
    src, dst = view_pairs(3, "cross")
    assert sorted(zip(src.tolist(), dst.tolist())) == [(v, u) for v in range(3) for u in range(3)]
    src, dst = view_pairs(3, "same")
    assert src.tolist() == dst.tolist() == [0, 1, 2]
    with pytest.raises(ValueError, match="mode"):
        view_pairs(2, "both")


def test_same_view_ground_truth_is_exact(synthetic_clips):
    for clip in synthetic_clips:
        loss, valid = geo(clip, mode="same")
        assert loss.item() < 1e-5 and valid.item() == 1.0  # pixel centres sample exactly (x_n = 2u/W − 1)


def test_cross_view_ground_truth_is_near_zero(synthetic_clips):
    for clip in synthetic_clips:
        loss, valid = geo(clip)
        assert loss.item() < 0.02 and valid.item() > 0.6
        reproj = reproject(clip.points, clip.viewmats, clip.Ks, clip.depth, "cross")
        cross = reproj.valid[:, reproj.src != reproj.dst]
        assert cross.float().mean() > 0.2  # the views really overlap
        error = (reproj.at_source(clip.images) - reproj.sample(clip.images)).abs().mean(dim=2)
        assert error[:, reproj.src != reproj.dst][cross].median() < 0.01  # residual = bilinear texture aliasing


def test_depth_test_excludes_occluded_points(synthetic_clips):
    kept, dropped = [], []
    for clip in synthetic_clips:
        strict = reproject(clip.points, clip.viewmats, clip.Ks, clip.depth, "cross")
        loose = reproject(clip.points, clip.viewmats, clip.Ks, clip.depth, "cross", depth_tol=1e9)
        error = (strict.at_source(clip.images) - strict.sample(clip.images)).abs().mean(dim=2)
        kept.append(error[strict.valid])
        dropped.append(error[loose.valid & ~strict.valid])  # in view and in front, but occluded in u
    kept, dropped = torch.cat(kept), torch.cat(dropped)
    assert dropped.numel() > 0.01 * kept.numel()
    assert dropped.mean() > 3 * kept.mean()


def test_grows_monotonically_with_pose_perturbation(synthetic_clips):
    for mode in ("cross", "same"):
        means = []
        for deg in DEGREES:
            losses = [geo(c, rotate_cameras(c.viewmats, deg, seed=i), mode)[0] for i, c in enumerate(synthetic_clips)]
            means.append(torch.stack(losses).mean())
        assert all(a < b for a, b in zip(means, means[1:])), f"{mode}: {[round(m.item(), 4) for m in means]}"
        assert means[0] < 0.3 * means[2]  # ≈ 0 relative to a 1° error


def test_semantic_term_on_ground_truth(synthetic_clips):
    for clip in synthetic_clips[:4]:
        sem = one_hot_semantics(clip.labels)
        same, _ = recalibration_sem(clip.points, clip.viewmats, clip.Ks, sem, clip.depth, "same")
        cross, _ = recalibration_sem(clip.points, clip.viewmats, clip.Ks, sem, clip.depth, "cross")
        moved = rotate_cameras(clip.viewmats, 4.0, seed=0)
        off, _ = recalibration_sem(clip.points, moved, clip.Ks, sem, clip.depth, "cross")
        assert same.item() < 1e-5 and cross.item() < 0.05 and off > cross


def test_gradients_reach_points_cameras_and_renders_not_depth(synthetic_clips):
    clip = synthetic_clips[0]
    points = clip.points.clone().requires_grad_(True)
    viewmats = rotate_cameras(clip.viewmats, 1.0, seed=0).requires_grad_(True)
    rendered = clip.images.flip(-1).clone().requires_grad_(True)
    sem = one_hot_semantics(clip.labels).requires_grad_(True)
    depth = clip.depth.clone().requires_grad_(True)
    loss_geo, _ = recalibration_geo(points, viewmats, clip.Ks, rendered, clip.images, depth)
    loss_sem, _ = recalibration_sem(points, viewmats, clip.Ks, sem * 0.9 + 0.05, depth)
    (loss_geo + loss_sem).backward()
    for t in (points, viewmats, rendered, sem):
        assert t.grad is not None and t.grad.abs().sum() > 0
    assert depth.grad is None  # D_u only gates the occlusion test


def test_nothing_in_view_gives_zero_attached_loss(synthetic_clips):
    clip = synthetic_clips[0]
    away = clip.viewmats.clone()
    away[..., 2, 3] -= 100.0  # every point now lies behind every camera
    points = clip.points.clone().requires_grad_(True)
    loss, valid = recalibration_geo(points, away, clip.Ks, clip.images, clip.images, clip.depth)
    assert loss.item() == 0.0 and valid.item() == 0.0 and loss.requires_grad


def test_depth_agreement_term(synthetic_clips):
    clip = synthetic_clips[0]
    assert recalibration_depth(clip.points, clip.viewmats, clip.Ks, clip.depth).item() < 1e-5
    off = recalibration_depth(clip.points, clip.viewmats, clip.Ks, clip.depth * 1.25).item()
    assert off == pytest.approx(0.2, abs=1e-4)  # |z − 1.25z| / 1.25z


def test_bad_shapes_raise(synthetic_clips):
    clip = synthetic_clips[0]
    with pytest.raises(ValueError, match="rendered_depth"):
        reproject(clip.points, clip.viewmats, clip.Ks, clip.depth[..., :-1], "cross")


@pytest.mark.parametrize("mode", ["cross", "same"])
def test_compare_without_per_pair_copies_matches_the_gathered_pairs(mode):
    """Reprojection.compare broadcasts the source maps over the pairs ("cross", "same"); it equals comparing
    at_source with sample pair by pair, values and gradients, and so does the generic path (mode None)."""
    from unisplat.losses.recalibration import Reprojection
    from unisplat.losses.semantic import cosine_distance

    g = torch.Generator().manual_seed(0)
    b, v, c, h, w = 2, 3, 5, 6, 7
    src, dst = view_pairs(v, mode)
    grid = torch.rand(b, src.numel(), h, w, 2, generator=g) * 2.2 - 1.1
    valid = torch.ones(b, src.numel(), h, w, dtype=torch.bool)
    maps = torch.randn(b, v, c, h, w, generator=g)
    results = []
    for pair_mode in (mode, None):
        x = maps.clone().requires_grad_()
        reproj = Reprojection(src=src, dst=dst, grid=grid, valid=valid, mode=pair_mode)
        value = reproj.compare(x, x, cosine_distance)
        value.sum().backward()
        results.append((value.detach(), x.grad))
    x = maps.clone().requires_grad_()
    explicit = cosine_distance(x[:, src], Reprojection(src, dst, grid, valid).sample(x))
    explicit.sum().backward()
    for value, grad in results:
        assert value.shape == (b, src.numel(), h, w)
        torch.testing.assert_close(value, explicit.detach())
        torch.testing.assert_close(grad, x.grad)
