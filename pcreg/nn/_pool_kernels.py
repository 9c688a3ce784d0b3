"""Numba kernels of the backbone's max pooling over padded neighbourhoods.

The torch path of :func:`pcreg.nn.backbone.max_pool` gathers an (Nq, K, C) tensor and reduces it; these
kernels read each neighbour row once into a running (C,) maximum, so nothing of size (Nq, K, C) is built.
The maximum is a select (``v if v > m else m``), which vectorizes over the channels; it does not propagate
NaN, so the caller routes features holding a NaN to the torch path. The row each maximum came from, which
the gradient needs, is a second pass (:func:`max_pool_rows`), run only when a gradient is wanted.
Layout: C-contiguous ``features`` (Ns, C), ``nbrs`` (Nq, K) int64 with any value outside [0, Ns) a padding
slot, ``out`` (Nq, C) in the dtype of ``features``, ``rows`` (Nq, C) int64.
"""

from __future__ import annotations

import numpy as np

from .._numba import pjit, prange

__all__ = ["max_pool_forward", "max_pool_rows"]


@pjit
def max_pool_forward(f, nbrs, zero_padding, out):
    """Fill ``out`` with the max over each neighbourhood of NaN-free features ``f``.

    ``zero_padding`` False (``"ignore"``): the max over the valid entries, 0 where it is -inf (no valid
    entry). True (``"zero"``): a row with a padding slot pools ``max(0, max over its valid entries)``.
    """
    nq, nk = nbrs.shape
    ns, nc = f.shape
    for i in prange(nq):
        acc = np.full(nc, -np.inf, dtype=out.dtype)
        padded = False
        for k in range(nk):
            j = nbrs[i, k]
            if j < 0 or j >= ns:
                padded = True
                continue
            for c in range(nc):
                v = f[j, c]
                acc[c] = v if v > acc[c] else acc[c]
        floor = 0 if zero_padding and padded else -np.inf  # "zero": the padding row's 0 takes part
        for c in range(nc):
            m = acc[c] if acc[c] > floor else floor
            out[i, c] = m if m != -np.inf else 0


@pjit
def max_pool_rows(f, nbrs, out, rows):
    """Fill ``rows`` with the feature row of the first neighbour (in neighbour order) equal to ``out``, the
    result of :func:`max_pool_forward`; -1 where none is (a 0 that came from the padding, or no valid entry)."""
    nq, nk = nbrs.shape
    ns, nc = f.shape
    for i in prange(nq):
        for c in range(nc):
            rows[i, c] = -1
        for k in range(nk - 1, -1, -1):  # backwards, so the first equal neighbour is written last
            j = nbrs[i, k]
            if j < 0 or j >= ns:
                continue
            for c in range(nc):
                rows[i, c] = j if f[j, c] == out[i, c] else rows[i, c]
