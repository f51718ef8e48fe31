"""EmbodiedScan-style transfer table (issue 20 item 4): does UniSplat pretraining help occupancy and grounding?

On the synthetic set, at equal steps, the occupancy and grounding tasks are fine-tuned with their tiny configs
(``configs/downstream/{occupancy,grounding}_tiny.yaml``) from the tiny pretraining checkpoint and from random
initialisation, over several seeds, then scored on the test split by ``unisplat test``; the table prints
mean ± sample std (over seeds) next to the trivial baselines.

    OMP_NUM_THREADS=2 .venv/bin/python tools/bench/transfer_embodied.py --pretrained CKPT --steps 60 --seeds 3
    .venv/bin/python tools/bench/transfer_embodied.py --pretrain-minutes 10 --steps 60     # pretrain tiny.yaml first

Every run is the real CLI in this process: ``unisplat fit`` with ``--trainer.max_steps`` = ``--model.total_steps``
= ``--steps`` (no time cap, validation off: it does not change the weights), ``--seed_everything`` = the seed and
``--model.pretrained`` = the checkpoint or nothing; then ``unisplat test --ckpt_path``. A cell whose
``results.json`` exists is not rerun (resumable). Each cell records the step it reached.

Trivial baselines, through the same ``unisplat.metrics`` on the same test scenes:

- occupancy: the all-empty grid (geometry IoU 0, every class IoU 0); the per-voxel majority label of the
  training split ("majority-class grid": the room layout is centred, so floor/ceiling/walls are predictable);
  the single most frequent occupied class everywhere;
- grounding (ground-truth candidates, the labelled oracle setting): a random candidate of the target's class
  picks the target with probability 1 / (1 + distractors) — its expected top-1 accuracy is the mean of that
  over the prompts (at both IoU thresholds: objects never overlap, so a distractor's IoU with the target is 0);
  a random candidate among all boxes: mean 1 / (number of boxes). Under the top-10 rule every method scores 1
  (at most 10 objects per room), so the table's grounding columns are top-1.

Outputs under ``--out`` (written atomically): ``transfer_embodied.json`` (every run's numbers, settings, load
average, wall time) and ``transfer_embodied.md``. The machine is shared: the load average is recorded.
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

import numpy as np
import torch

from unisplat.cli import main as cli_main
from unisplat.data.shards import class_counts, index_urls, iter_shard, read_evaluation_index, read_index
from unisplat.files import write_text_atomic
from unisplat.lifting import VoxelGrid
from unisplat.metrics.occupancy import OccupancyMetric, occupancy_grid

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs" / "downstream"
PRETRAIN_CONFIG = ROOT / "configs" / "pretrain" / "tiny.yaml"
TASKS = ("occupancy", "grounding")
INITS = ("pretrained", "random")
# label, key path in results.json
METRICS = {
    "occupancy": [("mIoU ↑", ("occupancy", "miou")), ("geometry IoU ↑", ("occupancy", "geometry_iou"))],
    "grounding": [("top-1 acc@0.25 ↑", ("grounding", "overall", "top1_0.25")),
                  ("top-1 acc@0.5 ↑", ("grounding", "overall", "top1_0.50")),
                  ("top-10 acc@0.25", ("grounding", "overall", "acc_0.25")),
                  ("top-10 acc@0.5", ("grounding", "overall", "acc_0.50"))],
}  # fmt: skip


def _get(tree: Any, path: tuple[str, ...]) -> Any:
    for key in path:
        if not isinstance(tree, dict) or key not in tree:
            return None
        tree = tree[key]
    return tree


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def pretrain(minutes: float, out: Path, data_args: list[str]) -> str:
    """Train configs/pretrain/tiny.yaml for ``minutes`` (its own step limit applies too); returns last.ckpt."""
    run = out / "pretrain"
    existing = sorted(run.rglob("last.ckpt"))
    if existing:
        return str(existing[-1])
    cli_main(["fit", "--config", str(PRETRAIN_CONFIG), f"--trainer.max_time=00:00:{int(minutes):02d}:{int(minutes % 1 * 60):02d}",
              f"--trainer.default_root_dir={run}", f"--trainer.logger.init_args.save_dir={run}", *data_args])  # fmt: skip
    return str(sorted(run.rglob("last.ckpt"))[-1])


def run_cell(task: str, init: str, seed: int, args: argparse.Namespace, pretrained: str, data_args: list[str]) -> dict:
    """fit + test of one (task, init, seed); results.json's numbers plus the steps reached and wall time."""
    cell = args.out / task / init / f"seed_{seed}"
    done = cell / "cell.json"
    if done.is_file():
        return json.loads(done.read_text())
    config = str(CONFIGS / f"{task}_tiny.yaml")
    common = ["--config", config, f"--seed_everything={seed}", f"--trainer.default_root_dir={cell}",
              f"--trainer.logger.init_args.save_dir={cell}", f"--data.batch_size={args.batch_size}",
              "--model.print_results=false", *data_args]  # fmt: skip
    fit = ["fit", *common, f"--trainer.max_steps={args.steps}", f"--model.total_steps={args.steps}",
           "--trainer.max_time=null", "--trainer.limit_val_batches=0"]  # fmt: skip
    if init == "pretrained":
        fit.append(f"--model.pretrained={pretrained}")
    start = time.time()
    cli_main(fit)
    last = sorted(cell.rglob("last.ckpt"))[-1]
    steps = int(torch.load(last, map_location="cpu", weights_only=True)["global_step"])
    cli_main(["test", *common, f"--ckpt_path={last}", f"--model.results_dir={cell / 'test'}"])
    results = json.loads((cell / "test" / "results.json").read_text())
    record = {"task": task, "init": init, "seed": seed, "global_step": steps, "wall_s": round(time.time() - start, 1),
              "load_after": _load(), "metrics": {label: _get(results, path) for label, path in METRICS[task]},
              "results": results}  # fmt: skip
    write_text_atomic(done, json.dumps(record, indent=2))
    return record


