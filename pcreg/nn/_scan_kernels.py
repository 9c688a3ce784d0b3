"""Numba kernels of the selective scan (Mamba S6): fused forward and a hand-written, recomputing backward.

Layout expected by every kernel (the wrapper in :mod:`pcreg.nn.scan` prepares it):

- ``u``, ``delta``, ``z``: (B, D, L), C-contiguous, one float dtype;
- ``A``: (D, N); ``Dv``, ``bias``: (D,) (zeros when absent: flags say which are used);
- ``Bm``, ``Cm``: (B, G, L, N), i.e. grouped with the state index last so the inner loop is contiguous.

All arithmetic runs in float64 locals; the float64 accumulators (dA, dD, dβ per channel, the dB/dC
partials) are those of a channel-by-channel sweep, in the same order. The argument of exp(δA) is rounded
to A's dtype, as in the reference.

- float64 inputs: every transcendental is libm's (``math.exp``, ``math.log1p``).
- float32 inputs: exp(δA), softplus and the sigmoids use :func:`_exp_poly` (relative error < 2.1e-9, i.e.
  0.03 float32 ulp, with expf's underflow/overflow thresholds) and :func:`_log1p_unit` (< 2e-12), both
  evaluated in float64, so that the loops over the N states and over time vectorise (AVX2: 4 lanes).
  libm's scalar ``expf`` was most of the kernel time; exp(δA) is computed inside the recurrence.

All kernels use ``error_model="numpy"``: numba's default Python error model guards every division with a
zero test that raises, which keeps LLVM from vectorising any loop that divides.

Work is organised chunk by chunk (``chunk`` time steps): each task owns a fixed block of channels of one
(batch, group) and sweeps all of them through one chunk before the next, so the chunk's B and C (and in
the backward the dB/dC partials) stay in cache across channels. Per channel and chunk, the per-step
scalars (δ, softplus and its derivative, the gate's sigmoid) come from a vectorised pre-pass, then the
recurrence runs over the chunk. The backward never divides by ``abar``: the forward keeps the state at
every ``chunk``-th step; the backward recomputes the states (and abar) of a chunk into small private
buffers and runs the reverse adjoint sweep over them, its inner loop split into several loops over few
arrays each (a single loop needs more run-time alias checks than LLVM allows, and stays scalar). Work is
split into fixed partitions ((b, group, sub-block) tasks, with private dB/dC partials in the backward), so
results do not depend on the number of threads.
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic, overload

from .._numba import jit, pjit, prange

__all__ = ["scan_forward", "scan_backward", "N_SUBBLOCKS", "CHUNK"]

#: Number of channel sub-blocks per (batch, group); fixed so sums do not depend on threads.
N_SUBBLOCKS = 8
#: LLVM fast-math flags: no nnan/ninf, so NaN and inf still propagate.
_FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}
#: Checkpoint interval (time steps) of the backward recomputation, and the block of the forward sweep.
CHUNK = 256

_LOG2E = 1.4426950408889634
_LN2 = 0.6931471805599453
_EXP_MAGIC = 4503599627371519.0  # 2**52 + 1023: k + _EXP_MAGIC holds the biased exponent k + 1023 in its low bits
# _exp_poly serves the float32 path: like expf it returns 0 below -103.972 (where expf underflows to 0) and
# inf above 88.7228 (where it overflows); in between 2^k stays a normal float64
_EXP_LO = -103.97208
_EXP_HI = 88.72284
# exp(r) on |r| <= ln2/2, relative error 2.1e-9 (weighted least squares refined to near-minimax; checked
# against np.exp in tests/nn/test_scan.py)
_E1 = 1.0000000321650835  # constant term exactly 1, so that exp(0) == 1
_E2 = 0.4999999420904122
_E3 = 0.16666431262526374
_E4 = 0.04166800203638729
_E5 = 0.00837415531739701
_E6 = 0.0013843653490516585


# ----------------------------------------------------------------------------------------------- helpers


def _single(a):  # pragma: no cover - replaced by the overload in compiled code
    return a.dtype == np.float32


@overload(_single)
def _single_ov(a):
    """Compile-time flag: True when ``a`` is a float32 array (the polynomial path)."""
    flag = isinstance(a, types.Array) and a.dtype == types.float32
    if flag:
        return lambda a: True
    return lambda a: False


@intrinsic
def _bits_to_f64(typingctx, x):
    """Reinterpret the bits of an int64 as a float64 (vectorisable, unlike a view)."""
    sig = types.float64(types.int64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())

    return sig, codegen


@intrinsic
def _f64_to_bits(typingctx, x):
    """Reinterpret the bits of a float64 as an int64."""
    sig = types.int64(types.float64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(64))

    return sig, codegen


@jit(fastmath=_FASTMATH, error_model="numpy", inline="always")
def _exp_poly(x):
    """exp(x) of a float32 ``x`` (passed as float64) with relative error < 2.1e-9 (0.02 float32 ulp) and
    expf's range: 0 below -103.972, inf above 88.7228, NaN for NaN. Vectorisable: reduction to
    r = x - k ln2, |r| <= ln2/2, a degree-6 polynomial, and 2^k built from its bits (valid for |k| <= 150;
    out of range the selects below replace the result)."""
    kf = np.floor(x * _LOG2E + 0.5)
    r = x - kf * _LN2  # float64: the error of k ln2 is below 1e-13, far under the polynomial's
    p = 1.0 + r * (_E1 + r * (_E2 + r * (_E3 + r * (_E4 + r * (_E5 + r * _E6)))))
    y = p * _bits_to_f64(_f64_to_bits(kf + _EXP_MAGIC) << 52)
    if x < _EXP_LO:
        y = 0.0
    if x > _EXP_HI:
        y = math.inf
    return y


@jit(fastmath=_FASTMATH, error_model="numpy", inline="always")
def _log1p_unit(e):
    """log(1 + e) for 0 <= e <= 1: 2 atanh(s), s = e / (2 + e) <= 1/3, series to s^21 (rel. error < 3e-12)."""
    s = e / (2.0 + e)
    s2 = s * s
    p = 1.0 / 21.0
    p = 1.0 / 19.0 + s2 * p
    p = 1.0 / 17.0 + s2 * p
    p = 1.0 / 15.0 + s2 * p
    p = 1.0 / 13.0 + s2 * p
    p = 1.0 / 11.0 + s2 * p
    p = 1.0 / 9.0 + s2 * p
    p = 1.0 / 7.0 + s2 * p
    p = 1.0 / 5.0 + s2 * p
    p = 1.0 / 3.0 + s2 * p
    p = 1.0 + s2 * p
    return 2.0 * s * p


@jit(fastmath=_FASTMATH, error_model="numpy")
def _delta_pass(fast, dl, beta, softplus, want_sg, dtb, dtc, sgb):
    """δ_k = softplus(dl_k + β) (identity above 20, as torch), its derivative σ (if ``want_sg``) and δ in
    A's dtype (``dtc``, the factor of exp(δA)), for the steps of one chunk ``dl``, into the buffers."""
    nk = dl.shape[0]
    if fast and softplus:
        for k in range(nk):
            xr = np.float64(dl[k]) + beta
            e = _exp_poly(-abs(xr))
            sp = max(xr, 0.0) + _log1p_unit(e)
            dt = sp if xr <= 20.0 else xr
            num = 1.0 if xr >= 0.0 else e
            sg = num / (1.0 + e) if xr <= 20.0 else 1.0
            dtb[k] = dt
            sgb[k] = sg
            dtc[k] = dt
    elif fast:
        for k in range(nk):
            dt = np.float64(dl[k]) + beta
            dtb[k] = dt
            sgb[k] = 1.0
            dtc[k] = dt
    else:
        for k in range(nk):
            xr = np.float64(dl[k]) + beta
            dt = xr
            sg = 1.0
            if softplus:
                if xr <= 20.0:
                    dt = math.log1p(math.exp(xr))
                if want_sg:
                    if xr > 20.0:  # softplus is the identity there, as torch's (threshold 20)
                        sg = 1.0
                    elif xr >= 0.0:
                        sg = 1.0 / (1.0 + math.exp(-xr))
                    else:
                        ex = math.exp(xr)
                        sg = ex / (1.0 + ex)
            dtb[k] = dt
            sgb[k] = sg
            dtc[k] = dt


