"""Shared fixtures for the deployment-stack tests: the study's Omniglot CNN and a batch."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    """The machine is shared: keep each test to one intra-op thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def images():
    return torch.rand(25, 1, 28, 28, generator=torch.Generator().manual_seed(1))
