"""Numba kernels of spot attention (CAST's sparse cross-attention): fused forward and hand-written backward.

Layout expected by both kernels (the wrapper in :mod:`pcreg.nn.attention` prepares it):

- ``q``: (B, H, N, D); ``k``: (B, M, H, D); ``v``: (B, M, H, E), C-contiguous, one float dtype;
- ``idx``: (B, N, S) int64 into M, ``pad``: (B, N, S) bool (True = unused slot, its index is ignored).

Per query the kernel gathers its S keys, takes the scaled dot products, a softmax over the unpadded slots (a
row with every slot padded gets zero weights and a zero output) and the weighted sum of the values, without
materialising the gathered (B, N, S, H, D) keys and values that the torch path builds. Sums run in float64
locals. Work is split by (batch, head), and within one task the queries run in order, so the key and value
gradients, which many queries add into, are summed in the same order whatever the thread count.
"""

from __future__ import annotations

import math

import numpy as np

from .._numba import pjit, prange

__all__ = ["spot_forward", "spot_backward"]

#: LLVM fast-math flags: no nnan/ninf, so NaN and inf still propagate.
_FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}


@pjit(fastmath=_FASTMATH)
def spot_forward(q, k, v, idx, pad, scale, out, w):
    """Fill ``out`` (B, H, N, E) and the attention weights ``w`` (B, H, N, S) in place."""
    nb, nh, nn_, nd = q.shape
    ns = idx.shape[2]
    ne = v.shape[3]
    for task in prange(nb * nh):
        b = task // nh
        h = task % nh
        logit = np.empty(ns, dtype=np.float64)
        acc = np.empty(ne, dtype=np.float64)
        for n in range(nn_):
            top = -math.inf
            for s in range(ns):
                if pad[b, n, s]:
                    logit[s] = -math.inf
                    continue
                j = idx[b, n, s]
                a = 0.0
                for d in range(nd):
                    a += q[b, h, n, d] * k[b, j, h, d]
                a *= scale
                logit[s] = a
                if a > top:
                    top = a
            if not math.isfinite(top):
                top = 0.0
            total = 0.0
            for s in range(ns):
                e = math.exp(logit[s] - top)
                logit[s] = e
                total += e
            if total <= 0.0:  # every slot padded
                total = 1.0
            acc[:] = 0.0
            for s in range(ns):
                p = logit[s] / total
                w[b, h, n, s] = p
                if not pad[b, n, s]:
                    j = idx[b, n, s]
                    for e in range(ne):
                        acc[e] += p * v[b, j, h, e]
            for e in range(ne):
                out[b, h, n, e] = acc[e]


@pjit(fastmath=_FASTMATH)
def spot_backward(q, k, v, idx, pad, scale, w, dout, dw, dq, dk, dv):
    """Gradients of :func:`spot_forward`: fill ``dq`` (B, H, N, D); add into the zeroed float64 ``dk``
    (B, M, H, D) and ``dv`` (B, M, H, E). ``dw`` is the gradient of the weights (zeros when unused)."""
    nb, nh, nn_, nd = q.shape
    ns = idx.shape[2]
    ne = v.shape[3]
    for task in prange(nb * nh):
        b = task // nh
        h = task % nh
        da = np.empty(ns, dtype=np.float64)
        gq = np.empty(nd, dtype=np.float64)
        for n in range(nn_):
            mean = 0.0
            for s in range(ns):
                if pad[b, n, s]:
                    da[s] = 0.0
                    continue
                j = idx[b, n, s]
                a = dw[b, h, n, s]
                for e in range(ne):
                    a += dout[b, h, n, e] * v[b, j, h, e]
                da[s] = a
                mean += w[b, h, n, s] * a
            gq[:] = 0.0
            for s in range(ns):
                if pad[b, n, s]:
                    continue
                j = idx[b, n, s]
                p = w[b, h, n, s]
                for e in range(ne):
                    dv[b, j, h, e] += p * dout[b, h, n, e]
                g = p * (da[s] - mean) * scale  # d loss / d (q . k), softmax then scale
                for d in range(nd):
                    gq[d] += g * k[b, j, h, d]
                    dk[b, j, h, d] += g * q[b, h, n, d]
            for d in range(nd):
                dq[b, h, n, d] = gq[d]