@jit(fastmath=_FASTMATH, error_model="numpy")
def _gate_pass(fast, zl, szb):
    """σ(z_k) for the steps of one chunk ``zl`` into ``szb``."""
    nk = zl.shape[0]
    if fast:
        for k in range(nk):
            zt = np.float64(zl[k])
            e = _exp_poly(-abs(zt))
            num = 1.0 if zt >= 0.0 else e
            szb[k] = num / (1.0 + e)
    else:
        for k in range(nk):
            zt = np.float64(zl[k])
            szb[k] = 1.0 / (1.0 + math.exp(-zt)) if zt >= 0.0 else math.exp(zt) / (1.0 + math.exp(zt))


@jit(fastmath=_FASTMATH, error_model="numpy")
def _abar_libm(A, d, nk, dtc, abuf):
    """abuf[k, n] = exp(δ_k A_dn) with libm's exp (the float64 path; the float32 path fuses
    :func:`_exp_poly` into the recurrence instead)."""
    nn_ = A.shape[1]
    for k in range(nk):
        dk = dtc[k]
        for n in range(nn_):
            abuf[k, n] = math.exp(dk * A[d, n])


# ----------------------------------------------------------------------------------------------- kernels


@pjit(fastmath=_FASTMATH, error_model="numpy")
def scan_forward(u, delta, A, Bm, Cm, Dv, z, bias, use_z, softplus, chunk, out, last, ckpt):
    """Fill ``out`` (B, D, L), ``last`` (B, D, N) and the states at the start of every chunk ``ckpt``
    (B, D, n_chunks, N), in place."""
    nb, nd, nl = u.shape
    nn_ = A.shape[1]
    ng = Bm.shape[1]
    dpg = nd // ng
    # channel blocks (results do not depend on the partition: channels are independent in the forward)
    nsub = max(1, min(4 * N_SUBBLOCKS, dpg))
    nchunks = (nl + chunk - 1) // chunk
    fast = _single(A)
    for task in prange(nb * ng * nsub):
        b = task // (ng * nsub)
        rem = task - b * ng * nsub
        g = rem // nsub
        s = rem - g * nsub
        d_lo = g * dpg + (s * dpg) // nsub
        d_hi = g * dpg + ((s + 1) * dpg) // nsub
        hs = np.zeros((d_hi - d_lo, nn_), dtype=np.float64)
        h = np.empty(nn_, dtype=np.float64)
        abuf = np.empty((chunk, nn_), dtype=np.float64)
        dtb = np.empty(chunk, dtype=np.float64)
        dtc = np.empty(chunk, dtype=A.dtype)
        sgb = np.empty(chunk, dtype=np.float64)
        szb = np.empty(chunk, dtype=np.float64)
        for c in range(nchunks):
            t0 = c * chunk
            t1 = min(nl, t0 + chunk)
            nk = t1 - t0
            for d in range(d_lo, d_hi):
                r = d - d_lo
                for n in range(nn_):
                    h[n] = hs[r, n]
                    ckpt[b, d, c, n] = hs[r, n]
                beta = np.float64(bias[d])
                skip = np.float64(Dv[d])
                _delta_pass(fast, delta[b, d, t0:t1], beta, softplus, False, dtb, dtc, sgb)
                if use_z:
                    _gate_pass(fast, z[b, d, t0:t1], szb)
                if not fast:
                    _abar_libm(A, d, nk, dtc, abuf)
                for k in range(nk):
                    t = t0 + k
                    ut = np.float64(u[b, d, t])
                    du = dtb[k] * ut
                    dk = dtc[k]
                    y = 0.0
                    for n in range(nn_):
                        a = _exp_poly(np.float64(dk * A[d, n])) if fast else abuf[k, n]
                        hn = a * h[n] + du * Bm[b, g, t, n]
                        h[n] = hn
                        y += Cm[b, g, t, n] * hn
                    y += skip * ut
                    if use_z:
                        y = y * np.float64(z[b, d, t]) * szb[k]
                    out[b, d, t] = y
                for n in range(nn_):
                    hs[r, n] = h[n]
        for d in range(d_lo, d_hi):
            for n in range(nn_):
                last[b, d, n] = hs[d - d_lo, n]


