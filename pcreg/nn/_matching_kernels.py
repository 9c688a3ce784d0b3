"""Numba kernel of the coarse matching's geometric compatibility (no gradient; CPU).

``compat[i] = mean_j relu(1 - |dist_a[i, j] - dist_b[match[i], match[j]]| / sigma)`` in one pass over the
(N, N) matrix, without the gathered copy of ``dist_b`` and the four temporaries the torch expression builds.
Rows are independent, so the result does not depend on the thread count; each row is summed in order, in
float64.
"""

from __future__ import annotations

import numpy as np

from .._numba import pjit, prange

__all__ = ["mean_compatibility"]


@pjit(fastmath={"nsz", "arcp", "contract", "afn", "reassoc"})
def mean_compatibility(dist_a, dist_b, match, inv_sigma, out):
    """Fill ``out`` (N,) from ``dist_a`` (N, N), ``dist_b`` (M, M) and ``match`` (N,) int64 into M."""
    n = dist_a.shape[0]
    for i in prange(n):
        row = dist_b[match[i]]
        total = 0.0
        for j in range(n):
            c = 1.0 - abs(dist_a[i, j] - row[match[j]]) * inv_sigma
            if c > 0.0:
                total += c
            elif c != c:  # NaN propagates as in torch
                total += c
        out[i] = total / n if n else np.nan
