"""A metric's states summed over every DDP rank, for the counts a results file reports beside its scores."""

from __future__ import annotations

from torch import Tensor
from torchmetrics import Metric


def synced_state(metric: Metric, name: str) -> Tensor:
    """State ``name`` of ``metric`` reduced over all ranks (its own ``dist_reduce_fx``), the rank's own state left
    in place. ``metric.<name>`` alone is this rank's share under DDP: torchmetrics syncs only inside ``compute``.
    Collective: every rank must call it. Without a process group it is the local state."""
    with metric.sync_context():
        return getattr(metric, name).clone()


__all__ = ["synced_state"]