@pjit(fastmath=_FASTMATH, error_model="numpy")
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
    fast = _single(A)
    for task in prange(nb * ng * nsub):
        b = task // (ng * nsub)
        rem = task - b * ng * nsub
        g = rem // nsub
        s = rem - g * nsub
        d_lo = g * dpg + (s * dpg) // nsub
        d_hi = g * dpg + ((s + 1) * dpg) // nsub
        nr = d_hi - d_lo
        hbuf = np.empty((chunk + 1, nn_), dtype=np.float64)
        abuf = np.empty((chunk, nn_), dtype=np.float64)
        dtb = np.empty(chunk, dtype=np.float64)
        dtc = np.empty(chunk, dtype=A.dtype)
        sgb = np.empty(chunk, dtype=np.float64)
        szb = np.empty(chunk, dtype=np.float64)
        ybuf = np.empty(chunk, dtype=np.float64)
        gadj = np.empty((nr, nn_), dtype=np.float64)
        dA_acc = np.zeros((nr, nn_), dtype=np.float64)
        dD_acc = np.zeros(nr, dtype=np.float64)
        dbias_acc = np.zeros(nr, dtype=np.float64)
        a_row = np.empty(nn_, dtype=np.float64)
        gbuf = np.empty(nn_, dtype=np.float64)
        for r in range(nr):
            for n in range(nn_):
                gadj[r, n] = dlast[b, d_lo + r, n]
        # reverse sweep, chunk by chunk, recomputing the chunk's states from the forward's checkpoints
        for c in range(nchunks - 1, -1, -1):
            t0 = c * chunk
            t1 = min(nl, t0 + chunk)
            nk = t1 - t0
            for d in range(d_lo, d_hi):
                r = d - d_lo
                beta = np.float64(bias[d])
                skip = np.float64(Dv[d])
                for n in range(nn_):
                    a_row[n] = A[d, n]
                    hbuf[0, n] = ckpt[b, d, c, n]
                _delta_pass(fast, delta[b, d, t0:t1], beta, softplus, True, dtb, dtc, sgb)
                if use_z:
                    _gate_pass(fast, z[b, d, t0:t1], szb)
                if not fast:
                    _abar_libm(A, d, nk, dtc, abuf)
                for k in range(nk):
                    t = t0 + k
                    du = dtb[k] * np.float64(u[b, d, t])
                    dk = dtc[k]
                    y = 0.0
                    for n in range(nn_):
                        if fast:
                            a = _exp_poly(np.float64(dk * A[d, n]))
                            abuf[k, n] = a
                        else:
                            a = abuf[k, n]
                        hn = a * hbuf[k, n] + du * Bm[b, g, t, n]
                        hbuf[k + 1, n] = hn
                        y += Cm[b, g, t, n] * hn
                    ybuf[k] = y
                dD = dD_acc[r]
                dbias = dbias_acc[r]
                for k in range(nk - 1, -1, -1):
                    t = t0 + k
                    dt = dtb[k]
                    ut = np.float64(u[b, d, t])
                    go = np.float64(dout[b, d, t])
                    if use_z:
                        y = ybuf[k] + skip * ut
                        zt = np.float64(z[b, d, t])
                        sz = szb[k]
                        dz_out[b, d, t] = go * y * sz * (1.0 + zt * (1.0 - sz))
                        gy = go * zt * sz
                    else:
                        gy = go
                    dD += gy * ut
                    sum_gb = 0.0
                    sum_qa = 0.0
                    dtu = dt * ut
                    # split into loops over few arrays each, so that LLVM vectorises them (one loop over
                    # all of them needs more run-time alias checks than it allows, and stays scalar)
                    for n in range(nn_):
                        gn = gadj[r, n] + Cm[b, g, t, n] * gy
                        gbuf[n] = gn
                        sum_gb += gn * Bm[b, g, t, n]
                    for n in range(nn_):
                        dB_part[s, b, g, t, n] += gbuf[n] * dtu
                    for n in range(nn_):
                        dC_part[s, b, g, t, n] += gy * hbuf[k + 1, n]
                    for n in range(nn_):
                        a = abuf[k, n]
                        q = gbuf[n] * a * hbuf[k, n]
                        sum_qa += q * a_row[n]
                        dA_acc[r, n] += q * dt
                    for n in range(nn_):
                        gadj[r, n] = abuf[k, n] * gbuf[n]
                    du_out[b, d, t] = skip * gy + dt * sum_gb
                    gdt = (ut * sum_gb + sum_qa) * sgb[k]
                    ddelta_out[b, d, t] = gdt
                    dbias += gdt
                dD_acc[r] = dD
                dbias_acc[r] = dbias
        for r in range(nr):
            for n in range(nn_):
                dA_rows[b, d_lo + r, n] = dA_acc[r, n]
            dD_rows[b, d_lo + r] = dD_acc[r]
            dbias_rows[b, d_lo + r] = dbias_acc[r]
