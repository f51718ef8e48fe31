"""tools/bench/render_ceiling.py: its true geometry lands where the other view sees it, its fit recovers the
context views at the true cameras but not at one camera, and its model rows reproduce the model's own render."""

import json
import math

import lightning as L
import pytest
import torch

from unisplat.geometry.camera import project
from unisplat.losses import UniSplatObjective
from unisplat.tasks import PretrainTask
from unisplat.tasks.baselines import eval_datamodule

from models.tiny import tiny_model


@pytest.fixture(scope="module")
def tool(tool_loader):
    return tool_loader("render_ceiling")


@pytest.fixture(scope="module")
def context(synth_2x2):
    dm = eval_datamodule(synth_2x2, "val", None, 2)
    dm.setup("test")
    return next(iter(dm.test_dataloader())).context()


def test_true_geometry_lands_where_the_other_view_sees_it(tool, context):
    g = tool.true_geometry(context.images, context.depth, context.cameras, stride=1)
    b, v, _, h, w = context.images.shape
    assert g.means.shape == (b, v * h * w, 3) and g.view_ids.shape == (b, v * h * w)
    # own view: each centre projects back onto its pixel
    own = g.means.reshape(b, v, h * w, 3)
    px, z = project(own, context.cameras.Ks, context.cameras.viewmats)
    assert torch.allclose(px, g.source_px.reshape(b, v, h * w, 2), atol=1e-3)
    assert torch.allclose(z, context.depth.reshape(b, v, -1), rtol=1e-4)
    # view 0's points in view 1: where they fall inside the image, most agree with view 1's own depth there
    px1, z1 = project(own[:, 0], context.cameras.Ks[:, 1], context.cameras.viewmats[:, 1])
    inside = (px1[..., 0] >= 0) & (px1[..., 0] < w) & (px1[..., 1] >= 0) & (px1[..., 1] < h) & (z1 > 0)
    ix, iy = px1[..., 0].long().clamp(0, w - 1), px1[..., 1].long().clamp(0, h - 1)
    seen = torch.stack([context.depth[i, 1][iy[i], ix[i]] for i in range(b)])
    agree = (z1 - seen).abs() < 0.05 * seen
    assert inside.sum() > 0.2 * inside.numel()
    assert agree[inside].float().mean() > 0.8  # the rest: occluded in view 1 (a 10 % depth error: ~1 %)


def test_fit_recovers_the_views_at_true_cameras_but_not_at_one(tool, context):
    torch.manual_seed(0)
    renderer = tool.SplatRenderer()
    start = tool.true_geometry(context.images, context.depth, context.cameras, stride=2)
    background = context.images.mean(dim=(1, 3, 4))
    before, after = tool.fit_gaussians(renderer, start, context.cameras, context.images, background, steps=60)
    _, collapsed = tool.fit_gaussians(renderer, start, tool.one_camera(context.cameras), context.images, background, 60)
    assert after.shape == before.shape == context.images.shape[:2]
    assert after.mean() > before.mean() + 2.0  # the fit works ...
    assert after.mean() > collapsed.mean() + 4.0  # ... and one camera for two different views bounds it
    # start parameters are left as they were
    again = tool.true_geometry(context.images, context.depth, context.cameras, stride=2)
    assert torch.equal(start.means, again.means) and torch.equal(start.features["rgb"], again.features["rgb"])


def test_a_group_fit_moves_only_that_group(tool, context):
    """Grey colours on the true geometry: fitting the colours alone recovers much of the views, fitting the means
    alone far less (their colours stay grey); an unknown group is refused."""
    torch.manual_seed(0)
    renderer = tool.SplatRenderer()
    start = tool.true_geometry(context.images, context.depth, context.cameras, stride=2)
    grey = tool.dataclasses.replace(start, features={"rgb": torch.full_like(start.features["rgb"], 0.5)})
    background = context.images.mean(dim=(1, 3, 4))
    before, colours = tool.fit_gaussians(renderer, grey, context.cameras, context.images, background, 40, ("rgb",))
    _, means = tool.fit_gaussians(renderer, grey, context.cameras, context.images, background, 40, ("means",))
    assert colours.mean() > before.mean() + 3.0
    assert colours.mean() > means.mean() + 2.0
    with pytest.raises(ValueError, match="subset of"):
        tool.fit_gaussians(renderer, grey, context.cameras, context.images, background, 1, ("rotations",))


