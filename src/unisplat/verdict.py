"""``unisplat verdict CKPT``: score a pretraining checkpoint on the synthetic validation split next to the
trivial baselines (mean-colour image, constant depth, identity pose, majority class) and say whether it clearly
beats each — the learning report's rule (:data:`unisplat.tasks.baselines.CLEAR_MARGIN`). ``make demo`` ends with it.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any, Sequence

from unisplat.files import write_text_atomic


def _finite(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return None if isinstance(value, float) and not math.isfinite(value) else value


def _fmt(value: Any) -> str:
    return "–" if value is None else f"{value:.3g}"


def verdict_markdown(rows: list[dict], checkpoint: str, split: str, num_scenes: int) -> str:
    """The comparison rows as a short Markdown table with a one-line summary."""
    wins = sum(r["clearly_better"] for r in rows)
    lines = [f"## Verdict: {checkpoint} on the {split} split ({num_scenes} scenes)", "",
             "'clearly': PSNR ≥ +1 dB, AbsRel and rotation error ≤ 0.8× the baseline, accuracy / mIoU ≥ +0.05", "",
             "| metric | model | baseline | clearly better |", "|---|---|---|---|"]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['metric']} | {_fmt(r['model'])} | {_fmt(r['baseline'])} | "
                     f"{'yes' if r['clearly_better'] else '**no**'} |")  # fmt: skip
    lines += ["", f"clearly beats {wins} of {len(rows)} trivial baselines"]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog="unisplat verdict", description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint", help="a pretraining checkpoint (.ckpt), e.g. runs/pretrain_tiny/version_0/checkpoints/last.ckpt")
    parser.add_argument("--data-root", default="data/synth", help="the synthetic set (its train split gives the baselines' constants)")
    parser.add_argument("--split", default="val", help="the split scored (default val; the test split stays unseen while tuning)")
    parser.add_argument("--image-size", type=int, nargs=2, default=None,
                        help="resize the views to H W (default: the checkpoint's image_size, the only size it takes)")
    parser.add_argument("--batch", type=int, default=8, help="evaluation batch size")
    parser.add_argument("--scenes", type=int, default=None,
                        help="score only the first N scenes of the split's evaluation_index.json (default: all)")
    parser.add_argument("--pnp", action="store_true", help="also run the PnP pose head (slower; not used by the verdict)")
    parser.add_argument("--out", default=None, help="where verdict.{json,md} and the protocol files go (default: beside the checkpoint)")
    args = parser.parse_args(argv)
    ckpt, root = Path(args.checkpoint), Path(args.data_root)
    if not ckpt.is_file():
        raise SystemExit(f"unisplat verdict: checkpoint {ckpt} not found")
    for split in ("train", args.split):
        if not (root / split / "evaluation_index.json").is_file() and not (root / split).is_dir():
            raise SystemExit(f"unisplat verdict: {root / split} is not a split of the synthetic set (no such folder)")
    out = Path(args.out) if args.out else ckpt.parent.parent / "verdict"
    out.mkdir(parents=True, exist_ok=True)

    from unisplat.data.shards import read_index  # late: `unisplat verdict --help` stays quick
    from unisplat.tasks.baselines import (
        baselines, checkpoint_image_size, comparison_rows, eval_datamodule, model_scores, protocol, training_constants,
    )  # fmt: skip

    start = time.perf_counter()
    if args.image_size is None:  # score the model at its own size (a 32² checkpoint of 64² shards: resize to 32²)
        args.image_size = checkpoint_image_size(ckpt)
    dm = lambda: eval_datamodule(root, args.split, args.image_size, args.batch, scenes=args.scenes, out=out)  # noqa: E731
    results = protocol(str(ckpt), dm(), out / "protocol", pnp=args.pnp)
    base = baselines(dm(), training_constants(root), len(read_index(root / args.split)["classes"]))
    model = model_scores(results)
    rows = comparison_rows(model, base)
    report = _finite({"schema": "unisplat-verdict-v1", "checkpoint": str(ckpt), "split": args.split,
                      "image_size": list(args.image_size), "model": model, "baseline": base, "comparison": rows,
                      "seconds": round(time.perf_counter() - start, 1)})  # fmt: skip
    markdown = verdict_markdown(rows, str(ckpt), args.split, model["num_scenes"])
    write_text_atomic(out / "verdict.json", json.dumps(report, indent=2, allow_nan=False) + "\n")
    write_text_atomic(out / "verdict.md", markdown)
    print(markdown + f"(scored in {report['seconds']} s; {out / 'verdict.md'})", flush=True)
    return report


if __name__ == "__main__":
    main()
