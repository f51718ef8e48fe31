"""3-D detection transfer table (issue 19 item 4): fine-tuned from the tiny pretraining checkpoint vs random
initialisation, same steps, several seeds, against the chance level, on the synthetic set.

    OMP_NUM_THREADS=2 .venv/bin/python tools/bench/transfer_det3d.py --out runs/transfer_det3d
        [--pretrained CKPT]          # a PretrainTask checkpoint of configs/pretrain/tiny.yaml; default: pretrain one
        [--steps 150] [--seeds 0 1 2] [--data-root data/synth] [--chance-boxes 10]

Each run is the real CLI: ``unisplat fit --config configs/downstream/det3d_tiny.yaml --seed_everything=SEED
--trainer.max_steps=STEPS --model.total_steps=STEPS [--model.pretrained CKPT]`` then ``unisplat test`` of its
last checkpoint on the test split (every clip with all its views); the numbers are read from each run's
results.json. Without ``--pretrained`` the tiny pretraining (``configs/pretrain/tiny.yaml`` as it stands: its
``max_steps``, capped by its ``max_time``) runs first on the same data root.

Chance level, as the issue defines it: per test scene and per class seen in the training split, ``--chance-boxes``
axis-aligned boxes of the class's mean training size at uniformly random positions inside the scene's bounds
(the extent of its occupied voxels; boxes kept inside), with uniformly random scores, scored by the same
:class:`~unisplat.metrics.det3d.Detection3DMetric`; one draw per seed.

Writes ``transfer_det3d.json`` and ``transfer_det3d.md`` (mean ± std over seeds, per-seed values) under ``--out``,
atomically, with the load average before and after (other jobs share the machine).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import torch

from unisplat.data.shards import class_counts, index_urls, iter_shard, read_index
from unisplat.files import write_text_atomic
from unisplat.lifting import VoxelGrid
from unisplat.metrics.det3d import IOU_THRESHOLDS, Detection3DMetric

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "configs" / "downstream" / "det3d_tiny.yaml"
PRETRAIN = REPO / "configs" / "pretrain" / "tiny.yaml"
KEYS = ("mAP_0.25", "mAP_0.50", "mAR_0.25", "mAR_0.50")


def _cli(args: list[str], log: Path) -> None:
    cmd = [sys.executable, "-m", "unisplat.cli", *args]
    with open(log, "w") as f:
        res = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=REPO)
    if res.returncode != 0:
        raise RuntimeError(f"transfer_det3d: {' '.join(cmd)} failed (rc {res.returncode}); see {log}")


def _last_ckpt(folder: Path) -> Path:
    found = sorted(folder.rglob("last.ckpt"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise FileNotFoundError(f"transfer_det3d: no last.ckpt under {folder}")
    return found[-1]


def pretrain(out: Path, root: str) -> Path:
    run = out / "pretrain"
    _cli(["fit", "--config", str(PRETRAIN), f"--trainer.default_root_dir={run}",
          f"--trainer.logger.init_args.save_dir={run}", f"--data.root={root}"], out / "pretrain.log")
    return _last_ckpt(run)


def finetune(out: Path, name: str, seed: int, steps: int, root: str, pretrained: Path | None) -> dict:
    run = out / f"{name}_seed{seed}"
    common = ["--config", str(CONFIG), f"--seed_everything={seed}", f"--trainer.default_root_dir={run}",
              f"--trainer.logger.init_args.save_dir={run}", f"--data.root={root}", "--model.print_results=false"]
    fit = ["fit", *common, f"--trainer.max_steps={steps}", f"--model.total_steps={steps}",
           "--trainer.max_time=null", f"--trainer.val_check_interval={steps}"]
    if pretrained is not None:
        fit.append(f"--model.pretrained={pretrained}")
    t0 = time.perf_counter()
    _cli(fit, out / f"{name}_seed{seed}_fit.log")
    fit_s = time.perf_counter() - t0
    ckpt = _last_ckpt(run)
    _cli(["test", *common, f"--ckpt_path={ckpt}", f"--model.results_dir={run / 'results'}"],
         out / f"{name}_seed{seed}_test.log")
    results = json.loads((run / "results" / "results.json").read_text())
    steps_done = torch.load(ckpt, map_location="cpu", weights_only=True)["global_step"]
    return {**{k: results["detection"][k] for k in KEYS}, "steps": int(steps_done), "fit_s": fit_s,
            "num_gt_boxes": results["num_gt_boxes"]}


def _scenes(split_dir: Path):
    class_args = class_counts(read_index(split_dir))
    for url in index_urls(split_dir):
        yield from iter_shard(url, **class_args)


def chance(root: str, seed: int, boxes_per_class: int) -> dict:
    """The issue's chance level on the test split (see the module docstring)."""
    train, test = Path(root) / "train", Path(root) / "test"
    classes = read_index(test)["classes"]
    sums, counts = torch.zeros(len(classes) + 1, 3, dtype=torch.float64), torch.zeros(len(classes) + 1)
    for s in _scenes(train):
        b = torch.as_tensor(s["boxes"], dtype=torch.float64).reshape(-1, 10)
        ids = b[:, 9].long()
        sums.index_add_(0, ids, b[:, 3:6])
        counts.index_add_(0, ids, torch.ones(len(ids)))
    seen = [int(k) for k in torch.nonzero(counts > 0).flatten()]
    mean_size = sums / counts.clamp_min(1)[:, None]
    gen = torch.Generator().manual_seed(seed)
    metric = Detection3DMetric(len(classes), IOU_THRESHOLDS, classes)
    for s in _scenes(test):
        gt = torch.as_tensor(s["boxes"], dtype=torch.float64).reshape(-1, 10)
        occ = torch.as_tensor(s["occ"], dtype=torch.long).reshape(-1, 4)
        if len(occ):
            grid = VoxelGrid.from_meta(s["meta"]["occupancy_grid"], f"{s['__key__']}: meta.occupancy_grid")
            o = torch.tensor(grid.origin, dtype=torch.float64)
            lo, hi = o + grid.voxel_size * occ[:, :3].min(0).values, o + grid.voxel_size * (occ[:, :3].max(0).values + 1)
        else:  # no occupancy: the extent of the GT boxes' centres ± half sizes (axis-aligned)
            lo, hi = (gt[:, :3] - gt[:, 3:6] / 2).min(0).values, (gt[:, :3] + gt[:, 3:6] / 2).max(0).values
        boxes, labels = [], []
        for k in seen:
            size = mean_size[k]
            room = (hi - lo - size).clamp_min(0)
            centre = lo + size / 2 + torch.rand(boxes_per_class, 3, generator=gen, dtype=torch.float64) * room
            boxes.append(torch.cat([centre, size.expand(boxes_per_class, 3), torch.zeros(boxes_per_class, 3)], 1))
            labels.append(torch.full((boxes_per_class,), k))
        boxes, labels = torch.cat(boxes), torch.cat(labels)
        metric.update([boxes], [torch.rand(len(boxes), generator=gen, dtype=torch.float64)], [labels], [gt])
    out = metric.compute()
    return {k: out[k] for k in KEYS}


