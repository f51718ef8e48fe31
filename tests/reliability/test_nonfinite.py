"""NaN/Inf in a loss or gradient skips that optimiser step (parameters and AdamW state untouched), is logged
and counted, and too many in a row stop the run with an error naming the switch. DDP: see test_ddp_faults."""

from __future__ import annotations

import logging

import lightning as L
import pytest
import torch

from unisplat.callbacks.nonfinite import NonFiniteGuard, NonFiniteTrainingError
from unisplat.losses import UniSplatObjective
from unisplat.tasks import PretrainTask

from models.tiny import tiny_batch, tiny_model
from reliability.faults import PoisonBatch, PoisonGradient


class Snapshots(L.Callback):
    """Parameters before each training batch, and AdamW's step count after it."""

    def __init__(self) -> None:
        self.before, self.adam_steps = {}, {}

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self.before[trainer.global_step] = [p.detach().clone() for p in pl_module.parameters()]

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        state = trainer.optimizers[0].state
        self.adam_steps[trainer.global_step] = max((int(s["step"]) for s in state.values()), default=0)


def _fit(*callbacks, steps: int = 4, guard: NonFiniteGuard | None = None):
    torch.manual_seed(0)
    task = PretrainTask(tiny_model(), UniSplatObjective(lambda_lpips=0.0), warmup_steps=1, total_steps=10)
    batches = torch.utils.data.DataLoader([tiny_batch(b=1) for _ in range(steps)], batch_size=None, collate_fn=lambda b: b)
    guard = guard or NonFiniteGuard(max_consecutive=3)
    trainer = L.Trainer(
        accelerator="cpu", max_steps=steps, logger=False, enable_checkpointing=False, enable_progress_bar=False,
        enable_model_summary=False, callbacks=[guard, *callbacks], log_every_n_steps=1,
    )  # fmt: skip
    trainer.fit(task, train_dataloaders=batches)
    return trainer, task, guard


def _same(a, b) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b))


def test_a_nan_batch_skips_exactly_its_step_and_is_counted(caplog):
    snap = Snapshots()
    with caplog.at_level(logging.WARNING, logger="unisplat.callbacks.nonfinite"):
        trainer, task, guard = _fit(PoisonBatch(steps=[1]), snap)
    assert trainer.global_step == 4 and guard.skipped == 1 and guard.consecutive == 0
    assert _same(snap.before[1], snap.before[2])  # step 1 changed nothing
    assert not _same(snap.before[0], snap.before[1]) and not _same(snap.before[2], snap.before[3])
    assert [snap.adam_steps[s] for s in (1, 2, 3, 4)] == [1, 1, 2, 3]  # AdamW's moments skipped it too
    assert all(torch.isfinite(p).all() for p in task.parameters())
    assert trainer.callback_metrics["train/nonfinite_skipped"] == 1
    assert "step 1: NaN/Inf in the loss; optimiser step skipped (1 in a row, 1 in this run" in caplog.text


def test_an_inf_gradient_with_a_finite_loss_is_skipped_and_named(caplog):
    with caplog.at_level(logging.WARNING, logger="unisplat.callbacks.nonfinite"):
        trainer, task, guard = _fit(PoisonGradient(steps=[2], parameter="model.encoder.camera_token"))
    assert guard.skipped == 1 and trainer.global_step == 4
    assert "step 2: NaN/Inf in the gradients of model.encoder.camera_token" in caplog.text
    assert all(torch.isfinite(p).all() for p in task.parameters())


def test_too_many_bad_steps_in_a_row_stop_with_an_error_naming_the_switch():
    with pytest.raises(NonFiniteTrainingError) as err:
        _fit(PoisonBatch(steps=[1, 2, 3]), guard=NonFiniteGuard(max_consecutive=2), steps=6)
    message = str(err.value)
    assert "2 optimiser steps in a row (steps 1..2" in message and "--nonfinite_guard.max_consecutive (now 2)" in message


def test_a_good_step_resets_the_run_of_bad_ones():
    trainer, _, guard = _fit(PoisonBatch(steps=[0, 2]), guard=NonFiniteGuard(max_consecutive=2))
    assert trainer.global_step == 4 and guard.skipped == 2 and guard.consecutive == 0


def test_max_consecutive_must_be_positive():
    with pytest.raises(ValueError, match="max_consecutive must be >= 1"):
        NonFiniteGuard(max_consecutive=0)
