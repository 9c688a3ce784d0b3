"""Numba kernels of :mod:`pcreg.features.fpfh`: hybrid-neighbourhood normals, SPFH and FPFH.

The kernels reproduce Open3D's ``EstimateNormals`` and ``ComputeFPFHFeature`` with
``KDTreeSearchParamHybrid(radius, max_nn)``: a neighbourhood is the at most ``max_nn`` nearest points at a
distance **strictly** below ``radius`` (Open3D's search; the point itself is one of them, first). The rows
come from :func:`pcreg.ops.radius_neighbors` (inclusive radius, nearest first, padded at the end), and
:func:`hybrid_rows` drops the neighbours at exactly the radius, which can only be the last ones of a row.

Everything is float64; each output row depends only on its own point (queries run in ``prange`` over
points), so results do not depend on the number of threads.
"""

from __future__ import annotations

import numpy as np

from .._numba import jit, pjit, prange

#: Number of bins per angle, and the descriptor length (3 angles).
BINS = 11
DIM = 3 * BINS

# 2 pi / 3 rounded from its decimal expansion (1 ulp above 2.0 * np.pi / 3.0), as in Eberly's solver
_TWO_THIRDS_PI = 2.09439510239319549


@pjit
def hybrid_rows(points, nbr_idx, r2):
    """Squared distances of each row's neighbours and the number of them strictly within the radius.

    Args:
        points: (N, 3) float64.
        nbr_idx: (N, K) int64 rows sorted nearest first, padded with N after the neighbours.
        r2: squared radius; a neighbour counts when its squared distance is ``< r2``.

    Returns:
        counts (N,) int64 (the first ``counts[i]`` entries of row i are its neighbourhood) and d2 (N, K)
        float64 (``inf`` past the count).
    """
    n = nbr_idx.shape[0]
    k = nbr_idx.shape[1]
    counts = np.zeros(n, np.int64)
    d2 = np.full((n, k), np.inf)
    for i in prange(n):
        qx = points[i, 0]
        qy = points[i, 1]
        qz = points[i, 2]
        c = 0
        for j in range(k):
            t = nbr_idx[i, j]
            if t == n:
                break
            ex = points[t, 0] - qx
            ey = points[t, 1] - qy
            ez = points[t, 2] - qz
            e = ex * ex + ey * ey + ez * ez
            if not e < r2:
                break  # rows are sorted: the rest is at the radius too
            d2[i, j] = e
            c += 1
        counts[i] = c
    return counts, d2


# -- normals -------------------------------------------------------------------------------------------


@jit
def _null_of_rows(m00, m01, m02, m11, m12, m22):
    """Unit vector orthogonal to the rows of a symmetric matrix: the longest of the 3 row cross products."""
    ax = m01 * m12 - m02 * m11  # r0 x r1
    ay = m02 * m01 - m00 * m12
    az = m00 * m11 - m01 * m01
    bx = m01 * m22 - m02 * m12  # r0 x r2
    by = m02 * m02 - m00 * m22
    bz = m00 * m12 - m01 * m02
    cx = m11 * m22 - m12 * m12  # r1 x r2
    cy = m12 * m02 - m01 * m22
    cz = m01 * m12 - m11 * m02
    da = ax * ax + ay * ay + az * az
    db = bx * bx + by * by + bz * bz
    dc = cx * cx + cy * cy + cz * cz
    if da >= db and da >= dc:
        s = np.sqrt(da)
        return ax / s, ay / s, az / s
    if db >= dc:
        s = np.sqrt(db)
        return bx / s, by / s, bz / s
    s = np.sqrt(dc)
    return cx / s, cy / s, cz / s


