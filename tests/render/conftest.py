"""Renderer tests run single-threaded: on a shared, busy CPU, OpenMP/MKL threads of tiny ops mostly spin."""

import pytest
import torch


@pytest.fixture(autouse=True)
def _single_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
