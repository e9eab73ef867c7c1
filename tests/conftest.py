"""Fixtures for every test: no test leaks process-wide torch settings into the next."""

import pytest
import torch


@pytest.fixture(autouse=True)
def _keep_torch_threads():
    """Scripts under test call ``torch.set_num_threads`` (benchmarks and training run on one thread);
    a thread count left changed alters float reduction order, and a later test that compares a
    forward with one computed at import time would then differ in the last bit."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)
