"""SafeCheckpointIO: the CLI's trainers use it; it loads safely, trusts only on weights_only=False, writes atomically."""

from __future__ import annotations

import os

import pytest
import torch

from unisplat.checkpoint_io import SafeCheckpointIO
from unisplat.cli import make_cli
from unisplat.safeload import UnsafeFileError

from reliability.conftest import SMALL, TINY
from reliability.test_safeload import CreatesAFile


def test_the_cli_trainer_uses_the_safe_checkpoint_io(tmp_path):
    cli = make_cli(["--config", str(TINY), "--config", str(SMALL), "--trainer.logger=false",
                    f"--data.init_args.root={tmp_path}"], run=False)  # fmt: skip
    assert isinstance(cli.trainer.strategy.checkpoint_io, SafeCheckpointIO)


def test_loading_refuses_code_unless_lightning_weights_only_is_false(tmp_path):
    io, marker, path = SafeCheckpointIO(), tmp_path / "pwned", tmp_path / "x.ckpt"
    torch.save({"state_dict": {}, "x": CreatesAFile(marker)}, path)
    for weights_only in (None, True):
        with pytest.raises(UnsafeFileError, match="--weights_only=false"):
            io.load_checkpoint(path, weights_only=weights_only)
    assert not marker.exists()
    io.load_checkpoint(path, weights_only=False)  # the user's explicit trust
    assert marker.exists()


def test_a_failed_save_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    io, path = SafeCheckpointIO(), tmp_path / "last.ckpt"
    io.save_checkpoint({"global_step": 1, "w": torch.ones(3)}, path)

    def full_disk(obj, f, *args, **kwargs):
        f.write(b"PK\x03\x04 half a zip")
        raise OSError("No space left on device")

    monkeypatch.setattr(torch, "save", full_disk)
    with pytest.raises(OSError, match="No space"):
        io.save_checkpoint({"global_step": 2, "w": torch.zeros(3)}, path)
    assert io.load_checkpoint(path)["global_step"] == 1
    assert os.listdir(tmp_path) == ["last.ckpt"]
