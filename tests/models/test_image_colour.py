"""The appearance shortcut and the render background (``UniSplat(rgb_shortcut=..., background=...)``)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from unisplat.geometry.camera import intrinsics_from_fov, unproject_pixels
from unisplat.models.image_colour import context_mean_background, image_shortcut, source_colours
from unisplat.types import Cameras, Gaussians

from tests.models.tiny import tiny_batch, tiny_model


def _cameras(b: int, v: int, hw: tuple[int, int]) -> Cameras:
    viewmats = torch.eye(4).repeat(b, v, 1, 1)
    viewmats[:, 1, :3, 3] = torch.tensor([0.3, -0.1, 0.2])  # view 1 shifted
    fov = torch.full((b, v), 1.0)
    return Cameras(viewmats, intrinsics_from_fov(fov, fov, hw), hw)


def test_source_colours_read_the_pixel_each_centre_was_unprojected_from():
    """Centres unprojected from pixel centres of their own view read exactly those pixels (no interpolation
    error: pixel centres at +0.5, align_corners=False), view-major."""
    b, v, hw = 2, 2, (6, 8)
    torch.manual_seed(0)
    images = torch.rand(b, v, 3, *hw)
    cams = _cameras(b, v, hw)
    rows, cols = torch.tensor([0, 2, 5, 3]), torch.tensor([0, 7, 4, 1])
    px = torch.stack([cols + 0.5, rows + 0.5], dim=-1).float().expand(b, v, 4, 2)
    depth = torch.rand(b, v, 4) + 1.0
    means = unproject_pixels(px, depth, cams.Ks, cams.viewmats).reshape(b, v * 4, 3)
    colours = source_colours(images, means, cams)
    expected = images[:, :, :, rows, cols].permute(0, 1, 3, 2).reshape(b, v * 4, 3)
    torch.testing.assert_close(colours, expected, atol=1e-5, rtol=0)


def test_a_centre_behind_its_camera_takes_the_border_colour_on_its_side():
    """Not the interior pixel a division by a negative z would mirror it onto."""
    hw = (8, 8)
    images = torch.zeros(1, 1, 3, *hw)
    images[..., 1:-1, 1:-1] = 1.0  # white inside a black border, the right column red
    images[..., 0, :, -1] = 1.0
    K = torch.tensor([[8.0, 0, 4], [0, 8.0, 4], [0, 0, 1]])
    cams = Cameras(torch.eye(4)[None, None], K[None, None], hw)
    means = torch.tensor([[[0.1, 0.0, -2.0], [0.1, 0.0, 2.0], [-0.1, 0.0, -2.0]]])  # behind right, front, behind left
    colours = source_colours(images, means, cams)
    torch.testing.assert_close(colours[0], torch.tensor([[1.0, 0, 0], [1.0, 1, 1], [0.0, 0, 0]]))


def test_source_colours_refuse_gaussians_that_do_not_split_over_the_views():
    cams = _cameras(1, 2, (4, 4))
    with pytest.raises(ValueError, match="view-major"):
        source_colours(torch.rand(1, 2, 3, 4, 4), torch.rand(1, 5, 3), cams)


def _gaussians(means: torch.Tensor, rgb: torch.Tensor) -> Gaussians:
    b, n, _ = means.shape
    return Gaussians(means=means, quats=torch.tensor([1.0, 0, 0, 0]).expand(b, n, 4),
                     scales=torch.full((b, n, 3), 0.01), opacities=torch.full((b, n), 0.5),
                     features={"rgb": rgb, "sem": torch.zeros(b, n, 2)})  # fmt: skip


def test_shortcut_is_a_residual_on_the_source_colour_and_never_moves_the_geometry():
    b, v, hw = 1, 2, (8, 8)
    torch.manual_seed(1)
    images = torch.rand(b, v, 3, *hw) * 0.8 + 0.1
    cams = _cameras(b, v, hw)
    means = unproject_pixels(torch.rand(b, v, 5, 2) * 8, torch.full((b, v, 5), 2.0), cams.Ks, cams.viewmats)
    means = means.reshape(b, 10, 3).requires_grad_(True)
    source = source_colours(images, means.detach(), cams)
    neutral = image_shortcut(_gaussians(means, torch.full((b, 10, 3), 0.5)), images, cams)
    torch.testing.assert_close(neutral.features["rgb"], source, atol=1e-5, rtol=0)  # head colour 0.5 keeps c_src
    assert neutral.features["sem"] is not None and neutral.means is means

    head = torch.full((b, 10, 3), 0.7, requires_grad=True)
    out = image_shortcut(_gaussians(means, head), images, cams)
    brighter = out.features["rgb"] > source  # a head colour above 0.5 brightens the source colour
    assert bool(brighter.all())
    out.features["rgb"].sum().backward()
    assert head.grad is not None and bool((head.grad > 0).all())
    assert means.grad is None  # the sample position carries no gradient


def test_context_mean_background_is_the_mean_over_views_and_pixels():
    images = torch.rand(2, 3, 3, 4, 5)
    torch.testing.assert_close(context_mean_background(images), images.permute(0, 2, 1, 3, 4).flatten(2).mean(-1))


def test_model_renders_the_context_mean_behind_the_gaussians_also_at_target_views():
    """With ``background="context_mean"`` a camera that sees no Gaussian renders the scene's mean input colour,
    and the context render is the black-background render plus (1 − α)·background."""
    batch = tiny_batch()
    torch.manual_seed(0)
    model = tiny_model(background="context_mean").eval()
    black = tiny_model(background="black").eval()
    black.load_state_dict(model.state_dict())
    with torch.no_grad():
        out, ref = model(batch.images), black(batch.images)
        bg = batch.images.mean(dim=(1, 3, 4))
        torch.testing.assert_close(out.rgb_background, bg)
        expected = ref.render_rgb + (1 - ref.render_alpha) * bg[:, None, :, None, None]
        torch.testing.assert_close(out.render_rgb, expected, atol=1e-5, rtol=1e-5)
        away = out.cameras_final.viewmats.clone()
        away[..., :3, :3] = away[..., :3, :3] @ torch.diag(torch.tensor([-1.0, 1.0, -1.0]))  # turn 180° about y
        views = model.render_views(out, dataclasses.replace(out.cameras_final, viewmats=away), ("rgb", "depth"))
    assert float(views.alpha.max()) < 1e-6
    torch.testing.assert_close(views.features["rgb"], bg[:, None, :, None, None].expand_as(views.features["rgb"]))


@pytest.mark.parametrize("coarse_to_fine", [True, False])
def test_model_with_the_shortcut_trains_every_part_and_round_trips_its_config(coarse_to_fine):
    batch = tiny_batch()
    model = tiny_model(rgb_shortcut=True, background="context_mean", train_background="random",
                       coarse_to_fine=coarse_to_fine).train()
    out = model(batch.images, mask_seed=0)
    (out.render_rgb - batch.images).abs().mean().backward()
    rgb_heads = [model.gaussian_app] if coarse_to_fine else [model.gaussian_anchor]
    for head in rgb_heads:
        assert all(p.grad is not None for p in head.parameters())
    rebuilt = type(model).from_config(model.config)
    assert rebuilt.rgb_shortcut and rebuilt.background == "context_mean" and rebuilt.train_background == "random"
    with pytest.raises(ValueError, match="background"):
        tiny_model(background="white")


def test_random_training_background_is_drawn_per_scene_in_training_and_context_mean_in_eval():
    batch = tiny_batch()
    model = tiny_model(background="context_mean", train_background="random").train()
    first, again = model(batch.images, mask_seed=3), model(batch.images, mask_seed=3)
    other = model(batch.images, mask_seed=4)
    assert first.rgb_background.shape == (2, 3) and bool(((first.rgb_background >= 0) & (first.rgb_background <= 1)).all())
    torch.testing.assert_close(first.rgb_background, again.rgb_background)  # seeded with the mask seed
    assert not torch.allclose(first.rgb_background, other.rgb_background)
    assert not torch.allclose(first.rgb_background[0], first.rgb_background[1])  # one colour per scene
    with torch.no_grad():
        evaluated = model.eval()(batch.images)
    torch.testing.assert_close(evaluated.rgb_background, context_mean_background(batch.images))


def test_black_training_background_renders_like_the_black_model_and_context_mean_in_eval():
    """``train_background="black"``: training passes equal a black-background model's, eval passes put the context
    mean behind the renders."""
    batch = tiny_batch()
    model = tiny_model(background="context_mean", train_background="black")
    black = tiny_model(background="black")
    black.load_state_dict(model.state_dict())
    model.train(), black.train()
    out, ref = model(batch.images, mask_seed=0), black(batch.images, mask_seed=0)
    assert out.rgb_background is None
    torch.testing.assert_close(out.render_rgb, ref.render_rgb)
    with torch.no_grad():
        assert model.eval()(batch.images).rgb_background is not None
    with pytest.raises(ValueError, match="train_background"):
        tiny_model(train_background="white")