def test_block_means_average_each_block(tool):
    images = torch.rand(2, 3, 3, 8, 8)
    whole = tool.block_means(images, 1)
    assert torch.allclose(whole, images.mean(dim=(-1, -2), keepdim=True).expand_as(images), atol=1e-6)
    assert torch.allclose(tool.block_means(images, 8), images, atol=1e-6)  # one block per pixel: the image


def test_own_view_renders_match_rendering_each_views_gaussians_alone(tool, context):
    g = tool.true_geometry(context.images, context.depth, context.cameras, stride=2)
    renderer = tool.SplatRenderer()
    background = context.images.mean(dim=(1, 3, 4))
    own = tool.own_view_renders(renderer, g, context.cameras, background)
    b, v = context.images.shape[:2]
    m = g.means.shape[1] // v  # view-major: view i's Gaussians are the i-th block of m
    for view in range(v):
        block = slice(view * m, (view + 1) * m)
        alone = tool.dataclasses.replace(
            g, means=g.means[:, block], quats=g.quats[:, block], scales=g.scales[:, block],
            opacities=g.opacities[:, block], features={"rgb": g.features["rgb"][:, block]},
            view_ids=g.view_ids[:, block], source_px=g.source_px[:, block],
        )  # fmt: skip
        ref = renderer(alone, context.cameras, channels=("rgb",), mode="RGB",
                       backgrounds={"rgb": background[:, None].expand(-1, v, -1)}).features["rgb"][:, view]  # fmt: skip
        assert torch.allclose(own[:, view], ref, atol=1e-5)
    both = renderer(g, context.cameras, channels=("rgb",), mode="RGB",
                    backgrounds={"rgb": background[:, None].expand(-1, v, -1)}).features["rgb"]  # fmt: skip
    assert not torch.allclose(own, both, atol=1e-3)  # the other view's Gaussians do show in each view


def test_model_rows_reproduce_the_models_render(tool, synth_2x2, tmp_path):
    from unisplat.data.datamodule import MultiViewDataModule

    data = MultiViewDataModule(root=str(synth_2x2), batch_size=2, image_size=(32, 32), n_context=2, batches_per_epoch=1)
    objective = UniSplatObjective(lambda_lpips=0.0)
    task = PretrainTask(tiny_model(teacher_sem_dim=64), objective, warmup_steps=1, total_steps=1)
    trainer = L.Trainer(accelerator="cpu", max_steps=1, limit_val_batches=0, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, enable_checkpointing=False, default_root_dir=tmp_path)  # fmt: skip
    trainer.fit(task, datamodule=data)
    ckpt = tmp_path / "one_step.ckpt"
    trainer.save_checkpoint(ckpt)

    out = tmp_path / "rc"
    result = tool.main(["--checkpoint", str(ckpt), "--data-root", str(synth_2x2), "--steps", "0", "--batch", "2",
                        "--out", str(out)])  # fmt: skip
    rows = result["psnr"]
    # with no fit steps, the tool's render of G_app at C_final is the model's own context render
    assert rows["model Gaussians, fitted at C_final"] == pytest.approx(rows["model"], abs=1e-3)
    assert rows["true geometry, true cameras: fitted"] == pytest.approx(rows["true geometry, true cameras: start"])
    assert math.isfinite(rows["model, own view's Gaussians"])
    for group in tool.FIT_GROUPS:  # no steps: every one-group fit is the model's render too
        assert rows[f"model Gaussians, only {group} fitted"] == pytest.approx(rows["model"], abs=1e-3)
    assert rows["image block means, 16×16"] > rows["image block means, 4×4"]
    assert result["scenes"] == 2
    assert json.loads((out / "render_ceiling.json").read_text())["psnr"] == rows
    assert "| model |" in (out / "render_ceiling.md").read_text()
