"""One intra-op thread for these small-tensor tests: on a shared 2-core machine OpenMP threads
spinning against other processes make tiny convolutions many times slower."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _single_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
