"""Skip optimiser steps whose loss or gradients are NaN/Inf, count them, and stop after too many in a row.

One bad batch (a degenerate clip, an overflow) should cost one step, not a week-long run; a run whose every
step is bad should stop with a clear error instead of training on garbage. Under DDP the decision is
all-reduced, so every rank skips the same steps and raises at the same step: ranks never diverge or wait on
one another. ``unisplat fit`` adds this callback to every run (``--nonfinite_guard.max_consecutive=N``).
"""

from __future__ import annotations

import logging
import math

import lightning as L
import torch
from torch import Tensor
from torch.optim import Optimizer

log = logging.getLogger(__name__)


class NonFiniteTrainingError(RuntimeError):
    """The loss or gradients were NaN/Inf for more consecutive steps than allowed."""


class NonFiniteGuard(L.Callback):
    """Skip every optimiser step whose loss or gradient has a NaN/Inf (parameters and optimiser state untouched).

    The step is skipped by clearing the gradients before ``optimizer.step()`` (torch optimisers leave a
    parameter without a gradient as it is: no moment update, no weight decay); the learning-rate schedule
    still advances. Each skip is logged (``train/nonfinite_skipped``, total so far) and warned about with the
    first offending parameters.

    Args:
        max_consecutive: stop with :class:`NonFiniteTrainingError` when this many optimiser steps in a row
            were skipped.
        check_gradients: also test the gradients (not only the loss); one fused norm per step.
    """

    def __init__(self, max_consecutive: int = 10, check_gradients: bool = True) -> None:
        if max_consecutive < 1:
            raise ValueError(f"NonFiniteGuard: max_consecutive must be >= 1, got {max_consecutive}")
        self.max_consecutive, self.check_gradients = int(max_consecutive), bool(check_gradients)
        self.skipped = 0  # steps skipped in the whole run (restored on resume)
        self.consecutive = 0  # steps skipped in a row up to now
        self.first_bad_step: int | None = None
        self._loss_finite = True

    @property
    def state_key(self) -> str:
        return "NonFiniteGuard"

    def state_dict(self) -> dict:
        return {"skipped": self.skipped, "consecutive": self.consecutive, "first_bad_step": self.first_bad_step}

    def load_state_dict(self, state_dict: dict) -> None:
        self.skipped = int(state_dict.get("skipped", 0))
        self.consecutive = int(state_dict.get("consecutive", 0))
        self.first_bad_step = state_dict.get("first_bad_step")

    def on_before_backward(self, trainer: L.Trainer, pl_module: L.LightningModule, loss: Tensor) -> None:
        self._loss_finite = self._loss_finite and bool(torch.isfinite(loss.detach()).all())

    def on_before_optimizer_step(self, trainer: L.Trainer, pl_module: L.LightningModule, optimizer: Optimizer) -> None:
        params = [p for group in optimizer.param_groups for p in group["params"] if p.grad is not None]
        grads_finite = True
        if self.check_gradients and params:
            norms = torch._foreach_norm([p.grad.detach() for p in params])
            grads_finite = bool(torch.isfinite(torch.stack(norms)).all())
        loss_finite, self._loss_finite = self._loss_finite, True
        local_bad = not (loss_finite and grads_finite)
        bad = trainer.strategy.reduce_boolean_decision(local_bad, all=False)  # any rank bad -> all skip
        step = trainer.global_step
        if not bad:
            self.consecutive, self.first_bad_step = 0, None
            return
        where = self._describe(pl_module, loss_finite, grads_finite) if local_bad else "on another rank"
        for p in params:
            p.grad = None
        self.skipped += 1
        self.consecutive += 1
        if self.first_bad_step is None:
            self.first_bad_step = step
        log.warning(
            "step %d: NaN/Inf %s; optimiser step skipped (%d in a row, %d in this run; stop after %d in a row)",
            step, where, self.consecutive, self.skipped, self.max_consecutive,
        )  # fmt: skip
        if self.consecutive >= self.max_consecutive:
            raise NonFiniteTrainingError(
                f"NonFiniteGuard: the loss or gradients were NaN/Inf for {self.consecutive} optimiser steps in a row "
                f"(steps {self.first_bad_step}..{step}; {self.skipped} skipped in this run; last: {where}). Training "
                f"stopped. Check the learning rate and the data, or allow more with "
                f"--nonfinite_guard.max_consecutive (now {self.max_consecutive})."
            )

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs, batch, batch_idx: int) -> None:
        pl_module.log("train/nonfinite_skipped", float(self.skipped), on_step=True, on_epoch=False, batch_size=1)

    def _describe(self, pl_module: L.LightningModule, loss_finite: bool, grads_finite: bool) -> str:
        if not loss_finite:
            return "in the loss"
        names = [
            n for n, p in pl_module.named_parameters()
            if p.grad is not None and not math.isfinite(float(p.grad.detach().float().norm()))
        ][:4]  # fmt: skip
        return f"in the gradients of {', '.join(names)}{' ...' if len(names) == 4 else ''}"


__all__ = ["NonFiniteGuard", "NonFiniteTrainingError"]
