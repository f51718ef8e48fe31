"""``unisplat grid``: run an ablation grid — one ``unisplat fit`` per override config stacked on a base
config — then (optionally) evaluate every checkpoint, and write one comparison table.

Each cell owns its run directory ``OUT/<name>``, whatever logger the base config sets: the grid points the
trainer's ``default_root_dir`` and the logger's ``save_dir`` (or ``root_dir``) there, so the checkpoints, the
logged metrics and the saved ``config.yaml`` of a cell are its own. A cell is done (``done.json``) only when its
fit succeeded, left a checkpoint inside its directory and (with ``--eval-config``) its evaluation wrote
``results.json``; anything less is an error that a rerun repairs. Runs go one after another in subprocesses
(a crash in one run is recorded and the grid goes on).

With ``--seeds N`` (N > 1) every cell runs N times, ``--seed_everything=k`` for k = 0..N-1, each into
``OUT/<name>/seed_<k>`` (resumable per cell and seed), and the table shows mean ± std over the seeds that
succeeded. Cells are compared at equal steps: a run whose fit stopped before ``trainer.max_steps`` (the
``max_time`` cap) is flagged ``time-capped`` in its record and in the table. ``--reference CELL`` adds a table
of every other cell's difference from that one, with its standard error over the seeds and whether it is beyond
twice that (worse / better) or within it (≈) — which of an ablation's directions the seeds can tell apart.
"""

from __future__ import annotations

import argparse
import csv
import importlib
import inspect
import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import yaml

from unisplat import dotted
from unisplat.files import write_text_atomic

# evaluation numbers shown by default (dotted keys into results.json; a list index picks AUC@5°)
EVAL_COLUMNS = ("target.nvs.psnr", "target.nvs.ssim", "source.ovss.miou", "target.ovss.miou",
                "source.depth.rendered.rel", "pose.C_final.overall.auc.0")  # fmt: skip
# columns where a lower value is better (the rest: higher is better), for --reference
LOWER_IS_BETTER = ("train/loss/total", "val/loss/total", "source.depth.rendered.rel")


def file_versions(run_dir: Path) -> dict[Path, int]:
    """Every ``metrics.csv`` and checkpoint under ``run_dir`` with its modification time (ns): taken before a fit,
    it tells the files that fit wrote from those an earlier, failed attempt at the cell left there."""
    paths = [*run_dir.rglob("metrics.csv"), *run_dir.rglob("*.ckpt")] if run_dir.is_dir() else []
    return {p: p.stat().st_mtime_ns for p in paths}


def _written_since(paths: list[Path], before: dict[Path, int] | None) -> list[Path]:
    """``paths`` new or changed since ``before`` (all when None), oldest first."""
    fresh = [p for p in paths if before is None or before.get(p) != p.stat().st_mtime_ns]
    return sorted(fresh, key=lambda p: p.stat().st_mtime_ns)


def last_logged_metrics(run_dir: Path, before: dict[Path, int] | None = None) -> dict[str, float]:
    """The last logged value of every metric in the run's ``metrics.csv`` files (CSVLogger), newest file last;
    with ``before`` (:func:`file_versions`), only the files written since."""
    values: dict[str, float] = {}
    for path in _written_since(list(run_dir.rglob("metrics.csv")), before):
        with path.open() as f:
            for row in csv.DictReader(f):
                for key, value in row.items():
                    if key not in ("epoch", "step") and value not in ("", None):
                        values[key] = float(value)
    return values


def find_checkpoint(run_dir: Path, before: dict[Path, int] | None = None) -> Path | None:
    """``last.ckpt`` if the run saved one, else the newest checkpoint under the run; with ``before``
    (:func:`file_versions`), only among the checkpoints written since."""
    ckpts = _written_since(list(run_dir.rglob("*.ckpt")), before)
    last = [p for p in ckpts if p.name == "last.ckpt"]
    return (last or ckpts or [None])[-1]


