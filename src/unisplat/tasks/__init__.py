"""LightningModules that compose the parts: pretraining (and, in other modules, evaluation and downstream tasks)."""

from unisplat.tasks.pretrain import PretrainTask

__all__ = ["PretrainTask"]