@jit
def _second_eigenvector(a00, a01, a02, a11, a12, a22, wx, wy, wz, lam):
    """Unit eigenvector of eigenvalue ``lam`` orthogonal to the unit eigenvector ``w`` (a 2x2 problem).

    The symmetric matrix restricted to the plane orthogonal to ``w`` (basis u, v) is solved for the
    null vector of ``M - lam I``, taking the better conditioned of its two rows (Eberly's robust
    3x3 symmetric eigensolver, Geometric Tools 2014).
    """
    if abs(wx) > abs(wy):
        s = 1.0 / np.sqrt(wx * wx + wz * wz)
        ux, uy, uz = -wz * s, 0.0, wx * s
    else:
        s = 1.0 / np.sqrt(wy * wy + wz * wz)
        ux, uy, uz = 0.0, wz * s, -wy * s
    vx = wy * uz - wz * uy
    vy = wz * ux - wx * uz
    vz = wx * uy - wy * ux
    aux = a00 * ux + a01 * uy + a02 * uz
    auy = a01 * ux + a11 * uy + a12 * uz
    auz = a02 * ux + a12 * uy + a22 * uz
    avx = a00 * vx + a01 * vy + a02 * vz
    avy = a01 * vx + a11 * vy + a12 * vz
    avz = a02 * vx + a12 * vy + a22 * vz
    m00 = ux * aux + uy * auy + uz * auz - lam
    m01 = ux * avx + uy * avy + uz * avz
    m11 = vx * avx + vy * avy + vz * avz - lam
    b00 = abs(m00)
    b01 = abs(m01)
    b11 = abs(m11)
    if b00 >= b11:
        if max(b00, b01) > 0.0:
            if b00 >= b01:
                m01 /= m00
                m00 = 1.0 / np.sqrt(1.0 + m01 * m01)
                m01 *= m00
            else:
                m00 /= m01
                m01 = 1.0 / np.sqrt(1.0 + m00 * m00)
                m00 *= m01
            return m01 * ux - m00 * vx, m01 * uy - m00 * vy, m01 * uz - m00 * vz
        return ux, uy, uz
    if max(b11, b01) > 0.0:
        if b11 >= b01:
            m01 /= m11
            m11 = 1.0 / np.sqrt(1.0 + m01 * m01)
            m01 *= m11
        else:
            m11 /= m01
            m01 = 1.0 / np.sqrt(1.0 + m11 * m11)
            m11 *= m01
        return m11 * ux - m01 * vx, m11 * uy - m01 * vy, m11 * uz - m01 * vz
    return ux, uy, uz


@jit
def smallest_eigenvector_robust(a00, a01, a02, a11, a12, a22):
    """Eigenvector of the smallest eigenvalue of a symmetric PSD 3x3 matrix, the way Open3D picks it.

    Open3D's default (``fast_normal_computation``) eigensolver follows Eberly's robust algorithm
    ("A Robust Eigensolver for 3x3 Symmetric Matrices", Geometric Tools): the matrix is scaled by its
    largest entry; a diagonal matrix gives the axis of the strictly smallest diagonal entry, else
    (0, 0, 1); otherwise the eigenvalues come from the trigonometric solution of the characteristic cubic,
    the eigenvector of the well-separated extreme eigenvalue (the largest when ``det((A - qI) / p) >= 0``,
    else the smallest) from the longest row cross product of ``A - lambda I``, the middle one from the 2x2
    problem in its orthogonal plane, the third as their cross product. A zero matrix gives (0, 0, 0).
    The operations are ordered so that the result is bit-identical to Open3D's on the covariances
    tested (the LiDAR pair, random and degenerate clouds). Degenerate neighbourhoods (a double smallest
    eigenvalue: a line) have no unique normal; this choice is Open3D's and deterministic.
    """
    s = max(a00, a01, a02, a11, a12, a22)  # the largest entry (signed, as Open3D's maxCoeff)
    if s == 0.0:
        return 0.0, 0.0, 0.0
    a00 /= s
    a01 /= s
    a02 /= s
    a11 /= s
    a12 /= s
    a22 /= s
    off = a01 * a01 + a02 * a02 + a12 * a12
    if not off > 0.0:
        if a00 < a11 and a00 < a22:
            return 1.0, 0.0, 0.0
        if a11 < a00 and a11 < a22:
            return 0.0, 1.0, 0.0
        return 0.0, 0.0, 1.0
    q = (a00 + a11 + a22) / 3.0
    b00 = a00 - q
    b11 = a11 - q
    b22 = a22 - q
    p = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * off) / 6.0)
    det = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    half = det / (p * p * p) * 0.5
    half = min(max(half, -1.0), 1.0)
    angle = np.arccos(half) / 3.0
    beta2 = 2.0 * np.cos(angle)
    beta0 = 2.0 * np.cos(angle + _TWO_THIRDS_PI)
    beta1 = -(beta0 + beta2)
    l0 = q + p * beta0
    l1 = q + p * beta1
    l2 = q + p * beta2
    if half >= 0.0:
        x2, y2, z2 = _null_of_rows(a00 - l2, a01, a02, a11 - l2, a12, a22 - l2)
        if l2 < l0 and l2 < l1:
            return x2, y2, z2
        x1, y1, z1 = _second_eigenvector(a00, a01, a02, a11, a12, a22, x2, y2, z2, l1)
        if l1 < l0 and l1 < l2:
            return x1, y1, z1
        return y1 * z2 - z1 * y2, z1 * x2 - x1 * z2, x1 * y2 - y1 * x2
    x0, y0, z0 = _null_of_rows(a00 - l0, a01, a02, a11 - l0, a12, a22 - l0)
    if l0 < l1 and l0 < l2:
        return x0, y0, z0
    x1, y1, z1 = _second_eigenvector(a00, a01, a02, a11, a12, a22, x0, y0, z0, l1)
    if l1 < l0 and l1 < l2:
        return x1, y1, z1
    return y0 * z1 - z0 * y1, z0 * x1 - x0 * z1, x0 * y1 - y0 * x1


