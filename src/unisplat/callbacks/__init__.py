"""Lightning callbacks (visualization and logging live here, never inside ``training_step``)."""

from unisplat.callbacks.eval_recording import EvalRecording, log_eval_scene
from unisplat.callbacks.rerun_view import RerunTrainingView, log_training_view

__all__ = ["EvalRecording", "RerunTrainingView", "log_eval_scene", "log_training_view"]
