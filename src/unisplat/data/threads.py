"""Running small-tensor data work on one torch thread: under a busy CPU, extra intra-op threads only contend
(measured: the oracle teacher's 4 × 64² clip takes 44 ms of CPU on 2 threads under load, 2.8 ms on one)."""

from __future__ import annotations

import contextlib
from typing import Iterator

import torch


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """Run torch on one intra-op thread inside the block, then restore the previous count."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


__all__ = ["single_thread"]