@pjit
def hybrid_normals(points, nbr_idx, counts):
    """Normal of each point from the covariance of the first ``counts[i]`` entries of its row, (N, 3).

    The covariance is Open3D's: raw second moments minus the product of the means, ``E[x y] - E[x] E[y]``
    (one pass, float64), which callers keep accurate by centring the cloud. That form loses digits on
    ill-conditioned neighbourhoods (say 3 nearly collinear points: up to 1e-2 on the LiDAR pair) where a
    two-pass covariance would not, but it is the one whose normals equal Open3D's (bit for bit on the
    clouds tested, with :func:`smallest_eigenvector_robust`), and FPFH bins flip on differences of one ulp
    (the end chosen for a pair with near-equal normals). Rows must list neighbours in Open3D's order:
    nearest first; exact distance ties (regular grids) are ordered by index here and by Open3D's kd-tree
    there, which can change the rounding of the sums. Fewer than 3
    neighbours, or a zero covariance (coincident points), give (0, 0, 1) as in Open3D. The sign is the
    eigensolver's.
    """
    n = nbr_idx.shape[0]
    out = np.empty((n, 3))
    for i in prange(n):
        c = counts[i]
        if c < 3:
            out[i, 0] = 0.0
            out[i, 1] = 0.0
            out[i, 2] = 1.0
            continue
        sx = 0.0
        sy = 0.0
        sz = 0.0
        sxx = 0.0
        sxy = 0.0
        sxz = 0.0
        syy = 0.0
        syz = 0.0
        szz = 0.0
        for j in range(c):
            t = nbr_idx[i, j]
            x = points[t, 0]
            y = points[t, 1]
            z = points[t, 2]
            sx += x
            sy += y
            sz += z
            sxx += x * x
            sxy += x * y
            sxz += x * z
            syy += y * y
            syz += y * z
            szz += z * z
        sx /= c
        sy /= c
        sz /= c
        x, y, z = smallest_eigenvector_robust(sxx / c - sx * sx, sxy / c - sx * sy, sxz / c - sx * sz,
                                              syy / c - sy * sy, syz / c - sy * sz, szz / c - sz * sz)
        if x == 0.0 and y == 0.0 and z == 0.0:
            z = 1.0
        out[i, 0] = x
        out[i, 1] = y
        out[i, 2] = z
    return out


# -- FPFH ----------------------------------------------------------------------------------------------


@jit
def _bin(v, lo, width):
    """floor(11 (v - lo) / width) clamped to [0, 10]."""
    h = np.floor(BINS * (v - lo) / width)
    if not h >= 0.0:  # NaN too
        return 0
    if h >= BINS:
        return BINS - 1
    return int(h)


