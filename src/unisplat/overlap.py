"""Context-overlap tags of the evaluation protocols (NoPoSplat's small / medium / large, DESIGN §4.1): the one
definition of the tags, their bounds and the tag of an overlap fraction."""

from __future__ import annotations

from typing import Any

OVERLAP_TAGS: tuple[str, ...] = ("small", "medium", "large")
# (lower, upper] bounds of each tag; "small" includes its lower bound
OVERLAP_BOUNDS: dict[str, tuple[float, float]] = {"small": (0.05, 0.3), "medium": (0.3, 0.55), "large": (0.55, 0.8)}


def overlap_tag(overlap: Any) -> str | None:
    """The tag of an overlap: a fraction by :data:`OVERLAP_BOUNDS` (None outside [0.05, 0.8]), a tag as it is,
    None for None; an unknown tag string raises."""
    if overlap is None:
        return None
    if isinstance(overlap, str):
        if overlap not in OVERLAP_TAGS:
            raise ValueError(f"overlap_tag: unknown overlap tag {overlap!r}; known: {OVERLAP_TAGS}")
        return overlap
    value = float(overlap)
    for tag, (lo, hi) in OVERLAP_BOUNDS.items():
        if lo < value <= hi or (tag == "small" and value == lo):
            return tag
    return None


__all__ = ["OVERLAP_BOUNDS", "OVERLAP_TAGS", "overlap_tag"]
