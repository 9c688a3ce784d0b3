"""Numba kernels of the solvers: counter-based sampling and one RANSAC block.

Randomness is counter-based: the indices of iteration ``i`` come from SplitMix64 hashes of (seed, i, j), so
any iteration can be evaluated on any thread, in any order, with the same result.
"""

from __future__ import annotations

import numpy as np

from .._numba import jit, pjit, prange

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)
_S32 = np.uint64(32)


@jit
def _mix64(x):
    """SplitMix64 finaliser of a uint64."""
    x = (x ^ (x >> _S30)) * _M1
    x = (x ^ (x >> _S27)) * _M2
    return x ^ (x >> _S31)


@jit
def _random_below(key, j, n):
    """Uniform-ish integer in [0, n) (n < 2**32) from hash key and counter j (bias < n / 2**32)."""
    r = _mix64(key + (np.uint64(j) + np.uint64(1)) * _GOLDEN)
    return np.int64(((r >> _S32) * np.uint64(n)) >> _S32)


@jit
def draw_sample(seed, iteration, n, size, work, row):
    """Distinct indices in [0, n) for ``iteration``, uniform without replacement.

    Writes them to ``work[row, :size]``; ``work[row, size:2 * size]`` is scratch (the sorted draws).
    """
    key = _mix64(seed ^ _mix64(np.uint64(iteration) * _GOLDEN + _GOLDEN))
    # the sorted draws so far; r in [0, n - j) maps onto the r-th unused index
    for j in range(size):
        r = _random_below(key, j, n - j)
        pos = 0
        while pos < j and r >= work[row, size + pos]:
            r += 1
            pos += 1
        for m in range(j, pos, -1):
            work[row, size + m] = work[row, size + m - 1]
        work[row, size + pos] = r
        work[row, j] = r


# Float scratch layout of one row of ``fwork`` (see ``FWORK``): Horn matrix N (16), eigenvectors V (16),
# eigenvalues (4), cross-covariance H (9), centroids cs (3) and ct (3).
_N, _V, _LAM, _H, _CS, _CT = 0, 16, 32, 36, 45, 48
FWORK = 51


@jit
def _jacobi_eigh4(w, row):
    """Eigen-decomposition of the symmetric 4x4 N = w[row, _N:_N+16] (destroyed) by cyclic Jacobi.

    Leaves eigenvectors in the columns of V = w[row, _V:_V+16] and eigenvalues in w[row, _LAM:_LAM+4].
    """
    for i in range(4):
        for j in range(4):
            w[row, _V + 4 * i + j] = 1.0 if i == j else 0.0
    for _sweep in range(30):
        off = 0.0
        diag = 0.0
        for i in range(4):
            diag += w[row, _N + 5 * i] ** 2
            for j in range(i + 1, 4):
                off += w[row, _N + 4 * i + j] ** 2
        if off <= 1e-30 * diag or off == 0.0:
            break
        for p in range(3):
            for q in range(p + 1, 4):
                apq = w[row, _N + 4 * p + q]
                if apq == 0.0:
                    continue
                theta = (w[row, _N + 5 * q] - w[row, _N + 5 * p]) / (2.0 * apq)
                tn = (1.0 if theta >= 0.0 else -1.0) / (abs(theta) + np.sqrt(theta * theta + 1.0))
                c = 1.0 / np.sqrt(tn * tn + 1.0)
                sn = tn * c
                for k in range(4):
                    akp = w[row, _N + 4 * k + p]
                    akq = w[row, _N + 4 * k + q]
                    w[row, _N + 4 * k + p] = c * akp - sn * akq
                    w[row, _N + 4 * k + q] = sn * akp + c * akq
                for k in range(4):
                    apk = w[row, _N + 4 * p + k]
                    aqk = w[row, _N + 4 * q + k]
                    w[row, _N + 4 * p + k] = c * apk - sn * aqk
                    w[row, _N + 4 * q + k] = sn * apk + c * aqk
                for k in range(4):
                    vkp = w[row, _V + 4 * k + p]
                    vkq = w[row, _V + 4 * k + q]
                    w[row, _V + 4 * k + p] = c * vkp - sn * vkq
                    w[row, _V + 4 * k + q] = sn * vkp + c * vkq
    for i in range(4):
        w[row, _LAM + i] = w[row, _N + 5 * i]


