"""Throughput of ``unisplat data teach`` with the ``oracle`` teacher, against a rewrite-only baseline.

    .venv/bin/python tools/bench/bench_teach.py [--scenes 64] [--views 4] [--res 64] [--threads 2]

Generates a synthetic train split in a temporary folder, then times, in the same run:

- ``rewrite only`` (the baseline): :func:`teach_set` with a teacher that hands back each clip's stored
  geometry fields — reading, decoding, validating, merging, encoding and writing the shards, no teacher math;
- ``oracle``: :func:`teach_set` with the oracle teacher (geometry + builtin-text-encoder semantics);
- ``oracle call``: the oracle's ``__call__`` alone on the decoded clips.

Prints clips/s (wall and this process's CPU) and the ratio to the baseline, with the load average (other
processes share these cores). VGGT-1B timing needs a GPU and the ``vggt`` package; see the closing note.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import torch

from unisplat.data.shards import index_urls, iter_samples
from unisplat.data.synthetic import write_synthetic_split
from unisplat.data.teachers import OracleTeacher, Provenance, Teacher
from unisplat.data.teachers.teach import teach_set


class StoredGeometry(Teacher):
    """The baseline: returns the geometry fields the clip already holds (no computation)."""

    name = "stored"

    def provenance(self):
        return {"geometry": Provenance("oracle", "unisplat-synthetic-1")}

    def __call__(self, images, ground_truth=None):
        return {k: ground_truth["teacher"][k] for k in ("pose_enc", "points", "conf")}


def _timed(fn) -> tuple[float, float]:
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=64)
    parser.add_argument("--views", type=int, default=4)
    parser.add_argument("--res", type=int, default=64)
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads (default 2: this machine)")
    parser.add_argument("--repeats", type=int, default=3, help="best of this many runs per case")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        src = write_synthetic_split(Path(tmp) / "train", "train", args.scenes, args.views, args.res,
                                    samples_per_shard=16)
        samples = list(iter_samples(index_urls(src)))
        oracle = OracleTeacher()
        oracle.bind({"generator": "unisplat-synthetic-1"})
        cases = {
            "rewrite only (baseline)": lambda: teach_set(src, StoredGeometry(), Path(tmp) / "a", progress=False),
            "oracle": lambda: teach_set(src, OracleTeacher(), Path(tmp) / "b", progress=False),
            "oracle call": lambda: [oracle(None, s) for s in samples],
        }
        cases["oracle"]()  # warm-up: imports, text-encoder table
        load = os.getloadavg()
        times = {name: min((_timed(fn) for _ in range(args.repeats)), key=lambda t: t[0]) for name, fn in cases.items()}
    base = times["rewrite only (baseline)"][0]
    print(f"{args.scenes} clips of {args.views} views at {args.res}x{args.res}, {args.threads} torch threads, "
          f"best of {args.repeats}; load average before: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print("| case | clips/s (wall) | clips/s (CPU) | time / baseline |")
    print("|---|---|---|---|")
    for name, (wall, cpu) in times.items():
        print(f"| {name} | {args.scenes / wall:.1f} | {args.scenes / cpu:.1f} | {wall / base:.2f} |")
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
