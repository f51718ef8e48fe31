"""What the true cameras would give the renders (issue 23): train the model with the ground-truth context cameras in
place of C_coarse and C_final, then score its context- and target-view renders with those cameras and with its own.

    OMP_NUM_THREADS=1 .venv/bin/python tools/bench/camera_oracle.py --steps 420
    OMP_NUM_THREADS=1 .venv/bin/python tools/bench/camera_oracle.py --steps 420 \\
        --set model.init_args.model.init_args.rgb_shortcut=true \\
        --checkpoint runs/pretrain_tiny/version_0/checkpoints/last.ckpt

The network never reads a camera (DESIGN §5). This study views the built model as :class:`TrueCameraUniSplat`, whose
:meth:`~unisplat.models.UniSplat.cameras_from` returns the batch's ground-truth cameras (relative to the first
context view, as ``Batch.cameras``): the coarse Gaussians are unprojected and every render is drawn at the true
cameras, while the camera heads still learn from L_pose. The training is ``unisplat fit --config`` of ``--config``
(tiny.yaml: its loggers and callbacks) for ``--steps`` steps, ``--set`` overrides in LightningCLI's dotted form.

===========================================  ============================================================
row                                          scored with
===========================================  ============================================================
trained with true cameras, true cameras      the true context cameras (C_coarse = C_final = truth)
trained with true cameras, own cameras       its own C_coarse / C_final, as ``unisplat verdict`` scores
checkpoint, own cameras                      (``--checkpoint``) that model as ``unisplat verdict`` scores it
checkpoint, true cameras                     the same weights with the true cameras put in at scoring only
mean colour                                  each image's own mean colour (``unisplat verdict``'s baseline)
===========================================  ============================================================

When the first row clears a target that the checkpoint misses with its own cameras, the predicted pose is what
holds the renders back; when the first row stays near the checkpoint's, the Gaussian heads do. Scenes are the
split's evaluation index; target views are rendered at their ground-truth poses carried into the predicted frame
(baseline scale), behind them the model's evaluation background, as the evaluation protocol does. Writes
``camera_oracle.json`` and ``camera_oracle.md`` under ``--out`` (atomically).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import torch
from jaxtyping import Float
from torch import Tensor

from unisplat.files import write_text_atomic
from unisplat.metrics import psnr
from unisplat.models.unisplat import UniSplat, load_unisplat
from unisplat.tasks import PretrainTask
from unisplat.tasks.baselines import eval_datamodule
from unisplat.tasks.eval_views import baseline_scale, target_cameras
from unisplat.types import Batch, Cameras, ModelOutput

ROOT = Path(__file__).resolve().parents[2]


class TrueCameraUniSplat(UniSplat):
    """UniSplat whose C_coarse and C_final are :attr:`true_cameras` while that is set (else its own)."""

    true_cameras: Cameras | None = None

    def cameras_from(self, pose_enc: Float[Tensor, "b v 9"]) -> Cameras:
        cams = self.true_cameras
        if cams is None:
            return super().cameras_from(pose_enc)
        if cams.viewmats.shape[:2] != pose_enc.shape[:2] or tuple(cams.hw) != self.image_size:
            raise ValueError(
                f"TrueCameraUniSplat: true cameras for {tuple(cams.viewmats.shape[:2])} views at {cams.hw}, the "
                f"pass has {tuple(pose_enc.shape[:2])} at {self.image_size}"
            )
        return Cameras(cams.viewmats.float().detach(), cams.Ks.float().detach(), self.image_size)


class TrueCameraTask(PretrainTask):
    """PretrainTask that hands each batch's ground-truth cameras to a :class:`TrueCameraUniSplat` for its pass."""

    def forward(self, batch: Batch, mask_seed: int | None = None) -> ModelOutput:
        self.model.true_cameras = batch.cameras
        try:
            return super().forward(batch, mask_seed)
        finally:
            self.model.true_cameras = None


def as_true_camera_model(model: UniSplat) -> TrueCameraUniSplat:
    """The same module (weights, config) viewed as :class:`TrueCameraUniSplat` (it adds no state)."""
    model.__class__ = TrueCameraUniSplat
    return model


def train(config: Path, steps: int, out: Path, overrides: list[str], seed: int) -> dict[str, Any]:
    """``unisplat fit`` of ``config`` for ``steps`` steps with the true cameras; returns its checkpoint and timing."""
    from unisplat.cli import make_cli

    cli = make_cli([
        "--config", str(config), f"--seed_everything={seed}", f"--trainer.max_steps={steps}", "--trainer.max_time=null",
        f"--model.init_args.total_steps={steps}", f"--trainer.default_root_dir={out}",
        f"--trainer.logger.init_args.save_dir={out}", "--trainer.logger.init_args.name=train",
        "--trainer.enable_progress_bar=false", *[f"--{o}" for o in overrides],
    ], run=False)  # fmt: skip
    if type(cli.model) is not PretrainTask or type(cli.model.model) is not UniSplat:
        raise TypeError(
            f"camera_oracle: {config} must build a PretrainTask of a UniSplat, got {type(cli.model).__name__}"
        )
    cli.model.__class__ = TrueCameraTask  # the same task, its forward handing the true cameras over (no new state)
    as_true_camera_model(cli.model.model)
    start = time.perf_counter()
    cli.trainer.fit(cli.model, datamodule=cli.datamodule)
    wall = time.perf_counter() - start
    ckpt = cli.trainer.checkpoint_callback.last_model_path or cli.trainer.checkpoint_callback.best_model_path
    return {"checkpoint": ckpt, "steps": int(cli.trainer.global_step), "wall_s": round(wall, 1),
            "data_root": str(cli.datamodule.hparams.get("root"))}  # fmt: skip


