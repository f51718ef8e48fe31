"""Every entry of every registry is built, run forward, gives finite output and (with parameters) a gradient
to every parameter — as timm tests its model registry. An entry needing CUDA, an optional package or local
weights is skipped with a reason naming it; a new entry without a case here fails."""

from __future__ import annotations

import importlib
import inspect
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from unisplat.registry import ALL_REGISTRIES, COMPONENT_MODULES
from unisplat.types import Cameras, Gaussians

for _module in COMPONENT_MODULES:
    importlib.import_module(_module)

HW = (32, 32)
B, V = 1, 2


def _cameras() -> Cameras:
    K = torch.tensor([[30.0, 0, 16], [0, 30.0, 16], [0, 0, 1]])
    viewmats = torch.eye(4).repeat(B, V, 1, 1)
    viewmats[:, 1, 0, 3] = -0.2
    return Cameras(viewmats, K.repeat(B, V, 1, 1), HW)


def _gaussians(n: int, sem_dim: int = 8, requires_grad: bool = False) -> Gaussians:
    g = torch.Generator().manual_seed(0)
    means = torch.cat([torch.rand(B, n, 2, generator=g) - 0.5, 2 + torch.rand(B, n, 1, generator=g)], -1)
    out = Gaussians(
        means=means, quats=torch.randn(B, n, 4, generator=g), scales=torch.full((B, n, 3), 0.1),
        opacities=torch.full((B, n), 0.6), features={"rgb": torch.rand(B, n, 3, generator=g), "sem": torch.randn(B, n, sem_dim, generator=g)},
        view_ids=torch.zeros(B, n, dtype=torch.long), source_px=torch.rand(B, n, 2, generator=g) * 32,
    )  # fmt: skip
    if requires_grad:
        for t in (out.means, out.scales, out.features["rgb"]):
            t.requires_grad_(True)
    return out


def _sum(out) -> torch.Tensor:
    """A random projection of every float tensor in a (nested) output to one scalar (a plain sum would be flat
    after a LayerNorm), asserting each tensor is finite."""
    if isinstance(out, torch.Tensor):
        assert torch.isfinite(out).all()
        if not out.is_floating_point():
            return torch.zeros(())
        weights = torch.randn(out.shape, generator=torch.Generator().manual_seed(out.numel())).to(out.device)
        return (out.float() * weights).sum().cpu()
    if isinstance(out, (list, tuple)):
        return sum((_sum(o) for o in out), torch.zeros(()))
    if isinstance(out, Gaussians):
        return _sum([out.means, out.quats, out.scales, out.opacities, *out.features.values()])
    if hasattr(out, "features"):  # RenderOutput
        return _sum([*out.features.values(), out.alpha] + ([out.depth] if out.depth is not None else []))
    if hasattr(out, "registers"):  # EncoderOutput
        return _sum([out.camera, out.registers, out.gaussian, out.patches])
    if hasattr(out, "layers"):  # DecoderOutput
        return _sum([out.camera, out.gaussian, out.patches, *out.layers])
    raise TypeError(type(out))


def _encoder_case(name):
    def run(registry):
        small = {"vit_large": dict(depth=2), "vit_base": dict(depth=2)}.get(name, {})  # widths as registered
        enc = registry.build(name, image_size=HW, gaussian_grid=(2, 2), **small)
        return enc, lambda: enc(torch.rand(B, V, 3, *HW))

    return run


def _head_cases():
    from unisplat.models.decoder import MultiViewDecoder
    from unisplat.models.encoder import MultiViewEncoder

    def camera(registry):
        head = registry.build("camera", dim=32, trunk_depth=1, iterations=2)
        return head, lambda: head(torch.randn(B, V, 32))

    def coarse(registry):
        head = registry.build("gaussian_coarse", dim=32, grid_hw=(2, 2), init_depth=2.0)
        cams = _cameras()
        return head, lambda: head(torch.randn(B, V, 4, 32), cams.viewmats, cams.Ks, HW)

    def anchor(registry):
        head = registry.build("gaussian_anchor", dim=32, sem_dim=8)
        return head, lambda: head(torch.randn(B, V, 4, 32), _gaussians(V * 4))

    def child(registry):
        head = registry.build("gaussian_child", dim=32, sem_dim=8, children=2)
        return head, lambda: head(_gaussians(6), torch.randn(B, 6, 32))

    def point(registry):
        head = registry.build("dpt_point", dim=32, num_layers=2, prior_depth=2.0, features=16)
        return head, lambda: head([torch.randn(B, V, 16, 32) for _ in range(2)], (4, 4), HW)

    def flow(registry):
        head = registry.build("view_flow", image_hw=HW, dims=(32, 16))
        return head, lambda: head(torch.rand(B, V, 3, *HW))

    def decoder(registry):
        dec = registry.build("multiview", in_dim=32, embed_dim=32, depth=2, num_heads=4)
        enc = MultiViewEncoder(HW, embed_dim=32, depth=2, num_heads=4, patch_size=8, gaussian_grid=(2, 2)).eval()
        with torch.no_grad():
            tokens = enc(torch.rand(B, V, 3, *HW))
        hidden = torch.zeros(B, V, 16, dtype=torch.bool)
        hidden[:, :, :3] = True  # some patches take the mask token
        return dec, lambda: dec(tokens, hidden)

    return {("heads", "camera"): camera, ("heads", "gaussian_coarse"): coarse, ("heads", "gaussian_anchor"): anchor,
            ("heads", "gaussian_child"): child, ("heads", "dpt_point"): point, ("heads", "view_flow"): flow,
            ("decoders", "multiview"): decoder}  # fmt: skip


