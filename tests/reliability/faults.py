"""Fault injectors and recorders the reliability tests add to real runs (``--trainer.callbacks+=...``).

Importable as ``reliability.faults`` when ``tests/`` is on ``PYTHONPATH`` (the tests set it for the CLI
subprocesses, DDP's re-launched ranks included).
"""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import lightning as L
import torch


class PoisonBatch(L.Callback):
    """Put a NaN into one value of the teacher's semantic features (a corrupt pseudo-label) at the given global steps,
    on one rank only: the forward pass is untouched, the loss becomes NaN.

    Args:
        steps: global steps whose batch is poisoned.
        rank: the rank that poisons (-1: every rank).
        value: what goes in (``nan`` or ``inf``).
    """

    def __init__(self, steps: list[int], rank: int = 0, value: str = "nan") -> None:
        self.steps, self.rank, self.value = set(steps), rank, float(value)

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if trainer.global_step in self.steps and self.rank in (-1, trainer.global_rank):
            batch.teacher.sem[:, 0, 0, 0, 0] = self.value


class PoisonGradient(L.Callback):
    """Make one parameter's gradient Inf after the backward of the given steps (the loss stays finite)."""

    def __init__(self, steps: list[int], parameter: str) -> None:
        self.steps, self.parameter = set(steps), parameter

    def on_after_backward(self, trainer, pl_module) -> None:
        if trainer.global_step in self.steps:
            dict(pl_module.named_parameters())[self.parameter].grad.view(-1)[0] = float("inf")


class KillAtStep(L.Callback):
    """SIGKILL this process at the end of the given global step (after its optimiser step and checkpoint)."""

    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.global_step == self.step:
            os.kill(os.getpid(), signal.SIGKILL)


class RecordRun(L.Callback):
    """At the end of fit, write ``<out>/rank<r>.json``: step, epoch, batches seen, skips, parameter digest."""

    def __init__(self, out: str) -> None:
        self.out, self.batches = Path(out), 0

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.batches += 1

    def on_train_end(self, trainer, pl_module) -> None:
        params = torch.cat([p.detach().flatten().double() for p in pl_module.parameters()])
        guard = next((cb for cb in trainer.callbacks if type(cb).__name__ == "NonFiniteGuard"), None)
        record = {
            "global_step": trainer.global_step,
            "epoch": trainer.current_epoch,
            "batches": self.batches,
            "skipped": None if guard is None else guard.skipped,
            "param_sum": float(params.sum()),
            "param_abs_sum": float(params.abs().sum()),
            "finite": bool(torch.isfinite(params).all()),
        }
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / f"rank{trainer.global_rank}.json").write_text(json.dumps(record))
