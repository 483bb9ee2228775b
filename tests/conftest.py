"""Fixtures shared across the suite."""

import pytest
import torch


@pytest.fixture
def one_thread():
    """Run a test on one intra-op thread: rollouts of tiny tensors only gain contention from
    more on a shared 2-core machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
