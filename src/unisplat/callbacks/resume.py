"""Resumable runs: the RNG streams continue across a restart, and a resume says where it picked up.

Lightning's checkpoint already holds the step counters, optimiser and scheduler states; it does not hold
the random-number generators, so a resumed run would draw different masks than the run it continues.
Restoring the generators' states from the checkpoint is not enough on its own: between the save and the
next step the uninterrupted run still draws (validation and the next epoch's DataLoader iterators take a
seed each), the resumed run does not. So by default every training batch starts from generators seeded by
(the run's seed, epoch, batch index), and the run's seed travels in the checkpoint: the resumed run draws
exactly what the uninterrupted one would have. The generator states are saved too (as tensors and plain
numbers, so the checkpoint still loads with ``torch.load(weights_only=True)``) and restored on load.

The training stream cannot resume in the middle of an epoch: a run resumed from a mid-epoch checkpoint
replays that epoch's sample order from its start for the batches that remain, and the log says so.
``unisplat fit`` adds this callback to every run.
"""

from __future__ import annotations

import hashlib
import logging
import random
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.utilities import rank_zero_info

log = logging.getLogger(__name__)


def rng_state() -> dict[str, Any]:
    """The global generators' states, as tensors and plain Python values."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"name": name, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": {"version": version, "internal": list(internal), "gauss_next": gauss},
    }  # fmt: skip
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore the generators saved by :func:`rng_state`."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    keys = n["keys"].numpy().astype(np.uint32)
    np.random.set_state((n["name"], keys, n["pos"], n["has_gauss"], n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["internal"]), p["gauss_next"]))
    if "cuda" in state and torch.cuda.is_available():
        cuda = state["cuda"]
        if len(cuda) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda)
        else:
            log.warning("resume: the checkpoint has %d CUDA generator states for %d devices; not restored",
                        len(cuda), torch.cuda.device_count())  # fmt: skip


def seed_batch(run_seed: int, epoch: int, batch_idx: int) -> None:
    """Seed torch (all devices), numpy and Python's generators from (run seed, epoch, batch index)."""
    digest = hashlib.sha256(f"{run_seed}-{epoch}-{batch_idx}".encode()).digest()
    seed = int.from_bytes(digest[:8], "little") & (2**63 - 1)
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


class ResumeState(L.Callback):
    """Save the RNG streams with every checkpoint; on resume restore them and log where the run continues.

    Under DDP every rank loads the same checkpoint, so ranks restore rank 0's streams; with ``reseed`` they use
    the same per-batch seeds, as ranks seeded alike (``seed_everything``) did before.

    Args:
        reseed: seed torch's, numpy's and Python's global generators at every training batch from (the run's
            seed, epoch, batch index), so a resumed run continues the uninterrupted run's random draws exactly.
            False: only restore the states saved with the checkpoint.
    """

    def __init__(self, reseed: bool = True) -> None:
        self.reseed = reseed
        self.run_seed: int | None = None  # torch.initial_seed() of the first fit (seed_everything's seed)
        self.resumed_from_step: int | None = None

    @property
    def state_key(self) -> str:
        return "ResumeState"

    def state_dict(self) -> dict[str, Any]:
        return {"rng": rng_state(), "run_seed": self.run_seed}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if "rng" in state_dict:
            set_rng_state(state_dict["rng"])
        self.run_seed = state_dict.get("run_seed", self.run_seed)

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self.run_seed is None:
            self.run_seed = int(torch.initial_seed())
        if trainer.ckpt_path is not None:
            self.resumed_from_step = trainer.global_step

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any, batch_idx: int) -> None:
        """Seed this batch's draws; on the first batch after a resume (the loops have settled), say where it is."""
        if self.reseed and self.run_seed is not None:
            seed_batch(self.run_seed, trainer.current_epoch, batch_idx)
        if self.resumed_from_step is None or self.resumed_from_step != trainer.global_step:
            return
        total = trainer.num_training_batches
        where = f"resumed from {trainer.ckpt_path} at step {trainer.global_step}, epoch {trainer.current_epoch}"
        if batch_idx > 0:
            log.warning(
                "%s, batch %d of %d: the training stream cannot resume mid-epoch, so it restarts epoch %d's sample "
                "order; the %d batches left in this epoch repeat its first samples",
                where, batch_idx, total, trainer.current_epoch, total - batch_idx,
            )  # fmt: skip
        else:
            rank_zero_info(f"{where} (an epoch boundary: the data stream continues exactly)")
        self.resumed_from_step = None


__all__ = ["ResumeState", "rng_state", "seed_batch", "set_rng_state"]
