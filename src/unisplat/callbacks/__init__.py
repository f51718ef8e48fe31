"""Lightning callbacks (visualization and logging live here, never inside ``training_step``)."""

from unisplat.callbacks.rerun_view import RerunTrainingView, log_training_view

__all__ = ["RerunTrainingView", "log_training_view"]
