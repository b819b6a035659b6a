"""Fixtures shared across test folders."""

import pytest


@pytest.fixture
def one_torch_thread():
    """torch at one intra-op thread for the test (the suite shares 2 cores), restored after."""
    import torch  # only the tests that ask for it need torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
