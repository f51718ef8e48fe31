"""Degenerate scenes give finite outputs and gradients; invalid input raises a clear ValueError."""

from __future__ import annotations

import pytest
import torch
from render_reference import reference_render
from render_scenes import NAMES, random_scene

from unisplat.render import rasterize

DIFFERENTIABLE = NAMES[:6]


def _finite_render_and_grads(scene, width=23, height=19, **kw):
    """Render (RGB+ED + background) and backpropagate random cotangents; everything must be finite."""
    scene = {k: v.clone().requires_grad_(k in DIFFERENTIABLE) for k, v in scene.items()}
    bg = torch.full((*scene["viewmats"].shape[:-2], scene["colors"].shape[-1]), 0.25)
    out, alpha, meta = rasterize(*(scene[k] for k in NAMES), width, height, render_mode="RGB+ED", backgrounds=bg, **kw)
    assert torch.isfinite(out).all() and torch.isfinite(alpha).all()
    assert ((alpha >= 0) & (alpha <= 1)).all()
    g = torch.Generator().manual_seed(0)
    loss = (out * torch.randn(out.shape, generator=g)).sum() + (alpha * torch.randn(alpha.shape, generator=g)).sum()
    grads = torch.autograd.grad(loss, [scene[k] for k in DIFFERENTIABLE])
    for name, grad in zip(DIFFERENTIABLE, grads):
        assert torch.isfinite(grad).all(), f"non-finite gradient for {name}"
    return out, alpha, meta, dict(zip(DIFFERENTIABLE, grads))


def _camera_at_origin(scene):
    scene["viewmats"] = torch.eye(4).expand_as(scene["viewmats"]).clone()
    return scene


def test_behind_camera_and_on_near_plane():
    scene = _camera_at_origin(random_scene(n=6, seed=1))
    scene["means"] = torch.tensor(
        [[0.0, 0.0, -1.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.01], [0.0, 0.0, 0.005], [0.2, 0.1, 1e-12], [0.0, 0.0, 2.0]]
    )
    out, alpha, meta, _ = _finite_render_and_grads(scene)
    radii = meta["radii"][0]
    assert (radii[[0, 1, 3, 4]] == 0).all()  # behind, at z = 0, inside the near plane, at z ≈ 0: culled
    assert (radii[[2, 5]] > 0).all()  # exactly on the near plane and in front: kept
    one_camera = {k: v[0] if k in ("viewmats", "Ks") else v for k, v in scene.items()}
    _, ref_alpha = reference_render(*(one_camera[k] for k in NAMES), 23, 19)
    torch.testing.assert_close(alpha[0], ref_alpha, rtol=0, atol=1e-5)


@pytest.mark.parametrize("scale", [0.0, 1e-8, 1e3, 1e6])
@pytest.mark.parametrize("rasterize_mode", ["classic", "antialiased"])
def test_tiny_and_huge_scales(scale, rasterize_mode):
    scene = random_scene(n=8, seed=2)
    scene["scales"][:4] = scale
    _finite_render_and_grads(scene, rasterize_mode=rasterize_mode)


def test_zero_quaternions_and_zero_opacity():
    scene = random_scene(n=8, seed=3)
    scene["quats"][:4] = 0.0
    scene["opacities"][4:] = 0.0
    out, alpha, _, grads = _finite_render_and_grads(scene)
    assert alpha.max() > 0.1  # the zero-quaternion Gaussians (identity rotation) still render
    assert (grads["opacities"][4:] == 0).all() and (grads["colors"][4:] == 0).all()


def test_empty_scene_renders_background():
    scene = random_scene(batch=(2,), cams=2, n=0, seed=4)
    out, alpha, meta, grads = _finite_render_and_grads(scene)
    assert out.shape == (2, 2, 19, 23, 4) and (alpha == 0).all()
    torch.testing.assert_close(out[..., :3], torch.full_like(out[..., :3], 0.25))
    assert (out[..., 3] == 0).all() and meta["radii"].shape == (2, 2, 0, 2)


def test_everything_culled():
    scene = random_scene(cams=2, n=10, seed=5)
    scene["means"] = scene["means"] - 50.0  # far behind every camera
    out, alpha, meta, grads = _finite_render_and_grads(scene)
    assert (meta["radii"] == 0).all() and (alpha == 0).all()
    assert all((g == 0).all() for g in grads.values())


def test_thousands_on_one_pixel():
    scene = _camera_at_origin(random_scene(n=3000, seed=6))
    jitter = torch.randn(3000, 3, generator=torch.Generator().manual_seed(0))
    scene["means"] = torch.tensor([0.0, 0.0, 3.0]) + 1e-4 * jitter
    scene["scales"] = torch.full((3000, 3), 0.02)
    out, alpha, meta, _ = _finite_render_and_grads(scene, width=33, height=31)
    assert meta["n_intersections"] >= 3000
    assert alpha.max() > 0.999


