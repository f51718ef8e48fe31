"""One prepared run for a CUDA machine (issue 22 item 4): a few minutes give the whole GPU table.

    python tools/bench/gpu_suite.py --out gpu_suite.json              # on the GPU machine (about 5-8 min)
    python tools/bench/gpu_suite.py --tiny --out /tmp/suite.json      # CPU tiny mode (seconds; what the test runs)
    python tools/bench/gpu_suite.py --wheels wheels/ --out ...        # first pip-installs the wheels in wheels/

It needs only torch, numpy, PyYAML and Pillow — none of kornia, webdataset, rerun, lpips, jsonargparse or
gsplat (the GPU machines have torch 2.11 without them, ECOSYSTEM.md): the model and objective are built from
the YAML's ``model`` section with :mod:`unisplat.composition` (no LightningCLI), the synthetic clips are
generated in memory (no shards, so no webdataset) with a 512-d builtin text encoder for the teacher
semantics, and LPIPS (random backbone) is used only when ``lpips`` imports. Rows, in this order:

1. ``gpu tests``: ``pytest -m gpu tests/render/test_render_api.py`` in a subprocess (needs pytest; CUDA only).
2. ``reconstruct``: eval forward of the paper model (``configs/pretrain/paper_vitl.yaml``, ViT-L, 256²) at
   batch 1 with 2 and 8 views, bf16 autocast: median seconds, peak memory.
3. ``render``: the torch renderer's forward + backward at 50k Gaussians, 256², 65 channels (fp32).
4. ``train``: one training step (forward, objective, backward, AdamW) of ``paper_vitl.yaml`` at its per-GPU
   batch (``data.batch_size``, ``n_context`` views), bf16 autocast, under DDP (the config's activation
   checkpointing) and under FSDP (``fully_shard`` per attention block and at the root) with activation
   checkpointing on — each in a 1-process group. Time, peak memory, and model FLOP utilisation: FLOPs of
   the step counted by ``torch.utils.flop_counter`` (without the checkpointing recompute; the renderer's
   element-wise compositing is not in it, so MFU is a lower bound) over the card's dense bf16 peak
   (table below; on CPU the fp32 ``torch.mm`` rate measured in the same run).
5. ``render gsplat``: the same render on gsplat's CUDA kernels, last, only when gsplat imports and its
   first call (which compiles the CUDA code) finishes within ``--gsplat-timeout`` seconds (a subprocess).

``--tiny`` runs the same rows at toy sizes (tiny.yaml's network at 32², 2 and 4 views, 2k Gaussians at
32², batch 2) on any device, so the script is exercised by the default test suite. The table is printed
(Markdown) and written as JSON (``--out``) atomically.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
import yaml

ROOT = Path(__file__).resolve().parents[2]
PAPER, TINY = ROOT / "configs/pretrain/paper_vitl.yaml", ROOT / "configs/pretrain/tiny.yaml"
HIDDEN = ("kornia", "webdataset", "rerun", "lpips", "jsonargparse", "gsplat")  # not on the GPU machines
# dense bf16 tensor-core peaks (TFLOP/s, no sparsity) by a substring of torch.cuda.get_device_name; GPUs without
# bf16 tensor cores (V100: its 125 TFLOP/s are fp16) are left out, so no MFU is claimed against a peak they lack
BF16_PEAK_TFLOPS = (("H200", 989.0), ("H100 PCIe", 756.0), ("H100", 989.0), ("A100", 312.0), ("L40S", 362.0),
                    ("A10G", 70.0), ("L4", 121.0), ("RTX 4090", 165.0))  # fmt: skip


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


WARMUP = 1  # untimed runs before each timed row (--warmup)


def timed(fn, device: torch.device, repeats: int, warmup: int | None = None) -> tuple[float, float]:
    """(median seconds, peak MB) of ``fn()`` over ``repeats`` runs after ``warmup``; peak memory on CUDA only."""
    for _ in range(WARMUP if warmup is None else warmup):
        fn()
    if device.type == "cuda":
        sync(device)
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
    times = []
    for _ in range(repeats):
        sync(device)
        start = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - start)
    peak = (torch.cuda.max_memory_allocated(device) - base) / 2**20 if device.type == "cuda" else float("nan")
    return statistics.median(times), peak


def peak_flops(device: torch.device) -> tuple[float, str]:
    """(FLOP/s, what it is): the card's dense bf16 peak, or on CPU the measured fp32 ``torch.mm`` rate."""
    if device.type == "cuda":
        name = torch.cuda.get_device_name(device)
        for key, tflops in BF16_PEAK_TFLOPS:
            if key in name:
                return tflops * 1e12, f"{name} dense bf16 peak {tflops:.0f} TFLOP/s (datasheet)"
        return float("nan"), f"{name}: bf16 peak unknown (add it to BF16_PEAK_TFLOPS)"
    n = 1024
    a, b = torch.randn(n, n), torch.randn(n, n)
    best = min(timed(lambda: torch.mm(a, b), device, 1, 1)[0] for _ in range(5))
    rate = 2 * n**3 / best
    return rate, f"CPU fp32 torch.mm {n}² measured {rate / 1e9:.1f} GFLOP/s"


