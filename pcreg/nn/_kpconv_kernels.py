"""Numba kernels of the rigid KPConv: kernel influence, fused neighbour aggregation and its backward.

The wrapper in :mod:`pcreg.nn.kpconv` splits a convolution into

    ws[q, p, :] = 1 / n(q) * sum_k h[q, k, p] * f[nbrs[q, k], :]      (these kernels, (Nq, P, C_in))
    out = ws.reshape(Nq, P * C_in) @ W.reshape(P * C_in, C_out)       (a torch GEMM, BLAS speed)

so the (Nq, K, C_in) gathered neighbour features of the torch path are never built. Layout expected by every
kernel: C-contiguous arrays, ``features`` (Ns, C), ``nbrs`` (Nq, K) int64 with any value outside [0, Ns) a
padding slot, ``influence`` (Nq, K, P) and ``ws`` (Nq, P, C) in the dtype of ``features``.

With more than one channel, zero influences are skipped (about 4 of the 15 kernel points touch a
neighbour at the usual sigma; the non-zero ones are listed without branches, which measured faster than a
test per kernel point), so a non-finite feature only reaches the outputs it has a non-zero influence on
(the torch path multiplies it by 0 and spreads NaN to every output of the query). Sums run in the dtype
of the features, as the torch path's bmm does. Work is split into partitions that depend on the sizes
only: fixed blocks of queries in the forward (each query's sums are its own); in the feature gradient,
which many queries add into, fixed contiguous chunks of queries, each adding its terms in query order into
a private (Ns, C) buffer, the buffers then summed in chunk order. So results do not depend on the number
of threads.
"""

from __future__ import annotations

import numpy as np

from .._numba import jit, pjit, prange

__all__ = ["influence_forward", "aggregate_forward", "backward_chunks", "aggregate_backward_features", "sum_chunks",
           "aggregate_backward_influence", "QUERY_BLOCK", "N_CHUNKS", "CHUNK_QUERIES"]

#: Queries per task of the forward (each task reuses one (P, C) accumulator).
QUERY_BLOCK = 64
#: Most query chunks of the feature gradient (each a private (Ns, C) buffer, summed in chunk order).
N_CHUNKS = 4
#: Queries per chunk below which the feature gradient uses fewer chunks.
CHUNK_QUERIES = 1024


@pjit
def influence_forward(q, s, nbrs, kp, consts, expanded, out):
    """Fill ``out`` (Nq, K * P), the (Nq, K, P) influences flattened, with
    ``max(0, 1 - ||(s_j - q_i) - k_p|| / sigma)`` (0 on padding slots).

    ``q`` (Nq, 3) and ``s`` (Ns, 3) share one dtype; ``kp`` (P, 3), ``consts`` = ``[1, 2, sigma, inf]`` and
    ``out`` share the working dtype. The offset ``s_j - q_i`` is taken in the points' dtype, then cast, and
    every later step runs in the working dtype in the order of the torch code (``expanded``: ``|o|^2 - 2 o.k
    + |k|^2``, clamped at 0; else the sum of the squared differences), without fast-math. Per query, a first
    pass writes the squared distances (inf on padding slots), a second turns the row into influences: one
    long loop, which vectorizes the square roots and divisions (twice as fast as per kernel point).
    NaN propagates as in torch.
    """
    nq, nk = nbrs.shape
    ns = s.shape[0]
    npk = kp.shape[0]
    one = consts[0]
    two = consts[1]
    sigma = consts[2]
    far = consts[3]
    zero = one - one
    kk = np.empty(npk, dtype=out.dtype)
    for p in range(npk):
        kk[p] = (kp[p, 0] * kp[p, 0] + kp[p, 1] * kp[p, 1]) + kp[p, 2] * kp[p, 2]
    for i in prange(nq):
        o = np.empty(3, dtype=out.dtype)  # the cast of the offset to the working dtype
        for k in range(nk):
            j = nbrs[i, k]
            if j < 0 or j >= ns:
                for p in range(npk):
                    out[i, k * npk + p] = far
                continue
            o[0] = s[j, 0] - q[i, 0]
            o[1] = s[j, 1] - q[i, 1]
            o[2] = s[j, 2] - q[i, 2]
            if expanded:
                oo = (o[0] * o[0] + o[1] * o[1]) + o[2] * o[2]
                for p in range(npk):
                    ok = (o[0] * kp[p, 0] + o[1] * kp[p, 1]) + o[2] * kp[p, 2]
                    d2 = (oo - two * ok) + kk[p]
                    out[i, k * npk + p] = d2 if not d2 < zero else zero
            else:
                for p in range(npk):
                    dx = o[0] - kp[p, 0]
                    dy = o[1] - kp[p, 1]
                    dz = o[2] - kp[p, 2]
                    out[i, k * npk + p] = (dx * dx + dy * dy) + dz * dz
        for e in range(nk * npk):
            h = one - np.sqrt(out[i, e]) / sigma
            out[i, e] = h if not h < zero else zero


