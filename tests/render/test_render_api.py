"""render() on the shared types, the registered renderers, and the gsplat backend (parity on GPU)."""

from __future__ import annotations

import pytest
import torch
from render_scenes import NAMES, random_scene

from unisplat.registry import RENDERERS
from unisplat.render import RasterSettings, SplatRenderer, rasterize, render
from unisplat.render.gsplat_backend import gsplat_status
from unisplat.types import Cameras, Gaussians


def _gaussians_and_cameras(b=2, v=3, n=14, width=21, height=17, seed=0):
    scene = random_scene(batch=(b,), cams=v, n=n, width=width, height=height, seed=seed)
    g = torch.Generator().manual_seed(seed)
    features = {
        "rgb": scene["colors"],
        "sem": torch.randn(b, n, 64, generator=g),
        "importance": torch.rand(b, n, 1, generator=g),
    }
    gaussians = Gaussians(scene["means"], scene["quats"], scene["scales"], scene["opacities"], features)
    return gaussians, Cameras(scene["viewmats"], scene["Ks"], (height, width))


def _rasterize_channels_first(gaussians, cameras, colors, **kw):
    h, w = cameras.hw
    out, alpha, _ = rasterize(gaussians.means, gaussians.quats, gaussians.scales, gaussians.opacities, colors,
                              cameras.viewmats, cameras.Ks, w, h, **kw)  # fmt: skip
    return out.permute(0, 1, 4, 2, 3), alpha.permute(0, 1, 4, 2, 3)


def test_render_splits_channels_back_by_name():
    gaussians, cameras = _gaussians_and_cameras()
    result = render(gaussians, cameras, channels=("rgb", "sem", "importance"), mode="RGB+ED")
    assert {k: tuple(v.shape) for k, v in result.features.items()} == {
        "rgb": (2, 3, 3, 17, 21), "sem": (2, 3, 64, 17, 21), "importance": (2, 3, 1, 17, 21),
    }  # fmt: skip
    assert result.depth.shape == (2, 3, 1, 17, 21) and result.alpha.shape == (2, 3, 1, 17, 21)
    for name in ("rgb", "sem", "importance"):
        alone, alpha = _rasterize_channels_first(gaussians, cameras, gaussians.features[name], render_mode="RGB+ED")
        torch.testing.assert_close(result.features[name], alone[:, :, :-1], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(result.depth, alone[:, :, -1:], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(result.alpha, alpha)


@pytest.mark.parametrize(("mode", "has_features", "has_depth"), [("RGB", True, False), ("RGB+D", True, True),
                                                                 ("D", False, True), ("ED", False, True)])  # fmt: skip
def test_render_modes(mode, has_features, has_depth):
    gaussians, cameras = _gaussians_and_cameras(b=1, v=2)
    result = render(gaussians, cameras, channels=("importance",), mode=mode)
    assert (set(result.features) == {"importance"}) is has_features
    assert (result.depth is not None) is has_depth
    if mode == "ED":
        accumulated = render(gaussians, cameras, mode="D")
        covered = result.alpha > 1e-3
        product = (result.depth * result.alpha)[covered]
        torch.testing.assert_close(product, accumulated.depth[covered], rtol=1e-4, atol=1e-6)


def test_render_backgrounds_by_name():
    gaussians, cameras = _gaussians_and_cameras(b=1, v=2)
    sky = torch.tensor([0.1, 0.2, 0.9])
    result = render(gaussians, cameras, channels=("rgb", "importance"), mode="RGB", backgrounds={"rgb": sky})
    plain = render(gaussians, cameras, channels=("rgb", "importance"), mode="RGB")
    torch.testing.assert_close(result.features["rgb"], plain.features["rgb"] + (1 - plain.alpha) * sky[:, None, None])
    torch.testing.assert_close(result.features["importance"], plain.features["importance"])


def test_render_gradients_reach_gaussians_and_cameras():
    gaussians, cameras = _gaussians_and_cameras(b=1, v=2)
    for t in (gaussians.means, gaussians.features["sem"], cameras.viewmats):
        t.requires_grad_()
    result = render(gaussians, cameras, channels=("sem",), mode="RGB+ED")
    (result.features["sem"].square().mean() + result.depth.mean()).backward()
    for t in (gaussians.means, gaussians.features["sem"], cameras.viewmats):
        assert t.grad is not None and t.grad.abs().sum() > 0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(channels=("rgb", "normals")), "no feature"),
        (dict(channels=()), "non-empty"),
        (dict(channels="rgb"), "non-empty sequence"),
        (dict(backgrounds={"depth": torch.zeros(1)}), "not rendered channels"),
        (dict(backgrounds=torch.zeros(2, 3, 4)), "backgrounds must be"),
    ],
)
def test_render_invalid_arguments(kwargs, message):
    gaussians, cameras = _gaussians_and_cameras()
    with pytest.raises(ValueError, match=message):
        render(gaussians, cameras, **kwargs)


