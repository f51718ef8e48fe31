"""Synthetic generator throughput (DESIGN §4.2 asks for >= 20 scenes/s at 64² with 4 views, one process).

    .venv/bin/python tools/bench/bench_synth.py [--scenes 100] [--views 4] [--res 64] [--write]

Prints scenes/s of ``generate_scene`` (everything in the sample: ray casting, textures, teacher fields,
boxes, occupancy, prompts) and, with ``--write``, of ``write_synthetic_split`` for a val split (adds the
overlap measurement, schema validation, PNG/npz encoding and tar writing).
"""

from __future__ import annotations

import argparse
import tempfile
import time

from unisplat.data.synthetic import generate_scene, write_synthetic_split
from unisplat.text import build_text_encoder


def _rates(fn, scenes: int) -> tuple[float, float]:
    """Scenes per second of wall time and of this process's CPU time (the latter is what a quiet machine
    gives a single-threaded generator; wall time also counts time lost to other processes)."""
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return scenes / (time.perf_counter() - wall), scenes / (time.process_time() - cpu)


def bench_generate(scenes: int, views: int, res: int) -> tuple[float, float]:
    encoder = build_text_encoder("builtin")
    generate_scene(10**6, views, res, encoder)  # warm-up: imports, caches

    def run() -> None:
        for i in range(scenes):
            generate_scene((0, 0, i), views, res, encoder)

    return _rates(run, scenes)


def bench_write(scenes: int, views: int, res: int) -> tuple[float, float]:
    with tempfile.TemporaryDirectory() as tmp:
        return _rates(lambda: write_synthetic_split(tmp, "val", scenes, views, res, seed=0), scenes)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=100)
    parser.add_argument("--views", type=int, default=4)
    parser.add_argument("--res", type=int, default=64)
    parser.add_argument("--write", action="store_true", help="also time writing a val split to shards")
    args = parser.parse_args()
    wall, cpu = bench_generate(args.scenes, args.views, args.res)
    print(f"generate_scene: {wall:.1f} scenes/s wall, {cpu:.1f} scenes/s CPU "
          f"({args.views} views at {args.res}x{args.res}, {args.scenes} scenes, one thread)")
    if args.write:
        wall, cpu = bench_write(args.scenes, args.views, args.res)
        print(f"write_synthetic_split (val): {wall:.1f} scenes/s wall, {cpu:.1f} scenes/s CPU")


if __name__ == "__main__":
    main()