@jit(inline="always")
def _nonzero(inf, i, k, nz):
    """Write the kernel points ``p`` with ``inf[i, k, p] != 0`` into ``nz``, in order; return how many.
    Branch-free (a data-dependent branch per kernel point costs more than the whole update)."""
    m = 0
    for p in range(inf.shape[2]):
        nz[m] = p
        m += inf[i, k, p] != 0
    return m


@pjit
def aggregate_forward(f, nbrs, inf, counted, ws, count):
    """Fill ``ws`` (Nq, P, C) with the count-normalised influence-weighted neighbour features and ``count``
    (Nq,) with ``n(q)``: the valid neighbours ``j`` with ``counted[j]``, at least 1."""
    nq, nk = nbrs.shape
    ns, nc = f.shape
    npk = inf.shape[2]
    nblocks = (nq + QUERY_BLOCK - 1) // QUERY_BLOCK
    for b in prange(nblocks):
        acc = np.empty((npk, nc), dtype=ws.dtype)
        nz = np.empty(npk, dtype=np.int64)
        for i in range(b * QUERY_BLOCK, min(nq, (b + 1) * QUERY_BLOCK)):
            acc[:] = 0
            n = 0
            for k in range(nk):
                j = nbrs[i, k]
                if j < 0 or j >= ns:
                    continue
                if counted[j]:
                    n += 1
                if nc == 1:  # one channel (the first layer): a dense loop over the kernel points is faster
                    fj = f[j, 0]
                    for p in range(npk):
                        acc[p, 0] += inf[i, k, p] * fj
                    continue
                m = _nonzero(inf, i, k, nz)
                for e in range(m):
                    p = nz[e]
                    h = inf[i, k, p]
                    for c in range(nc):
                        acc[p, c] += h * f[j, c]
            count[i] = max(n, 1)
            cnt = count[i]
            for p in range(npk):
                for c in range(nc):
                    ws[i, p, c] = acc[p, c] / cnt


def backward_chunks(nq: int) -> int:
    """Number of query chunks (each with a private feature-gradient buffer) of :func:`aggregate_backward_features`
    for ``nq`` queries: a function of the size only, so sums do not depend on the thread count."""
    return max(1, min(N_CHUNKS, nq // CHUNK_QUERIES))


@pjit
def aggregate_backward_features(dws, nbrs, inf, count, part):
    """Gradient of :func:`aggregate_forward` with respect to the features, given ``dws`` (Nq, P, C).

    The queries are split into ``part.shape[0]`` fixed contiguous chunks; chunk ``t`` adds the terms of its
    queries, in query order, into ``part[t]`` (Ns, C), which it zeroes first. The gradient is the sum of the
    chunks in chunk order (:func:`sum_chunks`; ``part[0]`` itself with one chunk).
    """
    nq, nk = nbrs.shape
    nchunks, ns, nc = part.shape
    npk = inf.shape[2]
    for t in prange(nchunks):
        i0 = (t * nq) // nchunks
        i1 = ((t + 1) * nq) // nchunks
        for j in range(ns):
            for c in range(nc):
                part[t, j, c] = 0
        v = np.empty(nc, dtype=part.dtype)
        nz = np.empty(npk, dtype=np.int64)
        for i in range(i0, i1):
            cnt = count[i]
            for k in range(nk):
                j = nbrs[i, k]
                if j < 0 or j >= ns:
                    continue
                if nc == 1:
                    a = inf[i, k, 0] * dws[i, 0, 0]
                    for p in range(1, npk):
                        a += inf[i, k, p] * dws[i, p, 0]
                    part[t, j, 0] += a / cnt
                    continue
                for c in range(nc):
                    v[c] = 0
                m = _nonzero(inf, i, k, nz)
                for e in range(m):
                    p = nz[e]
                    hs = inf[i, k, p] / cnt
                    for c in range(nc):
                        v[c] += hs * dws[i, p, c]
                for c in range(nc):
                    part[t, j, c] += v[c]


@pjit
def sum_chunks(part, df):
    """``df[j] = part[0, j] + part[1, j] + ...``, in chunk order."""
    nchunks, ns, nc = part.shape
    for j in prange(ns):
        for c in range(nc):
            a = part[0, j, c]
            for t in range(1, nchunks):
                a += part[t, j, c]
            df[j, c] = a


@pjit
def aggregate_backward_influence(dws, f, nbrs, count, dinf):
    """Fill ``dinf`` (Nq, K, P) with the gradient of :func:`aggregate_forward` with respect to the influence
    (0 on padding slots)."""
    nq, nk = nbrs.shape
    ns, nc = f.shape
    npk = dinf.shape[2]
    zero = np.zeros(1, dtype=dinf.dtype)[0]
    for i in prange(nq):
        cnt = count[i]
        for k in range(nk):
            j = nbrs[i, k]
            if j < 0 or j >= ns:
                for p in range(npk):
                    dinf[i, k, p] = 0
                continue
            for p in range(npk):
                a = zero
                for c in range(nc):
                    a += dws[i, p, c] * f[j, c]
                dinf[i, k, p] = a / cnt
