"""Settings that must agree between the model and the data, checked once at the task's set-up (DESIGN §5, §7).

A mismatch fails before the first step with an error that names both sides, instead of a shape error deep
inside a loss (or, worse, a silently resized image).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any


def split_index(datamodule: Any, split: str) -> tuple[dict[str, Any], Path] | None:
    """``(index.json, its folder)`` of a datamodule split when the datamodule has a ``root`` holding one."""
    root = getattr(datamodule, "root", None)
    if root is None or not (Path(root) / split / "index.json").is_file():
        return None
    from unisplat.data.shards import read_index

    return read_index(Path(root) / split), Path(root) / split


def check_model_data(model: Any, datamodule: Any, split: str, needs_teacher_sem: bool) -> None:
    """Raise ``ValueError`` naming both sides when the model's ``image_size`` differs from the data's
    (:func:`unisplat.callbacks.config_check.check_image_size`, the one image-size check), or (with
    ``needs_teacher_sem``) its ``teacher_sem_dim`` from the shards' teacher ``sem_dim``."""
    from unisplat.callbacks.config_check import check_image_size

    check_image_size(model, datamodule)
    found = split_index(datamodule, split)
    index, where = found if found is not None else (None, None)
    sem_dim = None if index is None else index.get("sem_dim")
    if needs_teacher_sem and sem_dim is not None and int(sem_dim) != int(model.teacher_sem_dim):
        raise ValueError(
            f"model.teacher_sem_dim is {model.teacher_sem_dim} but the teacher features of {where} are "
            f"{sem_dim}-d (index.json sem_dim); set teacher_sem_dim: {sem_dim} (or lambda_sem: 0)"
        )


__all__ = ["check_model_data", "split_index"]
