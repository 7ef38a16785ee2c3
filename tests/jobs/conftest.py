"""Fixtures of the job tests."""

import pytest
import torch


@pytest.fixture(scope="module")
def one_thread():
    """Small runs on one CPU thread (the machine's other cores are busy): a module that uses it
    (``pytestmark = pytest.mark.usefixtures("one_thread")``) runs on one thread, then the
    thread count is restored."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
