"""tools/bench/bench_compile.py runs end to end on the tiny config (slow: inductor compiles the blocks), and its
run-length column is the first training step + first eval forward + (steps − 1) × the median step."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_bench_compile_prints_both_arms_and_the_run_length_speed_up(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    cmd = [sys.executable, str(ROOT / "tools/bench/bench_compile.py"), "--repeats", "1", "--steps", "3"]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=tmp_path, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    rows = {}
    for line in done.stdout.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if cells[0] in ("off", "on"):
            rows[cells[0]] = [float(c) for c in cells[1:]]
    assert set(rows) == {"off", "on"}, done.stdout
    assert "| 3-step run (s) |" in done.stdout and "speed-up (off / on)" in done.stdout
    for first_train, first_eval, train, _eval, run in rows.values():
        assert run == pytest.approx(first_train + first_eval + 2 * train, abs=0.2)
    assert rows["on"][0] > rows["off"][0]  # the compiled arm's first step pays the (cold) compile
    assert "compile time per phase" in done.stdout
