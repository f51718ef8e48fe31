"""Learning report of a pretraining config (issue 5 item 4): train it for a wall-clock budget, then score the
checkpoint on the synthetic validation split against trivial baselines, and write curves + JSON + Markdown.

    OMP_NUM_THREADS=2 .venv/bin/python tools/bench/learning_report.py                      # tiny, 10 minutes
    .venv/bin/python tools/bench/learning_report.py --minutes 2 --out runs/learning_quick
    .venv/bin/python tools/bench/learning_report.py --checkpoint CKPT --metrics-csv CSV    # score a finished run
    .venv/bin/python tools/bench/learning_report.py --set model.init_args.lr=5e-4          # any config override

Training is ``unisplat fit`` on the config (``--config``, default configs/pretrain/tiny.yaml) with
``max_time`` = the budget and no step limit; because the number of steps a budget buys is not known in
advance, the warm-up + cosine schedule is driven by wall-clock progress instead of the config's
``total_steps`` (warm-up still counts steps). Scoring runs the evaluation protocol task
(:class:`~unisplat.tasks.eval_protocol.EvalProtocolTask`, the code path of ``unisplat test``) on the chosen split
once — :class:`~unisplat.tasks.baselines.ScoringProtocol` scores depth median-aligned and unaligned in the same
pass — and the baselines through the same ``unisplat.metrics``:

=====================  ==================================================  =========================================
metric                 model                                               baseline
=====================  ==================================================  =========================================
context-view PSNR      G_app render at C_final                             per-image mean colour image
target-view PSNR       G_app render at the GT target pose, C_final frame   the target image's mean colour
depth AbsRel           ED of G_app and point-head z, median-aligned / not  constant depth: aligned → the image's own
                                                                           median; unaligned → the training median
C_final rotation err.  relative rotation of view 1 to view 0 (degrees)     identity relative pose
semantic accuracy      OVSS pixel accuracy through the text encoder        the training split's majority class
=====================  ==================================================  =========================================

Outputs under ``--out`` (each file written atomically): ``learning_report.json``, ``learning_report.md``,
``curves.json`` and ``curves.svg`` (from the run's CSVLogger ``metrics.csv``), the protocol's own
``protocol/results.{json,md}``, and the training run (``train/version_N``). On the shared 2-core CPU every
timing depends on what else runs; the report records the load average before and after.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch

from unisplat.data.shards import read_index
from unisplat.files import write_text_atomic
from unisplat.tasks.baselines import (  # noqa: F401  (CLEAR_MARGIN and the scoring, shared with `unisplat verdict`)
    CLEAR_MARGIN, baselines, checkpoint_image_size, comparison_rows, eval_datamodule, model_scores, protocol,
    training_constants,
)

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_CONFIG = ROOT / "configs" / "pretrain" / "tiny.yaml"
CURVE_KEYS = (
    "train/loss/total", "train/loss/l1", "train/loss/sem", "train/loss/pose", "train/loss/point",
    "train/loss/recalib_geo", "train/loss/recalib_sem", "train/loss/recalib_depth", "train/loss/imp",
    "train/psnr", "train/recalib/valid_fraction", "val/psnr", "val/loss/total", "time/elapsed_min",
)  # fmt: skip


# ---- files ----------------------------------------------------------------------------------------------------
def _finite(value: Any) -> Any:
    """JSON-safe floats (NaN / inf → None), recursively."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