# ---------------------------------------------------------------- building without LightningCLI / shards


TINY_HW = 32  # --tiny: tiny.yaml's network at 32² (Gaussian grid 4×4), so the CPU test stays fast


def model_tree(config: Path) -> tuple[dict, dict, dict]:
    """(UniSplat tree, objective tree, data init_args) of a pretraining YAML (tiny.yaml at ``TINY_HW``)."""
    cfg = yaml.safe_load(config.read_text())
    task = cfg["model"]["init_args"]
    if config == TINY:
        args = task["model"]["init_args"]
        args["image_size"] = [TINY_HW, TINY_HW]
        args["encoder"]["init_args"]["gaussian_grid"] = [TINY_HW // 8, TINY_HW // 8]
    return task["model"], task["objective"], cfg["data"]["init_args"]


def build_model(tree: dict, checkpointing: bool | None = None):
    """The ``UniSplat`` of a YAML tree (optionally forcing activation checkpointing in encoder and decoder)."""
    from unisplat.models.unisplat import UniSplat

    tree = json.loads(json.dumps(tree))
    tree["class_path"] = "unisplat.models.unisplat.UniSplat"
    if checkpointing is not None:
        for part in ("encoder", "decoder"):
            tree["init_args"][part].setdefault("init_args", {})["grad_checkpointing"] = checkpointing
    return UniSplat.from_config(tree)


def build_objective(tree: dict) -> tuple[torch.nn.Module, str]:
    """The objective of a YAML tree; LPIPS with the random backbone when ``lpips`` imports, else off."""
    from unisplat.composition import build_value

    args = dict(tree.get("init_args") or {})
    note = ""
    if float(args.get("lambda_lpips", 0.05)) > 0:
        try:
            import lpips  # noqa: F401

            args["lpips_random_backbone"] = True
            note = "LPIPS random backbone"
        except ImportError:
            args["lambda_lpips"] = 0.0
            note = "LPIPS off (no lpips package)"
    return build_value({"class_path": tree["class_path"], "init_args": args}, "gpu_suite.objective"), note


def synthetic_batch(batch: int, views: int, res: int, sem_dim: int, seed: int = 0):
    """A context-only Batch of ``batch`` synthetic clips generated in memory (teacher fields included)."""
    from unisplat.data.synthetic import generate_scene
    from unisplat.data.views import ViewSelection, collate_clips, prepare_clip
    from unisplat.text.encoders import BuiltinTextEncoder

    encoder = BuiltinTextEncoder(sem_dim)
    selection = ViewSelection(context=tuple(range(views)), target=())
    clips = [prepare_clip(generate_scene((seed, i), views=views, res=res, sem_encoder=encoder), selection)
             for i in range(batch)]  # fmt: skip
    return collate_clips(clips)


# ---------------------------------------------------------------- rows


def row_gpu_tests(device: torch.device, tiny: bool) -> dict:
    if tiny or device.type != "cuda":
        return {"row": "gpu tests", "status": "not run (needs CUDA; tiny mode)"}
    try:
        import pytest  # noqa: F401
    except ImportError:
        return {"row": "gpu tests", "status": "not run: pytest is not installed (bring its wheel with --wheels)"}
    cmd = [sys.executable, "-m", "pytest", "-q", "-m", "gpu", "-p", "no:cacheprovider", "tests/render/test_render_api.py"]
    start = time.perf_counter()
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=240)
    tail = (done.stdout.strip().splitlines() or [""])[-1]
    return {"row": "gpu tests", "status": "passed" if done.returncode == 0 else f"FAILED (rc {done.returncode})",
            "summary": tail, "seconds": time.perf_counter() - start}  # fmt: skip