def step_budget(run_dir: Path, ckpt: Path | None) -> dict[str, Any]:
    """The steps a fit ran (the checkpoint's ``global_step``) against its resolved ``trainer.max_steps``.

    ``time_capped`` is True when the fit stopped before ``max_steps`` (the ``max_time`` cap, or any other early
    stop), None when either number is unknown (no checkpoint, or ``max_steps`` unset / -1).
    """
    import torch  # late: `unisplat grid --help` stays quick

    fit_configs = [p for p in run_dir.rglob("config.yaml") if "eval" not in p.relative_to(run_dir).parts]
    max_steps = None
    if fit_configs:
        trainer = (yaml.safe_load(max(fit_configs, key=lambda p: p.stat().st_mtime).read_text()) or {}).get("trainer") or {}
        if isinstance(trainer.get("max_steps"), int) and trainer["max_steps"] > 0:
            max_steps = trainer["max_steps"]
    global_step = None
    if ckpt is not None:
        state = torch.load(ckpt, map_location="cpu", weights_only=True, mmap=True)
        global_step = int(state["global_step"]) if "global_step" in state else None
    capped = None if global_step is None or max_steps is None else global_step < max_steps
    return {"global_step": global_step, "max_steps": max_steps, "time_capped": capped}


def merged_config(paths: Sequence[str]) -> dict[str, Any]:
    """The YAML files merged left to right (nested dicts merge; other values replace), as LightningCLI does."""

    def merge(a: Any, b: Any) -> Any:
        if isinstance(a, dict) and isinstance(b, dict):
            return {**a, **{k: merge(a.get(k), v) for k, v in b.items()}}
        return b

    out: dict[str, Any] = {}
    for path in paths:
        out = merge(out, yaml.safe_load(Path(path).read_text()) or {})
    return out


def logger_dir_args(configs: Sequence[str], run_dir: Path) -> list[str]:
    """Command-line overrides that put the (base) logger's files into ``run_dir``.

    ``logger: false`` / ``true`` / unset need none (``default_root_dir`` places them); a ``class_path`` logger
    gets its ``save_dir`` or ``root_dir`` set. A logger list, or a logger with neither argument, is an error:
    the grid could not keep its cells apart.
    """
    logger = merged_config(configs).get("trainer", {}).get("logger")
    if logger is None or isinstance(logger, bool):
        return []
    if not isinstance(logger, dict) or "class_path" not in logger:
        raise SystemExit(
            f"unisplat grid: trainer.logger of {list(configs)} is {logger!r}; the grid needs one logger given by "
            "class_path (or true/false) to give each cell its own run directory"
        )
    module, _, name = str(logger["class_path"]).rpartition(".")
    try:
        cls = getattr(importlib.import_module(module or "lightning.pytorch.loggers"), name)
    except (ImportError, AttributeError) as err:
        raise SystemExit(f"unisplat grid: cannot import the base logger {logger['class_path']!r}: {err}") from err
    params = inspect.signature(cls.__init__).parameters
    for arg in ("save_dir", "root_dir"):
        if arg in params:
            return [f"--trainer.logger.init_args.{arg}={run_dir}"]
    raise SystemExit(
        f"unisplat grid: the base logger {logger['class_path']} has no save_dir / root_dir argument, so its files "
        "cannot be kept inside each cell's run directory"
    )


