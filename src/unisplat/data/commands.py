"""``unisplat data synth``, ``unisplat data convert`` (dispatch), ``unisplat data inspect`` and ``unisplat data teach``."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from typing import Sequence

USAGE = """usage: unisplat data {synth,convert,inspect,teach} [options]

  synth    generate the built-in synthetic dataset (train/val/test shard sets)
  convert  convert a capture or dataset (transforms.json, COLMAP) into a shard set
  inspect  validate shards, print counts/schema/resolution, optionally write a Rerun recording
  teach    write a teacher's pseudo labels into a shard set (--report: its agreement with the ground truth)
"""


def synth_main(argv: Sequence[str]) -> None:
    """Generate the synthetic splits under ``--out`` (one shard-set folder per split)."""
    parser = argparse.ArgumentParser(prog="unisplat data synth", description="Generate the synthetic dataset.")
    parser.add_argument("--out", default="data/synth", help="root folder; splits go to OUT/<split> (default data/synth)")
    parser.add_argument("--scenes", type=int, default=None, help="training clips (default: the built-in set's 256)")
    parser.add_argument("--eval-scenes", type=int, default=None, help="clips in val and in test (default 32)")
    parser.add_argument("--views", type=int, default=4, help="views per clip (default 4)")
    parser.add_argument("--res", type=int, default=64, help="image size in pixels, square (default 64)")
    parser.add_argument("--seed", type=int, default=0, help="base seed; splits use disjoint seed streams (default 0)")
    parser.add_argument("--splits", nargs="+", default=["train", "val", "test"], choices=["train", "val", "test"],
                        help="splits to generate")
    parser.add_argument("--text-encoder", default="builtin", help="text encoder for semantic teacher features")
    parser.add_argument("--force", action="store_true", help="regenerate splits that already exist")
    args = parser.parse_args(argv)

    from pathlib import Path
    import shutil

    from unisplat.data.synthetic import DEFAULT_SCENES_PER_SPLIT, ensure_synthetic

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    sizes = {"train": args.scenes, "val": args.eval_scenes, "test": args.eval_scenes}
    scenes = {s: sizes[s] if sizes[s] is not None else DEFAULT_SCENES_PER_SPLIT[s] for s in args.splits}
    root = Path(args.out)
    if args.force:
        for split in scenes:
            shutil.rmtree(root / split, ignore_errors=True)
    start = time.perf_counter()
    ensure_synthetic(root, scenes, views=args.views, res=args.res, seed=args.seed, text_encoder=args.text_encoder)
    total = sum(scenes.values())
    print(f"synthetic data: {scenes} clips of {args.views} views at {args.res}px in {root} "
          f"({time.perf_counter() - start:.1f} s for {total} clips, or found in place)")


def main(argv: Sequence[str]) -> None:
    argv = list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return
    command, rest = argv[0], argv[1:]
    if command == "synth":
        synth_main(rest)
    elif command == "convert":
        from unisplat.data.converters.command import main as convert_main

        convert_main(rest)
    elif command == "inspect":
        from unisplat.data.inspect import main as inspect_main

        inspect_main(rest)
    elif command == "teach":
        from unisplat.data.teachers.command import main as teach_main

        teach_main(rest)
    else:
        print(f"unisplat data: unknown command {command!r}\n\n{USAGE}", file=sys.stderr)
        raise SystemExit(2)
