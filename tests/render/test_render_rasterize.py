"""rasterize (torch backend) against the brute-force reference: forward, VJPs, gradcheck, batching, modes."""

from __future__ import annotations

import math

import pytest
import torch
from render_reference import reference_render
from render_scenes import NAMES, random_scene

from unisplat.render import rasterize
from unisplat.render.composite import ChunkSettings

DIFFERENTIABLE = NAMES[:6]  # means, quats, scales, opacities, colors, viewmats


def _run(scene, width, height, **kw):
    return rasterize(*(scene[k] for k in NAMES), width, height, **kw)


def _reference(scene, width, height, backgrounds=None, render_mode="RGB", rasterize_mode="classic", tile_size=None):
    """Reference images [..., C, H, W, X] and alphas, looping over batch elements and cameras (no tiles)."""
    batch, cams = scene["means"].shape[:-2], scene["viewmats"].shape[-3]
    outs, alphas = [], []
    for b in range(math.prod(batch)):
        pick = {k: v.reshape(-1, *v.shape[len(batch) :])[b] for k, v in scene.items()}
        for c in range(cams):
            colors = pick["colors"][c] if pick["colors"].dim() == 3 else pick["colors"]
            bg = None if backgrounds is None else backgrounds.reshape(-1, cams, backgrounds.shape[-1])[b, c]
            out, alpha = reference_render(
                pick["means"], pick["quats"], pick["scales"], pick["opacities"], colors, pick["viewmats"][c],
                pick["Ks"][c], width, height, background=bg, antialiased=rasterize_mode == "antialiased",
                mode=render_mode,
            )  # fmt: skip
            outs.append(out)
            alphas.append(alpha)
    shape = (*batch, cams, height, width)
    return torch.stack(outs).reshape(*shape, -1), torch.stack(alphas).reshape(*shape, 1)


def _assert_vjp_matches(scene, width, height, seed=0, rtol=1e-4, **kw):
    """Random-cotangent VJPs of every differentiable input (and the backgrounds) agree with the reference."""
    scene = {k: v.clone().requires_grad_(k in DIFFERENTIABLE) for k, v in scene.items()}
    if kw.get("backgrounds") is not None:
        kw["backgrounds"] = kw["backgrounds"].clone().requires_grad_()
    out, alpha, _ = _run(scene, width, height, **kw)
    ref_out, ref_alpha = _reference(scene, width, height, **kw)
    g = torch.Generator().manual_seed(seed)
    cot_out = torch.randn(out.shape, generator=g, dtype=out.dtype)
    cot_alpha = torch.randn(alpha.shape, generator=g, dtype=out.dtype)
    names = [k for k in DIFFERENTIABLE if k != "colors" or kw.get("render_mode", "RGB").startswith("RGB")]
    inputs = [scene[k] for k in names]
    if kw.get("backgrounds") is not None:
        names, inputs = [*names, "backgrounds"], [*inputs, kw["backgrounds"]]
    grads = torch.autograd.grad((out * cot_out).sum() + (alpha * cot_alpha).sum(), inputs)
    ref_grads = torch.autograd.grad((ref_out * cot_out).sum() + (ref_alpha * cot_alpha).sum(), inputs)
    for name, got, want in zip(names, grads, ref_grads):
        assert want.abs().max() > 0, f"reference gradient of {name} is zero: the scene tests nothing"
        err = (got - want).abs().max() / want.abs().max()
        assert err < rtol, f"VJP of {name}: relative error {err:.2e}"


@pytest.mark.parametrize("mode", ["RGB", "D", "ED", "RGB+D", "RGB+ED"])
@pytest.mark.parametrize("rasterize_mode", ["classic", "antialiased"])
def test_forward_matches_reference(mode, rasterize_mode):
    scene = random_scene(cams=2, n=16, width=23, height=19)
    out, alpha, meta = _run(scene, 23, 19, render_mode=mode, rasterize_mode=rasterize_mode)
    ref_out, ref_alpha = _reference(scene, 23, 19, render_mode=mode, rasterize_mode=rasterize_mode)
    assert ref_alpha.max() > 0.5 and (ref_alpha == 0).any()  # the scene has covered and empty pixels
    torch.testing.assert_close(alpha, ref_alpha, rtol=0, atol=1e-5)
    if mode.endswith("ED"):  # ED divides by 1 − T: float32 rounding of T is amplified where alpha is small
        torch.testing.assert_close(out[..., :-1], ref_out[..., :-1], rtol=0, atol=1e-5)
        torch.testing.assert_close(out[..., -1], ref_out[..., -1], rtol=1e-4, atol=1e-5)
    else:
        torch.testing.assert_close(out, ref_out, rtol=0, atol=1e-5)
    assert out.shape == (2, 19, 23, {"RGB": 3, "D": 1, "ED": 1, "RGB+D": 4, "RGB+ED": 4}[mode])
    for key in ("radii", "means2d", "depths", "conics"):
        assert meta[key].shape[:2] == (2, 16)