def run_one(
    name: str,
    base: list[str],
    override: Path,
    out: Path,
    extra: list[str],
    eval_config: str | None,
    eval_extra: Sequence[str] = (),
    seed: int | None = None,
) -> dict:
    """Fit (and evaluate) one grid cell (with ``seed``: its run of that seed, in ``OUT/<name>/seed_<seed>``);
    returns its record (``done.json`` only when everything succeeded)."""
    run_dir = (out / name if seed is None else out / name / f"seed_{seed}").resolve()
    done = run_dir / "done.json"
    if done.is_file():
        return json.loads(done.read_text())
    run_dir.mkdir(parents=True, exist_ok=True)
    configs = [*base, str(override)]
    cmd = [sys.executable, "-m", "unisplat.cli", "fit"]
    for cfg in configs:
        cmd += ["--config", cfg]
    cmd += [f"--trainer.default_root_dir={run_dir}", *logger_dir_args(configs, run_dir), *extra]
    if seed is not None:
        cmd.append(f"--seed_everything={seed}")
    before = file_versions(run_dir)  # a cell without done.json may hold a failed attempt's logs and checkpoints
    start = time.perf_counter()
    with (run_dir / "fit.log").open("w") as log:
        rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT).returncode
    record: dict = {"name": name, "seed": seed, "override": str(override), "returncode": rc,
                    "fit_seconds": round(time.perf_counter() - start, 1), "command": cmd}  # fmt: skip
    record["metrics"] = last_logged_metrics(run_dir, before)
    ckpt = find_checkpoint(run_dir, before)
    record["checkpoint"] = str(ckpt) if ckpt else None
    record.update(step_budget(run_dir, ckpt))
    record["error"] = None
    if rc != 0:
        record["error"] = f"fit failed with return code {rc} (see {run_dir / 'fit.log'})"
    elif ckpt is None:
        record["error"] = f"fit left no checkpoint under {run_dir} (is ModelCheckpoint in the base callbacks?)"
    elif eval_config:
        record.update(evaluate(run_dir, ckpt, eval_config, eval_extra))
    if record["error"] is None:
        write_text_atomic(done, json.dumps(record, indent=2))
    return record


def evaluate(run_dir: Path, ckpt: Path, eval_config: str, extra: Sequence[str]) -> dict:
    """``unisplat test`` of one checkpoint into ``run_dir/eval``; its results.json (or the error)."""
    eval_dir = run_dir / "eval"
    cmd = [sys.executable, "-m", "unisplat.cli", "test", "--config", eval_config, f"--model.checkpoint={ckpt}",
           f"--model.results_dir={eval_dir}", f"--trainer.default_root_dir={eval_dir}",
           *logger_dir_args([eval_config], eval_dir), *extra]  # fmt: skip
    with (run_dir / "eval.log").open("w") as log:
        rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT).returncode
    results = eval_dir / "results.json"
    out: dict = {"eval_command": cmd, "eval_returncode": rc, "results": None}
    if rc == 0 and results.is_file():
        out["results"] = json.loads(results.read_text())
    else:
        out["error"] = f"evaluation failed with return code {rc} (see {run_dir / 'eval.log'})"
    return out


def result_value(results: Any, key: str) -> Any:
    """The value at a dotted ``key`` of results.json (integers index lists, :func:`unisplat.dotted.lookup`);
    None when absent."""
    return dotted.get(results, key)


def mean_std(values: Sequence[float]) -> str:
    """``mean ± std`` (sample std, n - 1) of the values; the value alone for one; ``–`` for none."""
    values = [v for v in values if isinstance(v, (int, float)) and v == v]
    if not values:
        return "–"
    mean, var = _mean_var(values)
    if len(values) == 1:
        return f"{mean:.4g}"
    return f"{mean:.4g} ± {math.sqrt(var):.2g}"


