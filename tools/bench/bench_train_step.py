"""Benchmark one UniSplat training step (issue 5 item 3): forward + objective + backward + AdamW step.

    OMP_NUM_THREADS=2 .venv/bin/python tools/bench/bench_train_step.py            # tiny and small_128
    .venv/bin/python tools/bench/bench_train_step.py --quick                      # fewer repeats, small batch 1
    .venv/bin/python tools/bench/bench_train_step.py --configs configs/pretrain/tiny.yaml --device cuda

For each config the model, objective and data settings come from the YAML (LightningCLI parses it; nothing
is trained). One batch of the config's shape is drawn from a small synthetic set generated in a temporary
folder at the config's resolution and view count, so the Gaussians and teacher fields are realistic. Columns:

- step time: median of ``--repeats`` timed steps after ``--warmup`` untimed ones (masks drawn fresh each
  step, as in training);
- peak memory: on CPU the rise of the process' peak resident set (``/proc/self/clear_refs`` reset, glibc told
  to return freed blocks) during one step; on CUDA torch's peak allocation;
- FLOPs per step: ``torch.utils.flop_counter.FlopCounterMode`` over forward + backward (matmuls,
  convolutions, attention; the renderer's element-wise compositing is not counted, so this is a lower bound);
- achieved fraction: (FLOPs / step time) over this machine's fp32 matmul throughput, measured in the same run
  as the best of several ``torch.mm`` of ``--mm-size``² matrices.

On the shared 2-core CPU, timings depend on what else runs: the table prints the load average.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import importlib
import os
import re
import statistics
import tempfile
import time
from pathlib import Path

import torch
from torch.utils import flop_counter
from torch.utils.flop_counter import FlopCounterMode

from unisplat.files import write_text_atomic

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_CONFIGS = (ROOT / "configs" / "pretrain" / "tiny.yaml", ROOT / "configs" / "pretrain" / "small_128.yaml")
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


def register_cpu_attention_flops() -> None:
    """Count CPU ``scaled_dot_product_attention`` (its CPU kernels have no formula in ``FlopCounterMode``)."""
    aten = torch.ops.aten
    fwd, bwd = aten._scaled_dot_product_flash_attention_for_cpu, aten._scaled_dot_product_flash_attention_for_cpu_backward
    if fwd.default in flop_counter.flop_registry:
        return

    @flop_counter.register_flop_formula(fwd)
    def _forward(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
        return flop_counter.sdpa_flop_count(query_shape, key_shape, value_shape)

    @flop_counter.register_flop_formula(bwd)
    def _backward(grad_out_shape, query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
        return flop_counter.sdpa_backward_flop_count(grad_out_shape, query_shape, key_shape, value_shape)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _status_mb(key: str) -> float:
    with open("/proc/self/status", encoding="ascii") as f:
        return int(re.search(rf"{key}:\s+(\d+) kB", f.read()).group(1)) / 1024


@contextlib.contextmanager
def peak_memory(device: torch.device, result: dict):
    """``result["peak_mb"]``: peak memory rise of the block (CUDA: allocator peak; CPU: resident set)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        start = torch.cuda.memory_allocated(device)
        yield
        torch.cuda.synchronize(device)
        result["peak_mb"] = (torch.cuda.max_memory_allocated(device) - start) / 2**20
        return
    libc = ctypes.CDLL("libc.so.6")
    libc.mallopt(_M_MMAP_THRESHOLD, 1 << 16)  # large blocks are mmapped and unmapped on free: RSS follows tensors
    libc.mallopt(_M_TRIM_THRESHOLD, 1 << 17)
    libc.malloc_trim(0)
    with open("/proc/self/clear_refs", "w", encoding="ascii") as f:
        f.write("5")  # reset VmHWM to the current resident set
    start = _status_mb("VmRSS")
    try:
        yield
    finally:
        result["peak_mb"] = _status_mb("VmHWM") - start
        libc.mallopt(_M_MMAP_THRESHOLD, 1 << 25)
        libc.mallopt(_M_TRIM_THRESHOLD, 1 << 27)


def matmul_gflops(device: torch.device, n: int, repeats: int = 5) -> float:
    """Best fp32 ``torch.mm`` throughput (GFLOP/s) over ``repeats`` products of n×n matrices."""
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    torch.mm(a, b)
    best = float("inf")
    for _ in range(repeats):
        _sync(device)
        start = time.perf_counter()
        torch.mm(a, b)
        _sync(device)
        best = min(best, time.perf_counter() - start)
    return 2 * n**3 / best / 1e9


def build(config: Path, batch_size: int | None):
    """(task, datamodule settings) of a pretraining config, parsed by LightningCLI without a trainer run."""
    from lightning.pytorch.cli import LightningCLI

    from unisplat.cli import TASK_MODULES

    for name in TASK_MODULES:
        importlib.import_module(name)
    args = ["--config", str(config), "--trainer.logger=false", "--trainer.callbacks=[]"]
    if batch_size is not None:
        args.append(f"--data.init_args.batch_size={batch_size}")
    cli = LightningCLI(
        model_class=None, datamodule_class=None, subclass_mode_model=True, subclass_mode_data=True, args=args,
        run=False, auto_configure_optimizers=False, save_config_kwargs={"overwrite": True},
    )  # fmt: skip
    return cli.model, cli.datamodule


