"""``unisplat grid``: run an ablation grid — one ``unisplat fit`` per override config stacked on a base
config — then (optionally) evaluate every checkpoint, and write one comparison table.

Each run gets its own directory ``OUT/<name>``; a run whose ``done.json`` exists is not repeated, so an
interrupted grid resumes where it stopped. Runs go one after another in subprocesses (a crash in one
run is recorded and the grid goes on).
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

from unisplat.files import write_text_atomic


def last_logged_metrics(run_dir: Path) -> dict[str, float]:
    """The last logged value of every metric in the run's ``metrics.csv`` files (CSVLogger)."""
    values: dict[str, float] = {}
    for path in sorted(run_dir.rglob("metrics.csv")):
        with path.open() as f:
            for row in csv.DictReader(f):
                for key, value in row.items():
                    if key not in ("epoch", "step") and value not in ("", None):
                        values[key] = float(value)
    return values


def find_checkpoint(run_dir: Path) -> Path | None:
    """``last.ckpt`` if the run saved one, else the newest checkpoint under the run."""
    ckpts = sorted(run_dir.rglob("*.ckpt"), key=lambda p: p.stat().st_mtime)
    last = [p for p in ckpts if p.name == "last.ckpt"]
    return (last or ckpts or [None])[-1]


def run_one(name: str, base: list[str], override: Path, out: Path, extra: list[str], eval_config: str | None) -> dict:
    """Fit (and evaluate) one grid cell; returns its record (also written to ``done.json``)."""
    run_dir = out / name
    done = run_dir / "done.json"
    if done.is_file():
        return json.loads(done.read_text())
    run_dir.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "unisplat.cli", "fit"]
    for cfg in base:
        cmd += ["--config", cfg]
    cmd += ["--config", str(override), f"--trainer.default_root_dir={run_dir}", *extra]
    start = time.perf_counter()
    with (run_dir / "fit.log").open("w") as log:
        rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT).returncode
    record: dict = {"name": name, "override": str(override), "returncode": rc,
                    "fit_seconds": round(time.perf_counter() - start, 1), "command": cmd}
    record["metrics"] = last_logged_metrics(run_dir)
    ckpt = find_checkpoint(run_dir)
    record["checkpoint"] = str(ckpt) if ckpt else None
    if rc == 0 and ckpt is not None and eval_config:
        eval_dir = run_dir / "eval"
        ecmd = [sys.executable, "-m", "unisplat.cli", "test", "--config", eval_config,
                f"--model.checkpoint={ckpt}", f"--model.results_dir={eval_dir}",
                f"--trainer.default_root_dir={eval_dir}"]
        with (run_dir / "eval.log").open("w") as log:
            record["eval_returncode"] = subprocess.run(ecmd, stdout=log, stderr=subprocess.STDOUT).returncode
        results = eval_dir / "results.json"
        record["results"] = json.loads(results.read_text()) if results.is_file() else None
    if rc == 0:
        write_text_atomic(done, json.dumps(record, indent=2))
    return record


def summary_table(records: list[dict], keys: Sequence[str]) -> str:
    """Markdown table: one row per run, the chosen logged metrics as columns."""
    head = "| run | status | " + " | ".join(keys) + " |"
    lines = [head, "|" + "---|" * (len(keys) + 2)]
    for r in records:
        status = "ok" if r["returncode"] == 0 else f"failed ({r['returncode']}, see {r['name']}/fit.log)"
        cells = [f"{r['metrics'][k]:.4g}" if k in r["metrics"] else "–" for k in keys]
        lines.append(f"| {r['name']} | {status} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="unisplat grid", description=__doc__.split("\n")[0])
    parser.add_argument("--base", action="append", required=True, help="base config(s), stacked in order")
    parser.add_argument("overrides", nargs="+", help="override configs, one grid cell each (e.g. configs/ablations/table5/*.yaml)")
    parser.add_argument("--out", default="runs/grid", help="grid directory (default runs/grid)")
    parser.add_argument("--eval-config", help="evaluate each checkpoint with this config (unisplat test)")
    parser.add_argument("--metrics", nargs="*", default=["train/loss/total", "val/psnr", "val/loss/total"],
                        help="logged metrics shown in the summary table")
    parser.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    args, extra = parser.parse_known_args(argv)
    out = Path(args.out)
    names = [Path(p).stem for p in args.overrides]
    if len(set(names)) != len(names):
        raise SystemExit(f"unisplat grid: override configs must have distinct file names, got {names}")
    missing = [p for p in [*args.base, *args.overrides] if not Path(p).is_file()]
    if missing:
        raise SystemExit(f"unisplat grid: config file(s) not found: {missing}")
    if args.dry_run:
        for name, ov in zip(names, args.overrides):
            base = " ".join(f"--config {b}" for b in args.base)
            print(f"unisplat fit {base} --config {ov} --trainer.default_root_dir={out / name} {' '.join(extra)}")
        return
    out.mkdir(parents=True, exist_ok=True)
    records = []
    for name, ov in zip(names, args.overrides):
        print(f"[grid] {name} ...", flush=True)
        records.append(run_one(name, args.base, Path(ov), out, extra, args.eval_config))
        print(f"[grid] {name}: returncode {records[-1]['returncode']} in {records[-1]['fit_seconds']} s", flush=True)
    table = summary_table(records, args.metrics)
    write_text_atomic(out / "grid.json", json.dumps(records, indent=2))
    write_text_atomic(out / "grid.md", table + "\n")
    print(table)
    if any(r["returncode"] != 0 for r in records):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