def _renderer_case(name):
    def run(registry):
        if name == "gsplat":
            from unisplat.render.gsplat_backend import gsplat_status

            problem = gsplat_status()
            if problem is not None:
                pytest.skip(f"renderer 'gsplat' needs CUDA and the gsplat package: {problem}")
        renderer = registry.build(name)
        device = "cuda" if name == "gsplat" else "cpu"
        gaussians, cams = _gaussians(20, requires_grad=True).to(device), _cameras().to(device)
        return renderer, lambda: renderer(gaussians, cams, channels=("rgb", "sem"), mode="RGB+ED")

    return run


def _tiny_open_clip(tmp_path_factory):
    """A tiny random open_clip model and its weights file (the CLIP entries' case), or a skip without open_clip."""
    pytest.importorskip("open_clip")
    sys.path.insert(0, str(Path(__file__).parent / "data" / "teachers"))
    from clip_fixture import tiny_clip

    return tiny_clip(tmp_path_factory.mktemp("registry_clip"))


def _text_case(name):
    def run(registry, tmp_path_factory):
        try:
            if name in ("clip", "lseg"):  # need local weights: a tiny random open_clip model stands in
                config, weights = _tiny_open_clip(tmp_path_factory)
                from unisplat.text.clip import build_open_clip

                model = build_open_clip(str(config))
                kwargs = {"weights": str(weights), "model_name": str(config)} if name == "clip" else \
                    {"model": model, "version": "tiny"}
                encoder = registry.build(name, **kwargs)
            else:
                encoder = registry.build(name)
        except ImportError as err:
            pytest.skip(f"text encoder {name!r} needs an optional package or its local weights: {err}")
        return None, lambda: encoder.encode(["chair", "a wooden table"])

    return run


def _teacher_case(name):
    def run(registry, tmp_path_factory):
        if name == "vggt":
            pytest.skip("teacher 'vggt' needs the optional vggt package and local VGGT weights (--weights PATH)")
        if name == "clip_dense":
            config, weights = _tiny_open_clip(tmp_path_factory)
            teacher = registry.build(name, weights=str(weights), model_name=str(config), device="cpu", short_side=16)
            return None, lambda: [torch.as_tensor(a.astype("float32")) for a in teacher(torch.rand(V, 3, *HW)).values()]
        if name == "lseg":  # LSeg's code is not installable here: a 1x1 conv stands in for its feature path
            net = torch.nn.Sequential(torch.nn.AvgPool2d(2), torch.nn.Conv2d(3, 512, 1))
            teacher = registry.build(name, model=net, version="stand-in", device="cpu", short_side=32)
            return None, lambda: [torch.as_tensor(a.astype("float32")) for a in teacher(torch.rand(V, 3, *HW)).values()]
        teacher = registry.build(name)
        cams = _cameras()
        truth = {"cams": cams.viewmats[0].numpy(), "K": cams.Ks[0].numpy(), "depth": torch.full((V, *HW), 2.0).numpy(),
                 "label": torch.randint(1, 9, (V, *HW)).numpy()}  # fmt: skip
        return None, lambda: [torch.as_tensor(a.astype("float32")) for a in teacher(None, truth).values()]

    return run


def cases():
    heads = _head_cases()
    out = []
    for registry in ALL_REGISTRIES:
        for name in registry.names():
            key = (registry.name, name)
            if registry.name == "encoders":
                case = _encoder_case(name)
            elif registry.name == "renderers":
                case = _renderer_case(name)
            elif registry.name == "text_encoders":
                case = _text_case(name)
            elif registry.name == "teachers":
                case = _teacher_case(name)
            else:
                case = heads.get(key)
            marks = [pytest.mark.slow] if key == ("encoders", "vit_large") else []
            out.append(pytest.param(registry, name, case, id=f"{registry.name}:{name}", marks=marks))
    return out


@pytest.mark.parametrize(("registry", "name", "case"), cases())
def test_every_registry_entry_builds_runs_and_learns(registry, name, case, tmp_path_factory):
    assert case is not None, f"registry {registry.name!r} entry {name!r} has no case in tests/test_registries.py"
    torch.manual_seed(0)
    takes_tmp = "tmp_path_factory" in inspect.signature(case).parameters  # cases that write fixture weights
    module, forward = case(registry, tmp_path_factory) if takes_tmp else case(registry)
    out = forward()
    total = _sum(out)
    params = [] if module is None or not hasattr(module, "named_parameters") else list(module.named_parameters())
    if not params and not total.requires_grad:
        return  # no parameters and no differentiable input (text encoders): built, run and finite suffices
    total.backward()
    silent = [n for n, p in params if p.requires_grad and (p.grad is None or not p.grad.abs().sum() > 0)]
    assert not silent, f"{registry.name}:{name} parameters without gradient: {silent}"


def test_unisplat_list_imports_every_teacher_module():
    """``unisplat list`` (and this file's cases) fill the registries from COMPONENT_MODULES: every teacher too."""
    from unisplat.data.teachers import TEACHER_MODULES

    assert set(TEACHER_MODULES) <= set(COMPONENT_MODULES)
    listed = subprocess.run([sys.executable, "-m", "unisplat.cli", "list"], capture_output=True, text=True, check=True)
    teachers = next(line for line in listed.stdout.splitlines() if line.split()[:1] == ["teachers"])
    assert {"oracle", "vggt", "clip_dense", "lseg"} <= {t.strip(",") for t in teachers.split()[1:]}, teachers