# ---- training ------------------------------------------------------------------------------------------------
class WallClockSchedule(L.Callback):
    """Warm-up then cosine to ``min_lr_ratio`` over the wall-clock budget instead of ``total_steps``; logs the
    elapsed training time as ``time/elapsed_min`` (steps per minute show the CPU contention).

    The warm-up is the task's ``warmup_steps``, or, when it sets ``warmup_fraction`` (a fraction of a step count a
    time budget does not have), that fraction of the wall-clock budget, the cosine then running over the rest."""

    def __init__(self, seconds: float) -> None:
        self.seconds = float(seconds)
        self.start = time.monotonic()
        self.warmup, self.floor, self.warmup_fraction = 0, 0.0, None

    def factor(self, step: int) -> float:
        progress = min(1.0, (time.monotonic() - self.start) / self.seconds)
        if self.warmup_fraction is not None:
            if progress < self.warmup_fraction:
                return max(progress / self.warmup_fraction, 1e-3)
            progress = (progress - self.warmup_fraction) / (1.0 - self.warmup_fraction)
        elif step < self.warmup:
            return (step + 1) / self.warmup
        return self.floor + (1.0 - self.floor) * 0.5 * (1.0 + math.cos(math.pi * progress))

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        hp = pl_module.hparams
        self.warmup, self.floor = int(hp.get("warmup_steps", 0)), float(hp.get("min_lr_ratio", 0.0))
        fraction = hp.get("warmup_fraction")
        self.warmup_fraction = None if fraction is None else float(fraction)
        self.start = time.monotonic()
        for config in trainer.lr_scheduler_configs:
            config.scheduler.lr_lambdas = [self.factor] * len(config.scheduler.lr_lambdas)

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, *args: Any) -> None:
        pl_module.log("time/elapsed_min", (time.monotonic() - self.start) / 60.0, on_step=True, on_epoch=False)


def train(config: Path, seconds: float, out: Path, overrides: list[str]) -> dict[str, Any]:
    """``unisplat fit`` of ``config`` for ``seconds`` of wall time; returns checkpoint, metrics.csv and timing.

    Trains through :func:`unisplat.cli.make_cli`, the CLI ``unisplat fit`` is (its non-finite guard, config
    check, resume state and safe checkpoint IO included), not a second, bare LightningCLI."""
    from unisplat.cli import make_cli

    s = int(round(seconds))
    args = [
        "--config", str(config), f"--trainer.max_time=00:{s // 3600:02d}:{s % 3600 // 60:02d}:{s % 60:02d}",
        "--trainer.max_steps=-1", f"--trainer.default_root_dir={out}", f"--trainer.logger.init_args.save_dir={out}",
        "--trainer.logger.init_args.name=train", "--trainer.enable_progress_bar=false",
        *[f"--{o}" for o in overrides],
    ]  # fmt: skip
    cli = make_cli(args, run=False)
    cli.trainer.callbacks.append(WallClockSchedule(seconds))
    load_before, start = os.getloadavg(), time.perf_counter()
    cli.trainer.fit(cli.model, datamodule=cli.datamodule)
    wall = time.perf_counter() - start
    ckpt = cli.trainer.checkpoint_callback.last_model_path or cli.trainer.checkpoint_callback.best_model_path
    steps = int(cli.trainer.global_step)
    return {
        "checkpoint": ckpt,
        "metrics_csv": str(Path(cli.trainer.logger.log_dir) / "metrics.csv"),
        "config": str(config),
        "overrides": overrides,
        "budget_s": seconds,
        "wall_s": wall,
        "steps": steps,
        "s_per_step": wall / max(1, steps),
        "threads": torch.get_num_threads(),
        "loadavg_before": list(load_before),
        "loadavg_after": list(os.getloadavg()),
        "data_root": str(cli.datamodule.hparams.get("root")),
        "image_size": list(cli.datamodule.hparams.get("image_size") or []),
    }


