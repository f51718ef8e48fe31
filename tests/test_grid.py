"""``unisplat grid``: one fit per override, resumable, and a comparison table."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from unisplat.data.synthetic import ensure_synthetic
from unisplat.grid import last_logged_metrics, main, summary_table

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_last_logged_metrics_and_table(tmp_path):
    (tmp_path / "v0").mkdir()
    (tmp_path / "v0" / "metrics.csv").write_text("epoch,step,train/loss/total,val/psnr\n0,9,2.5,\n0,19,1.5,\n0,19,,14.0\n")
    metrics = last_logged_metrics(tmp_path)
    assert metrics == {"train/loss/total": 1.5, "val/psnr": 14.0}
    table = summary_table([{"name": "a", "returncode": 0, "metrics": metrics},
                           {"name": "b", "returncode": 1, "metrics": {}}], ["val/psnr", "train/loss/total"])
    assert "| a | ok | 14 | 1.5 |" in table and "| b | failed (1, see b/fit.log) | – | – |" in table


def test_missing_config_is_reported(tmp_path):
    with pytest.raises(SystemExit, match="not found"):
        main(["--base", str(CONFIGS / "pretrain" / "tiny.yaml"), str(tmp_path / "nope.yaml")])


def test_grid_runs_each_cell_once_and_resumes(tmp_path):
    data = ensure_synthetic(tmp_path / "synth", {"train": 4, "val": 2}, views=3, res=32)
    override = tmp_path / "fast.yaml"
    override.write_text(
        "model:\n  init_args:\n    model:\n      init_args:\n        image_size: [32, 32]\n"
        "        gaussian_grid: [4, 4]\n"
    )
    args = ["--base", str(CONFIGS / "pretrain" / "tiny.yaml"), str(override), "--out", str(tmp_path / "grid"),
            "--trainer.max_steps=2", "--trainer.log_every_n_steps=1", "--trainer.limit_val_batches=1", "--trainer.max_time=null",
            f"--data.init_args.root={data}", "--data.init_args.synthetic=null", "--data.init_args.batch_size=2",
            "--data.init_args.image_size=[32, 32]", "--trainer.callbacks=[]", "--trainer.logger.init_args.save_dir="
            + str(tmp_path / "grid" / "fast")]
    main(args)
    record = json.loads((tmp_path / "grid" / "fast" / "done.json").read_text())
    assert record["returncode"] == 0 and "train/loss/total" in record["metrics"]
    assert (tmp_path / "grid" / "grid.md").read_text().startswith("| run | status |")
    stamp = (tmp_path / "grid" / "fast" / "done.json").stat().st_mtime
    main(args)  # resumes: the finished cell is not run again
    assert (tmp_path / "grid" / "fast" / "done.json").stat().st_mtime == stamp