@pytest.mark.parametrize(("width", "height"), [(1, 1), (5, 3), (17, 33), (40, 9)])
def test_image_sizes_not_multiples_of_tiles(width, height):
    scene = random_scene(cams=1, n=12, width=width, height=height, seed=7)
    out, alpha, _, _ = _finite_render_and_grads(scene, width=width, height=height)
    assert out.shape == (1, height, width, 4)
    p = {k: v[0] if k in ("viewmats", "Ks") else v for k, v in scene.items()}
    _, ref_alpha = reference_render(*(p[k] for k in NAMES), width, height)
    torch.testing.assert_close(alpha[0], ref_alpha, rtol=0, atol=1e-5)


def _call(scene, **kw):
    options = dict(width=23, height=19) | kw
    return rasterize(*(scene[k] for k in NAMES), options.pop("width"), options.pop("height"), **options)


@pytest.mark.parametrize(
    ("name", "value", "message"),
    [
        ("quats", torch.ones(7, 4), "quats must be"),
        ("scales", torch.ones(8, 2), "scales must be"),
        ("opacities", torch.ones(8, 1), "opacities must be"),
        ("colors", torch.ones(9, 3), "colors must be"),
        ("Ks", torch.eye(3).expand(2, 3, 3), "Ks must be"),
        ("viewmats", torch.eye(4)[None, :3], "viewmats must be"),
        ("means", torch.ones(8, 2), "means must be"),
    ],
)
def test_mismatched_shapes_raise(name, value, message):
    scene = random_scene(n=8, seed=0)
    scene[name] = value
    with pytest.raises(ValueError, match=message):
        _call(scene)


@pytest.mark.parametrize("name", ["means", "quats", "scales", "opacities", "colors", "viewmats", "Ks"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_parameters_raise(name, bad):
    scene = random_scene(n=8, seed=0)
    scene[name].view(-1)[1] = bad
    with pytest.raises(ValueError, match=f"{name} contains NaN or Inf"):
        _call(scene)


@pytest.mark.parametrize("name", ["means", "quats", "scales", "opacities", "viewmats", "Ks"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_unchecked_non_finite_gaussians_are_culled(name, bad):
    """check_finite=False skips the NaN/Inf test; a non-finite Gaussian (or camera) then renders nothing
    instead of breaking the binning, and the rest of the image is as without it."""
    scene = random_scene(n=8, seed=0)
    if name in ("viewmats", "Ks"):
        scene[name][0, 0, 0] = bad  # camera 0's R00 / fx
    else:
        scene[name].reshape(8, -1)[1, 0] = bad  # Gaussian 1
    out, alpha, meta = _call(scene, check_finite=False, render_mode="RGB+D")
    assert torch.isfinite(out).all() and torch.isfinite(alpha).all()
    clean = random_scene(n=8, seed=0)
    radii = meta["radii"]
    culled = (radii == 0).all(-1)
    if name in ("viewmats", "Ks"):  # one camera entry: that camera sees nothing
        assert culled[0].all() and alpha[0].max() == 0
        return
    if bad == float("inf") and name == "opacities":  # o = inf composites as o ≥ 0.999 (α clamped)
        return
    clean["opacities"][1] = 0.0
    expected, expected_alpha, _ = _call(clean, render_mode="RGB+D")
    torch.testing.assert_close(out, expected)
    torch.testing.assert_close(alpha, expected_alpha)


def test_unchecked_non_finite_colours_reach_the_image():
    scene = random_scene(n=8, seed=0)
    scene["colors"][:] = float("nan")
    out, _, _ = _call(scene, check_finite=False)
    assert torch.isnan(out).any()
    with pytest.raises(ValueError, match="colors contains NaN or Inf"):
        _call(scene)


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        (dict(render_mode="RGBD"), "render_mode must be one of"),
        (dict(rasterize_mode="aa"), "rasterize_mode must be one of"),
        (dict(backend="cuda"), "backend must be one of"),
        (dict(width=0), "width must be a positive int"),
        (dict(height=2.5), "height must be a positive int"),
        (dict(tile_size=0), "tile_size must be a positive int"),
        (dict(near_plane=2.0, far_plane=1.0), "near_plane"),
        (dict(backgrounds=torch.zeros(1, 4)), "backgrounds must be"),
    ],
)
def test_invalid_options_raise(kw, message):
    with pytest.raises(ValueError, match=message):
        _call(random_scene(n=8, seed=0), **kw)