# ---- curves --------------------------------------------------------------------------------------------------
def read_curves(metrics_csv: str | Path) -> dict[str, list[list[float]]]:
    """``{column: [[step, value], ...]}`` for :data:`CURVE_KEYS` present in a CSVLogger ``metrics.csv``."""
    curves: dict[str, list[list[float]]] = {}
    with open(metrics_csv, newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            for key in CURVE_KEYS:
                value = row.get(key)
                if value not in (None, "") and row.get("step") not in (None, ""):
                    curves.setdefault(key, []).append([float(row["step"]), float(value)])
    return curves


def curves_svg(curves: dict[str, list[list[float]]], cols: int = 3, w: int = 300, h: int = 170) -> str:
    """Small multiples of the curves as a self-contained SVG (one panel per metric, min/max labelled)."""
    keys = [k for k in CURVE_KEYS if k in curves]
    rows = max(1, math.ceil(len(keys) / cols))
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{cols * w}" height="{rows * h}" font-size="11" '
             'font-family="sans-serif">', '<rect width="100%" height="100%" fill="white"/>']  # fmt: skip
    for i, key in enumerate(keys):
        x0, y0 = (i % cols) * w, (i // cols) * h
        pts = np.asarray(curves[key], dtype=float)
        sx, sy = pts[:, 0], pts[:, 1]
        lo, hi = float(sy.min()), float(sy.max())
        span_x, span_y = max(float(sx.max() - sx.min()), 1e-9), max(hi - lo, 1e-9)
        px = x0 + 40 + (sx - sx.min()) / span_x * (w - 55)
        py = y0 + h - 25 - (sy - lo) / span_y * (h - 50)
        line = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(px, py))
        parts += [
            f'<rect x="{x0 + 40}" y="{y0 + 25}" width="{w - 55}" height="{h - 50}" fill="none" stroke="#ccc"/>',
            f'<text x="{x0 + 40}" y="{y0 + 16}">{key}</text>',
            f'<text x="{x0 + 2}" y="{y0 + 30}">{hi:.3g}</text>',
            f'<text x="{x0 + 2}" y="{y0 + h - 25}">{lo:.3g}</text>',
            f'<text x="{x0 + w - 60}" y="{y0 + h - 8}">step {int(sx.max())}</text>',
            f'<polyline points="{line}" fill="none" stroke="#1f77b4" stroke-width="1.2"/>',
        ]
    parts.append("</svg>")
    return "\n".join(parts) + "\n"


def curve_summary(curves: dict[str, list[list[float]]], window: int = 5) -> dict[str, dict[str, float]]:
    """Mean of the first and last ``window`` logged values of each curve."""
    out = {}
    for key, pts in curves.items():
        values = [v for _, v in pts]
        out[key] = {"first": float(np.mean(values[:window])), "last": float(np.mean(values[-window:])),
                    "points": len(values)}  # fmt: skip
    return out


def steps_per_minute(curves: dict[str, list[list[float]]]) -> list[int]:
    """Training steps completed in each minute of the run (from ``time/elapsed_min``): the CPU's contention."""
    points = curves.get("time/elapsed_min", [])
    if not points:
        return []
    counts = [0] * (int(max(t for _, t in points)) + 1)
    previous = -1.0  # the logged step is 0-based: step k means k + 1 steps done
    for step, t in points:
        counts[int(t)] += int(step - previous)
        previous = step
    return counts


# ---- report --------------------------------------------------------------------------------------------------
def _fmt(value: Any, digits: int = 3) -> str:
    return "–" if value is None else f"{value:.{digits}g}" if abs(value) < 1 else f"{value:.2f}"