def row_reconstruct(device, tiny: bool, views: int, repeats: int) -> dict:
    tree, _, _ = model_tree(TINY if tiny else PAPER)
    net = build_model(tree).to(device).eval()
    res = net.image_size[0]
    images = synthetic_batch(1, views, res, net.teacher_sem_dim).images.to(device)
    dtype = torch.bfloat16

    def forward():
        with torch.no_grad(), torch.autocast(device.type, dtype=dtype):
            net(images)

    seconds, peak = timed(forward, device, repeats)
    gaussians = int(net(images).g_app.means.shape[1]) if tiny else None
    return {"row": f"reconstruct {views} views", "model": "tiny" if tiny else "paper ViT-L", "hw": list(net.image_size),
            "batch": 1, "views": views, "dtype": "bf16 autocast", "seconds": seconds, "peak_mb": peak,
            "gaussians": gaussians}  # fmt: skip


def row_render(device, tiny: bool, repeats: int, backend: str = "torch") -> dict:
    from unisplat.render import rasterize

    n, res, d = (2000, 32, 65) if tiny else (50_000, 256, 65)
    g = torch.Generator().manual_seed(0)
    means = torch.randn(1, n, 3, generator=g) * 0.6 + torch.tensor([0.0, 0.0, 3.0])
    quats = torch.nn.functional.normalize(torch.randn(1, n, 4, generator=g), dim=-1)
    scales = torch.rand(1, n, 3, generator=g) * 0.03 + 0.005
    opac = torch.rand(1, n, generator=g) * 0.8 + 0.1
    colors = torch.rand(1, n, d, generator=g)
    viewmats = torch.eye(4)[None, None]
    f = res * 1.2
    Ks = torch.tensor([[f, 0.0, res / 2], [0.0, f, res / 2], [0.0, 0.0, 1.0]])[None, None]
    leaves = [x.to(device).requires_grad_(True) for x in (means, quats, scales, opac, colors)]
    cams = [viewmats.to(device), Ks.to(device)]

    def step():
        out, alpha, _ = rasterize(*leaves, *cams, res, res, render_mode="RGB", backend=backend)
        (out.sum() + alpha.sum()).backward()
        for x in leaves:
            x.grad = None

    seconds, peak = timed(step, device, repeats)
    return {"row": f"render {backend} fwd+bwd", "gaussians": n, "hw": [res, res], "channels": d, "seconds": seconds,
            "peak_mb": peak}  # fmt: skip


def _wrap(net: torch.nn.Module, strategy: str, device: torch.device) -> torch.nn.Module:
    if strategy == "ddp":
        from torch.nn.parallel import DistributedDataParallel

        index = (device.index if device.index is not None else torch.cuda.current_device()) if device.type == "cuda" else None
        return DistributedDataParallel(net, device_ids=None if index is None else [index])
    from torch.distributed.fsdp import fully_shard

    from unisplat.models.attention import AlternatingAttention

    for module in list(net.modules()):
        if isinstance(module, AlternatingAttention):
            for block in module.blocks:
                fully_shard(block)
    fully_shard(net)
    return net


