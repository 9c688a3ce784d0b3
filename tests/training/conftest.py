"""Fixtures of the training tests: one torch thread (the machine is shared), toy pairs."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def _one_torch_thread():
    # Several torch threads on busy cores oversubscribe them (10x slower steps); results do not depend on it.
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def toy_pairs():
    from ._toy import network_pairs

    return network_pairs(3)