@pytest.mark.parametrize(("batch", "cams"), [((), 1), ((), 3), ((2,), 2), ((1, 2), 2)])
def test_batch_dims_and_cameras(batch, cams):
    scene = random_scene(batch=batch, cams=cams, n=12, width=17, height=21, seed=3)
    bg = torch.rand(*batch, cams, 3, generator=torch.Generator().manual_seed(1))
    out, alpha, meta = _run(scene, 17, 21, backgrounds=bg, render_mode="RGB+D")
    ref_out, ref_alpha = _reference(scene, 17, 21, backgrounds=bg, render_mode="RGB+D")
    assert out.shape == (*batch, cams, 21, 17, 4) and alpha.shape == (*batch, cams, 21, 17, 1)
    assert meta["radii"].shape == (*batch, cams, 12, 2)
    torch.testing.assert_close(out, ref_out, rtol=0, atol=1e-5)
    torch.testing.assert_close(alpha, ref_alpha, rtol=0, atol=1e-5)


def test_backgrounds_fill_uncovered_pixels():
    scene = random_scene(cams=2, n=10, seed=5)
    bg = torch.tensor([[0.2, 0.5, 0.9], [1.0, 0.0, 0.3]])
    out, alpha, _ = _run(scene, 23, 19, backgrounds=bg, render_mode="RGB+ED")
    plain, _, _ = _run(scene, 23, 19, render_mode="RGB+ED")
    torch.testing.assert_close(out[..., :3], plain[..., :3] + (1 - alpha) * bg[:, None, None], rtol=0, atol=1e-6)
    torch.testing.assert_close(out[..., 3], plain[..., 3])  # depth channels get a zero background
    empty = alpha[..., 0] == 0
    assert empty.any()
    torch.testing.assert_close(out[..., :3][empty], bg[:, None, None].expand(2, 19, 23, 3)[empty])


def test_per_camera_colors():
    scene = random_scene(cams=2, n=12, seed=7)
    scene["colors"] = torch.rand(2, 12, 5, generator=torch.Generator().manual_seed(0))
    out, alpha, _ = _run(scene, 23, 19)
    ref_out, _ = _reference(scene, 23, 19)
    torch.testing.assert_close(out, ref_out, rtol=0, atol=1e-5)


@pytest.mark.parametrize(
    ("mode", "rasterize_mode", "seed"), [("RGB", "classic", 0), ("RGB+D", "antialiased", 1), ("D", "classic", 2)]
)
def test_vjp_matches_reference(mode, rasterize_mode, seed):
    scene = random_scene(cams=2, n=16, width=21, height=17, seed=seed, d=4)
    bg = torch.rand(2, 4, generator=torch.Generator().manual_seed(seed)) if mode != "D" else None
    _assert_vjp_matches(scene, 21, 17, seed=seed, render_mode=mode, rasterize_mode=rasterize_mode, backgrounds=bg)


def test_vjp_expected_depth_float64():
    scene = random_scene(cams=2, n=16, width=19, height=15, seed=4, dtype=torch.float64)
    _assert_vjp_matches(scene, 19, 15, rtol=1e-9, render_mode="RGB+ED")


def test_vjp_with_clamped_alpha_and_early_stop(monkeypatch):
    """Stacked opaque Gaussians (α clamped at 0.999, transmittance stops) in K-blocks of 2, one tile a chunk."""
    monkeypatch.setattr(ChunkSettings, "for_device", staticmethod(lambda device: ChunkSettings(64, 2)))
    scene = random_scene(cams=1, n=16, width=15, height=13, seed=2, max_opacity=1.0)
    scene["means"] = scene["means"] * 0.3
    scene["opacities"] = torch.where(torch.arange(16) % 3 == 0, 1.0, scene["opacities"].clamp_min(0.6))
    scene["scales"] = scene["scales"] * 2.0
    _, alpha, _ = _run(scene, 15, 13)
    p = {k: v[0] if k in ("viewmats", "Ks") else v for k, v in scene.items()}
    _, ref_alpha, stops = reference_render(*(p[k] for k in NAMES), 15, 13, with_stops=True)
    assert 5 < stops.sum() < stops.numel() - 5, "the stop should split the pixels"
    torch.testing.assert_close(alpha[0], ref_alpha, rtol=0, atol=1e-5)
    _assert_vjp_matches(scene, 15, 13, seed=3, tile_size=4)
    _assert_vjp_matches(scene, 15, 13, seed=4, tile_size=16, render_mode="RGB+D")


