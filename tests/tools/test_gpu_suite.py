"""tools/bench/gpu_suite.py --tiny runs on the CPU, in a process where kornia, webdataset, rerun, lpips,
jsonargparse and gsplat cannot be imported (the GPU machines lack them), and writes every row as JSON."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
HIDDEN = ("kornia", "webdataset", "rerun", "lpips", "jsonargparse", "gsplat")
BLOCKER = f'''
import importlib.abc, sys

class _Hidden(importlib.abc.MetaPathFinder):
    """Acts as if these packages were not installed."""

    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {HIDDEN!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}} (hidden by test_gpu_suite)", name=name)
        return None

sys.meta_path.insert(0, _Hidden())
'''


def test_gpu_suite_tiny_mode_needs_none_of_the_missing_packages(tmp_path):
    (tmp_path / "sitecustomize.py").write_text(BLOCKER)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), str(ROOT / "src")]), OMP_NUM_THREADS="1",
               MKL_NUM_THREADS="1")  # fmt: skip
    for name in HIDDEN:  # the blocker is active in such a process
        probe = subprocess.run([sys.executable, "-c", f"import {name}"], env=env, capture_output=True, text=True)
        assert probe.returncode != 0 and "hidden by test_gpu_suite" in probe.stderr, name
    out = tmp_path / "suite.json"
    cmd = [sys.executable, str(ROOT / "tools/bench/gpu_suite.py"), "--tiny", "--device", "cpu", "--repeats", "1",
           "--warmup", "0", "--out", str(out)]  # fmt: skip
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(out.read_text())
    rows = {r["row"]: r for r in result["rows"]}
    assert set(rows) == {"gpu tests", "reconstruct 2 views", "reconstruct 4 views", "render torch fwd+bwd",
                         "train ddp", "train fsdp + activation ckpt", "render gsplat fwd+bwd"}  # fmt: skip
    for name in ("reconstruct 2 views", "reconstruct 4 views", "render torch fwd+bwd", "train ddp",
                 "train fsdp + activation ckpt"):  # fmt: skip
        assert rows[name]["seconds"] > 0, name
    assert rows["reconstruct 4 views"]["gaussians"] == 2 * rows["reconstruct 2 views"]["gaussians"]
    assert rows["train ddp"]["step_flops"] > 1e9 and 0 < rows["train ddp"]["mfu"] < 1
    assert rows["train ddp"]["note"] == ""  # tiny.yaml has LPIPS off: nothing was dropped
    assert rows["gpu tests"]["status"].startswith("not run") and rows["render gsplat fwd+bwd"]["status"].startswith("not run")
    assert "| train fsdp + activation ckpt |" in done.stdout


def test_the_gsplat_row_renders_what_the_torch_row_renders(monkeypatch):
    """Its child process gets the suite's --tiny, --warmup and --device (not one fixed setting)."""
    import importlib.util
    import types

    import torch

    spec = importlib.util.spec_from_file_location("gpu_suite", ROOT / "tools" / "bench" / "gpu_suite.py")
    suite = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(suite)
    seen = {}

    def run(cmd, **kwargs):
        seen["cmd"] = cmd
        return types.SimpleNamespace(returncode=0, stdout='{"row": "render gsplat fwd+bwd"}\n', stderr="")

    monkeypatch.setitem(sys.modules, "gsplat", types.ModuleType("gsplat"))
    monkeypatch.setattr(suite.subprocess, "run", run)
    monkeypatch.setattr(suite, "WARMUP", 3)
    suite.row_gsplat(torch.device("cuda:1"), True, 2, 10.0)
    args = seen["cmd"][2:]
    assert args[:3] == ["--gsplat-child", "--repeats", "2"] and "--tiny" in args
    assert args[args.index("--warmup") + 1] == "3" and args[args.index("--device") + 1] == "cuda:1"
    assert all(key != "V100" for key, _ in suite.BF16_PEAK_TFLOPS)  # no bf16 tensor cores: no bf16 peak
