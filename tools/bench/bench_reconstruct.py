"""Benchmark ``unisplat reconstruct`` (issue 21): seconds per reconstruction split into load, preprocess, forward
and export, for the tiny and the small (vit_small 128²) model.

    .venv/bin/python tools/bench/bench_reconstruct.py                  # tiny and small_128, 2 photos, 3 repeats
    .venv/bin/python tools/bench/bench_reconstruct.py --views 4 --repeats 5 --device cuda

The networks are built from the pretraining configs' ``model`` section with **random weights** (timing does not
depend on them) and saved as checkpoints in a temporary folder; the photos are fabricated JPEGs of
``--photo-size`` (default 1600×1200, a phone photo's order of size). Phases, each the median of ``--repeats``
runs after one warm-up:

- load: ``unisplat.load_model(CKPT)`` (read the checkpoint, rebuild the network);
- preprocess: read, orient, crop and resize the photos (``model.prepare``);
- forward: ``model.reconstruct`` (the network pass plus gathering the result; one query text);
- export: ``Reconstruction.save`` (ply, semantics, relevance, COLMAP, transforms.json, depth, Rerun recording).

Baseline, timed in the same run: the bare network forward pass on the same prepared images (``network(x)``), so
``forward / bare`` is the overhead of turning an output into a Reconstruction. The load average is printed:
the 2-core machine is shared and timings move with what else runs.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from PIL import Image

import unisplat
from unisplat.files import write_text_atomic
from unisplat.models.unisplat import UniSplat

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = {"tiny": ROOT / "configs/pretrain/tiny.yaml", "small_128": ROOT / "configs/pretrain/small_128.yaml"}


def build_network(config: Path) -> UniSplat:
    """The ``UniSplat`` of a pretraining YAML, as LightningCLI instantiates it (random weights, CPU trainer)."""
    from unisplat.cli import make_cli

    warnings.filterwarnings("ignore", message="LightningCLI's args parameter")  # the bench's own argv is not for it
    args = ["--config", str(config), "--trainer.logger=false", "--trainer.callbacks=[]", "--trainer.accelerator=cpu",
            "--trainer.devices=1", "--trainer.strategy=auto", "--trainer.precision=32-true", "--trainer.num_nodes=1"]  # fmt: skip
    return make_cli(args, run=False).model.model


def save_random_checkpoint(config: Path, path: Path) -> tuple[Path, int]:
    """A checkpoint in ``unisplat fit``'s layout (hyper-parameters + ``model.`` weights) of a random network."""
    torch.manual_seed(0)
    network = build_network(config)
    state = {f"model.{k}": v for k, v in network.state_dict().items()}
    torch.save({"hyper_parameters": {"model_config": network.config}, "state_dict": state}, path)
    return path, sum(p.numel() for p in network.parameters())


def write_photos(folder: Path, views: int, size: tuple[int, int]) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    w, h = size
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:h, 0:w]
    paths = []
    for i in range(views):
        rgb = np.stack([(x + 40 * i) % 256, y % 256, (x // 7 + y // 5) % 256], -1).astype(np.uint8)
        rgb = np.clip(rgb + rng.integers(0, 20, rgb.shape), 0, 255).astype(np.uint8)
        paths.append(folder / f"photo_{i:02d}.jpg")
        Image.fromarray(rgb).save(paths[-1], quality=90)
    return paths


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device: torch.device):
    _sync(device)
    start = time.perf_counter()
    out = fn()
    _sync(device)
    return out, time.perf_counter() - start


def bench(
    name: str, config: Path, work: Path, views: int, photo_size, repeats: int, device: torch.device, threads: int
) -> dict:
    ckpt, params = save_random_checkpoint(config, work / f"{name}.ckpt")
    torch.set_num_threads(threads)
    photos = write_photos(work / f"{name}_photos", views, photo_size)
    phases: dict[str, list[float]] = {"load": [], "preprocess": [], "forward": [], "export": [], "bare": []}
    for run in range(repeats + 1):  # run 0 warms up
        model, t_load = timed(lambda: unisplat.load_model(ckpt, device=device), device)
        inputs, t_pre = timed(lambda: model.prepare(photos), device)
        rec, t_fwd = timed(lambda: model.reconstruct(inputs, queries=["chair"]), device)
        _, t_exp = timed(lambda: rec.save(work / f"{name}_out"), device)
        x = inputs.images[None].to(device)
        with torch.no_grad():
            _, t_bare = timed(lambda: model.network(x), device)
        if run:
            for key, t in zip(phases, (t_load, t_pre, t_fwd, t_exp, t_bare)):
                phases[key].append(t)
    med = {k: statistics.median(v) for k, v in phases.items()}
    med.update(name=name, params=params, gaussians=int(rec.gaussians.means.shape[1]), hw=model.image_size)
    return med


def format_table(rows: list[dict], args, device: str, threads: int, load: tuple[float, ...]) -> str:
    lines = [
        f"# unisplat reconstruct: {args.views} photos of {args.photo_size[0]}x{args.photo_size[1]} (JPEG), random weights",
        f"device {device}, torch threads {threads}, load average before/after {load[0]:.2f} / {load[1]:.2f} "
        f"(shared machine), median of {args.repeats} after 1 warm-up",
        "",
        "| model | params | input | Gaussians | load s | preprocess s | forward s | export s | total s "
        "| bare forward s (baseline) | forward / bare |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        total = r["load"] + r["preprocess"] + r["forward"] + r["export"]
        lines.append(
            f"| {r['name']} | {r['params'] / 1e6:.1f} M | {r['hw'][0]}x{r['hw'][1]} | {r['gaussians']} | {r['load']:.2f} "
            f"| {r['preprocess']:.2f} | {r['forward']:.2f} | {r['export']:.2f} | {total:.2f} | {r['bare']:.2f} "
            f"| {r['forward'] / r['bare']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> str:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    p.add_argument("--views", type=int, default=2)
    p.add_argument("--photo-size", type=int, nargs=2, default=(1600, 1200), metavar=("W", "H"))
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's at start)")
    p.add_argument("--out", default=None, help="also write the table to this Markdown file")
    args = p.parse_args(argv)
    device = torch.device(args.device)
    threads = args.threads or torch.get_num_threads()  # building a Trainer may change it: re-applied per model
    before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        rows = [bench(m, CONFIGS[m], Path(tmp), args.views, tuple(args.photo_size), args.repeats, device, threads)
                for m in args.models]  # fmt: skip
    table = format_table(rows, args, str(device), threads, (before, os.getloadavg()[0]))
    print(table, flush=True)
    if args.out:
        write_text_atomic(args.out, table)
    return table


if __name__ == "__main__":
    main()