def one_batch(datamodule, workdir: Path):
    """A training batch of the config's shape from a 4-scene synthetic set at the config's resolution."""
    from unisplat.data.datamodule import MultiViewDataModule

    hp = datamodule.hparams
    synth = dict(hp.get("synthetic") or {})
    res = int(synth.get("res", (hp.get("image_size") or [64])[0]))
    views = int(synth.get("views", max(4, hp["n_context"] + hp["n_target"])))
    scenes = max(4, hp["batch_size"])
    dm = MultiViewDataModule(
        root=str(workdir), batch_size=hp["batch_size"], image_size=hp["image_size"], n_context=hp["n_context"],
        n_target=hp["n_target"], batches_per_epoch=1,
        synthetic={"scenes_per_split": {"train": scenes}, "views": views, "res": res},
    )  # fmt: skip
    dm.prepare_data()
    dm.setup("fit")
    return next(iter(dm.train_dataloader())).context()


def train_step(task, batch, optimizer) -> None:
    output = task(batch)
    loss, _ = task.objective(output, batch)
    loss.backward()
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)


def bench_config(config: Path, device: torch.device, repeats: int, warmup: int, batch_size: int | None) -> dict:
    task, datamodule = build(config, batch_size)
    with tempfile.TemporaryDirectory(prefix="bench_train_step_") as tmp:
        batch = one_batch(datamodule, Path(tmp))
    task = task.to(device).train()
    batch = batch.to(device)
    optimizer = torch.optim.AdamW(task.parameter_groups(), lr=task.hparams.lr, betas=tuple(task.hparams.betas))
    for _ in range(warmup):
        train_step(task, batch, optimizer)
    memory: dict = {}
    with peak_memory(device, memory):
        train_step(task, batch, optimizer)
    times = []
    for _ in range(repeats):
        _sync(device)
        start = time.perf_counter()
        train_step(task, batch, optimizer)
        _sync(device)
        times.append(time.perf_counter() - start)
    counter = FlopCounterMode(display=False)
    with counter:
        output = task(batch)
        loss, _ = task.objective(output, batch)
        loss.backward()
    optimizer.zero_grad(set_to_none=True)
    net = task.model
    return {
        "config": config.stem,
        "params_m": sum(p.numel() for p in net.parameters()) / 1e6,
        "batch": tuple(batch.images.shape),
        "gaussians": int(output.g_app.means.shape[1]),
        "step_s": statistics.median(times),
        "step_s_min": min(times),
        "peak_mb": memory["peak_mb"],
        "gflop": counter.get_total_flops() / 1e9,
    }


def format_table(rows: list[dict], device: str, threads: int, mm: float, mm_size: int) -> str:
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    head = (
        f"Device: {device}, torch threads: {threads}, load average {load} ({os.cpu_count()} cores). "
        f"fp32 matmul peak (torch.mm {mm_size}²): {mm:.1f} GFLOP/s.\n\n"
        "| config | params (M) | batch [b v 3 h w] | G_app / scene | step (s) median / min | peak mem (MB) "
        "| GFLOP / step | GFLOP/s | of matmul peak |\n|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        rate = r["gflop"] / r["step_s"]
        lines.append(
            f"| {r['config']} | {r['params_m']:.2f} | {list(r['batch'])} | {r['gaussians']} | "
            f"{r['step_s']:.3f} / {r['step_s_min']:.3f} | {r['peak_mb']:.0f} | {r['gflop']:.2f} | {rate:.1f} | "
            f"{100 * rate / mm:.1f}% |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> str:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--configs", type=Path, nargs="+", default=list(DEFAULT_CONFIGS), help="pretraining configs")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--repeats", type=int, default=5, help="timed steps per config")
    p.add_argument("--warmup", type=int, default=2, help="untimed steps before timing")
    p.add_argument("--batch", type=int, default=None, help="override every config's batch size")
    p.add_argument("--mm-size", type=int, default=2048, help="side of the matmul throughput probe")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    p.add_argument("--quick", action="store_true", help="2 timed steps, 1 warm-up, batch 1 for non-tiny configs")
    p.add_argument("--out", type=Path, help="also write the table here (Markdown)")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.quick:
        args.repeats, args.warmup = 2, 1
    device = torch.device(args.device)
    register_cpu_attention_flops()
    torch.manual_seed(0)
    mm = matmul_gflops(device, args.mm_size)
    rows = []
    for config in args.configs:
        batch = args.batch
        if batch is None and args.quick and config.stem != "tiny":
            batch = 1
        rows.append(bench_config(config, device, args.repeats, args.warmup, batch))
        print(f"{config.stem}: {rows[-1]['step_s']:.3f} s/step", flush=True)
    mm = max(mm, matmul_gflops(device, args.mm_size))  # probe again after the runs: the best of both
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU ({os.cpu_count()} cores)"
    table = format_table(rows, name, torch.get_num_threads(), mm, args.mm_size)
    print(table)
    if args.out is not None:
        write_text_atomic(args.out, table)
    return table


if __name__ == "__main__":
    main()
