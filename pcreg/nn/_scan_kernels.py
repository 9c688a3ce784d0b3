"""Numba kernels of the selective scan (Mamba S6): fused forward and a hand-written, recomputing backward.

Layout expected by every kernel (the wrapper in :mod:`pcreg.nn.scan` prepares it):

- ``u``, ``delta``, ``z``: (B, D, L), C-contiguous, one float dtype;
- ``A``: (D, N); ``Dv``, ``bias``: (D,) (zeros when absent: flags say which are used);
- ``Bm``, ``Cm``: (B, G, L, N), i.e. grouped with the state index last so the inner loop is contiguous.

All arithmetic runs in float64 locals, except exp(δA), which runs in A's dtype (expf for float32). The
backward never divides by ``abar``: the forward keeps the state at every ``chunk``-th step; the backward
recomputes the states of a chunk into a small private buffer and runs the reverse adjoint sweep over it.
Work is split into fixed partitions (rows in the forward; (b, group, sub-block) tasks with private dB/dC
partials in the backward), so results do not depend on the number of threads.
"""

from __future__ import annotations

import math

import numpy as np

from .._numba import pjit, prange

__all__ = ["scan_forward", "scan_backward", "N_SUBBLOCKS", "CHUNK"]

#: Number of channel sub-blocks per (batch, group) in the backward; fixed so sums do not depend on threads.
N_SUBBLOCKS = 8
#: LLVM fast-math flags: no nnan/ninf, so NaN and inf still propagate.
_FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}
#: Checkpoint interval (time steps) of the backward recomputation.
CHUNK = 512


