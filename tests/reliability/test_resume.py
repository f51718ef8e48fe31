"""A fit killed with SIGKILL resumes with ``--ckpt_path last``: at an epoch boundary exactly (same parameters
as the run that was never killed), mid-epoch with the step counter, optimiser, scheduler and RNG restored and
the log saying the epoch's stream restarts. A kill inside a checkpoint write leaves the previous last.ckpt."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from unisplat.models.unisplat import load_unisplat

from reliability.conftest import ROOT, fit_args

RESUME = Path(__file__).resolve().parent / "resume.yaml"
TESTS = ROOT / "tests"


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src"), str(TESTS), env.get("PYTHONPATH", "")])
    env["OMP_NUM_THREADS"] = "1"  # the same arithmetic in every run
    return env


def _fit(run: Path, data: Path, *extra: str, timeout: float = 300, prelude: str = "") -> subprocess.CompletedProcess:
    """``unisplat fit`` in a fresh process (the console script, so DDP can re-launch it); ``prelude`` runs first."""
    args = fit_args(run, data, "--config", str(RESUME), "--trainer.enable_progress_bar=false", *extra)
    if prelude:
        command = [sys.executable, "-c", f"{prelude}\nfrom unisplat.cli import main\nmain({args!r})"]
    else:
        command = [str(Path(sys.executable).with_name("unisplat")), *args]
    return subprocess.run(command, env=_env(), capture_output=True, text=True, timeout=timeout)


def _record(out: Path) -> list[str]:
    return [f'--trainer.callbacks+={{"class_path": "reliability.faults.RecordRun", "init_args": {{"out": "{out}"}}}}']


def _kill_at(step: int) -> list[str]:
    return [f'--trainer.callbacks+={{"class_path": "reliability.faults.KillAtStep", "init_args": {{"step": {step}}}}}']


def _last(run: Path) -> Path:
    found = sorted(run.rglob("last.ckpt"), key=lambda p: p.stat().st_mtime)
    assert found, f"no last.ckpt under {run}"
    return found[-1]


@pytest.mark.slow
def test_a_kill_after_an_epoch_boundary_resumes_exactly(tmp_path, small_data):
    ref = _fit(tmp_path / "ref", small_data, "--trainer.max_steps=4", *_record(tmp_path / "ref_out"))
    assert ref.returncode == 0, ref.stderr[-3000:]
    killed = _fit(tmp_path / "run", small_data, "--trainer.max_steps=4", *_kill_at(3))
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    assert torch.load(_last(tmp_path / "run"), weights_only=True)["global_step"] == 2
    resumed = _fit(tmp_path / "run", small_data, "--trainer.max_steps=4", "--ckpt_path=last", *_record(tmp_path / "res_out"))
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    log = resumed.stdout + resumed.stderr
    assert "resumed from" in log and "at step 2, epoch 1 (an epoch boundary" in log
    want = json.loads((tmp_path / "ref_out" / "rank0.json").read_text())
    got = json.loads((tmp_path / "res_out" / "rank0.json").read_text())
    assert got["global_step"] == want["global_step"] == 4 and got["batches"] == 2  # only steps 3 and 4 ran again
    assert got["param_sum"] == want["param_sum"] and got["param_abs_sum"] == want["param_abs_sum"]


@pytest.mark.slow
def test_a_kill_mid_epoch_resumes_its_state_and_says_the_epoch_restarts(tmp_path, small_data):
    extra = ("--trainer.max_steps=6", "--data.init_args.batches_per_epoch=4")
    killed = _fit(tmp_path / "run", small_data, *extra, *_kill_at(3))
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    resumed = _fit(tmp_path / "run", small_data, *extra, "--ckpt_path=last", *_record(tmp_path / "out"))
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    log = resumed.stdout + resumed.stderr
    assert "at step 2, epoch 0, batch 2 of 4: the training stream cannot resume mid-epoch" in log
    got = json.loads((tmp_path / "out" / "rank0.json").read_text())
    assert got["global_step"] == 6 and got["batches"] == 4
    final = torch.load(_last(tmp_path / "run"), weights_only=True)
    assert final["global_step"] == 6
    assert {int(s["step"]) for s in final["optimizer_states"][0]["state"].values()} == {6}
    assert final["lr_schedulers"][0]["last_epoch"] == 6
    assert final["callbacks"]["NonFiniteGuard"]["skipped"] == 0 and "rng" in final["callbacks"]["ResumeState"]


KILL_IN_SECOND_LAST_WRITE = """
import io, os, signal, torch
_save, _seen = torch.save, []
def save(obj, f, *args, **kwargs):
    name = os.path.basename(os.readlink(f"/proc/self/fd/{f.fileno()}")) if hasattr(f, "fileno") else ""
    if name.startswith(".last.ckpt."):
        _seen.append(name)
        if len(_seen) == 2:  # the second last.ckpt (step 4): write half of it, then die
            buf = io.BytesIO(); _save(obj, buf, *args, **kwargs)
            f.write(buf.getvalue()[: len(buf.getvalue()) // 2]); f.flush(); os.fsync(f.fileno())
            os.kill(os.getpid(), signal.SIGKILL)
    return _save(obj, f, *args, **kwargs)
torch.save = save
"""


@pytest.mark.slow
def test_a_kill_inside_a_checkpoint_write_leaves_the_previous_last_ckpt(tmp_path, small_data):
    killed = _fit(tmp_path / "run", small_data, "--trainer.max_steps=6", prelude=KILL_IN_SECOND_LAST_WRITE)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    last = _last(tmp_path / "run")
    assert torch.load(last, weights_only=True)["global_step"] == 2  # the step-2 checkpoint, whole
    assert load_unisplat(str(last)).config["image_size"] == [32, 32]
    debris = [p.name for p in last.parent.iterdir() if p.name.endswith(".tmp")]
    assert len(debris) == 1 and debris[0].startswith(".last.ckpt.")  # the half-written one never became last.ckpt
