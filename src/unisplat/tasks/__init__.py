"""LightningModules that compose the parts: pretraining and the evaluation protocols."""

from unisplat.tasks.eval_protocol import EvalProtocolTask, EvalStep
from unisplat.tasks.pretrain import PretrainTask

__all__ = ["EvalProtocolTask", "EvalStep", "PretrainTask"]
