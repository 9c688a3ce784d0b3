"""Numba set-up shared by every kernel module: threading layer, JIT decorators, thread control.

Importing open3d disables numba's TBB layer, so OpenMP is tried first, with numba's own workqueue as the
fallback. Kernels are compiled with ``cache=True``; the first call of each costs 1-2 s once per machine.
"""

from __future__ import annotations

import contextlib
import os

import numba

if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]

__all__ = ["jit", "pjit", "prange", "num_threads"]

prange = numba.prange


def jit(fn=None, **kwargs):
    """``numba.njit(cache=True, nogil=True)`` for serial kernels."""
    opts = {"cache": True, "nogil": True, **kwargs}
    return numba.njit(**opts)(fn) if fn is not None else numba.njit(**opts)


def pjit(fn=None, **kwargs):
    """``numba.njit(cache=True, nogil=True, parallel=True)`` for kernels with ``prange`` loops.

    Work must be split into fixed partitions (never by thread count) so results do not depend on it.
    """
    opts = {"cache": True, "nogil": True, "parallel": True, **kwargs}
    return numba.njit(**opts)(fn) if fn is not None else numba.njit(**opts)


@contextlib.contextmanager
def num_threads(n: int):
    """Temporarily run numba parallel kernels on ``n`` threads (benchmarks pin one thread with this)."""
    old = numba.get_num_threads()
    numba.set_num_threads(n)
    try:
        yield
    finally:
        numba.set_num_threads(old)
