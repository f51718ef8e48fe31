"""Shard reading throughput: samples/s read (decoded + validated) and read + collated into batches.

    PYTHONPATH=src .venv/bin/python tools/bench/bench_shards.py [--res 64 256] [--scenes 64 16]
        [--baseline-src OLD/src] [--rounds 2] [--json out.json]

For each resolution it writes a synthetic train split (4 views, teacher fields included) with the
shard writer of the code under test, then times, on one thread and in one process:

- ``read``: one pass of ``unisplat.data.shards.iter_samples`` over the split's shards (tar reading,
  PNG/npy/npz decoding, schema validation);
- ``read+collate``: one epoch of ``MultiViewDataModule.train_dataloader()`` (batch 4, no workers, no
  shuffling, native resolution): the above plus view sampling, relative cameras and collation into a
  ``Batch``.

``--baseline-src`` names another checkout's ``src`` folder (e.g. ``git archive main src | tar -x -C /tmp/old``):
the same measurements run there in a subprocess, alternating with the current code for ``--rounds``
rounds, so both are measured in the same machine state; the table gives medians and the ratio
current / baseline, per second of wall time and per second of this process's CPU time (all its
threads; less sensitive to other processes on a shared machine). Load average is printed before and
after.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


MEASURES = ("read", "read+collate", "read (CPU s)", "read+collate (CPU s)")


def _measure(res: int, scenes: int, repeats: int) -> dict[str, float]:
    """Samples/s of the code importable as ``unisplat`` (this process), medians over ``repeats`` passes."""
    import torch

    torch.set_num_threads(1)
    from unisplat.data.datamodule import MultiViewDataModule
    from unisplat.data.shards import index_urls, iter_samples
    from unisplat.data.synthetic import write_synthetic_split

    batch = 4
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        write_synthetic_split(root / "train", "train", scenes, views=4, res=res, seed=0, samples_per_shard=8)
        urls = index_urls(root / "train")
        dm = MultiViewDataModule(
            root=str(root), batch_size=batch, num_workers=0, resampled=False, shardshuffle=False,
            shuffle_buffer=0, batches_per_epoch=scenes // batch, seed=0,
        )  # fmt: skip
        rates: dict[str, list[float]] = {name: [] for name in MEASURES}
        for _ in range(repeats):
            wall, cpu = time.perf_counter(), time.process_time()
            n = sum(1 for _ in iter_samples(urls))
            rates["read"].append(n / (time.perf_counter() - wall))
            rates["read (CPU s)"].append(n / (time.process_time() - cpu))
            loader = dm.train_dataloader()
            wall, cpu = time.perf_counter(), time.process_time()
            n = sum(int(b.images.shape[0]) for b in loader)
            rates["read+collate"].append(n / (time.perf_counter() - wall))
            rates["read+collate (CPU s)"].append(n / (time.process_time() - cpu))
    return {name: statistics.median(values) for name, values in rates.items()}


def _run_baseline(src: str, res: int, scenes: int, repeats: int) -> dict[str, float]:
    env = dict(os.environ, PYTHONPATH=os.path.abspath(src))
    cmd = [sys.executable, __file__, "--worker", str(res), str(scenes), str(repeats)]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--res", type=int, nargs="+", default=[64, 256], help="square resolutions (default 64 256)")
    parser.add_argument("--scenes", type=int, nargs="+", default=[64, 16], help="clips per resolution")
    parser.add_argument("--repeats", type=int, default=3, help="timed passes per measurement (median)")
    parser.add_argument("--rounds", type=int, default=1, help="alternating baseline/current rounds")
    parser.add_argument("--baseline-src", help="src folder of the baseline checkout (run in a subprocess)")
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--worker", nargs=3, type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(_measure(*args.worker)))
        return
    if len(args.scenes) != len(args.res):
        parser.error("--scenes needs one count per --res")
    print(f"load average before: {os.getloadavg()}  ({os.cpu_count()} CPUs, one thread per measurement)")
    results: dict[str, dict[str, list[float]]] = {}
    for res, scenes in zip(args.res, args.scenes):
        for _ in range(args.rounds):
            runs = [("current", lambda: _measure(res, scenes, args.repeats))]
            if args.baseline_src:
                runs.insert(0, ("baseline", lambda: _run_baseline(args.baseline_src, res, scenes, args.repeats)))
            for name, fn in runs:
                for metric, value in fn().items():
                    results.setdefault(f"{res}", {}).setdefault(f"{name} {metric}", []).append(value)
    print(f"load average after: {os.getloadavg()}")
    print("\n| res | measure | baseline samples/s | current samples/s | current / baseline |")
    print("|---|---|---|---|---|")
    for res, by in results.items():
        for metric in MEASURES:
            cur = statistics.median(by[f"current {metric}"])
            base = by.get(f"baseline {metric}")
            base_s = f"{statistics.median(base):.1f}" if base else "-"
            ratio = f"{cur / statistics.median(base):.2f}x" if base else "-"
            print(f"| {res}² | {metric} | {base_s} | {cur:.1f} | {ratio} |")
    if args.json:
        from unisplat.files import write_text_atomic

        write_text_atomic(args.json, json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
