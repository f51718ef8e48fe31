"""Reconstruction tests run single-threaded: on a shared, busy CPU the tiny model's ops mostly spin with two
threads (a 32² forward pass took 8 s with 2 threads under load, 0.5 s with one)."""

import pytest
import torch


@pytest.fixture(scope="module", autouse=True)
def _single_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