def test_render_batch_mismatch():
    gaussians, cameras = _gaussians_and_cameras(b=2)
    with pytest.raises(ValueError, match="does not match cameras batch"):
        render(gaussians, Cameras(cameras.viewmats[:1], cameras.Ks[:1], cameras.hw))


def test_registered_torch_renderer_matches_render():
    gaussians, cameras = _gaussians_and_cameras(b=1, v=2)
    renderer = RENDERERS.build("torch", rasterize_mode="antialiased")
    got = renderer(gaussians, cameras, channels=("rgb",), mode="RGB+D")
    want = render(gaussians, cameras, channels=("rgb",), mode="RGB+D", rasterize_mode="antialiased")
    torch.testing.assert_close(got.features["rgb"], want.features["rgb"])
    with pytest.raises(ValueError, match="rasterize_mode"):
        RENDERERS.build("torch", rasterize_mode="fancy")
    with pytest.raises(ValueError, match="unknown option"):
        render(gaussians, cameras, channels=("rgb",), eps_2d=0.1)


def test_settings_are_one_frozen_value():
    settings = RasterSettings(eps2d=0.1, rasterize_mode="antialiased")
    with pytest.raises(AttributeError):
        settings.eps2d = 0.2  # type: ignore[misc]
    gaussians, cameras = _gaussians_and_cameras(b=1, v=1)
    got = SplatRenderer(settings)(gaussians, cameras, channels=("rgb",), mode="RGB")
    want = render(gaussians, cameras, channels=("rgb",), mode="RGB", eps2d=0.1, rasterize_mode="antialiased")
    torch.testing.assert_close(got.features["rgb"], want.features["rgb"])


@pytest.mark.skipif(gsplat_status() is None, reason="gsplat and CUDA are available")
def test_gsplat_backend_explains_what_is_missing():
    with pytest.raises(RuntimeError, match="gsplat"):
        SplatRenderer(RasterSettings(backend="gsplat"))
    scene = random_scene(n=4)
    with pytest.raises(RuntimeError, match="backend='gsplat'"):
        rasterize(*(scene[k] for k in NAMES), 23, 19, backend="gsplat")


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("mode", ["RGB", "RGB+ED"])
@pytest.mark.parametrize("rasterize_mode", ["classic", "antialiased"])
def test_torch_backend_on_cuda_matches_cpu(mode, rasterize_mode):
    scene = random_scene(batch=(2,), cams=2, n=200, width=67, height=45, seed=3, d=8)
    cpu = rasterize(*(scene[k] for k in NAMES), 67, 45, render_mode=mode, rasterize_mode=rasterize_mode)
    gpu = rasterize(*(scene[k].cuda() for k in NAMES), 67, 45, render_mode=mode, rasterize_mode=rasterize_mode)
    torch.testing.assert_close(gpu[0].cpu(), cpu[0], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(gpu[1].cpu(), cpu[1], rtol=0, atol=1e-5)


@pytest.mark.gpu
@pytest.mark.skipif(gsplat_status() is not None, reason="needs gsplat and CUDA")
@pytest.mark.parametrize("mode", ["RGB", "RGB+ED"])
@pytest.mark.parametrize("rasterize_mode", ["classic", "antialiased"])
def test_gsplat_parity(mode, rasterize_mode):
    """Images and alphas agree (radii differ: gsplat's CUDA kernel uses opacity-aware extents)."""
    scene = {k: v.cuda() for k, v in random_scene(batch=(2,), cams=2, n=300, width=67, height=45, seed=1, d=5).items()}
    bg = torch.rand(2, 2, 5, device="cuda")
    kw = dict(render_mode=mode, rasterize_mode=rasterize_mode, backgrounds=bg)
    ours = rasterize(*(scene[k] for k in NAMES), 67, 45, backend="torch", **kw)
    theirs = rasterize(*(scene[k] for k in NAMES), 67, 45, backend="gsplat", **kw)
    assert theirs[1].max() > 0.5
    torch.testing.assert_close(ours[1], theirs[1], rtol=0, atol=1e-4)
    torch.testing.assert_close(ours[0][..., :5], theirs[0][..., :5], rtol=0, atol=1e-4)
    if mode == "RGB+ED":
        covered = theirs[1][..., 0] > 0.05
        torch.testing.assert_close(ours[0][..., 5][covered], theirs[0][..., 5][covered], rtol=1e-3, atol=1e-3)