@jit
def fit_rotation(w, row, Rs, ts, out):
    """Best rotation for the cross-covariance H in scratch row ``w[row]`` by Horn's quaternion method.

    ``H = sum (s - cs)(q - ct)^T`` and the centroids are read from ``w[row]`` (layout above). The rotation
    maximising ``trace(R H)`` is the quaternion of the largest eigenvalue of Horn's symmetric 4x4 matrix (a
    proper rotation, the same answer as the SVD with the reflection fix). Writes ``Rs[out]`` and
    ``ts[out] = ct - R cs``; returns False when that eigenvalue is not simple (collinear or coincident points:
    the rotation is undetermined). No LAPACK and no allocation, so it is cheap inside parallel loops.
    """
    sxx, sxy, sxz = w[row, _H + 0], w[row, _H + 1], w[row, _H + 2]
    syx, syy, syz = w[row, _H + 3], w[row, _H + 4], w[row, _H + 5]
    szx, szy, szz = w[row, _H + 6], w[row, _H + 7], w[row, _H + 8]
    vals = (
        sxx + syy + szz, syz - szy, szx - sxz, sxy - syx,
        syz - szy, sxx - syy - szz, sxy + syx, szx + sxz,
        szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy,
        sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz,
    )
    for i in range(16):
        w[row, _N + i] = vals[i]
    scale = 0.0
    for i in range(9):
        scale = max(scale, abs(w[row, _H + i]))
    _jacobi_eigh4(w, row)
    best = 0
    for i in range(1, 4):
        if w[row, _LAM + i] > w[row, _LAM + best]:
            best = i
    second = -np.inf
    for i in range(4):
        if i != best and w[row, _LAM + i] > second:
            second = w[row, _LAM + i]
    if not (w[row, _LAM + best] - second > 1e-9 * scale):
        return False
    qw, qx, qy, qz = w[row, _V + best], w[row, _V + 4 + best], w[row, _V + 8 + best], w[row, _V + 12 + best]
    nrm = np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw / nrm, qx / nrm, qy / nrm, qz / nrm
    Rs[out, 0, 0] = 1.0 - 2.0 * (qy * qy + qz * qz)
    Rs[out, 0, 1] = 2.0 * (qx * qy - qw * qz)
    Rs[out, 0, 2] = 2.0 * (qx * qz + qw * qy)
    Rs[out, 1, 0] = 2.0 * (qx * qy + qw * qz)
    Rs[out, 1, 1] = 1.0 - 2.0 * (qx * qx + qz * qz)
    Rs[out, 1, 2] = 2.0 * (qy * qz - qw * qx)
    Rs[out, 2, 0] = 2.0 * (qx * qz - qw * qy)
    Rs[out, 2, 1] = 2.0 * (qy * qz + qw * qx)
    Rs[out, 2, 2] = 1.0 - 2.0 * (qx * qx + qy * qy)
    for i in range(3):
        ts[out, i] = w[row, _CT + i] - (
            Rs[out, i, 0] * w[row, _CS] + Rs[out, i, 1] * w[row, _CS + 1] + Rs[out, i, 2] * w[row, _CS + 2]
        )
    return True


@jit
def _fit_sample(sx, tx, iwork, fwork, b, m, Rs, ts):
    """Kabsch on the m sampled columns iwork[b, :m] of sx, tx (3, K). False when the sample is degenerate."""
    for d in range(3):
        fwork[b, _CS + d] = 0.0
        fwork[b, _CT + d] = 0.0
    for a in range(m):
        k = iwork[b, a]
        for d in range(3):
            fwork[b, _CS + d] += sx[d, k]
            fwork[b, _CT + d] += tx[d, k]
    for d in range(3):
        fwork[b, _CS + d] /= m
        fwork[b, _CT + d] /= m
    for i in range(9):
        fwork[b, _H + i] = 0.0
    for a in range(m):
        k = iwork[b, a]
        for i in range(3):
            si = sx[i, k] - fwork[b, _CS + i]
            for j in range(3):
                fwork[b, _H + 3 * i + j] += si * (tx[j, k] - fwork[b, _CT + j])
    return fit_rotation(fwork, b, Rs, ts, b)


