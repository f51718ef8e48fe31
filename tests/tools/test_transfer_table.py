"""tools/bench/transfer_table.py at its smallest setting, as a user runs it: every downstream task fine-tuned
from a (2-step) pretraining checkpoint and from random initialisation over 2 seeds, scored by ``unisplat test``,
and the table written with mean ± std next to each metric's trivial baseline."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_the_transfer_table_runs_at_its_smallest_setting(tmp_path):
    script = ROOT / "tools" / "bench" / "transfer_table.py"
    subprocess.run([sys.executable, str(script), "--smallest", "--out", str(tmp_path)], check=True, cwd=ROOT)
    report = json.loads((tmp_path / "transfer_table.json").read_text())
    tasks = {row["task"] for row in report["rows"]}
    assert tasks == {"depth", "probe_depth", "nvs", "ovss", "probe_seg", "pose"}
    for row in report["rows"]:
        for init in ("pretrained", "random"):
            assert row[init]["n"] == 2, row  # every seed of every cell scored
    base = report["baselines"]
    assert 0 < base["psnr"] < 60 and 0 <= base["miou"] <= 1 and base["depth_rel_median"] > 0 and base["auc"] == 0
    runs = report["runs"]["nvs"]["pretrained"]
    assert [r["seed"] for r in runs] == [0, 1] and all(r["steps"] == 2 for r in runs)
    table = (tmp_path / "transfer_table.md").read_text()
    assert "| nvs | target PSNR ↑ |" in table and " ± " in table and "load average" in table
    # resumable: a second run reuses every cell's results
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("results.json")}
    subprocess.run([sys.executable, str(script), "--smallest", "--out", str(tmp_path)], check=True, cwd=ROOT)
    assert before and all(p.stat().st_mtime_ns == t for p, t in before.items())


def test_the_baselines_are_scored_at_the_size_the_task_configs_test_at():
    """The tiny downstream configs test at 32² from 64² shards: the baselines must see the same views."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("transfer_table", ROOT / "tools" / "bench" / "transfer_table.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert {tuple(module.config_image_size(task)) for task in module.TASKS} == {(32, 32)}
    assert dict((label, key) for label, _, _, key in module.METRICS["ovss"])["target mIoU ↑"] == "target_miou"