def _scenes(root: Path, split: str, scored: bool = False):
    """The split's samples; ``scored``: only those the index sampler scores (a non-null entry of the split's
    evaluation_index.json, as the occupancy and grounding configs test), so the baselines see the models' scenes."""
    class_args = class_counts(read_index(root / split))
    entries = read_evaluation_index(root / split) if scored else None
    for url in index_urls(root / split):
        for sample in iter_shard(url, **class_args):
            if entries is None or entries.get(sample["__key__"]) is not None:
                yield sample


def occupancy_baselines(root: Path) -> dict[str, dict[str, float]]:
    """All-empty, per-voxel training majority and constant most-frequent-class grids, scored on the test split."""
    meta = read_index(root / "train")
    k = len(meta.get("occupancy_classes", meta["classes"]))
    counts, grid = None, None
    for sample in _scenes(root, "train"):
        grid = grid or VoxelGrid.from_meta(sample["meta"]["occupancy_grid"], f"{sample['__key__']}: occupancy_grid")
        counts = torch.zeros(*grid.dims, k + 1, dtype=torch.long) if counts is None else counts
        g = occupancy_grid(torch.from_numpy(sample["occ"].astype(np.int64)), grid.dims)
        counts += torch.nn.functional.one_hot(g.clamp_max(k), k + 1)
    per_voxel = counts.argmax(-1)
    constant = int(counts[..., 1:].sum((0, 1, 2)).argmax()) + 1
    metrics = {name: OccupancyMetric(k) for name in ("all_empty", "voxel_majority", "constant_class")}
    for sample in _scenes(root, "test", scored=True):
        gt = occupancy_grid(torch.from_numpy(sample["occ"].astype(np.int64)), grid.dims)[None]
        metrics["all_empty"].update(torch.zeros_like(gt), gt)
        metrics["voxel_majority"].update(per_voxel[None], gt)
        metrics["constant_class"].update(torch.full_like(gt, constant), gt)
    out = {}
    for name, metric in metrics.items():
        s = metric.compute()
        out[name] = {"mIoU ↑": s["miou"], "geometry IoU ↑": s["geometry_iou"]}
    out["constant_class"]["class"] = meta["classes"][constant - 1]
    return out


def grounding_baselines(root: Path) -> dict[str, dict[str, float]]:
    """Expected top-1 accuracy of a random same-class candidate and of a random candidate, on the test prompts."""
    same, any_box, n = 0.0, 0.0, 0
    for sample in _scenes(root, "test", scored=True):
        for item in sample.get("refer", []):
            same += 1.0 / (1 + int(item["distractors"]))
            any_box += 1.0 / len(sample["boxes"])
            n += 1
    rows = {"random_same_class": same / n, "random_candidate": any_box / n}
    return {name: {"top-1 acc@0.25 ↑": v, "top-1 acc@0.5 ↑": v, "top-10 acc@0.25": 1.0, "top-10 acc@0.5": 1.0}
            for name, v in rows.items()} | {"_prompts": n}  # fmt: skip


