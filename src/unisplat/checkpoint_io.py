"""Lightning checkpoint IO that never runs code from a checkpoint and never leaves a half-written one.

``unisplat fit/validate/test/predict`` install :class:`SafeCheckpointIO` on the trainer's strategy (see
:func:`install_safe_checkpoint_io`), so ``--ckpt_path`` (resume, or the weights to test) loads through
:func:`unisplat.safeload.load_torch_file` and every checkpoint (``last.ckpt`` included) is written through
:func:`unisplat.files.atomic_open`. Outside the CLI: ``Trainer(plugins=[SafeCheckpointIO()])``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable

import torch
from lightning.fabric.plugins.io.checkpoint_io import CheckpointIO
from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO

from unisplat.files import atomic_open
from unisplat.safeload import SAFE_GLOBALS, load_torch_file

TRUST_HINT = (
    "rerun with --weights_only=false (unisplat fit/validate/test/predict), or pass weights_only=False to "
    "Trainer.fit/validate/test"
)


def _is_remote(path: Any) -> bool:
    return "://" in str(path)


class SafeCheckpointIO(TorchCheckpointIO):
    """Checkpoints saved atomically (temp file + fsync + rename) and loaded with ``weights_only=True``.

    Loading treats Lightning's ``weights_only=False`` (``--weights_only=false`` on the command line) as the
    user's explicit trust in the file; ``None`` (the default) and ``True`` load safely and refuse a checkpoint
    that would need unsafe unpickling with a message naming that switch.
    """

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Any | None = None) -> None:
        if storage_options is not None or _is_remote(path):
            super().save_checkpoint(checkpoint, path, storage_options)  # object storage: fsspec transaction
            return
        with atomic_open(path, "wb") as f:
            torch.save(checkpoint, f)

    def load_checkpoint(
        self,
        path: Any,
        map_location: Callable | str | None = lambda storage, loc: storage,
        weights_only: bool | None = None,
    ) -> dict[str, Any]:
        trust = weights_only is False
        if _is_remote(path):
            with torch.serialization.safe_globals(SAFE_GLOBALS):
                return super().load_checkpoint(path, map_location, weights_only=not trust)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"Checkpoint file not found: {path}")
        return load_torch_file(path, map_location, trust=trust, trust_hint=TRUST_HINT)


def find_last_checkpoint(trainer: Any) -> Path | None:
    """The newest ``last*.ckpt`` this trainer's configuration writes, across the logger's earlier versions.

    Lightning looks for ``--ckpt_path last`` only in the *new* run's checkpoint folder, which a versioned
    logger (CSVLogger, TensorBoard) has just made empty, so a restarted run silently began from scratch.
    This searches the ``ModelCheckpoint`` ``dirpath`` when one is set, else ``<logger root>/*/checkpoints``
    (every version of the run), else ``<default_root_dir>/checkpoints``.
    """
    folders: list[Path] = [Path(cb.dirpath) for cb in trainer.checkpoint_callbacks if cb.dirpath]
    if not folders:
        logger = trainer.logger
        root = getattr(logger, "root_dir", None) if logger is not None else None
        if root is not None:
            folders = [p for p in Path(root).glob("*/checkpoints") if p.is_dir()]
        else:
            folders = [Path(trainer.default_root_dir) / "checkpoints"]
    found = [p for folder in folders for p in folder.glob("last*.ckpt") if p.is_file()]
    return max(found, key=lambda p: p.stat().st_mtime) if found else None


def install_safe_checkpoint_io(trainer: Any) -> None:
    """Put :class:`SafeCheckpointIO` on ``trainer.strategy`` unless the user configured their own checkpoint IO."""
    from lightning.pytorch.plugins.io.wrapper import _WrappingCheckpointIO

    strategy = trainer.strategy
    current: CheckpointIO = strategy.checkpoint_io
    if isinstance(current, _WrappingCheckpointIO):  # e.g. AsyncCheckpointIO: make the wrapped one safe
        if type(current.checkpoint_io) is TorchCheckpointIO:
            current.checkpoint_io = SafeCheckpointIO()
    elif type(current) is TorchCheckpointIO:
        strategy.checkpoint_io = SafeCheckpointIO()


__all__ = ["SafeCheckpointIO", "TRUST_HINT", "find_last_checkpoint", "install_safe_checkpoint_io"]