def test_backward_is_the_same_with_or_without_the_forwards_alphas(monkeypatch):
    """ChunkSettings.keep: the backward reuses the forward's α and transmittance of the blocks that fit (all,
    some or none here, K-blocks of 2 with clamps and stops) and recomputes the rest: identical gradients, also
    on a second backward of the same graph."""
    scene = random_scene(cams=2, n=16, width=15, height=13, seed=2, max_opacity=1.0)
    scene["means"] = scene["means"] * 0.3
    scene["opacities"] = torch.where(torch.arange(16) % 3 == 0, 1.0, scene["opacities"].clamp_min(0.6))
    weights = torch.randn(2, 13, 15, 5, generator=torch.Generator().manual_seed(0))
    grads = []
    for keep in (0, 2000, 1 << 30):
        monkeypatch.setattr(ChunkSettings, "for_device", staticmethod(lambda device, keep=keep: ChunkSettings(64, 2, keep)))
        inputs = {k: scene[k].clone().requires_grad_() for k in DIFFERENTIABLE}
        out, alpha, _ = rasterize(*(inputs.get(k, scene[k]) for k in NAMES), 15, 13, render_mode="RGB+D", tile_size=4)
        loss = (out * weights[..., :4]).sum() + (alpha[..., 0] * weights[..., 4]).sum()
        first = torch.autograd.grad(loss, list(inputs.values()), retain_graph=True)
        second = torch.autograd.grad(loss, list(inputs.values()))
        for a, b in zip(first, second):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
        grads.append(first)
    for other in grads[1:]:
        for a, b in zip(other, grads[0]):
            torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.parametrize("keep", [0, 1 << 30])
def test_colour_only_backward_matches_the_full_backward(monkeypatch, keep):
    """Only the colours need a gradient (the importance render J): the backward skips the geometry terms and
    gives the same colour gradient as when everything needs one."""
    monkeypatch.setattr(ChunkSettings, "for_device", staticmethod(lambda device: ChunkSettings(64, 2, keep)))
    scene = random_scene(cams=2, n=16, width=15, height=13, seed=5, max_opacity=1.0, d=4)
    weights = torch.randn(2, 13, 15, 4, generator=torch.Generator().manual_seed(1))
    grads = []
    for geometry in (True, False):
        inputs = {k: scene[k].clone().requires_grad_(geometry or k == "colors") for k in NAMES}
        out, alpha, _ = rasterize(*(inputs[k] for k in NAMES), 15, 13, tile_size=4)
        ((out * weights).sum() + alpha.sum()).backward()
        grads.append(inputs["colors"].grad)
        assert geometry or inputs["means"].grad is None
    torch.testing.assert_close(grads[1], grads[0], rtol=0, atol=0)


def test_tile_size_does_not_change_the_image():
    scene = random_scene(cams=2, n=16, width=37, height=29, seed=8)
    renders = [_run(scene, 37, 29, render_mode="RGB+D", tile_size=s)[0] for s in (2, 8, 16, 32)]
    for other in renders[1:]:
        torch.testing.assert_close(other, renders[0], rtol=0, atol=1e-6)


@pytest.mark.parametrize("fast_mode", [True, False])
def test_gradcheck_three_gaussians(fast_mode):
    scene = random_scene(cams=2, n=3, width=9, height=7, seed=11, dtype=torch.float64, max_opacity=0.9)
    scene["scales"] = scene["scales"] * 3
    inputs = tuple(scene[k].clone().requires_grad_() for k in DIFFERENTIABLE)

    def fn(*args):
        out, alpha, _ = rasterize(*args, scene["Ks"], 9, 7, render_mode="RGB+D")
        return out, alpha

    assert fn(*inputs)[1].max() > 0.3
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5, fast_mode=fast_mode)


def test_autocast_runs_in_float32():
    scene = random_scene(cams=1, n=8, seed=9)
    plain, _, _ = _run(scene, 23, 19)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out, alpha, _ = _run(scene, 23, 19)
    assert out.dtype == torch.float32 and alpha.dtype == torch.float32
    torch.testing.assert_close(out, plain)
    half = _run({k: v.bfloat16() for k, v in scene.items()}, 23, 19)[0]
    assert half.dtype == torch.float32


def test_means2d_gradient_is_exposed_in_meta():
    scene = random_scene(cams=1, n=8, seed=1)
    scene["means"].requires_grad_()
    out, _, meta = _run(scene, 23, 19)
    meta["means2d"].retain_grad()
    out.sum().backward()
    visible = (meta["radii"] > 0).all(-1)
    assert meta["means2d"].grad[visible].abs().sum() > 0
