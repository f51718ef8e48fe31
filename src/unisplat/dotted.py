"""Dotted paths into nested results (``results.json``, logged rows): ``"target.nvs.psnr"``,
``"pose.C_final.overall.auc.2"`` (an integer indexes a list), ``"grounding.overall.acc_0.25"`` (a key that holds
dots itself). Pure Python, so the CLI's quick commands can read results without importing torch."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


def lookup(tree: Any, key: str) -> Any:
    """The value at the dotted ``key`` of ``tree``; raises ``KeyError(key)`` when absent. At each mapping the
    longest run of the remaining parts that names a key is taken (so ``acc_0.25`` is found whole, and a flat row
    keyed by the full dotted name too); at a list or tuple an integer part indexes it."""
    node, parts = tree, key.split(".")
    while parts:
        if isinstance(node, (list, tuple)) and parts[0].isdigit() and int(parts[0]) < len(node):
            node, parts = node[int(parts[0])], parts[1:]
        elif isinstance(node, Mapping):
            for n in range(len(parts), 0, -1):
                name = ".".join(parts[:n])
                if name in node:
                    node, parts = node[name], parts[n:]
                    break
            else:
                raise KeyError(key)
        else:
            raise KeyError(key)
    return node


def get(tree: Any, key: str, default: Any = None) -> Any:
    """:func:`lookup`, or ``default`` when the path is absent."""
    try:
        return lookup(tree, key)
    except KeyError:
        return default


__all__ = ["get", "lookup"]