@pjit(fastmath=_FASTMATH)
def scan_forward(u, delta, A, Bm, Cm, Dv, z, bias, use_z, softplus, chunk, out, last, ckpt):
    """Fill ``out`` (B, D, L), ``last`` (B, D, N) and the states at the start of every chunk ``ckpt``
    (B, D, n_chunks, N), in place."""
    nb, nd, nl = u.shape
    nn_ = A.shape[1]
    ng = Bm.shape[1]
    dpg = nd // ng
    for row in prange(nb * nd):
        b = row // nd
        d = row - b * nd
        g = d // dpg
        h = np.zeros(nn_, dtype=np.float64)
        # unused, but without this float64 copy of A's row numba/LLVM emitted a 4x slower loop (measured)
        a_row = np.empty(nn_, dtype=np.float64)
        for n in range(nn_):
            a_row[n] = A[d, n]
        dtv = np.empty(1, dtype=A.dtype)  # exp(δA) runs in A's precision (expf for float32)
        beta = np.float64(bias[d])
        skip = np.float64(Dv[d])
        for t in range(nl):
            if t % chunk == 0:
                for n in range(nn_):
                    ckpt[b, d, t // chunk, n] = h[n]
            dt = np.float64(delta[b, d, t]) + beta
            if softplus and dt <= 20.0:
                dt = math.log1p(math.exp(dt))
            dtv[0] = dt
            dtc = dtv[0]
            ut = np.float64(u[b, d, t])
            du = dt * ut
            y = 0.0
            for n in range(nn_):
                hn = math.exp(dtc * A[d, n]) * h[n] + du * Bm[b, g, t, n]
                h[n] = hn
                y += Cm[b, g, t, n] * hn
            y += skip * ut
            if use_z:
                zt = np.float64(z[b, d, t])
                y = y * zt / (1.0 + math.exp(-zt))
            out[b, d, t] = y
        for n in range(nn_):
            last[b, d, n] = h[n]


@pjit(fastmath=_FASTMATH)
def scan_backward(
    dout, dlast, ckpt, u, delta, A, Bm, Cm, Dv, z, bias, use_z, softplus, chunk, nsub,
    du_out, ddelta_out, dz_out, dA_rows, dD_rows, dbias_rows, dB_part, dC_part,
):
    """Gradients of the scan, given the forward's chunk checkpoints ``ckpt`` (B, D, n_chunks, N).

    Writes ``du_out``, ``ddelta_out``, ``dz_out`` (B, D, L) and the per-(b, d) partials ``dA_rows``
    (B, D, N), ``dD_rows``, ``dbias_rows`` (B, D) (float64) and the per-sub-block partials ``dB_part``,
    ``dC_part`` (nsub, B, G, L, N) (float64; zero on entry). ``dlast`` (B, D, N) is the adjoint of the last
    state (zeros when unused).
    """
    nb, nd, nl = u.shape
    nn_ = A.shape[1]
    ng = Bm.shape[1]
    dpg = nd // ng
    nchunks = (nl + chunk - 1) // chunk
    for task in prange(nb * ng * nsub):
        b = task // (ng * nsub)
        rem = task - b * ng * nsub
        g = rem // nsub
        s = rem - g * nsub
        d_lo = g * dpg + (s * dpg) // nsub
        d_hi = g * dpg + ((s + 1) * dpg) // nsub
        dtv = np.empty(1, dtype=A.dtype)
        hbuf = np.empty((chunk + 1, nn_), dtype=np.float64)
        abuf = np.empty((chunk, nn_), dtype=np.float64)
        dtbuf = np.empty(chunk, dtype=np.float64)
        sgbuf = np.empty(chunk, dtype=np.float64)
        ybuf = np.empty(chunk, dtype=np.float64)
        gadj = np.empty(nn_, dtype=np.float64)
        dA_acc = np.empty(nn_, dtype=np.float64)
        a_row = np.empty(nn_, dtype=np.float64)
        for d in range(d_lo, d_hi):
            beta = np.float64(bias[d])
            skip = np.float64(Dv[d])
            for n in range(nn_):
                a_row[n] = A[d, n]
            # reverse sweep, chunk by chunk, recomputing the chunk's states from the forward's checkpoints
            for n in range(nn_):
                gadj[n] = dlast[b, d, n]
                dA_acc[n] = 0.0
            dD_acc = 0.0
            dbias_acc = 0.0
            for c in range(nchunks - 1, -1, -1):
                t0 = c * chunk
                t1 = min(nl, t0 + chunk)
                for n in range(nn_):
                    hbuf[0, n] = ckpt[b, d, c, n]
                for t in range(t0, t1):
                    k = t - t0
                    xr = np.float64(delta[b, d, t]) + beta
                    dt = xr
                    sg = 1.0
                    if softplus:
                        if xr <= 20.0:
                            dt = math.log1p(math.exp(xr))
                        if xr > 20.0:  # softplus is the identity there, as torch's (threshold 20)
                            sg = 1.0
                        elif xr >= 0.0:
                            sg = 1.0 / (1.0 + math.exp(-xr))
                        else:
                            ex = math.exp(xr)
                            sg = ex / (1.0 + ex)
                    dtbuf[k] = dt
                    sgbuf[k] = sg
                    du = dt * np.float64(u[b, d, t])
                    dtv[0] = dt
                    dtc = dtv[0]
                    y = 0.0
                    for n in range(nn_):
                        a = math.exp(dtc * A[d, n])
                        abuf[k, n] = a
                        hn = a * hbuf[k, n] + du * Bm[b, g, t, n]
                        hbuf[k + 1, n] = hn
                        y += Cm[b, g, t, n] * hn
                    ybuf[k] = y
                for t in range(t1 - 1, t0 - 1, -1):
                    k = t - t0
                    dt = dtbuf[k]
                    ut = np.float64(u[b, d, t])
                    go = np.float64(dout[b, d, t])
                    if use_z:
                        y = ybuf[k] + skip * ut
                        zt = np.float64(z[b, d, t])
                        sz = 1.0 / (1.0 + math.exp(-zt)) if zt >= 0.0 else math.exp(zt) / (1.0 + math.exp(zt))
                        dz_out[b, d, t] = go * y * sz * (1.0 + zt * (1.0 - sz))
                        gy = go * zt * sz
                    else:
                        gy = go
                    dD_acc += gy * ut
                    sum_gb = 0.0
                    sum_qa = 0.0
                    dtu = dt * ut
                    for n in range(nn_):
                        gn = gadj[n] + Cm[b, g, t, n] * gy
                        bn = Bm[b, g, t, n]
                        sum_gb += gn * bn
                        dB_part[s, b, g, t, n] += gn * dtu
                        dC_part[s, b, g, t, n] += gy * hbuf[k + 1, n]
                        q = gn * abuf[k, n] * hbuf[k, n]
                        sum_qa += q * a_row[n]
                        dA_acc[n] += q * dt
                        gadj[n] = abuf[k, n] * gn
                    du_out[b, d, t] = skip * gy + dt * sum_gb
                    gdt = (ut * sum_gb + sum_qa) * sgbuf[k]
                    ddelta_out[b, d, t] = gdt
                    dbias_acc += gdt
            for n in range(nn_):
                dA_rows[b, d, n] = dA_acc[n]
            dD_rows[b, d] = dD_acc
            dbias_rows[b, d] = dbias_acc
