"""Shared test settings."""

import pytest
import torch


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """One torch thread per test module, the recipes' default: on a shared 2-core machine the
    small ops of these tests run many times slower with 2 threads (benchmarks/threads.py)."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