def report_markdown(report: dict[str, Any]) -> str:
    t, c = report.get("training") or {}, report["constants"]
    lines = ["# UniSplat learning report", ""]
    if t:
        lines += [
            f"- config `{t['config']}` {' '.join(t['overrides'])}; budget {t['budget_s'] / 60:.1f} min, "
            f"{t['steps']} steps in {t['wall_s'] / 60:.1f} min ({t['s_per_step']:.2f} s/step, {t['threads']} threads; "
            f"load average {t['loadavg_before'][0]:.2f} → {t['loadavg_after'][0]:.2f} on {os.cpu_count()} cores)",
        ]
    if report.get("steps_per_minute"):
        lines.append(f"- training steps per minute of the run: {report['steps_per_minute']}")
    lines += [
        f"- checkpoint `{report['checkpoint']}`; {report['model']['num_scenes']} scenes of the `{report['split']}` "
        f"split, context views from its evaluation_index.json",
        f"- baselines: mean colour of each image; constant depth {c['median_depth']:.3f} (training median) — "
        f"median alignment turns any constant into the image's own median; identity relative pose; majority "
        f"class `{c['majority_name']}` of the training labels",
        "- 'clearly': PSNR ≥ +1 dB, AbsRel and rotation error ≤ 0.8× the baseline, accuracy / mIoU ≥ +0.05",
        "", "| metric | model | baseline | clearly better |", "|---|---|---|---|",
    ]  # fmt: skip
    for row in report["comparison"]:
        lines.append(f"| {row['metric']} | {_fmt(row['model'])} | {_fmt(row['baseline'])} | "
                     f"{'yes' if row['clearly_better'] else '**no**'} |")  # fmt: skip
    lines += ["", f"C_final pose AUC@5/10/20: {report['model']['pose_auc_C_final']}; target-view PSNR "
              f"{_fmt(report['model']['target_psnr'])} dB.", "", "## Curves (mean of the first / last 5 logged values)",
              "", "| curve | first | last |", "|---|---|---|"]  # fmt: skip
    for key, s in report["curves"].items():
        lines.append(f"| {key} | {_fmt(s['first'])} | {_fmt(s['last'])} |")
    lines += ["", "![curves](curves.svg)", ""]
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="pretraining config (default: tiny)")
    p.add_argument("--minutes", type=float, default=10.0, help="training wall-clock budget")
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "learning_report", help="report folder")
    p.add_argument("--split", default="val", choices=("val", "test"), help="split scored")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override in LightningCLI's dotted form, e.g. model.init_args.lr=5e-4 (repeatable)")
    p.add_argument("--checkpoint", help="score this checkpoint instead of training")
    p.add_argument("--metrics-csv", help="the CSVLogger metrics.csv of --checkpoint's run (for the curves)")
    p.add_argument("--data-root", type=Path, help="synthetic data root for scoring (default: the config's)")
    p.add_argument("--image-size", type=int, nargs=2, default=None,
                   help="scoring resolution (default: the config's, else the checkpoint's)")
    p.add_argument("--batch", type=int, default=8, help="evaluation batch size")
    p.add_argument("--no-pnp", action="store_true", help="skip the protocol's PnP pose rows (faster)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    training = None
    if args.checkpoint is None:
        training = train(args.config, args.minutes * 60.0, args.out, args.overrides)
        checkpoint, metrics_csv = training["checkpoint"], training["metrics_csv"]
    else:
        checkpoint, metrics_csv = args.checkpoint, args.metrics_csv
    root = args.data_root or Path(training["data_root"] if training else "data/synth")
    size = args.image_size or (training["image_size"] if training else None)
    if not size:  # score the model at its own size, as `unisplat verdict` does
        size = checkpoint_image_size(checkpoint)
    results = protocol(checkpoint, eval_datamodule(root, args.split, size, args.batch), args.out / "protocol",
                       pnp=not args.no_pnp)  # fmt: skip
    constants = training_constants(root)
    classes = read_index(root / args.split)["classes"]
    base = baselines(eval_datamodule(root, args.split, size, args.batch), constants, len(classes))
    model = model_scores(results)
    curves = read_curves(metrics_csv) if metrics_csv and Path(metrics_csv).is_file() else {}
    report = _finite({
        "schema": "unisplat-learning-report-v1", "checkpoint": str(checkpoint), "split": args.split,
        "training": training, "constants": constants, "model": model, "baseline": base,
        "comparison": comparison_rows(model, base), "curves": curve_summary(curves),
        "steps_per_minute": steps_per_minute(curves),
    })  # fmt: skip
    write_text_atomic(args.out / "curves.json", json.dumps(curves) + "\n")
    write_text_atomic(args.out / "curves.svg", curves_svg(curves) if curves else "<svg xmlns='http://www.w3.org/2000/svg'/>\n")
    write_text_atomic(args.out / "learning_report.json", json.dumps(report, indent=2, allow_nan=False) + "\n")
    markdown = report_markdown(report)
    write_text_atomic(args.out / "learning_report.md", markdown)
    print(markdown, flush=True)
    print(f"report: {args.out / 'learning_report.md'}\n        {args.out / 'learning_report.json'}", flush=True)
    return report


if __name__ == "__main__":
    main()
