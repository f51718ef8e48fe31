"""``unisplat grid``: each cell owns its run directory, is done only with a checkpoint (and its evaluation),
resumes, and prints the evaluation results."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from unisplat.grid import last_logged_metrics, logger_dir_args, main, result_value, summary_table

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
    assert "| a | ok | 14 | 1.5 | 17.25 | 0.5 |" in table
    assert "| b | failed: fit left no checkpoint under b | – | – | – | – |" in table
    assert result_value(results, "target.nvs.ssim") is None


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