def count_step_flops(tree: dict, objective, batch, device) -> float:
    """FLOPs of forward + objective + backward (no checkpointing recompute), counted by FlopCounterMode."""
    from torch.utils.flop_counter import FlopCounterMode

    net = build_model(tree, checkpointing=False).to(device).train()
    counter = FlopCounterMode(display=False)
    with counter:
        with torch.autocast(device.type, dtype=torch.bfloat16):
            loss, _ = objective(net(batch.images, mask_seed=0), batch)
        loss.backward()
    return float(counter.get_total_flops())


def row_train(device, tiny: bool, strategy: str, repeats: int, peak: float) -> dict:
    tree, obj_tree, data = model_tree(TINY if tiny else PAPER)
    checkpointing = True if strategy == "fsdp" else None  # ddp: as the config says
    net = build_model(tree, checkpointing).to(device).train()
    objective, note = build_objective(obj_tree)
    objective = objective.to(device)
    b = 2 if tiny else int(data["batch_size"])
    views = int(data.get("n_context", 2))
    batch = synthetic_batch(b, views, net.image_size[0], net.teacher_sem_dim).to(device)
    model = _wrap(net, strategy, device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def step():
        with torch.autocast(device.type, dtype=torch.bfloat16):
            loss, _ = objective(model(batch.images), batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    seconds, peak_mb = timed(step, device, repeats)
    flops = count_step_flops(tree, objective, batch, device) if strategy == "ddp" else None
    ac = bool(net.encoder.blocks.grad_checkpointing)
    return {"row": f"train {strategy}" + (" + activation ckpt" if ac else ""), "batch": [b, views, *net.image_size],
            "seconds": seconds, "peak_mb": peak_mb, "step_flops": flops,
            "mfu": None if flops is None else flops / seconds / peak, "note": note}  # fmt: skip


def row_gsplat(device, tiny: bool, repeats: int, timeout: float) -> dict:
    if device.type != "cuda":
        return {"row": "render gsplat fwd+bwd", "status": "not run (CUDA only)"}
    try:
        import gsplat  # noqa: F401
    except ImportError:
        return {"row": "render gsplat fwd+bwd", "status": "not run: gsplat is not installed"}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--gsplat-child", "--repeats", str(repeats),
           "--warmup", str(WARMUP), "--device", str(device), *(["--tiny"] if tiny else [])]  # the torch row's render
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    except subprocess.TimeoutExpired:
        return {"row": "render gsplat fwd+bwd", "status": f"not run: gsplat's CUDA compile took over {timeout:.0f} s"}
    if done.returncode != 0:
        return {"row": "render gsplat fwd+bwd", "status": f"FAILED: {done.stderr.strip()[-300:]}"}
    return json.loads(done.stdout.strip().splitlines()[-1])


@contextlib.contextmanager
def process_group(device: torch.device):
    """A 1-process group (NCCL on CUDA, gloo on CPU) for the DDP and FSDP rows."""
    import torch.distributed as dist

    os.environ.setdefault("MASTER_ADDR", "127.0.0.1")
    if "MASTER_PORT" not in os.environ:
        import socket

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            os.environ["MASTER_PORT"] = str(s.getsockname()[1])
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo", rank=0, world_size=1)
    try:
        yield
    finally:
        dist.destroy_process_group()


def format_table(rows: list[dict], header: str) -> str:
    lines = [header, "", "| row | shape | seconds | peak MB | MFU / status |", "|---|---|---|---|---|"]
    for r in rows:
        shape = ", ".join(f"{k} {r[k]}" for k in ("model", "batch", "views", "hw", "gaussians", "channels") if r.get(k))
        secs = f"{r['seconds']:.4f}" if isinstance(r.get("seconds"), float) else "—"
        peak = f"{r['peak_mb']:.0f}" if isinstance(r.get("peak_mb"), float) and r["peak_mb"] == r["peak_mb"] else "—"
        last = r.get("status") or (f"{100 * r['mfu']:.1f}%" if r.get("mfu") is not None else "")
        if r.get("note"):
            last = f"{last} ({r['note']})" if last else r["note"]
        lines.append(f"| {r['row']} | {shape} | {secs} | {peak} | {last} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tiny", action="store_true", help="toy sizes on any device (the CPU test)")
    p.add_argument("--device", default=None, help="default: cuda when available, else cpu")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per row (after one warm-up)")
    p.add_argument("--warmup", type=int, default=1, help="untimed runs before each timed row")
    p.add_argument("--out", type=Path, default=None, help="write the table as JSON here")
    p.add_argument("--wheels", type=Path, default=None, help="pip-install every wheel in this folder first")
    p.add_argument("--gsplat-timeout", type=float, default=180.0, help="seconds allowed for gsplat's first call")
    p.add_argument("--skip", nargs="*", default=[], choices=["tests", "reconstruct", "render", "train", "gsplat"])
    p.add_argument("--gsplat-child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.wheels is not None:
        wheels = sorted(str(w) for w in args.wheels.glob("*.whl"))
        if not wheels:
            raise SystemExit(f"gpu_suite: --wheels {args.wheels} holds no .whl files")
        subprocess.run([sys.executable, "-m", "pip", "install", "--no-index", "--no-deps", *wheels], check=True)
    global WARMUP
    WARMUP = args.warmup
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if args.gsplat_child:  # one row on gsplat, as JSON on the last line
        print(json.dumps(row_render(device, args.tiny, args.repeats, backend="gsplat")))
        return {}
    started = time.perf_counter()
    peak, peak_note = peak_flops(device)
    rows: list[dict] = []

    class Rows(list):
        """Each row records the wall seconds since the previous one (building, data, timing)."""

        mark = time.perf_counter()

        def append(self, row: dict) -> None:
            now = time.perf_counter()
            row["wall_s"], Rows.mark = now - Rows.mark, now
            super().append(row)

    rows = Rows()
    if "tests" not in args.skip:
        rows.append(row_gpu_tests(device, args.tiny))
    if "reconstruct" not in args.skip:
        for views in (2, 4) if args.tiny else (2, 8):
            rows.append(row_reconstruct(device, args.tiny, views, args.repeats))
    if "render" not in args.skip:
        rows.append(row_render(device, args.tiny, args.repeats))
    if "train" not in args.skip:
        with process_group(device):
            for strategy in ("ddp", "fsdp"):
                rows.append(row_train(device, args.tiny, strategy, max(1, args.repeats - 1), peak))
                if device.type == "cuda":
                    torch.cuda.empty_cache()
    if "gsplat" not in args.skip:
        rows.append(row_gsplat(device, args.tiny, args.repeats, args.gsplat_timeout))
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU ({os.cpu_count()} cores)"
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    header = (f"gpu_suite{' --tiny' if args.tiny else ''}: {name}, torch {torch.__version__}, threads "
              f"{torch.get_num_threads()}, load {load}; MFU against {peak_note}; {time.perf_counter() - started:.0f} s")  # fmt: skip
    table = format_table(rows, header)
    print(table, flush=True)
    result = {"device": name, "torch": torch.__version__, "tiny": args.tiny, "peak_flops": peak,
              "peak_note": peak_note, "load_average": os.getloadavg(), "seconds": time.perf_counter() - started,
              "rows": list(rows)}  # fmt: skip
    if args.out is not None:
        from unisplat.files import write_text_atomic

        write_text_atomic(args.out, json.dumps(result, indent=2, default=str) + "\n")
    return result


if __name__ == "__main__":
    main()