def _mean_std(values: list[float]) -> str:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    if not vals:
        return "–"
    std = statistics.stdev(vals) if len(vals) > 1 else 0.0
    return f"{statistics.mean(vals):.4f} ± {std:.4f}"


def table(report: dict[str, Any]) -> str:
    lines = ["# Transfer to EmbodiedScan-style tasks (synthetic set)", ""]
    s = report["settings"]
    lines += [f"Fine-tuned {s['steps']} steps (batch {s['batch_size']}), {s['seeds']} seeds, from `{s['pretrained']}` "
              f"vs random initialisation; mean ± sample std over seeds. Machine: {s['machine']}; load average "
              f"{report['load_before']} → {report['load_after']}; wall {report['wall_min']:.1f} min.", ""]  # fmt: skip
    for task in TASKS:
        labels = [label for label, _ in METRICS[task]]
        lines += [f"## {task}", "", "| row | " + " | ".join(labels) + " | steps |", "|---|" + "---:|" * (len(labels) + 1)]
        for init in INITS:
            cells = [c for c in report["cells"] if c["task"] == task and c["init"] == init]
            vals = [_mean_std([c["metrics"][label] for c in cells]) for label in labels]
            steps = ",".join(str(c["global_step"]) for c in cells)
            lines.append(f"| UniSplat {init} | " + " | ".join(vals) + f" | {steps} |")
        for name, row in report["baselines"][task].items():
            if name.startswith("_"):
                continue
            extra = f" ({row['class']})" if "class" in row else ""
            lines.append(f"| baseline: {name}{extra} | " + " | ".join(
                "–" if row.get(label) is None else f"{row[label]:.4f}" for label in labels) + " | – |")  # fmt: skip
        lines.append("")
    lines.append("Grounding candidates are the ground-truth boxes (labelled oracle setting); top-10 accuracy is 1 by "
                 "construction there (<= 10 objects per room), so top-1 is the comparison.")  # fmt: skip
    return "\n".join(lines) + "\n"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--pretrained", help="tiny pretraining checkpoint (configs/pretrain/tiny.yaml's network)")
    p.add_argument("--pretrain-minutes", type=float, default=10.0, help="without --pretrained: pretrain this long")
    p.add_argument("--steps", type=int, default=60, help="fine-tuning steps of every run")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    p.add_argument("--data-root", default=str(ROOT / "data" / "synth"), help="synthetic set (generated if missing)")
    p.add_argument("--synthetic", default="{}", help="ensure_synthetic arguments (JSON), as the configs' data.synthetic")
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "transfer_embodied")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    start, load_before = time.time(), _load()
    data_args = [f"--data.root={args.data_root}", f"--data.synthetic={args.synthetic}"]
    pretrained = args.pretrained or pretrain(args.pretrain_minutes, args.out, data_args)
    cells = [run_cell(task, init, seed, args, pretrained, data_args)
             for task in args.tasks for init in INITS for seed in range(args.seeds)]  # fmt: skip
    root = Path(args.data_root)
    base = {"occupancy": occupancy_baselines(root), "grounding": grounding_baselines(root)}
    report = {
        "settings": {"steps": args.steps, "seeds": args.seeds, "batch_size": args.batch_size, "pretrained": pretrained,
                     "tasks": args.tasks, "data_root": args.data_root, "threads": torch.get_num_threads(),
                     "machine": f"{os.cpu_count()} CPU cores, no GPU, torch {torch.__version__}"},
        "load_before": load_before, "load_after": _load(), "wall_min": (time.time() - start) / 60,
        "cells": [{k: v for k, v in c.items() if k != "results"} for c in cells], "baselines": base,
    }  # fmt: skip
    write_text_atomic(args.out / "transfer_embodied.json", json.dumps(report, indent=2))
    markdown = table(report)
    write_text_atomic(args.out / "transfer_embodied.md", markdown)
    print(markdown, flush=True)
    return report


if __name__ == "__main__":
    main()