def _mean_std(rows: list[dict], key: str) -> tuple[float, float]:
    v = torch.tensor([r[key] for r in rows], dtype=torch.float64)
    return float(v.mean()), float(v.std()) if len(v) > 1 else 0.0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs/transfer_det3d")
    p.add_argument("--pretrained", default=None, help="tiny PretrainTask checkpoint (default: run the tiny pretraining)")
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--data-root", default="data/synth")
    p.add_argument("--chance-boxes", type=int, default=10)
    a = p.parse_args()
    out = Path(a.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    root = str(Path(a.data_root).resolve())
    load_before, t0 = os.getloadavg(), time.perf_counter()
    ckpt = Path(a.pretrained).resolve() if a.pretrained else pretrain(out, root)
    table: dict[str, list[dict]] = {"pretrained": [], "random init": [], "chance": []}
    for seed in a.seeds:
        table["pretrained"].append(finetune(out, "pretrained", seed, a.steps, root, ckpt))
        table["random init"].append(finetune(out, "random", seed, a.steps, root, None))
        table["chance"].append(chance(root, seed, a.chance_boxes))
        print(json.dumps({k: v[-1] for k, v in table.items()}), flush=True)
    load_after = os.getloadavg()
    summary = {name: {k: _mean_std(rows, k) for k in KEYS} for name, rows in table.items()}
    result = {"config": str(CONFIG.relative_to(REPO)), "pretrained": str(ckpt), "steps": a.steps, "seeds": a.seeds,
              "data_root": root, "chance_boxes_per_class": a.chance_boxes, "runs": table, "summary": summary,
              "load_before": load_before, "load_after": load_after, "wall_s": time.perf_counter() - t0,
              "threads": os.environ.get("OMP_NUM_THREADS")}
    lines = [f"**3-D detection transfer (synthetic test split, {len(a.seeds)} seeds, {a.steps} fine-tuning steps, "
             "AP/AR ×100, mean ± std)**", "", "| start | AP25 | AP50 | AR25 | AR50 |", "|---|---:|---:|---:|---:|"]
    for name, stats in summary.items():
        cells = [f"{100 * m:.2f} ± {100 * s:.2f}" for m, s in (stats[k] for k in KEYS)]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    steps = {name: [r["steps"] for r in rows] for name, rows in table.items() if name != "chance"}
    lines += ["", f"- steps reached: {steps}; pretraining checkpoint {ckpt}",
              f"- chance: {a.chance_boxes} class-mean-size axis-aligned boxes per class at random positions inside "
              "each scene's occupied extent, random scores",
              f"- CPU, OMP_NUM_THREADS={result['threads']}, load average before {load_before[0]:.1f}, after "
              f"{load_after[0]:.1f}; wall {result['wall_s'] / 60:.1f} min"]
    write_text_atomic(out / "transfer_det3d.json", json.dumps(result, indent=1, allow_nan=True))
    write_text_atomic(out / "transfer_det3d.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
