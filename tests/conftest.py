"""Shared fixtures of the test suite."""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")

import numpy as np
import pytest
from hypothesis import settings

# Numba compiles on first call and the machine is shared: no per-example deadline anywhere.
settings.register_profile("pcreg", deadline=None, print_blob=True)
settings.load_profile("pcreg")


@pytest.fixture(scope="session")
def lidar_pair():
    """The bundled real LiDAR pair (RegistrationPair)."""
    from pcreg.data import load_lidar_pair

    return load_lidar_pair()


@pytest.fixture
def rng():
    return np.random.default_rng(0)
