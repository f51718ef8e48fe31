"""Run by test_datamodule.py in a subprocess: 2 CPU ranks (gloo) read one shard set through the DataModule.

``python ddp_check.py ROOT OUT_JSON dist`` forks two ranks that iterate the loaders directly (fast);
``python ddp_check.py ROOT OUT_JSON lightning`` runs ``Trainer(strategy="ddp_spawn", devices=2)`` fit.
Either way OUT_JSON gets, per rank, the keys and valid flags of every train and val batch.
"""

from __future__ import annotations

import json
import os
import socket
import sys

import lightning as L
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from unisplat.data.datamodule import MultiViewDataModule

DM_ARGS = dict(batch_size=2, eval_batch_size=2, resampled=False, image_size=(8, 12))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run(rank: int, world: int, port: int, root: str, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    dm = MultiViewDataModule(root=root, **DM_ARGS)
    result = {}
    for split, loader in (("train", dm.train_dataloader()), ("val", dm.val_dataloader())):
        result[split] = {"len": len(loader), "batches": [(b.keys, b.valid.tolist()) for b in loader]}
    gathered = [None] * world
    dist.all_gather_object(gathered, result)
    if rank == 0:
        with open(out, "w") as f:
            json.dump(gathered, f)
    dist.destroy_process_group()


class Recorder(L.LightningModule):
    """Records the keys of every batch it sees; rank 0 gathers them after validation."""

    def __init__(self, out: str) -> None:
        super().__init__()
        self.out, self.w = out, torch.nn.Parameter(torch.zeros(()))
        self.seen = {"train": [], "val": []}

    def training_step(self, batch, _):
        self.seen["train"].append((batch.keys, batch.valid.tolist()))
        return (self.w - batch.images.mean()) ** 2

    def validation_step(self, batch, _):
        self.seen["val"].append((batch.keys, batch.valid.tolist()))

    def on_fit_end(self) -> None:
        gathered = [None] * self.trainer.world_size
        result = {split: {"len": len(b), "batches": b} for split, b in self.seen.items()}
        dist.all_gather_object(gathered, result)
        if self.global_rank == 0:
            with open(self.out, "w") as f:
                json.dump(gathered, f)

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


if __name__ == "__main__":
    root, out, mode = sys.argv[1], sys.argv[2], sys.argv[3]
    torch.set_num_threads(1)
    if mode == "dist":  # fork: the children inherit the imports instead of re-importing torch and lightning
        mp.start_processes(_run, args=(2, _free_port(), root, out), nprocs=2, join=True, start_method="fork")
    else:
        trainer = L.Trainer(
            accelerator="cpu", devices=2, strategy="ddp_spawn", max_epochs=1, logger=False,
            enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
        )  # fmt: skip
        trainer.fit(Recorder(out), datamodule=MultiViewDataModule(root=root, **DM_ARGS))
