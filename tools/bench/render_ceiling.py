"""How far the cameras let a context-view render go (issue 23): fit Gaussians straight to the context views, with
no network, and report the PSNR each set of cameras allows next to the model's own render.

    OMP_NUM_THREADS=2 .venv/bin/python tools/bench/render_ceiling.py \
        --checkpoint runs/pretrain_tiny/version_0/checkpoints/last.ckpt
    .venv/bin/python tools/bench/render_ceiling.py --scenes 8 --steps 50           # the true-geometry rows only

Each row renders every context view of a scene from one set of Gaussians (as UniSplat's L_rgb does) and fits
all their parameters (means, log-scales, opacity and colour logits; Adam, L1, ``--steps``) to the context images:

=============================  ==========================================================================
row                            Gaussians, cameras
=============================  ==========================================================================
model                          the checkpoint's G_app render at its C_final, as scored (no fit)
model, own view's Gaussians    the same render of each context view from that view's Gaussians alone: the gap
                               to ``model`` is what the other view's Gaussians, placed through the predicted
                               pose and depth, cost the view
model Gaussians, fitted        the checkpoint's G_app as the start, fitted at its own C_final
model Gaussians, only X fitted the same start with one parameter group fitted (X: rgb, opacity, scales or
                               means) and the rest as predicted: which group holds the render back most
image block means, n×n         each view's mean colour over an n×n grid of blocks, bilinearly upsampled (no
                               Gaussians): the level a render that resolves only n×n blocks reaches
true geometry, true cameras    one Gaussian per ``--stride``² pixels on the true depth, 1-pixel scales,
                               the pixel's colour; fitted at the dataset's cameras
true geometry, one camera      the same start, but every view rendered at the first view's camera
                               (the limit a camera head that predicts no relative pose leaves)
=============================  ==========================================================================

When the model's fitted row sits near the one-camera row and far below the true-camera row, its cameras, not
its Gaussian heads, bound the render: the two views' Gaussians cannot both line up with images seen from
cameras the model places too close together. Scenes are the split's evaluation index (its context views);
the background is the mean context colour, as ``configs/pretrain/tiny.yaml`` renders. Writes
``render_ceiling.json`` and ``render_ceiling.md`` under ``--out`` (atomically).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import torch
from jaxtyping import Float
from torch import Tensor

from unisplat.files import write_text_atomic
from unisplat.geometry.camera import unproject_pixels
from unisplat.metrics import psnr
from unisplat.models.image_colour import context_mean_background
from unisplat.render import SplatRenderer
from unisplat.tasks.baselines import eval_datamodule
from unisplat.types import Cameras, Gaussians

ROOT = Path(__file__).resolve().parents[2]
IDENTITY_QUAT = (1.0, 0.0, 0.0, 0.0)  # wxyz
LOGIT_EPS = 1e-3
LR = {"logits": 0.05, "log_scales": 0.01, "means": 0.002}  # Adam step sizes per parameter group
FIT_GROUPS = ("rgb", "opacity", "scales", "means")  # what fit_gaussians can fit (rotations stay as they start)
BLOCK_GRIDS = (4, 8, 16)  # the image block-mean reference rows


def true_geometry(
    images: Float[Tensor, "b v 3 h w"], depth: Float[Tensor, "b v h w"], cameras: Cameras, stride: int = 2
) -> Gaussians:
    """One isotropic Gaussian per ``stride``×``stride`` pixel block: at the block's centre pixel, unprojected at its
    true depth with the true camera; σ = one pixel's footprint at that depth; opacity 0.9; the pixel's colour.

    Pixels without a valid depth (≤ 0 or non-finite) get no Gaussian: their opacity is 0.
    """
    b, v, _, h, w = images.shape
    if depth.shape != (b, v, h, w) or cameras.viewmats.shape[:2] != (b, v):
        raise ValueError(
            f"true_geometry: depth must be [{b}, {v}, {h}, {w}] and cameras [{b}, {v}, ...] like the images "
            f"{tuple(images.shape)}, got depth {tuple(depth.shape)} and cameras {tuple(cameras.viewmats.shape)}"
        )
    ys, xs = torch.arange(stride // 2, h, stride), torch.arange(stride // 2, w, stride)
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    px = torch.stack([xx, yy], -1).reshape(-1, 2).to(images) + 0.5  # pixel centres at +0.5 (DESIGN §3)
    z = depth[:, :, yy.reshape(-1), xx.reshape(-1)].float()  # [b, v, m]
    valid = torch.isfinite(z) & (z > 0)
    z = torch.where(valid, z, torch.ones_like(z))
    means = unproject_pixels(px, z, cameras.Ks.float(), cameras.viewmats.float())  # [b, v, m, 3]
    focal = 0.5 * (cameras.Ks[:, :, 0, 0] + cameras.Ks[:, :, 1, 1]).float()[:, :, None]
    colours = images[:, :, :, yy.reshape(-1), xx.reshape(-1)].permute(0, 1, 3, 2).float()  # [b, v, m, 3]
    m = px.shape[0]
    n = v * m
    return Gaussians(
        means=means.reshape(b, n, 3),
        quats=means.new_tensor(IDENTITY_QUAT).expand(b, n, 4).contiguous(),
        scales=(z / focal)[..., None].expand(b, v, m, 3).reshape(b, n, 3).contiguous(),
        opacities=torch.where(valid, 0.9, 0.0).reshape(b, n).to(means),
        features={"rgb": colours.reshape(b, n, 3)},
        view_ids=torch.arange(v, device=means.device).repeat_interleave(m).expand(b, n),
        source_px=px.expand(b, v, m, 2).reshape(b, n, 2),
    )


def fit_gaussians(
    renderer: SplatRenderer,
    start: Gaussians,
    cameras: Cameras,
    images: Float[Tensor, "b v 3 h w"],
    background: Float[Tensor, "b 3"],
    steps: int,
    groups: tuple[str, ...] = FIT_GROUPS,
) -> tuple[Float[Tensor, "b v"], Float[Tensor, "b v"]]:
    """Fit the ``groups`` of ``start``'s parameters (colour and opacity logits, log-scales, means; all by default)
    to ``images`` rendered at ``cameras``: ``steps`` Adam steps on the L1 error; the other groups keep their start
    values. Returns the per-view PSNR before and after the fit."""
    unknown = sorted(set(groups) - set(FIT_GROUPS))
    if unknown or not groups:
        raise ValueError(f"fit_gaussians: groups must be a non-empty subset of {FIT_GROUPS}, got {groups}")
    rgb = torch.logit(start.features["rgb"].detach().float().clamp(LOGIT_EPS, 1 - LOGIT_EPS))
    opacity = torch.logit(start.opacities.detach().float().clamp(LOGIT_EPS, 1 - LOGIT_EPS))
    log_scales = start.scales.detach().float().clamp_min(1e-8).log()
    means = start.means.detach().float().clone()
    fitted = {"rgb": (rgb, LR["logits"]), "opacity": (opacity, LR["logits"]), "scales": (log_scales, LR["log_scales"]),
              "means": (means, LR["means"])}  # fmt: skip
    optimiser = torch.optim.Adam(
        [{"params": [fitted[g][0].requires_grad_()], "lr": fitted[g][1]} for g in FIT_GROUPS if g in groups]
    )
    v = images.shape[1]
    backgrounds = {"rgb": background[:, None].expand(-1, v, -1)}

    def rendered() -> Tensor:
        g = dataclasses.replace(
            start, means=means, scales=log_scales.exp(), opacities=torch.sigmoid(opacity),
            features={"rgb": torch.sigmoid(rgb)},
        )  # fmt: skip
        return renderer(g, cameras, channels=("rgb",), mode="RGB", backgrounds=backgrounds).features["rgb"]

    with torch.no_grad():
        before = psnr(rendered().clamp(0, 1), images)
    for _ in range(steps):
        loss = (rendered() - images).abs().mean()
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        after = psnr(rendered().clamp(0, 1), images)
    return before, after


def own_view_renders(
    renderer: SplatRenderer, gaussians: Gaussians, cameras: Cameras, background: Float[Tensor, "b 3"]
) -> Float[Tensor, "b v 3 h w"]:
    """Each view rendered from its own Gaussians only (``view_ids``; the others' opacity set to 0)."""
    v = cameras.viewmats.shape[1]
    backgrounds = {"rgb": background[:, None].expand(-1, v, -1)}
    views = []
    for view in range(v):
        own = dataclasses.replace(gaussians, opacities=gaussians.opacities * (gaussians.view_ids == view))
        rendered = renderer(own, cameras, channels=("rgb",), mode="RGB", backgrounds=backgrounds).features["rgb"]
        views.append(rendered[:, view])
    return torch.stack(views, dim=1)


def block_means(images: Float[Tensor, "b v 3 h w"], grid: int) -> Float[Tensor, "b v 3 h w"]:
    """Each view's mean colour over a ``grid``×``grid`` array of blocks, bilinearly upsampled to the view's size."""
    flat = images.flatten(0, 1)
    pooled = torch.nn.functional.adaptive_avg_pool2d(flat, grid)
    up = torch.nn.functional.interpolate(pooled, size=images.shape[-2:], mode="bilinear", align_corners=False)
    return up.reshape_as(images)


def one_camera(cameras: Cameras) -> Cameras:
    """Every view at the first view's camera (its own intrinsics kept)."""
    v = cameras.viewmats.shape[1]
    return Cameras(cameras.viewmats[:, :1].expand(-1, v, -1, -1).contiguous(), cameras.Ks, cameras.hw)


def ceilings(
    data_root: Path, split: str, scenes: int | None, steps: int, stride: int, batch: int,
    checkpoint: str | None = None, out: Path | None = None,
) -> dict:
    """Every row's per-view PSNR (mean over the scored context views) on ``split``'s evaluation index."""
    model = None
    if checkpoint is not None:
        from unisplat.models.unisplat import load_unisplat

        model = load_unisplat(checkpoint).eval()
    image_size = list(model.image_size) if model is not None else None
    dm = eval_datamodule(data_root, split, image_size, batch, scenes, out)
    dm.setup("test")
    renderer = model.renderer if model is not None else SplatRenderer()
    rows: dict[str, list[Tensor]] = {}

    def add(name: str, value: Tensor) -> None:
        rows.setdefault(name, []).append(value.flatten().cpu())

    n_scenes = 0
    for full in dm.test_dataloader():
        ctx = full.context()
        if ctx.depth is None:
            raise ValueError(
                f"render_ceiling: the {split} split of {data_root} has no depth; the true-geometry rows need it"
            )
        n_scenes += ctx.images.shape[0]
        background = context_mean_background(ctx.images)
        start = true_geometry(ctx.images, ctx.depth, ctx.cameras, stride)
        before, after = fit_gaussians(renderer, start, ctx.cameras, ctx.images, background, steps)
        add("true geometry, true cameras: start", before)
        add("true geometry, true cameras: fitted", after)
        _, after = fit_gaussians(renderer, start, one_camera(ctx.cameras), ctx.images, background, steps)
        add("true geometry, one camera: fitted", after)
        for grid in BLOCK_GRIDS:
            add(f"image block means, {grid}×{grid}", psnr(block_means(ctx.images, grid).clamp(0, 1), ctx.images))
        if model is not None:
            with torch.no_grad():
                output = model(ctx.images)
            add("model", psnr(output.render_rgb.clamp(0, 1), ctx.images))
            bg = output.rgb_background if output.rgb_background is not None else torch.zeros_like(background)
            with torch.no_grad():
                own = own_view_renders(renderer, output.g_app, output.cameras_final, bg)
            add("model, own view's Gaussians", psnr(own.clamp(0, 1), ctx.images))
            _, after = fit_gaussians(renderer, output.g_app, output.cameras_final, ctx.images, bg, steps)
            add("model Gaussians, fitted at C_final", after)
            for group in FIT_GROUPS:
                _, after = fit_gaussians(renderer, output.g_app, output.cameras_final, ctx.images, bg, steps, (group,))
                add(f"model Gaussians, only {group} fitted", after)
    return {
        "split": split, "scenes": n_scenes, "steps": steps, "stride": stride, "checkpoint": checkpoint,
        "gaussians_per_view_true_geometry": None if not n_scenes else start.means.shape[1] // ctx.images.shape[1],
        "psnr": {name: float(torch.cat(values).mean()) for name, values in rows.items()},
    }


def format_markdown(result: dict) -> str:
    lines = [
        f"## Context-view PSNR ceilings ({result['split']} split, {result['scenes']} scenes, "
        f"{result['steps']} fit steps)",
        "",
        "| row | PSNR (dB) |",
        "|---|---|",
    ]
    lines += [f"| {name} | {value:.2f} |" for name, value in result["psnr"].items()]
    lines += ["", f"checkpoint: {result['checkpoint']}; true geometry: {result['gaussians_per_view_true_geometry']} "
              f"Gaussians per view (stride {result['stride']})"]  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--checkpoint", default=None, help="a PretrainTask checkpoint: adds the model rows")
    p.add_argument("--data-root", type=Path, default=ROOT / "data" / "synth", help="the synthetic set (shards + index)")
    p.add_argument("--split", default="val", help="split whose evaluation index gives the scenes (default val)")
    p.add_argument("--scenes", type=int, default=None, help="the first N scenes of the index (default all)")
    p.add_argument("--steps", type=int, default=100, help="Adam steps of every fit")
    p.add_argument("--stride", type=int, default=2, help="one true-geometry Gaussian per stride² pixels")
    p.add_argument("--batch", type=int, default=8, help="scenes per fit")
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "render_ceiling", help="output folder")
    args = p.parse_args(argv)
    if args.steps < 0 or args.stride < 1 or args.batch < 1:
        p.error(f"--steps must be >= 0, --stride and --batch >= 1; got {args.steps}, {args.stride}, {args.batch}")
    start = time.perf_counter()
    result = ceilings(args.data_root, args.split, args.scenes, args.steps, args.stride, args.batch,
                      args.checkpoint, args.out / "index" if args.scenes else None)  # fmt: skip
    result["seconds"] = round(time.perf_counter() - start, 1)
    text = format_markdown(result)
    write_text_atomic(args.out / "render_ceiling.json", json.dumps(result, indent=2) + "\n")
    write_text_atomic(args.out / "render_ceiling.md", text)
    print(text + f"\n(in {result['seconds']} s; {args.out / 'render_ceiling.md'})")
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
