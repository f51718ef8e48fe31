"""``unisplat grid``: each cell owns its run directory, is done only with a checkpoint (and its evaluation),
resumes, and prints the evaluation results."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from unisplat.grid import (
    difference,
    file_versions,
    find_checkpoint,
    last_logged_metrics,
    logger_dir_args,
    main,
    mean_std,
    reference_table,
    result_value,
    summary_table,
)

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
TINY = CONFIGS / "pretrain" / "tiny.yaml"


def test_last_logged_metrics_and_table(tmp_path):
    (tmp_path / "v0").mkdir()
    (tmp_path / "v0" / "metrics.csv").write_text("epoch,step,train/loss/total,val/psnr\n0,9,2.5,\n0,19,1.5,\n0,19,,14.0\n")
    metrics = last_logged_metrics(tmp_path)
    assert metrics == {"train/loss/total": 1.5, "val/psnr": 14.0}
    results = {"target": {"nvs": {"psnr": 17.25}}, "pose": {"C_final": {"overall": {"auc": [0.5, 0.7]}}}}
    records = [{"name": "a", "returncode": 0, "metrics": metrics, "results": results, "error": None},
               {"name": "b", "returncode": 0, "metrics": {}, "error": "fit left no checkpoint under b"}]
    table = summary_table(records, ["val/psnr", "train/loss/total"], ["target.nvs.psnr", "pose.C_final.overall.auc.0"])
    assert "| a | ok | 1/1 | ?/? | 14 | 1.5 | 17.25 | 0.5 |" in table
    assert "| b | failed: fit left no checkpoint under b | 0/1 | – | – | – | – | – |" in table
    assert result_value(results, "target.nvs.ssim") is None


def test_a_rerun_cell_reports_its_own_metrics_and_checkpoint_not_a_failed_attempts(tmp_path):
    """A cell without done.json is fit again in the same directory: only what that fit writes counts."""
    import os

    old = tmp_path / "version_0"
    old.mkdir()
    (old / "metrics.csv").write_text("epoch,step,train/loss/total,val/psnr\n0,9,0.9,21.5\n")
    (old / "last.ckpt").write_bytes(b"old")
    before = file_versions(tmp_path)
    for n, loss in ((2, 0.5), (10, 0.4)):  # version_10 is written after version_2 (and sorts before it as text)
        new = tmp_path / f"version_{n}"
        new.mkdir()
        (new / "metrics.csv").write_text(f"epoch,step,train/loss/total\n0,19,{loss}\n")
        os.utime(new / "metrics.csv", ns=(0, (old / "metrics.csv").stat().st_mtime_ns + n))
    assert last_logged_metrics(tmp_path, before) == {"train/loss/total": 0.4}
    assert last_logged_metrics(tmp_path)["val/psnr"] == 21.5  # without ``before``: every file, as before
    assert find_checkpoint(tmp_path, before) is None and find_checkpoint(tmp_path) == old / "last.ckpt"


def test_logger_dir_args_follow_the_base_logger(tmp_path):
    def config(logger) -> str:
        path = tmp_path / f"c{len(list(tmp_path.iterdir()))}.yaml"
        path.write_text(yaml.safe_dump({"trainer": {"logger": logger}}))
        return str(path)

    csv = {"class_path": "lightning.pytorch.loggers.CSVLogger", "init_args": {"save_dir": "runs", "name": "x"}}
    assert logger_dir_args([str(TINY)], tmp_path / "cell") == [f"--trainer.logger.init_args.save_dir={tmp_path / 'cell'}"]
    assert logger_dir_args([config(csv)], tmp_path / "c") == [f"--trainer.logger.init_args.save_dir={tmp_path / 'c'}"]
    assert logger_dir_args([config(False)], tmp_path / "c") == []
    with pytest.raises(SystemExit, match="no save_dir / root_dir"):
        logger_dir_args([config({"class_path": "unisplat.files.write_text_atomic"})], tmp_path / "c")
    with pytest.raises(SystemExit, match="one logger"):
        logger_dir_args([config([csv, csv])], tmp_path / "c")


def test_missing_config_is_reported(tmp_path):
    with pytest.raises(SystemExit, match="not found"):
        main(["--base", str(TINY), str(tmp_path / "nope.yaml")])


def _flat(tree, prefix=""):
    if isinstance(tree, dict):
        return {k: v for key, sub in tree.items() for k, v in _flat(sub, f"{prefix}{key}.").items()}
    return {prefix[:-1]: tree}


def _keys(path: Path) -> set[str]:
    return set(_flat(yaml.safe_load(path.read_text())))


@pytest.mark.slow
def test_grid_of_the_real_tiny_config_owns_its_cells_evaluates_them_and_resumes(tmp_path, monkeypatch):
    """The README's grid command on the real tiny config (its CSVLogger, callbacks and all), only max_steps and
    the data size overridden on the command line."""
    monkeypatch.chdir(tmp_path)  # the configs' data/synth and runs/ resolve here
    cells = [CONFIGS / "ablations" / "table5" / f"{name}.yaml" for name in ("wo_sem", "wo_coarse_to_fine")]
    extra = ["--trainer.max_steps=2", "--data.init_args.synthetic={scenes_per_split: {train: 4, val: 2}}"]
    args = ["--base", str(TINY), *map(str, cells), "--out", "grid", "--eval-config", str(CONFIGS / "eval" / "synth.yaml"),
            "--eval-arg=--data.init_args.synthetic={scenes_per_split: {test: 2}}", *extra]
    main(args)
    table = (tmp_path / "grid" / "grid.md").read_text()
    base = yaml.safe_load(subprocess.run(
        [sys.executable, "-m", "unisplat.cli", "fit", "--config", str(TINY), *extra, "--print_config"],
        capture_output=True, text=True, check=True,
    ).stdout)  # fmt: skip
    grid_keys = {"trainer.default_root_dir", "trainer.logger.init_args.save_dir"}
    for cell in cells:
        run = tmp_path / "grid" / cell.stem
        record = json.loads((run / "done.json").read_text())
        assert record["error"] is None and Path(record["checkpoint"]).is_relative_to(run)
        assert not (tmp_path / "runs" / "pretrain_tiny").exists()  # nothing in the base logger's folder
        assert isinstance(result_value(record["results"], "target.nvs.psnr"), float)
        # the fit's resolved config (the evaluation under run/eval saves its own)
        (resolved,) = [p for p in run.rglob("config.yaml") if p.relative_to(run).parts[0] != "eval"]
        differs = {k for k, v in _flat(yaml.safe_load(resolved.read_text())).items() if _flat(base).get(k) != v}
        assert differs - grid_keys <= _keys(cell), f"{cell.stem}: {sorted(differs - grid_keys - _keys(cell))}"
        row = next(line for line in table.splitlines() if line.startswith(f"| {cell.stem} | ok |"))
        assert row.count("–") <= 2, row  # evaluation numbers, not dashes (no labels-free columns here)
    stamp = (tmp_path / "grid" / cells[0].stem / "done.json").stat().st_mtime
    main(args)  # resumes: finished cells are not run again
    assert (tmp_path / "grid" / cells[0].stem / "done.json").stat().st_mtime == stamp


def test_a_cell_without_checkpoint_is_an_error_not_done(tmp_path, monkeypatch):
    """A fit that saves no checkpoint (no ModelCheckpoint) fails the cell, and no done.json marks it finished."""
    monkeypatch.chdir(tmp_path)
    no_ckpt = tmp_path / "no_ckpt.yaml"
    no_ckpt.write_text("trainer:\n  enable_checkpointing: false\n  callbacks: []\n")
    with pytest.raises(SystemExit, match=r"cells \['no_ckpt'\] failed"):
        main(["--base", str(TINY), str(no_ckpt), "--out", "grid", "--trainer.max_steps=1",
              "--data.init_args.synthetic={scenes_per_split: {train: 2, val: 1}}"])
    assert not (tmp_path / "grid" / "no_ckpt" / "done.json").exists()
    assert "no checkpoint" in (tmp_path / "grid" / "grid.md").read_text()


def test_seeds_are_summarised_as_mean_and_std_and_a_time_cap_is_flagged():
    """Known per-seed results: the row is mean ± sample std over the successful seeds, a failed seed is counted
    and named, and a seed that stopped before max_steps marks its cell time-capped."""
    def rec(name, seed, psnr, loss, step=10, error=None):
        return {"name": name, "seed": seed, "returncode": 0, "error": error, "metrics": {"train/loss/total": loss},
                "results": {"target": {"nvs": {"psnr": psnr}}}, "global_step": step, "max_steps": 10,
                "time_capped": step < 10}
    records = [rec("a", 0, 12.0, 1.0), rec("a", 1, 14.0, 2.0), rec("a", 2, 16.0, 3.0),
               rec("b", 0, 10.0, 1.0), rec("b", 1, 11.0, 1.0, step=7), rec("b", 2, 99.0, 9.0, error="boom")]
    table = summary_table(records, ["train/loss/total"], ["target.nvs.psnr"])
    assert "| a | ok | 3/3 | 10/10 | 2 ± 1 | 14 ± 2 |" in table  # std of (12, 14, 16) with n - 1 is 2
    assert "| b | failed (seed 2): boom | 2/3 | 7/10, 10/10 time-capped (seed 1) | 1 ± 0 | 10.5 ± 0.71 |" in table
    assert mean_std([]) == "–" and mean_std([3.0]) == "3" and mean_std([1.0, float("nan")]) == "1"


def test_seeded_runs_have_their_own_directories_resume_per_seed_and_read_the_steps_they_ran(tmp_path, monkeypatch):
    """The fit subprocess stubbed by one that leaves what a Lightning fit leaves (config.yaml with max_steps,
    metrics.csv, a checkpoint with global_step; seed 1 stops early): the grid reads those files."""
    import torch

    calls = []

    def fake_fit(cmd, stdout=None, stderr=None):
        calls.append(cmd)
        run = Path(next(a.split("=", 1)[1] for a in cmd if a.startswith("--trainer.default_root_dir=")))
        seed = int(next(a.split("=", 1)[1] for a in cmd if a.startswith("--seed_everything=")))
        (run / "version_0" / "checkpoints").mkdir(parents=True)
        (run / "version_0" / "config.yaml").write_text(f"seed_everything: {seed}\ntrainer:\n  max_steps: 4\n")
        (run / "version_0" / "metrics.csv").write_text(f"epoch,step,train/loss/total\n0,1,{seed + 1.0}\n")
        torch.save({"global_step": 4 - seed}, run / "version_0" / "checkpoints" / "last.ckpt")
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr("unisplat.grid.subprocess.run", fake_fit)
    cell = tmp_path / "cell.yaml"
    cell.write_text("trainer:\n  max_steps: 4\n")
    args = ["--base", str(TINY), str(cell), "--out", str(tmp_path / "grid"), "--seeds", "2", "--metrics", "train/loss/total"]
    main(args)
    assert [c[-1] for c in calls] == ["--seed_everything=0", "--seed_everything=1"]
    records = json.loads((tmp_path / "grid" / "grid.json").read_text())
    assert [(r["seed"], r["global_step"], r["max_steps"], r["time_capped"]) for r in records] == [(0, 4, 4, False), (1, 3, 4, True)]
    assert all(Path(r["checkpoint"]).is_relative_to(tmp_path / "grid" / "cell" / f"seed_{r['seed']}") for r in records)
    assert "| cell | ok | 2/2 | 3/4, 4/4 time-capped (seed 1) | 1.5 ± 0.71 |" in (tmp_path / "grid" / "grid.md").read_text()
    (tmp_path / "grid" / "cell" / "seed_1" / "done.json").unlink()
    shutil.rmtree(tmp_path / "grid" / "cell" / "seed_1" / "version_0")
    main(args)  # resumes per (cell, seed): only seed 1 runs again
    assert [c[-1] for c in calls[2:]] == ["--seed_everything=1"]
    with pytest.raises(SystemExit, match="--reference 'full' is not one of the cells"):
        main([*args, "--reference", "full"])  # refused before anything runs
    assert len(calls) == 3
    main([*args, "--reference", "cell"])  # all done: the table of differences is written (no other cell: no rows)
    assert "Against `cell`" in (tmp_path / "grid" / "grid.md").read_text() and len(calls) == 3


@pytest.mark.slow
def test_seeded_cells_run_into_their_own_directories_and_a_time_cap_is_recorded(tmp_path, monkeypatch):
    """The real CLI on the tiny config, 2 seeds of one cell: one run directory per seed with its
    --seed_everything, resumable per seed, and max_time=1 s stopping the fit before step 20 is flagged."""
    monkeypatch.chdir(tmp_path)
    cell = CONFIGS / "ablations" / "table5" / "wo_sem.yaml"
    args = ["--base", str(TINY), str(cell), "--out", "grid", "--seeds", "2", "--trainer.max_steps=20",
            "--trainer.max_time=00:00:00:01", "--trainer.limit_val_batches=0",
            "--data.init_args.synthetic={scenes_per_split: {train: 2, val: 1}}"]
    main(args)
    for seed in (0, 1):
        record = json.loads((tmp_path / "grid" / "wo_sem" / f"seed_{seed}" / "done.json").read_text())
        assert record["seed"] == seed and f"--seed_everything={seed}" in record["command"]
        assert record["max_steps"] == 20 and 0 < record["global_step"] < 20 and record["time_capped"] is True
    table = (tmp_path / "grid" / "grid.md").read_text()
    assert "/20 time-capped (seed 0, 1) |" in table and "| wo_sem | ok | 2/2 |" in table
    stamp = (tmp_path / "grid" / "wo_sem" / "seed_1" / "done.json").stat().st_mtime
    (tmp_path / "grid" / "wo_sem" / "seed_0" / "done.json").unlink()
    main(args)  # only the seed without done.json runs again
    assert (tmp_path / "grid" / "wo_sem" / "seed_1" / "done.json").stat().st_mtime == stamp
    assert (tmp_path / "grid" / "wo_sem" / "seed_0" / "done.json").is_file()


def test_reference_table_marks_differences_beyond_twice_their_standard_error():
    """Known seeds: Δ and Welch's SE by hand; a gap beyond 2 SE is worse or better by the column's direction,
    one within it is ≈, a single seed has no spread to judge, and an unknown reference is refused."""
    def rec(name, seed, psnr, rel):
        return {"name": name, "seed": seed, "returncode": 0, "error": None, "metrics": {},
                "results": {"target": {"nvs": {"psnr": psnr}}, "depth": {"rel": rel}}}
    records = [rec("full", 0, 14.0, 26.0), rec("full", 1, 14.2, 27.0), rec("full", 2, 14.4, 28.0),
               rec("wo_a", 0, 13.0, 44.0), rec("wo_a", 1, 13.2, 46.0), rec("wo_a", 2, 13.4, 48.0),
               rec("wo_b", 0, 14.1, 20.0), rec("wo_b", 1, 14.3, 21.0), rec("wo_b", 2, 14.5, 22.0),
               rec("wo_c", 0, 15.0, 27.0)]
    table = reference_table(records, [], ["target.nvs.psnr", "depth.rel"], "full", lower_is_better=["depth.rel"])
    # psnr: Δ = -1.0, SE = sqrt(0.04/3 + 0.04/3) = 0.163; rel: Δ = +19, SE = sqrt(1/3 + 4/3) = 1.29
    assert "| wo_a | -1.00 ± 0.16 worse | +19.0 ± 1.3 worse |" in table
    # psnr: Δ = +0.1 within 2 SE; rel: Δ = -6 with SE 0.82, lower is better
    assert "| wo_b | +0.10 ± 0.16 ≈ | -6.00 ± 0.82 better |" in table
    assert "| wo_c | +0.8 (one seed) | +0 (one seed) |" in table
    assert "| full |" not in table
    assert difference([], [1.0]) == "–"
    assert difference([1.0, 1.0], [1.0, 1.0]) == "+0 ± 0 ≈" and difference([1.0, 1.0], [2.0, 2.0]) == "+1 ± 0 better"
    assert difference([0.14, 0.15, 0.16], [0.1401, 0.1501, 0.1601]) == "+0.0001 ± 0.0082 ≈"
    with pytest.raises(SystemExit, match="--reference 'nope' is not a cell"):
        reference_table(records, [], ["depth.rel"], "nope")