def _mean_var(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample variance (n - 1; 0 for one value)."""
    mean = sum(values) / len(values)
    return mean, sum((v - mean) ** 2 for v in values) / max(len(values) - 1, 1)


def _ok(r: dict) -> bool:
    return r.get("error") is None and r["returncode"] == 0


def _by_cell(records: list[dict]) -> dict[str, list[dict]]:
    """The records grouped by cell name, in grid order (a cell's seeds together)."""
    cells: dict[str, list[dict]] = {}
    for r in records:
        cells.setdefault(r["name"], []).append(r)
    return cells


def _column(runs: list[dict], key: str, logged: bool) -> list[float]:
    """The finite values of one column (a logged metric, else a results.json key) over the successful runs."""
    values = [r["metrics"].get(key) if logged else result_value(r.get("results"), key) for r in runs if _ok(r)]
    return [float(v) for v in values if isinstance(v, (int, float)) and v == v]


def summary_table(records: list[dict], keys: Sequence[str], eval_keys: Sequence[str] = ()) -> str:
    """Markdown table: one row per cell (its seeds' records grouped by name), the chosen logged metrics and
    evaluation results as columns, mean ± std over the cell's successful seeds, the seed count and the steps
    run (``time-capped`` when a seed stopped before ``max_steps``)."""
    head = "| run | status | seeds | steps | " + " | ".join([*keys, *eval_keys]) + " |"
    lines = [head, "|" + "---|" * (len(keys) + len(eval_keys) + 4)]
    for name, runs in _by_cell(records).items():
        ok = [r for r in runs if _ok(r)]
        failed = [r for r in runs if not _ok(r)]
        status = "ok" if not failed else "; ".join(
            ("failed" if r.get("seed") is None else f"failed (seed {r['seed']})") + f": {r.get('error') or r['returncode']}"
            for r in failed
        )
        steps = sorted({(r.get("global_step"), r.get("max_steps")) for r in ok},
                       key=lambda gm: tuple(-1 if v is None else v for v in gm))
        step_text = ", ".join(f"{'?' if g is None else g}/{'?' if m is None else m}" for g, m in steps) or "–"
        capped = [r for r in ok if r.get("time_capped")]
        if capped:
            seeds = ", ".join(str(r.get("seed")) for r in capped if r.get("seed") is not None)
            step_text += f" time-capped{f' (seed {seeds})' if seeds else ''}"
        values = [mean_std(_column(runs, k, True)) for k in keys]
        values += [mean_std(_column(runs, k, False)) for k in eval_keys]
        lines.append(f"| {name} | {status} | {len(ok)}/{len(runs)} | {step_text} | " + " | ".join(values) + " |")
    return "\n".join(lines)


def difference(reference: Sequence[float], values: Sequence[float], lower_is_better: bool = False) -> str:
    """``Δ ± SE verdict`` of a cell's seeds against the reference cell's: Δ = mean(values) − mean(reference),
    SE = sqrt(s_ref²/n_ref + s²/n) (Welch, sample stds); the verdict is ``worse`` / ``better`` when |Δ| > 2 SE
    (the direction of "better" given by ``lower_is_better``), ``≈`` within it, and ``one seed`` when either side
    has fewer than two runs (no spread to judge against). ``–`` when either side has no value."""
    if not reference or not values:
        return "–"
    (mean_ref, var_ref), (mean, var) = _mean_var(reference), _mean_var(values)
    delta = mean - mean_ref
    if len(reference) < 2 or len(values) < 2:
        return f"{delta:+.3g} (one seed)"
    se = math.sqrt(var_ref / len(reference) + var / len(values))
    if abs(delta) <= 2 * se:
        verdict = "≈"
    else:
        verdict = "better" if (delta < 0) == lower_is_better else "worse"
    if se == 0:
        return f"{delta:+.3g} ± 0 {verdict}"
    decimals = max(0, 1 - math.floor(math.log10(se)))  # Δ to the SE's second significant digit
    return f"{delta:+.{decimals}f} ± {se:.{decimals}f} {verdict}"


def reference_table(records: list[dict], keys: Sequence[str], eval_keys: Sequence[str], reference: str,
                    lower_is_better: Sequence[str] = LOWER_IS_BETTER) -> str:
    """Markdown table: every other cell against ``reference`` (e.g. the full model of an ablation grid), one
    column per metric, each entry :func:`difference` of the two cells' seeds."""
    cells = _by_cell(records)
    if reference not in cells:
        raise SystemExit(f"unisplat grid: --reference {reference!r} is not a cell of this grid ({sorted(cells)})")
    columns = [(k, True) for k in keys] + [(k, False) for k in eval_keys]
    lines = [f"Against `{reference}`: Δ = cell − {reference} (± SE of Δ over seeds); worse / better when |Δ| > 2 SE, "
             "≈ within.", "",
             "| run | " + " | ".join(k for k, _ in columns) + " |", "|" + "---|" * (len(columns) + 1)]
    ref = cells[reference]
    for name, runs in cells.items():
        if name == reference:
            continue
        entries = [difference(_column(ref, k, logged), _column(runs, k, logged), k in lower_is_better)
                   for k, logged in columns]
        lines.append(f"| {name} | " + " | ".join(entries) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="unisplat grid", description=__doc__.split("\n")[0])
    parser.add_argument("--base", action="append", required=True, help="base config(s), stacked in order")
    parser.add_argument("overrides", nargs="+", help="override configs, one grid cell each (e.g. configs/ablations/table5/*.yaml)")
    parser.add_argument("--out", default="runs/grid", help="grid directory (default runs/grid)")
    parser.add_argument("--eval-config", help="evaluate each checkpoint with this config (unisplat test)")
    parser.add_argument("--metrics", nargs="*", default=["train/loss/total", "val/psnr", "val/loss/total"],
                        help="logged metrics shown in the summary table")
    parser.add_argument("--eval-columns", nargs="*", default=list(EVAL_COLUMNS),
                        help="results.json entries (dotted keys) shown in the summary table after an evaluation")
    parser.add_argument("--eval-arg", action="append", default=[],
                        help="an extra argument of every evaluation (repeatable), e.g. a smaller test split")
    parser.add_argument("--seeds", type=int, default=1,
                        help="runs per cell (default 1: the config's seed, in OUT/<cell>); N > 1 runs "
                             "--seed_everything=0..N-1 into OUT/<cell>/seed_<k> and the table shows mean ± std")
    parser.add_argument("--reference",
                        help="a cell to compare every other cell against (e.g. full): a second table of differences "
                             "in mean with their standard error, marked worse / better beyond 2 SE")
    parser.add_argument("--lower-is-better", nargs="*", default=list(LOWER_IS_BETTER),
                        help="columns where lower is better, for --reference's worse / better "
                             f"(default {' '.join(LOWER_IS_BETTER)})")
    parser.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    args, extra = parser.parse_known_args(argv)
    out = Path(args.out)
    names = [Path(p).stem for p in args.overrides]
    if len(set(names)) != len(names):
        raise SystemExit(f"unisplat grid: override configs must have distinct file names, got {names}")
    missing = [p for p in [*args.base, *args.overrides] if not Path(p).is_file()]
    if missing:
        raise SystemExit(f"unisplat grid: config file(s) not found: {missing}")
    if args.reference is not None and args.reference not in names:
        raise SystemExit(f"unisplat grid: --reference {args.reference!r} is not one of the cells {names}")
    if args.seeds < 1:
        raise SystemExit(f"unisplat grid: --seeds must be at least 1, got {args.seeds}")
    seeds: list[int | None] = [None] if args.seeds == 1 else list(range(args.seeds))
    if args.dry_run:
        for name, ov in zip(names, args.overrides):
            configs = [*args.base, ov]
            for seed in seeds:
                run_dir = out / name if seed is None else out / name / f"seed_{seed}"
                where = [f"--trainer.default_root_dir={run_dir}", *logger_dir_args(configs, run_dir), *extra]
                where += [] if seed is None else [f"--seed_everything={seed}"]
                print("unisplat fit " + " ".join(f"--config {c}" for c in configs) + " " + " ".join(where))
        return
    out.mkdir(parents=True, exist_ok=True)
    records = []
    for name, ov in zip(names, args.overrides):
        for seed in seeds:
            label = name if seed is None else f"{name} seed {seed}"
            print(f"[grid] {label} ...", flush=True)
            records.append(run_one(name, args.base, Path(ov), out, extra, args.eval_config, args.eval_arg, seed))
            r = records[-1]
            capped = " — time-capped at step {global_step} of {max_steps}".format(**r) if r.get("time_capped") else ""
            print(f"[grid] {label}: {r.get('error') or 'ok'} (fit {r['fit_seconds']} s){capped}", flush=True)
    eval_columns = args.eval_columns if args.eval_config else ()
    table = summary_table(records, args.metrics, eval_columns)
    if args.reference:
        table += "\n\n" + reference_table(records, args.metrics, eval_columns, args.reference, args.lower_is_better)
    write_text_atomic(out / "grid.json", json.dumps(records, indent=2))
    write_text_atomic(out / "grid.md", table + "\n")
    print(table)
    failed = sorted({r["name"] for r in records if not _ok(r)})
    if failed:
        raise SystemExit(f"unisplat grid: cells {failed} failed (see their logs under {out})")


if __name__ == "__main__":
    main()
