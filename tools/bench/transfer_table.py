"""The transfer table (issue 17 item 5): does UniSplat pretraining help the downstream tasks?

On the synthetic set, at equal steps, every downstream task — depth (DPT head), NVS, OVSS, pose and the two
linear probes — is fine-tuned with its tiny config from the tiny pretraining checkpoint and from random
initialisation, over several seeds, then scored on the test split by ``unisplat test``; the table prints
mean ± std (over seeds) of each metric next to its trivial baseline.

    OMP_NUM_THREADS=2 .venv/bin/python tools/bench/transfer_table.py --pretrained CKPT --steps 100 --seeds 3
    .venv/bin/python tools/bench/transfer_table.py --pretrain-steps 200 --steps 100     # pretrain first
    .venv/bin/python tools/bench/transfer_table.py --smallest --out runs/transfer_smoke  # the slow test's setting

Every run is the real CLI (``unisplat fit`` then ``unisplat test --ckpt_path``, in this process): the
configs under ``configs/downstream/<task>_tiny.yaml`` with ``--trainer.max_steps`` = ``--model.total_steps``
= ``--steps``, ``--seed_everything`` = the seed, and ``--model.pretrained`` = the checkpoint or nothing.
Validation is switched off (it does not change the weights); each run's Rerun task view stays on. A cell whose
``results.json`` exists is not rerun (resumable).

Trivial baselines, through the same ``unisplat.metrics`` on the same test views (the learning report's
functions, :mod:`unisplat.tasks.baselines`):

- depth rel / τ: constant depth (median-aligned: the image's own median; unaligned: the training median);
- NVS PSNR: each image's own mean colour (target views for the target rows, context views for the context row);
- OVSS / probe mIoU, Acc.: the training split's majority class;
- pose: the identity relative pose (AUC: its translation direction is undefined, error 90°, so AUC 0;
  mean rotation error: the ground-truth rotation angle).

Outputs under ``--out`` (written atomically): ``transfer_table.json`` (every run's numbers, settings, load
average, wall time) and ``transfer_table.md``. The machine is shared: the load average is recorded.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from pathlib import Path
from typing import Any

import torch
import yaml

from unisplat import dotted
from unisplat.cli import main as cli_main
from unisplat.data.shards import read_index
from unisplat.data.synthetic import DEFAULT_SCENES_PER_SPLIT
from unisplat.files import write_text_atomic

from unisplat.tasks.baselines import baselines, eval_datamodule, training_constants

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs" / "downstream"
PRETRAIN_CONFIG = ROOT / "configs" / "pretrain" / "tiny.yaml"
TASKS = ("depth", "probe_depth", "nvs", "ovss", "probe_seg", "pose")
INITS = ("pretrained", "random")
SMALLEST = {"train": 4, "val": 1, "test": 4}


# metric label, path in results.json, higher is better, baseline key (in the baselines dict) or None
METRICS: dict[str, list[tuple[str, str, bool, str | None]]] = {
    "depth": [("rel (median-aligned) ↓", "source.depth.median.rel", False, "depth_rel_median"),
              ("τ (median-aligned) ↑", "source.depth.median.tau", True, None),
              ("rel (unaligned) ↓", "source.depth.none.rel", False, "depth_rel_none")],
    "probe_depth": [("rel (median-aligned) ↓", "source.depth.median.rel", False, "depth_rel_median"),
                    ("rel (unaligned) ↓", "source.depth.none.rel", False, "depth_rel_none")],
    "nvs": [("target PSNR ↑", "target.nvs.psnr", True, "target_psnr"),
            ("target SSIM ↑", "target.nvs.ssim", True, None),
            ("context PSNR ↑", "source.nvs.psnr", True, "psnr")],
    "ovss": [("source mIoU ↑", "source.ovss.miou", True, "miou"),
             ("source Acc. ↑", "source.ovss.acc", True, "acc"),
             ("target mIoU ↑", "target.ovss.miou", True, "target_miou")],
    "probe_seg": [("mIoU ↑", "source.segmentation.miou", True, "miou"),
                  ("Acc. ↑", "source.segmentation.acc", True, "acc")],
    "pose": [("C_final AUC@5 ↑", "pose.C_final.overall.auc5", True, "auc"),
             ("C_final AUC@20 ↑", "pose.C_final.overall.auc20", True, "auc"),
             ("C_final rot. err. (°) ↓", "pose_errors.C_final.rot_deg", False, "rot_deg")],
}  # fmt: skip


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def synthetic_arg(scenes: dict[str, int], views: int) -> str:
    return json.dumps({"scenes_per_split": scenes, "views": views, "res": 64})


def common_args(config: Path, out: Path, data_root: Path, synthetic: str, batch_size: int) -> list[str]:
    return [
        "--config", str(config), f"--trainer.default_root_dir={out}", f"--trainer.logger.init_args.save_dir={out}",
        "--trainer.logger.init_args.name=run", f"--data.root={data_root}", f"--data.synthetic={synthetic}",
        f"--data.batch_size={batch_size}", "--trainer.max_time=null",
    ]  # fmt: skip


def pretrain(args: argparse.Namespace, synthetic: str) -> str:
    """``unisplat fit`` of configs/pretrain/tiny.yaml for ``--pretrain-steps`` (resumable: reuses last.ckpt)."""
    out = args.out / "pretrain"
    found = sorted(out.rglob("last.ckpt"))
    if found:
        return str(found[-1])
    cli_main([
        "fit", *common_args(PRETRAIN_CONFIG, out, args.data_root, synthetic, args.batch_size),
        f"--trainer.max_steps={args.pretrain_steps}", f"--model.total_steps={args.pretrain_steps}",
        "--trainer.limit_val_batches=0", f"--seed_everything={args.pretrain_seed}",
    ])  # fmt: skip
    return str(sorted(out.rglob("last.ckpt"))[-1])


def run_cell(args: argparse.Namespace, task: str, init: str, seed: int, checkpoint: str, synthetic: str) -> dict[str, Any]:
    """Fine-tune one (task, init, seed) cell and test it; its results.json (reused when present)."""
    cell = args.out / "cells" / f"{task}-{init}-seed{seed}"
    results_path = cell / "results" / "results.json"
    if results_path.is_file():
        return json.loads(results_path.read_text())
    config = CONFIGS / f"{task}_tiny.yaml"
    base = common_args(config, cell, args.data_root, synthetic, args.batch_size)
    fit = [
        "fit", *base, f"--trainer.max_steps={args.steps}", f"--model.total_steps={args.steps}",
        f"--model.warmup_steps={max(1, args.steps // 10)}", f"--seed_everything={seed}", "--trainer.limit_val_batches=0",
        "--model.print_results=false", "--trainer.enable_progress_bar=false",
    ]  # fmt: skip
    if init == "pretrained":
        fit.append(f"--model.pretrained={checkpoint}")
    start = time.perf_counter()
    cli_main(fit)
    last = sorted(cell.rglob("last.ckpt"))[-1]
    cli_main(["test", *base, f"--ckpt_path={last}", f"--model.results_dir={cell / 'results'}",
              "--model.print_results=false", "--trainer.enable_progress_bar=false"])  # fmt: skip
    results = json.loads(results_path.read_text())
    results["transfer"] = {"seconds": time.perf_counter() - start, "steps": args.steps, "seed": seed, "init": init}
    write_text_atomic(results_path, json.dumps(results, indent=2, default=str))
    return results


def config_image_size(task: str) -> list[int] | None:
    """``data.init_args.image_size`` of ``configs/downstream/<task>_tiny.yaml`` (None: the shards' own size)."""
    config = yaml.safe_load((CONFIGS / f"{task}_tiny.yaml").read_text())
    size = config.get("data", {}).get("init_args", {}).get("image_size")
    return None if size is None else [int(x) for x in size]


def baseline_values(args: argparse.Namespace) -> dict[str, Any]:
    """The trivial baselines on the test split (the learning report's functions) plus identity-pose AUC, at the
    image size the tasks' configs test at (they must agree: the baselines are one set of views)."""
    classes = read_index(args.data_root / "train")["classes"]
    sizes = {task: config_image_size(task) for task in args.tasks}
    if len({None if s is None else tuple(s) for s in sizes.values()}) > 1:
        raise ValueError(f"transfer_table: the task configs test at different image sizes {sizes}; run them apart")
    dm = eval_datamodule(args.data_root, "test", next(iter(sizes.values())), args.batch_size)
    constants = training_constants(args.data_root)
    base = baselines(dm, constants, len(classes))
    return {
        "psnr": base["psnr"], "target_psnr": base.get("target_psnr"), "depth_rel_median": base["depth_rel"]["median"], "depth_rel_none": base["depth_rel"]["none"],
        "miou": base["ovss"]["miou"], "acc": base["ovss"]["acc"], "rot_deg": base["rot_deg"]["mean"],
        "target_miou": None if base["ovss_target"] is None else base["ovss_target"]["miou"],
        "auc": 0.0,  # identity: zero translation has no direction (error 90° > every threshold)
        "constants": constants,
    }  # fmt: skip


def summarise(values: list[float | None]) -> dict[str, Any]:
    xs = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not xs:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": statistics.fmean(xs), "std": statistics.stdev(xs) if len(xs) > 1 else 0.0, "n": len(xs)}


def verdict(pre: dict[str, Any], rand: dict[str, Any], higher: bool) -> str:
    """``helps`` / ``hurts`` when the means differ by more than the larger std, else ``within noise``."""
    if pre["mean"] is None or rand["mean"] is None:
        return "–"
    delta = pre["mean"] - rand["mean"]
    noise = max(pre["std"] or 0.0, rand["std"] or 0.0)
    if abs(delta) <= noise or delta == 0:
        return "within noise"
    return "helps" if (delta > 0) == higher else "hurts"


def table(cells: dict[str, dict[str, list[dict[str, Any]]]], base: dict[str, Any]) -> list[dict[str, Any]]:
    rows = []
    for task, by_init in cells.items():
        for label, path, higher, base_key in METRICS[task]:
            pre = summarise([dotted.get(r, path) for r in by_init["pretrained"]])
            rand = summarise([dotted.get(r, path) for r in by_init["random"]])
            rows.append({
                "task": task, "metric": label, "pretrained": pre, "random": rand,
                "baseline": base.get(base_key) if base_key else None, "verdict": verdict(pre, rand, higher),
            })  # fmt: skip
    return rows


def _pm(s: dict[str, Any], digits: int) -> str:
    return "–" if s["mean"] is None else f"{s['mean']:.{digits}f} ± {s['std']:.{digits}f}"


def markdown(report: dict[str, Any]) -> str:
    st = report["settings"]
    lines = [
        "# Transfer table: UniSplat pretraining vs random initialisation (synthetic set)",
        "",
        f"{st['steps']} fine-tuning steps per run (batch {st['batch_size']}), seeds {st['seeds']}, pretraining "
        f"checkpoint {st['pretrained']}; test split {st['test_scenes']} scenes. Mean ± std over seeds; "
        "'helps' / 'hurts' = the means differ by more than the larger std.",
        "",
        "| task | metric | pretrained | random init | trivial baseline | pretraining |",
        "|---|---|---|---|---|---|",
    ]
    for row in report["rows"]:
        digits = 4 if any(k in row["metric"] for k in ("mIoU", "Acc", "SSIM", "AUC")) else 2
        b = "–" if row["baseline"] is None else f"{row['baseline']:.{digits}f}"
        lines.append(f"| {row['task']} | {row['metric']} | {_pm(row['pretrained'], digits)} | "
                     f"{_pm(row['random'], digits)} | {b} | {row['verdict']} |")  # fmt: skip
    lines += [
        "",
        f"Machine: {report['machine']}; load average before {report['load_before']}, after {report['load_after']}; "
        f"wall time {report['seconds'] / 60:.1f} min.",
        "Baselines: constant depth (aligned: own median; unaligned: training median), each image's own mean "
        "colour, majority class, identity relative pose (AUC 0: no translation direction).",
        "",
    ]
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "transfer_table")
    p.add_argument("--pretrained", type=str, default=None, help="tiny pretraining checkpoint; default: pretrain first")
    p.add_argument("--pretrain-steps", type=int, default=200, help="steps of that pretraining (without --pretrained)")
    p.add_argument("--pretrain-seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=100, help="fine-tuning steps of every run")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--data-root", type=Path, default=None, help="synthetic set (default <out>/synth, generated)")
    p.add_argument("--scenes", type=str, default=None,
                   help='JSON scenes per split, e.g. {"train": 64, "val": 4, "test": 16}; default the configs\' set')  # fmt: skip
    p.add_argument("--views", type=int, default=4)
    p.add_argument("--smallest", action="store_true", help="smoke setting: 4/1/4 scenes, 2 steps, 2 seeds")
    args = p.parse_args(argv)
    if args.smallest:
        args.scenes, args.steps, args.seeds, args.pretrain_steps = json.dumps(SMALLEST), 2, 2, 2
        args.batch_size = 1
    args.data_root = args.data_root or args.out / "synth"
    if args.steps < 1 or args.seeds < 1 or args.pretrain_steps < 1:
        p.error("--steps, --seeds and --pretrain-steps must be >= 1")
    return args


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    scenes = json.loads(args.scenes) if args.scenes else dict(DEFAULT_SCENES_PER_SPLIT)
    synthetic = synthetic_arg(scenes, args.views)
    start, load_before = time.perf_counter(), load()
    checkpoint = args.pretrained or pretrain(args, synthetic)
    if not Path(checkpoint).is_file():
        raise FileNotFoundError(f"transfer_table: --pretrained {checkpoint} is not a file")
    cells: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for task in args.tasks:
        cells[task] = {init: [run_cell(args, task, init, seed, checkpoint, synthetic) for seed in range(args.seeds)]
                       for init in INITS}  # fmt: skip
    base = baseline_values(args)
    report = {
        "settings": {"steps": args.steps, "seeds": list(range(args.seeds)), "batch_size": args.batch_size,
                     "pretrained": checkpoint, "scenes": scenes, "test_scenes": scenes.get("test"), "tasks": args.tasks,
                     "torch_threads": torch.get_num_threads()},
        "machine": f"{os.cpu_count()} CPU cores, no GPU, torch threads {torch.get_num_threads()}",
        "load_before": load_before, "load_after": load(), "seconds": time.perf_counter() - start,
        "baselines": base, "rows": table(cells, base),
        "runs": {t: {i: [r.get("transfer") for r in rs] for i, rs in by.items()} for t, by in cells.items()},
    }  # fmt: skip
    write_text_atomic(args.out / "transfer_table.json", json.dumps(report, indent=2, default=str))
    text = markdown(report)
    write_text_atomic(args.out / "transfer_table.md", text)
    print(text, flush=True)
    return report


if __name__ == "__main__":
    main()