@jit
def pair_feature(p1x, p1y, p1z, n1x, n1y, n1z, p2x, p2y, p2z, n2x, n2y, n2z):
    """Darboux-frame angles (f1, f2, f3) of the oriented pair ((p1, n1), (p2, n2)); zeros when degenerate.

    The pair is taken from the end whose normal makes the smaller angle with the line between them
    (the larger ``|n . d|``; the first end on ties), which makes the feature independent of the order of the pair: with
    ``d = (p2 - p1) / |p2 - p1|``, ``f3 = n1 . d``, ``v = d x n1 / |d x n1|``, ``w = n1 x v``,
    ``f2 = v . n2``, ``f1 = atan2(w . n2, n1 . n2)``. Coincident points or a normal along ``d`` give zeros.
    """
    dx = p2x - p1x
    dy = p2y - p1y
    dz = p2z - p1z
    dist = np.sqrt(dx * dx + dy * dy + dz * dz)
    if dist == 0.0:
        return 0.0, 0.0, 0.0
    c1 = (n1x * dx + n1y * dy + n1z * dz) / dist
    c2 = (n2x * dx + n2y * dy + n2z * dz) / dist
    # Open3D's test is acos(|c1|) > acos(|c2|), which it evaluates as the exact |c1| < |c2| (measured: a glibc
    # acos rounds values 1 ulp apart to the same angle, and Open3D still swaps by the cosines)
    if abs(c1) < abs(c2):
        n1x, n2x = n2x, n1x
        n1y, n2y = n2y, n1y
        n1z, n2z = n2z, n1z
        dx = -dx
        dy = -dy
        dz = -dz
        f3 = -c2
    else:
        f3 = c1
    vx = dy * n1z - dz * n1y
    vy = dz * n1x - dx * n1z
    vz = dx * n1y - dy * n1x
    vn = np.sqrt(vx * vx + vy * vy + vz * vz)
    if vn == 0.0:
        return 0.0, 0.0, 0.0
    vx /= vn
    vy /= vn
    vz /= vn
    wx = n1y * vz - n1z * vy
    wy = n1z * vx - n1x * vz
    wz = n1x * vy - n1y * vx
    f2 = vx * n2x + vy * n2y + vz * n2z
    f1 = np.arctan2(wx * n2x + wy * n2y + wz * n2z, n1x * n2x + n1y * n2y + n1z * n2z)
    return f1, f2, f3


@pjit
def spfh(points, normals, nbr_idx, counts):
    """Simplified Point Feature Histograms, (N, 33): each third the histogram of one angle over the pairs
    (point, neighbour) of the point's neighbourhood (entry 0, the point itself, is skipped), each pair
    adding ``100 / (count - 1)``; zeros where the neighbourhood holds the point alone."""
    n = nbr_idx.shape[0]
    out = np.zeros((n, DIM))
    for i in prange(n):
        c = counts[i]
        if c <= 1:
            continue
        inc = 100.0 / (c - 1)
        px = points[i, 0]
        py = points[i, 1]
        pz = points[i, 2]
        nx = normals[i, 0]
        ny = normals[i, 1]
        nz = normals[i, 2]
        for j in range(1, c):
            t = nbr_idx[i, j]
            f1, f2, f3 = pair_feature(px, py, pz, nx, ny, nz, points[t, 0], points[t, 1], points[t, 2],
                                      normals[t, 0], normals[t, 1], normals[t, 2])
            out[i, _bin(f1, -np.pi, 2.0 * np.pi)] += inc
            out[i, BINS + _bin(f2, -1.0, 2.0)] += inc
            out[i, 2 * BINS + _bin(f3, -1.0, 2.0)] += inc
    return out


@pjit
def fpfh(spfh_features, nbr_idx, d2, counts):
    """FPFH from the SPFH, (N, 33): the point's own SPFH plus the mean of its neighbours' SPFH weighted by
    ``1 / squared distance`` (entry 0 and coincident neighbours skipped), each third of that mean scaled
    to sum to 100; zeros where the neighbourhood holds the point alone."""
    n = nbr_idx.shape[0]
    out = np.zeros((n, DIM))
    for i in prange(n):
        c = counts[i]
        if c <= 1:
            continue
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        for j in range(1, c):
            e = d2[i, j]
            if e == 0.0:
                continue
            t = nbr_idx[i, j]
            for b in range(DIM):
                v = spfh_features[t, b] / e
                out[i, b] += v
                if b < BINS:
                    s0 += v
                elif b < 2 * BINS:
                    s1 += v
                else:
                    s2 += v
        if s0 != 0.0:
            s0 = 100.0 / s0
        if s1 != 0.0:
            s1 = 100.0 / s1
        if s2 != 0.0:
            s2 = 100.0 / s2
        for b in range(DIM):
            scale = s0 if b < BINS else (s1 if b < 2 * BINS else s2)
            out[i, b] = out[i, b] * scale + spfh_features[i, b]
    return out
