"""Does ``UniSplat(compile_blocks=True)`` (torch.compile of every transformer block) pay? (issue 22 item 3)

    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 timeout 1500 .venv/bin/python tools/bench/bench_compile.py   # tiny.yaml
    .venv/bin/python tools/bench/bench_compile.py --config configs/pretrain/small_128.yaml --batch 1 --device cuda

Two networks of the config, same weights, compile off and on, timed in the same run and interleaved (so a
change in the machine's load hits both): the first training step and the first eval forward (which pay the
compile; inductor's cache is a fresh temporary directory unless ``--warm-cache``, so it is a cold compile), then
the median of ``--repeats`` training steps (forward + objective + backward) and of eval-mode forwards. The
speed-up is off / on, excluding the compile and including it over a run of ``--steps`` training steps
(first training step + first eval forward + (steps − 1) × median step). The load average is printed (the
2-core machine is shared), and dynamo's per-phase compile times.

Measured (2-core CPU shared with one 1-thread training, 1 thread, torch 2.14.1, tiny config, batch 4×2×64²):

Times in s, off / on; train = training step, eval = eval forward, "300 steps" = the run-length speed-up.

| run (load) | first train | first eval | train (speed-up) | eval (speed-up) | 300 steps |
|---|---|---|---|---|---|
| cold, 5 repeats (2.15→2.64) | 1.07 / 47.61 | 0.35 / 8.57 | 0.921 / 0.886 (1.04×) | 0.288 / 0.269 (1.07×) | 0.86× |
| cold, 15 repeats (2.22→2.97) | 1.15 / 48.18 | 0.31 / 7.02 | 0.880 / 0.896 (0.98×) | 0.312 / 0.295 (1.06×) | 0.82× |
| warm, 15 repeats (2.98→2.99) | 1.02 / 4.54 | 0.37 / 2.15 | 0.919 / 0.908 (1.01×) | 0.314 / 0.312 (1.01×) | 0.99× |

Cold, dynamo's phase times put ~45 s of the 48 s in inductor (``async_compile.wait`` 26 s on the C++ compile,
``Scheduler.codegen`` 16 s). So ``compile_blocks`` stays off on CPU. A prototype that compiled the renderer's
α chain (``render.blocks.alpha``'s element-wise math as one pure function, ``dynamic=True``) was equal to eager
within 6e-8 on every call of a tiny step and made those 23 calls 1.28–1.38× faster (66→52 ms, 51→37 ms), i.e.
~1.5 % of the step, after a ~22 s cold compile; the whole-step A/B (0.90× and 1.11× in two runs) stayed inside
the load noise, so it was left out.
"""

from __future__ import annotations

import argparse
import atexit
import importlib.util
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import torch


def _sibling(name: str):
    spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parent / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main(argv: list[str] | None = None) -> str:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", type=Path, default=Path(__file__).resolve().parents[2] / "configs/pretrain/tiny.yaml")
    p.add_argument("--batch", type=int, default=None, help="override the config's batch size")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--device", default="cpu")
    p.add_argument("--steps", type=int, default=300, help="run length for the speed-up including the compile")
    p.add_argument("--warm-cache", action="store_true", help="keep inductor's on-disk cache (default: a fresh one)")
    args = p.parse_args(argv)
    if not args.warm_cache:
        cache = tempfile.mkdtemp(prefix="bench_compile_inductor_")
        atexit.register(shutil.rmtree, cache, ignore_errors=True)
        os.environ["TORCHINDUCTOR_CACHE_DIR"] = cache
    bench = _sibling("bench_train_step")
    from unisplat.models.unisplat import UniSplat

    task, datamodule = bench.build(args.config, args.batch)
    with tempfile.TemporaryDirectory(prefix="bench_compile_") as tmp:
        batch = bench.one_batch(datamodule, Path(tmp)).to(args.device)
    device = torch.device(args.device)
    plain = task.model.to(device)
    tree = plain.config
    tree["init_args"]["compile_blocks"] = True
    compiled = UniSplat.from_config(tree).to(device)
    compiled.load_state_dict(plain.state_dict())
    objective = task.objective.to(device)
    nets = {"off": plain, "on": compiled}

    def train(net):
        net.train()
        loss, _ = objective(net(batch.images, mask_seed=0), batch)
        loss.backward()
        net.zero_grad(set_to_none=True)

    def evaluate(net):
        net.eval()
        with torch.no_grad():
            net(batch.images)

    def clock(fn, net) -> float:
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        fn(net)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return time.perf_counter() - start

    load = [os.getloadavg()[0]]
    first: dict[tuple[str, str], float] = {}
    for k, n in nets.items():
        for phase, fn in (("train", train), ("eval", evaluate)):
            first[(k, phase)] = clock(fn, n)
            print(f"first {phase} step, compile_blocks {k}: {first[(k, phase)]:.2f} s "
                  f"(load {os.getloadavg()[0]:.2f})", flush=True)
    times = {(k, phase): [] for k in nets for phase in ("train", "eval")}
    for _ in range(args.repeats):
        for k, n in nets.items():
            times[(k, "train")].append(clock(train, n))
            times[(k, "eval")].append(clock(evaluate, n))
    load.append(os.getloadavg()[0])
    med = {key: statistics.median(v) for key, v in times.items()}
    run = {k: first[(k, "train")] + first[(k, "eval")] + (args.steps - 1) * med[(k, "train")] for k in nets}
    lines = [
        f"# torch.compile of the transformer blocks: {args.config.stem}, batch {list(batch.images.shape)}, "
        f"{device}, torch {torch.__version__}, torch threads {torch.get_num_threads()}, "
        f"load average {load[0]:.2f} → {load[1]:.2f}, inductor cache {'warm' if args.warm_cache else 'cold'}",
        "",
        f"| compile_blocks | first train step (s) | first eval forward (s) | train step (s) | eval forward (s) "
        f"| {args.steps}-step run (s) |",
        "|---|---|---|---|---|---|",
    ]
    for k in nets:
        lines.append(f"| {k} | {first[(k, 'train')]:.2f} | {first[(k, 'eval')]:.2f} | {med[(k, 'train')]:.4f} | "
                     f"{med[(k, 'eval')]:.4f} | {run[k]:.1f} |")  # fmt: skip
    lines.append(f"| speed-up (off / on) | — | — | {med[('off', 'train')] / med[('on', 'train')]:.2f}× | "
                 f"{med[('off', 'eval')] / med[('on', 'eval')]:.2f}× | {run['off'] / run['on']:.2f}× |")  # fmt: skip
    from torch._dynamo.utils import compile_times

    lines += ["", "dynamo/inductor compile time per phase (s, summed over all compiled frames):", "",
              str(compile_times(repr="str", aggregate=True))]  # fmt: skip
    table = "\n".join(lines) + "\n"
    print(table, flush=True)
    return table


if __name__ == "__main__":
    main()