@torch.no_grad()
def score(model: UniSplat, data_root: Path, split: str, true_cameras: bool, batch: int = 8) -> dict[str, float]:
    """Mean context- and target-view PSNR (dB) over the split's evaluation index, at the true cameras or the
    model's own (C_final; target poses carried into its frame at the baseline scale)."""
    model = as_true_camera_model(model).eval()
    dm = eval_datamodule(data_root, split, list(model.image_size), batch)
    dm.setup("test")
    context_psnr, target_psnr = [], []
    for full in dm.test_dataloader():
        ctx, tgt = full.context(), full.target()
        model.true_cameras = ctx.cameras if true_cameras else None
        try:
            out = model(ctx.images)
        finally:
            model.true_cameras = None
        scale = baseline_scale(out.cameras_final.viewmats, ctx.cameras.viewmats)
        cams = target_cameras(out.cameras_final, full.cameras, full.n_context, scale)
        rgb = model.render_views(out, cams, ("rgb",)).features["rgb"]
        context_psnr.append(psnr(out.render_rgb.clamp(0, 1), ctx.images).flatten())
        target_psnr.append(psnr(rgb.clamp(0, 1), tgt.images).flatten())
    return {"context_psnr": torch.cat(context_psnr).mean().item(), "target_psnr": torch.cat(target_psnr).mean().item()}


def mean_colour(data_root: Path, split: str, image_size: list[int], batch: int = 8) -> dict[str, float]:
    """The verdict's mean-colour baseline over the same scenes: context- and target-view PSNR (dB) of each image's
    own mean colour."""
    dm = eval_datamodule(data_root, split, image_size, batch)
    dm.setup("test")
    context_psnr, target_psnr = [], []
    for full in dm.test_dataloader():
        for views, out in ((full.context().images, context_psnr), (full.target().images, target_psnr)):
            out.append(psnr(views.mean(dim=(-2, -1), keepdim=True).expand_as(views), views).flatten())
    return {"context_psnr": torch.cat(context_psnr).mean().item(), "target_psnr": torch.cat(target_psnr).mean().item()}


def study(
    config: Path, steps: int, out: Path, overrides: list[str], seed: int, split: str, checkpoint: str | None
) -> dict[str, Any]:
    """Train with the true cameras, then score the rows of the module docstring."""
    run = train(config, steps, out, overrides, seed)
    data_root = Path(run["data_root"])
    oracle = load_unisplat(run["checkpoint"])
    rows = {
        "trained with true cameras, true cameras": score(oracle, data_root, split, True),
        "trained with true cameras, own cameras": score(oracle, data_root, split, False),
    }
    if checkpoint is not None:
        model = load_unisplat(checkpoint)
        rows["checkpoint, own cameras"] = score(model, data_root, split, False)
        rows["checkpoint, true cameras"] = score(model, data_root, split, True)
    rows["mean colour"] = mean_colour(data_root, split, list(oracle.image_size))
    return {"config": str(config), "overrides": overrides, "seed": seed, "split": split, "checkpoint": checkpoint,
            "train": run, "rows": rows}  # fmt: skip


def format_markdown(result: dict[str, Any]) -> str:
    lines = [
        f"# Camera oracle — {result['config']} {' '.join(result['overrides'])} (seed {result['seed']}, "
        f"{result['train']['steps']} steps, {result['split']} split)",
        "",
        "| row | context PSNR (dB) | target PSNR (dB) |",
        "|---|---|---|",
    ]
    for name, row in result["rows"].items():
        lines.append(f"| {name} | {row['context_psnr']:.2f} | {row['target_psnr']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--config", type=Path, default=ROOT / "configs" / "pretrain" / "tiny.yaml", help="training config")
    p.add_argument("--steps", type=int, default=420, help="training steps (the schedule's total_steps too)")
    p.add_argument("--seed", type=int, default=0, help="seed_everything of the training")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   help="config override in LightningCLI's dotted form, e.g. model.init_args.lr=5e-4 (repeatable)")
    p.add_argument("--checkpoint", default=None, help="a PretrainTask checkpoint to score both ways as well")
    p.add_argument("--split", default="val", help="split whose evaluation index gives the scenes (default val)")
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "camera_oracle", help="output folder")
    args = p.parse_args(argv)
    if args.steps < 1:
        p.error(f"--steps must be >= 1, got {args.steps}")
    start = time.perf_counter()
    result = study(args.config, args.steps, args.out, args.overrides, args.seed, args.split, args.checkpoint)
    result["seconds"] = round(time.perf_counter() - start, 1)
    text = format_markdown(result)
    write_text_atomic(args.out / "camera_oracle.json", json.dumps(result, indent=2) + "\n")
    write_text_atomic(args.out / "camera_oracle.md", text)
    print(text + f"\n(in {result['seconds']} s; {args.out / 'camera_oracle.md'})")
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