@jit
def _edge_ok(sx, tx, iwork, b, m, ratio):
    """Open3D-style edge-length check: every pair's source and target distances agree within ``ratio``."""
    for a in range(m):
        ia = iwork[b, a]
        for c in range(a + 1, m):
            ic = iwork[b, c]
            ds = 0.0
            dt = 0.0
            for d in range(3):
                u = sx[d, ia] - sx[d, ic]
                v = tx[d, ia] - tx[d, ic]
                ds += u * u
                dt += v * v
            ds = np.sqrt(ds)
            dt = np.sqrt(dt)
            if ds < dt * ratio or dt < ds * ratio:
                return False
    return True


@jit
def count_inliers(sx0, sx1, sx2, tx0, tx1, tx2, Rs, ts, b, thr2):
    """Number of k with ||R s_k + t - q_k||^2 < thr2, for R = Rs[b], t = ts[b], coordinates as 1-D rows."""
    K = sx0.shape[0]
    r00, r01, r02 = Rs[b, 0, 0], Rs[b, 0, 1], Rs[b, 0, 2]
    r10, r11, r12 = Rs[b, 1, 0], Rs[b, 1, 1], Rs[b, 1, 2]
    r20, r21, r22 = Rs[b, 2, 0], Rs[b, 2, 1], Rs[b, 2, 2]
    t0, t1, t2 = ts[b, 0], ts[b, 1], ts[b, 2]
    count = 0
    for k in range(K):
        a, c, e = sx0[k], sx1[k], sx2[k]
        e0 = r00 * a + r01 * c + r02 * e + t0 - tx0[k]
        e1 = r10 * a + r11 * c + r12 * e + t1 - tx1[k]
        e2 = r20 * a + r21 * c + r22 * e + t2 - tx2[k]
        count += 1 if e0 * e0 + e1 * e1 + e2 * e2 < thr2 else 0
    return count


@pjit
def ransac_block(sx, tx, seed, start, sample_size, thr2, edge_ratio, distance_check, counts, Rs, ts, iwork, fwork):
    """Evaluate iterations ``start .. start + len(counts) - 1``.

    Writes each iteration's inlier count into ``counts`` (-1 when a checker rejected its sample or the sample
    was degenerate) and its hypothesis into ``Rs``/``ts``. ``iwork`` (n, 2 * sample_size) int64 and
    ``fwork`` (n, FWORK) float64 are scratch, so the loops allocate nothing. Each iteration depends only on
    (seed, its index), so the output does not depend on the number of threads. Hypotheses and scores are
    two separate parallel loops: fused, numba compiled a loop that ran slower on 2 threads than on 1.
    """
    K = sx.shape[1]
    n_it = counts.shape[0]
    m = sample_size
    for b in prange(n_it):
        draw_sample(seed, start + b, K, m, iwork, b)
        ok = True
        if edge_ratio > 0.0:
            ok = _edge_ok(sx, tx, iwork, b, m, edge_ratio)
        if ok:
            ok = _fit_sample(sx, tx, iwork, fwork, b, m, Rs, ts)
        if ok and distance_check:
            for a in range(m):
                k = iwork[b, a]
                e2 = 0.0
                for i in range(3):
                    e = Rs[b, i, 0] * sx[0, k] + Rs[b, i, 1] * sx[1, k] + Rs[b, i, 2] * sx[2, k] + ts[b, i] - tx[i, k]
                    e2 += e * e
                if not (e2 < thr2):
                    ok = False
        counts[b] = 0 if ok else -1
    sx0, sx1, sx2 = sx[0], sx[1], sx[2]
    tx0, tx1, tx2 = tx[0], tx[1], tx[2]
    for b in prange(n_it):
        if counts[b] == 0:
            counts[b] = count_inliers(sx0, sx1, sx2, tx0, tx1, tx2, Rs, ts, b, thr2)
