"""The class list of the built-in label space (LSM's eight ScanNet classes, in LSM's order): label k >= 1 is
``CLASSES[k - 1]``, 0 = ignore. The one definition that data, metrics, tasks and visualisation share."""

CLASSES: tuple[str, ...] = ("wall", "floor", "ceiling", "chair", "table", "sofa", "bed", "other")

__all__ = ["CLASSES"]
