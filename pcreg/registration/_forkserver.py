"""Imported once by the forkserver that starts :mod:`._parallel`'s workers, never by pcreg itself.

Its import sets numba's CPU target up in the server (one call of a serial cached kernel: numba's registries,
and the ``scipy.linalg`` import of its BLAS check), so that every worker forked from the server starts with
it instead of paying about 0.4 s itself. It runs no parallel kernel: the server starts no thread, so forking
it stays safe.
"""

from .._numba import jit


@jit
def _increment(x):
    return x + 1


_increment(1)
