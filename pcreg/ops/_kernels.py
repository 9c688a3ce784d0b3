"""Numba kernels of :mod:`pcreg.ops`.

Every kernel works on float64 coordinates and int64 indices (the public functions convert), so each
compiles to one specialisation that the on-disk cache keeps. Parallel kernels (``pjit``) split the work per
query or per fixed-size chunk of queries; each result depends only on its own query, so outputs do not
depend on the number of threads.

Building blocks:

- a voxel hash: open addressing with linear probing over integer keys ``(cloud, ix, iy, iz)``; voxel ids
  are handed out in first-occurrence order, which makes them independent of the table layout;
- a uniform grid of cells (cell size = radius) whose points are counting-sorted by cell id, for radius
  search: 27 cells per query, every support in them read (``radius_search``), or, when the radius holds
  many more supports than K, read ring by ring of cells (of edge radius or radius / 2) nearest first,
  skipping the cells beyond the K-th distance found so far (``radius_search_rings``);
- a kd-tree (median splits, leaves of a few points, per-node bounding boxes) for k-nearest neighbours,
  searched with the node boxes (``kdtree_knn``) or, for ICP's matching (``kdtree_track_nearest``), with the
  split gaps (nanoflann-style incremental cell distances) and a per-query certificate that skips the search
  when a point moved too little to change its nearest neighbour.

Neighbour lists are kept sorted by the pair ``(squared distance, index)``, a total order, so ties between
equal distances go to the smaller index and the result is unique (hence deterministic).
"""

from __future__ import annotations

import numpy as np

from .._numba import jit, pjit, prange

# Odd 64-bit mixing constants (golden ratio and friends), as signed int64; integer products wrap.
_M1 = -7046029254386353131
_M2 = -4417276706812531889
_M3 = 1609587929392839161
_M4 = 2870177450012600261
_M5 = -4658895280553007687

_QUERY_CHUNK = 64


def table_capacity(n: int) -> int:
    """Power of two >= 2 n (load factor <= 0.5), at least 16."""
    if n >= 2**30:
        raise ValueError(f"at most 2**30 points are supported per call, got {n}; split the input")
    return 1 << max(4, int(2 * max(n, 1) - 1).bit_length())


# Cell coordinates are stored as int32; grids are limited to fewer cells per axis than this (the public
# functions check it), and query cells far outside are clamped to +-_CLAMP so neighbours +-1 still fit.
_CLAMP = 2**30


@jit
def _hash_slot(b, x, y, z, mask):
    h = x * _M1 + y * _M2 + z * _M3 + b * _M4
    h ^= h >> 29
    h *= _M5
    h ^= h >> 32
    return h & mask


@jit
def _cell_of(v, origin, cell):
    """floor((v - origin) / cell) as int64, clamped far outside any grid (far queries find nothing)."""
    t = np.floor((v - origin) / cell)
    if t > _CLAMP:
        t = _CLAMP
    elif t < -_CLAMP:
        t = -_CLAMP
    return np.int64(t)


@jit
def _lookup(table, keys, mask, vlo, vhi, b, x, y, z):
    """Id of the voxel with cell (x, y, z) in cloud b (whose voxel ids are [vlo, vhi)), or -1."""
    h = _hash_slot(b, x, y, z, mask)
    while True:
        v = table[h]
        if v < 0:
            return -1
        if keys[v, 0] == x and keys[v, 1] == y and keys[v, 2] == z and v >= vlo and v < vhi:
            return v
        h = (h + 1) & mask


@jit
def voxelize(points, offsets, origins, cell, capacity):
    """Assign each point the id of its voxel, ids in first-occurrence order.

    Clouds are processed one after another, so the voxels of cloud b have the contiguous ids
    ``[voxel_offsets[b], voxel_offsets[b + 1])``; the cloud index enters the hash, and a key matches only
    within its cloud's id range.

    Args:
        points: (N, 3) float64, packed clouds.
        offsets: (B + 1,) int64, cloud b is ``points[offsets[b]:offsets[b + 1]]``.
        origins: (B, 3) float64 grid origin of each cloud.
        cell: voxel edge length.
        capacity: hash table size, a power of two >= 2 N.

    Returns:
        inverse (N,) int64 voxel id per point, number of voxels M, hash table (capacity,) int32,
        voxel cells (N, 3) int32 (rows < M used), voxel_offsets (B + 1,) int64.
    """
    n = points.shape[0]
    nb = offsets.shape[0] - 1
    mask = capacity - 1
    table = np.full(capacity, -1, np.int32)
    keys = np.empty((n, 3), np.int32)
    inverse = np.empty(n, np.int64)
    voxel_offsets = np.zeros(nb + 1, np.int64)
    m = 0
    for b in range(nb):
        m0 = m
        ox = origins[b, 0]
        oy = origins[b, 1]
        oz = origins[b, 2]
        for i in range(offsets[b], offsets[b + 1]):
            x = _cell_of(points[i, 0], ox, cell)
            y = _cell_of(points[i, 1], oy, cell)
            z = _cell_of(points[i, 2], oz, cell)
            h = _hash_slot(b, x, y, z, mask)
            while True:
                v = table[h]
                if v < 0:
                    table[h] = m
                    keys[m, 0] = x
                    keys[m, 1] = y
                    keys[m, 2] = z
                    inverse[i] = m
                    m += 1
                    break
                if keys[v, 0] == x and keys[v, 1] == y and keys[v, 2] == z and v >= m0:
                    inverse[i] = v
                    break
                h = (h + 1) & mask
        voxel_offsets[b + 1] = m
    return inverse, m, table, keys, voxel_offsets


@jit
def cloud_bounds(points, offsets):
    """Per-cloud (min, max) corners, (B, 3) each; zeros for empty clouds."""
    nb = offsets.shape[0] - 1
    lo = np.zeros((nb, 3))
    hi = np.zeros((nb, 3))
    for b in range(nb):
        s = offsets[b]
        e = offsets[b + 1]
        if e == s:
            continue
        for d in range(3):
            lo[b, d] = points[s, d]
            hi[b, d] = points[s, d]
        for i in range(s + 1, e):
            for d in range(3):
                v = points[i, d]
                if v < lo[b, d]:
                    lo[b, d] = v
                elif v > hi[b, d]:
                    hi[b, d] = v
    return lo, hi


@jit
def barycenters(points, inverse, m):
    """Float64 mean of the points of each voxel, (M, 3), accumulated in point order."""
    sums = np.zeros((m, 3))
    counts = np.zeros(m, np.int64)
    for i in range(points.shape[0]):
        v = inverse[i]
        sums[v, 0] += points[i, 0]
        sums[v, 1] += points[i, 1]
        sums[v, 2] += points[i, 2]
        counts[v] += 1
    for v in range(m):
        c = counts[v]
        sums[v, 0] /= c
        sums[v, 1] /= c
        sums[v, 2] /= c
    return sums


@jit
def _counting_sort(inverse, m):
    """Stable counting sort of items by voxel id: (start (M + 1,), order (N,)) int64."""
    n = inverse.shape[0]
    start = np.zeros(m + 1, np.int64)
    for i in range(n):
        start[inverse[i] + 1] += 1
    for v in range(m):
        start[v + 1] += start[v]
    fill = start[:m].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        v = inverse[i]
        order[fill[v]] = i
        fill[v] += 1
    return start, order


@jit
def build_grid(points, offsets, origins, cell, capacity):
    """Uniform grid over packed supports, points counting-sorted by cell (stable, so by index in a cell).

    Returns:
        table, keys, voxel_offsets (voxel hash, see :func:`voxelize`), start (M + 1,) int64 cell ranges into the sorted
        order, order (N,) int64 original index of each sorted point, sorted_points (N, 3) float64.
    """
    inverse, m, table, keys, voxel_offsets = voxelize(points, offsets, origins, cell, capacity)
    start, order = _counting_sort(inverse, m)
    n = points.shape[0]
    sorted_points = np.empty((n, 3))
    for p in range(n):
        i = order[p]
        sorted_points[p, 0] = points[i, 0]
        sorted_points[p, 1] = points[i, 1]
        sorted_points[p, 2] = points[i, 2]
    return table, keys, voxel_offsets, start, order, sorted_points


@jit
def group_queries(queries, offsets, origins, cell, capacity):
    """Group queries by grid cell (same cells as the supports' grid).

    Returns start (M + 1,), order (Nq,), cells (M, 4) int64 rows (cloud, ix, iy, iz) of each query cell.
    """
    inverse, m, _, keys, voxel_offsets = voxelize(queries, offsets, origins, cell, capacity)
    start, order = _counting_sort(inverse, m)
    cells = np.empty((m, 4), np.int64)
    for b in range(offsets.shape[0] - 1):
        for v in range(voxel_offsets[b], voxel_offsets[b + 1]):
            cells[v, 0] = b
            cells[v, 1] = keys[v, 0]
            cells[v, 2] = keys[v, 1]
            cells[v, 3] = keys[v, 2]
    return start, order, cells


@jit
def _cell_ranges(table, keys, voxel_offsets, start, b, cx, cy, cz, rs, re, rd):
    """Support ranges of the (up to 27) non-empty cells around cell (cx, cy, cz) of cloud b."""
    mask = table.shape[0] - 1
    vlo = voxel_offsets[b]
    vhi = voxel_offsets[b + 1]
    nr = 0
    for dx in range(-1, 2):
        for dy in range(-1, 2):
            for dz in range(-1, 2):
                v = _lookup(table, keys, mask, vlo, vhi, b, cx + dx, cy + dy, cz + dz)
                if v < 0:
                    continue
                rs[nr] = start[v]
                re[nr] = start[v + 1]
                rd[nr, 0] = dx
                rd[nr, 1] = dy
                rd[nr, 2] = dz
                nr += 1
    return nr


@jit
def _cell_gap2(rd, a, lx, hx, ly, hy, lz, hz):
    """Squared distance from a query to neighbouring cell ``a`` (by the faces of its own cell)."""
    g = 0.0
    if rd[a, 0] < 0:
        g += lx * lx
    elif rd[a, 0] > 0:
        g += hx * hx
    if rd[a, 1] < 0:
        g += ly * ly
    elif rd[a, 1] > 0:
        g += hy * hy
    if rd[a, 2] < 0:
        g += lz * lz
    elif rd[a, 2] > 0:
        g += hz * hz
    return g


@jit
def _gather(qx, qy, qz, nr, rs, re, rd, lx, hx, ly, hy, lz, hz, r2, prune2, sorted_points, order, bd, bi):
    """Collect (d2, index) of the supports within sqrt(r2) into bd/bi; returns the count.

    Stores at most len(bd) entries but always returns the true count (the caller grows the buffers).
    """
    cap = bd.shape[0]
    c = 0
    for a in range(nr):
        if _cell_gap2(rd, a, lx, hx, ly, hy, lz, hz) > prune2:
            continue
        for j in range(rs[a], re[a]):
            ex = sorted_points[j, 0] - qx
            ey = sorted_points[j, 1] - qy
            ez = sorted_points[j, 2] - qz
            d2 = ex * ex + ey * ey + ez * ez
            if c < cap:
                bd[c] = d2
                bi[c] = order[j]
                c += d2 <= r2
            elif d2 <= r2:
                c += 1
    return c


_RANK_SORT_MAX = 64


@jit
def _write_sorted(bd, bi, c, out_idx, out_d2, i):
    """Write the first K of c (d2, index) pairs, sorted by (d2, index), into row i."""
    k = out_idx.shape[1]
    if c <= _RANK_SORT_MAX:
        # rank sort: branch-free O(c^2) comparisons, fastest for KPConv-sized neighbourhoods
        for a in range(c):
            da = bd[a]
            ia = bi[a]
            r = 0
            for b in range(c):
                db = bd[b]
                r += (db < da) | ((db == da) & (bi[b] < ia))
            if r < k:
                out_idx[i, r] = ia
                out_d2[i, r] = da
        return
    # large neighbourhoods: sort by distance, then an insertion pass puts equal distances in index order
    # (the array is sorted but for runs of ties, so the pass is linear but for them)
    by_dist = np.argsort(bd[:c])
    sd = bd[:c][by_dist]
    si = bi[:c][by_dist]
    for a in range(1, c):
        d = sd[a]
        ia = si[a]
        p = a
        while p > 0 and sd[p - 1] == d and si[p - 1] > ia:
            si[p] = si[p - 1]
            p -= 1
        si[p] = ia
    for a in range(min(c, k)):
        out_idx[i, a] = si[a]
        out_d2[i, a] = sd[a]


@jit
def _write_by_index(bd, bi, c, out_idx, out_d2, i):
    """Write the c (d2, index) pairs with the K smallest indices, in increasing index order, into row i.

    The indices of one row are distinct (each support is gathered once), so the rank of a pair is the number
    of smaller indices: pytorch3d ``ball_query``'s "first K within the radius in support order".
    """
    k = out_idx.shape[1]
    if c <= _RANK_SORT_MAX:
        for a in range(c):
            ia = bi[a]
            r = 0
            for b in range(c):
                r += bi[b] < ia
            if r < k:
                out_idx[i, r] = ia
                out_d2[i, r] = bd[a]
        return
    by_index = np.argsort(bi[:c])
    for a in range(min(c, k)):
        out_idx[i, a] = bi[by_index[a]]
        out_d2[i, a] = bd[by_index[a]]


@jit
def _open_query_cell(qkeys, qc, cell, table, keys, voxel_offsets, start, rs, re, rd):
    """Look up the neighbour cells of query cell ``qc`` into rs/re/rd: (cloud b, count nr, cell corner ox, oy, oz).

    The corner is relative to the cloud's grid origin.
    """
    b = qkeys[qc, 0]
    cx = qkeys[qc, 1]
    cy = qkeys[qc, 2]
    cz = qkeys[qc, 3]
    nr = _cell_ranges(table, keys, voxel_offsets, start, b, cx, cy, cz, rs, re, rd)
    return b, nr, cx * cell, cy * cell, cz * cell


@jit
def _query_in_cell(queries, i, origins, b, ox, oy, oz, cell):
    """Query i and its distances to the low/high faces of its cell: (qx, qy, qz, lx, hx, ly, hy, lz, hz)."""
    qx = queries[i, 0]
    qy = queries[i, 1]
    qz = queries[i, 2]
    lx = (qx - origins[b, 0]) - ox
    ly = (qy - origins[b, 1]) - oy
    lz = (qz - origins[b, 2]) - oz
    return qx, qy, qz, lx, cell - lx, ly, cell - ly, lz, cell - lz


@pjit
def radius_search(
    queries, qstart, qorder, qkeys, origins, cell, r2,
    table, keys, voxel_offsets, start, order, sorted_points,
    out_idx, out_d2, by_index=False,
):
    """Fill ``out_idx``/``out_d2`` (pre-set to padding/inf) with supports within sqrt(r2) (``d2 <= r2``).

    Queries are processed cell by cell (``group_queries``): the 27 cells around a query cell are looked
    up once, and each query skips the cells farther than the radius from it. Rows are sorted by
    (squared distance, index), keeping the K nearest, or with ``by_index`` by index alone, keeping the K
    smallest indices; each row is computed independently of the others.
    """
    mq = qstart.shape[0] - 1
    prune2 = r2 * (1.0 + 1e-5)  # conservative against rounding of the cell faces
    for qc in prange(mq):
        bd = np.empty(256)
        bi = np.empty(256, np.int64)
        rs = np.empty(27, np.int64)
        re = np.empty(27, np.int64)
        rd = np.empty((27, 3), np.int64)
        b, nr, ox, oy, oz = _open_query_cell(qkeys, qc, cell, table, keys, voxel_offsets, start, rs, re, rd)
        if nr == 0:
            continue
        for t in range(qstart[qc], qstart[qc + 1]):
            i = qorder[t]
            qx, qy, qz, lx, hx, ly, hy, lz, hz = _query_in_cell(queries, i, origins, b, ox, oy, oz, cell)
            c = _gather(qx, qy, qz, nr, rs, re, rd, lx, hx, ly, hy, lz, hz, r2, prune2, sorted_points, order,
                        bd, bi)
            if c > bd.shape[0]:  # a crowded neighbourhood: grow the buffers and gather again
                bd = np.empty(2 * c)
                bi = np.empty(2 * c, np.int64)
                c = _gather(qx, qy, qz, nr, rs, re, rd, lx, hx, ly, hy, lz, hz, r2, prune2, sorted_points, order,
                            bd, bi)
            if by_index:
                _write_by_index(bd, bi, c, out_idx, out_d2, i)
            else:
                _write_sorted(bd, bi, c, out_idx, out_d2, i)


@pjit
def radius_count(queries, qstart, qorder, qkeys, origins, cell, r2, table, keys, voxel_offsets, start, sorted_points):
    """Number of supports within sqrt(r2) of each query, (Nq,) int64 (same traversal as radius_search)."""
    mq = qstart.shape[0] - 1
    prune2 = r2 * (1.0 + 1e-5)
    counts = np.zeros(queries.shape[0], np.int64)
    # _gather with empty buffers stores nothing (never writes them) and only counts
    bd = np.empty(0)
    bi = np.empty(0, np.int64)
    order = np.empty(0, np.int64)
    for qc in prange(mq):
        rs = np.empty(27, np.int64)
        re = np.empty(27, np.int64)
        rd = np.empty((27, 3), np.int64)
        b, nr, ox, oy, oz = _open_query_cell(qkeys, qc, cell, table, keys, voxel_offsets, start, rs, re, rd)
        if nr == 0:
            continue
        for t in range(qstart[qc], qstart[qc + 1]):
            i = qorder[t]
            qx, qy, qz, lx, hx, ly, hy, lz, hz = _query_in_cell(queries, i, origins, b, ox, oy, oz, cell)
            counts[i] = _gather(qx, qy, qz, nr, rs, re, rd, lx, hx, ly, hy, lz, hz, r2, prune2, sorted_points, order,
                                bd, bi)
    return counts


@jit
def _insert(row_idx, row_d2, d2, idx):
    """Insert (d2, idx) into a row sorted by (d2, idx), dropping the last entry; no-op if not smaller."""
    k = row_idx.shape[0]
    last = k - 1
    if d2 > row_d2[last] or (d2 == row_d2[last] and idx >= row_idx[last]):
        return
    p = last
    while p > 0 and (d2 < row_d2[p - 1] or (d2 == row_d2[p - 1] and idx < row_idx[p - 1])):
        row_d2[p] = row_d2[p - 1]
        row_idx[p] = row_idx[p - 1]
        p -= 1
    row_d2[p] = d2
    row_idx[p] = idx

# ---------------------------------------------------------------- radius search on a fine grid, ring by ring

# Slack of the ring and cell lower bounds, in cells: covers the rounding of the cell coordinates (about 1e-7
# cells at the largest allowed grids), so a neighbour is never skipped because of it.
_RING_SLACK = 2e-6


@jit
def _lookup_ring(table, keys, voxel_offsets, start, b, cx, cy, cz, ring_off, lo, hi, rs, re, rd, nr):
    """Append the non-empty cells at offsets ``ring_off[lo:hi]`` around (cx, cy, cz) to rs/re/rd; new count."""
    mask = table.shape[0] - 1
    vlo = voxel_offsets[b]
    vhi = voxel_offsets[b + 1]
    for a in range(lo, hi):
        dx = ring_off[a, 0]
        dy = ring_off[a, 1]
        dz = ring_off[a, 2]
        v = _lookup(table, keys, mask, vlo, vhi, b, cx + dx, cy + dy, cz + dz)
        if v < 0:
            continue
        rs[nr] = start[v]
        re[nr] = start[v + 1]
        rd[nr, 0] = dx
        rd[nr, 1] = dy
        rd[nr, 2] = dz
        nr += 1
    return nr


@jit
def _axis_gap(d, lo, hi, cell, slack):
    """Lower bound of the distance along one axis from a query to the cell at offset d (slack subtracted)."""
    if d < 0:
        g = (-d - 1) * cell + lo - slack
    elif d > 0:
        g = (d - 1) * cell + hi - slack
    else:
        return 0.0
    return g if g > 0.0 else 0.0


@jit
def _count_within(bd, c, t):
    n = 0
    for a in range(c):
        n += bd[a] <= t
    return n


@jit
def _shrink(bd, bi, c, k, hi, target):
    """Drop pairs of bd/bi[:c] (all with d2 <= hi, c > k) beyond a bound that keeps at least k: (new c, bound).

    The bound t <= hi is searched (at most 8 counting passes, no comparison of pairs) so that between k and
    ``target`` pairs have ``d2 <= t``, by interpolating the count linearly in d2 (exact for a uniform
    surface density) between a bound known too small and one known large enough, then the pairs with
    ``d2 <= t`` are kept in place, in order. The k nearest pairs are among those kept; ``t`` is an upper
    bound of the k-th distance. Crowded ties (many equal distances) may keep more than ``target``.
    """
    goal = (k + target) // 2
    lo = 0.0
    nlo = 0
    nhi = c
    for _ in range(8):
        if nhi <= target:
            break
        # linear interpolation of the count towards the goal, kept inside the bracket
        f = (goal - nlo) / (nhi - nlo)
        if f < 0.02:
            f = 0.02
        elif f > 0.98:
            f = 0.98
        t = lo + (hi - lo) * f
        n = _count_within(bd, c, t)
        if n >= k:
            hi = t
            nhi = n
        else:
            lo = t
            nlo = n
    if nhi < c:
        m = 0
        for a in range(c):
            d = bd[a]
            bd[m] = d
            bi[m] = bi[a]
            m += d <= hi
        c = m
    return c, hi


@jit
def _max_within(bd, c):
    w = bd[0]
    for a in range(1, c):
        if bd[a] > w:
            w = bd[a]
    return w


@pjit
def radius_search_rings(
    queries, qstart, qorder, qkeys, origins, cell, r2, ring_off, ring_end,
    table, keys, voxel_offsets, start, order, sorted_points, out_idx, out_d2,
):
    """``radius_search`` (nearest order) on a grid finer than the radius, visiting cells ring by ring.

    The grid cell is ``radius / s`` (a hair larger), so the radius is covered by the rings 0..s of cells
    around a query's cell (Chebyshev distance in cells; ``ring_off[ring_end[m - 1]:ring_end[m]]`` are the
    offsets of ring m, pre-filtered to the cells that can reach the radius). Each query collects the
    supports within its current bound ``worst`` (``r2`` until K are found) and, after each ring, drops
    those beyond a bound that keeps a little more than K (``_shrink``), ``worst`` becoming that bound
    (an upper bound of the K-th distance); the rows are rank-sorted by (squared distance, index) at the
    end (``_write_sorted``). It skips
    the cells farther than ``worst`` and stops before ring m once the ring's lower bound ``(m - 1) cell``
    exceeds it: with many more supports in the radius than K, only the cells near the query are read.
    Bounds are lowered by a slack against the rounding of the cell coordinates and compared strictly, so
    every support that could enter the row (ties included, which go to the smaller index) is read and the
    answer is that of ``radius_search``. ``out_idx``/``out_d2`` are pre-set to padding/inf. The cells of a
    ring are looked up once per query cell, when the first of its queries reaches that ring.
    """
    mq = qstart.shape[0] - 1
    k = out_idx.shape[1]
    nring = ring_end.shape[0]
    ncell = ring_off.shape[0]
    slack = _RING_SLACK * cell
    for qc in prange(mq):
        rs = np.empty(ncell, np.int64)
        re = np.empty(ncell, np.int64)
        rd = np.empty((ncell, 3), np.int64)
        cend = np.zeros(nring, np.int64)
        bd = np.empty(max(256, 2 * k))
        bi = np.empty(max(256, 2 * k), np.int64)
        b = qkeys[qc, 0]
        cx = qkeys[qc, 1]
        cy = qkeys[qc, 2]
        cz = qkeys[qc, 3]
        ox = cx * cell
        oy = cy * cell
        oz = cz * cell
        looked = 0  # rings looked up so far
        nr = 0
        for t in range(qstart[qc], qstart[qc + 1]):
            i = qorder[t]
            qx, qy, qz, lx, hx, ly, hy, lz, hz = _query_in_cell(queries, i, origins, b, ox, oy, oz, cell)
            worst = r2
            c = 0
            for m in range(nring):
                if m >= 2:
                    lb = (m - 1) * cell - slack
                    if lb * lb > worst:
                        break
                if m >= looked:
                    nr = _lookup_ring(table, keys, voxel_offsets, start, b, cx, cy, cz, ring_off,
                                      ring_end[m - 1] if m > 0 else 0, ring_end[m], rs, re, rd, nr)
                    cend[m] = nr
                    looked = m + 1
                for a in range(cend[m - 1] if m > 0 else 0, cend[m]):
                    gx = _axis_gap(rd[a, 0], lx, hx, cell, slack)
                    gy = _axis_gap(rd[a, 1], ly, hy, cell, slack)
                    gz = _axis_gap(rd[a, 2], lz, hz, cell, slack)
                    if gx * gx + gy * gy + gz * gz > worst:
                        continue
                    j0 = rs[a]
                    j1 = re[a]
                    if c + (j1 - j0) > bd.shape[0]:  # full: drop the farthest, else grow the buffers
                        if c > k:
                            c, worst = _shrink(bd, bi, c, k, worst, k + (k >> 3) + 1)
                        if c + (j1 - j0) > bd.shape[0]:
                            size = 2 * (c + (j1 - j0))
                            nbd = np.empty(size)
                            nbi = np.empty(size, np.int64)
                            nbd[:c] = bd[:c]
                            nbi[:c] = bi[:c]
                            bd = nbd
                            bi = nbi
                    for j in range(j0, j1):
                        ex = sorted_points[j, 0] - qx
                        ey = sorted_points[j, 1] - qy
                        ez = sorted_points[j, 2] - qz
                        d2 = ex * ex + ey * ey + ez * ez
                        bd[c] = d2
                        bi[c] = order[j]
                        c += d2 <= worst
                if c > k + (k >> 3) + 1:
                    c, worst = _shrink(bd, bi, c, k, worst, k + (k >> 3) + 1)
                elif c >= k:
                    worst = _max_within(bd, c)
            if c > k + (k >> 4) + 1:  # fewer pairs to sort
                c, worst = _shrink(bd, bi, c, k, worst, k + (k >> 4) + 1)
            _write_sorted(bd, bi, c, out_idx, out_d2, i)


@jit
def _swap_rows(perm, pts, i, j):
    t = perm[i]
    perm[i] = perm[j]
    perm[j] = t
    for d in range(3):
        v = pts[i, d]
        pts[i, d] = pts[j, d]
        pts[j, d] = v


@jit
def _nth_element(perm, pts, lo, hi, nth, dim):
    """Reorder rows lo..hi of ``pts`` (and ``perm`` alike) so row nth holds the nth smallest ``pts[:, dim]``
    (Hoare quickselect, median-of-three pivot)."""
    while hi > lo:
        a = pts[lo, dim]
        b = pts[(lo + hi) // 2, dim]
        c = pts[hi, dim]
        if a > b:
            a, b = b, a
        if b > c:
            b = c
        pivot = a if a > b else b
        i = lo
        j = hi
        while i <= j:
            while pts[i, dim] < pivot:
                i += 1
            while pts[j, dim] > pivot:
                j -= 1
            if i <= j:
                _swap_rows(perm, pts, i, j)
                i += 1
                j -= 1
        if nth <= j:
            hi = j
        elif nth >= i:
            lo = i
        else:
            return


@jit
def kdtree_build(points, offsets, leaf_size):
    """One kd-tree per packed cloud (median split on the widest axis; per-node bounding boxes).

    The points are reordered in place in a copy (rows move with ``perm``), so every pass reads memory in order.

    Returns:
        perm (N,) int64 original index of each tree-ordered point, tree_points (N, 3) float64,
        node_range (M, 2) int64, node_child (M, 2) int64 (-1 for leaves; right = left + 1), node_box (M, 6)
        float64 (min xyz, max xyz), roots (B,) int64 (-1 for an empty cloud), depth (max depth, int).
    """
    n = points.shape[0]
    nb = offsets.shape[0] - 1
    cap = 4 * (n // leaf_size) + 2 * nb + 4
    perm = np.arange(n).astype(np.int64)
    pts = points.copy()
    node_range = np.empty((cap, 2), np.int64)
    node_child = np.full((cap, 2), -1, np.int64)
    node_box = np.empty((cap, 6))
    roots = np.full(nb, -1, np.int64)
    stack = np.empty(cap, np.int64)
    depth_of = np.zeros(cap, np.int64)
    nn = 0
    max_depth = 0
    for b in range(nb):
        if offsets[b + 1] == offsets[b]:
            continue
        roots[b] = nn
        node_range[nn, 0] = offsets[b]
        node_range[nn, 1] = offsets[b + 1]
        stack[0] = nn
        nn += 1
        top = 1
        while top > 0:
            top -= 1
            nd = stack[top]
            s = node_range[nd, 0]
            e = node_range[nd, 1]
            if depth_of[nd] > max_depth:
                max_depth = depth_of[nd]
            lx = hx = pts[s, 0]
            ly = hy = pts[s, 1]
            lz = hz = pts[s, 2]
            for j in range(s + 1, e):
                v = pts[j, 0]
                if v < lx:
                    lx = v
                elif v > hx:
                    hx = v
                v = pts[j, 1]
                if v < ly:
                    ly = v
                elif v > hy:
                    hy = v
                v = pts[j, 2]
                if v < lz:
                    lz = v
                elif v > hz:
                    hz = v
            node_box[nd, 0] = lx
            node_box[nd, 1] = ly
            node_box[nd, 2] = lz
            node_box[nd, 3] = hx
            node_box[nd, 4] = hy
            node_box[nd, 5] = hz
            if e - s <= leaf_size:
                continue
            dim = 0
            ext = hx - lx
            if hy - ly > ext:
                ext = hy - ly
                dim = 1
            if hz - lz > ext:
                ext = hz - lz
                dim = 2
            if ext <= 0.0:
                continue  # all points coincide: keep them in one leaf
            mid = (s + e) // 2
            _nth_element(perm, pts, s, e - 1, mid, dim)
            left = nn
            right = nn + 1
            nn += 2
            node_child[nd, 0] = left
            node_child[nd, 1] = right
            node_range[left, 0] = s
            node_range[left, 1] = mid
            node_range[right, 0] = mid
            node_range[right, 1] = e
            depth_of[left] = depth_of[nd] + 1
            depth_of[right] = depth_of[nd] + 1
            stack[top] = right
            stack[top + 1] = left
            top += 2
    return perm, pts, node_range[:nn].copy(), node_child[:nn].copy(), node_box[:nn].copy(), roots, max_depth


@jit
def _box_dist2(box, nd, qx, qy, qz):
    s = 0.0
    t = box[nd, 0] - qx
    if t > 0.0:
        s += t * t
    else:
        t = qx - box[nd, 3]
        if t > 0.0:
            s += t * t
    t = box[nd, 1] - qy
    if t > 0.0:
        s += t * t
    else:
        t = qy - box[nd, 4]
        if t > 0.0:
            s += t * t
    t = box[nd, 2] - qz
    if t > 0.0:
        s += t * t
    else:
        t = qz - box[nd, 5]
        if t > 0.0:
            s += t * t
    return s


@pjit
def kdtree_knn(queries, qcloud, roots, perm, tree_points, node_range, node_child, node_box, depth, out_idx, out_d2):
    """Fill ``out_idx``/``out_d2`` (pre-set to padding/inf) with the k nearest supports of each query.

    Depth-first search, nearer child first, pruning nodes whose box is farther than the current k-th
    neighbour (boxes at exactly that distance are still visited so ties go to the smaller index).
    """
    nq = queries.shape[0]
    k = out_idx.shape[1]
    nchunks = (nq + _QUERY_CHUNK - 1) // _QUERY_CHUNK
    for c in prange(nchunks):
        stack = np.empty(2 * depth + 8, np.int64)
        stack_d = np.empty(2 * depth + 8)
        row_idx = np.empty(k, np.int64)
        row_d2 = np.empty(k)
        for i in range(c * _QUERY_CHUNK, min(nq, (c + 1) * _QUERY_CHUNK)):
            root = roots[qcloud[i]]
            if root < 0:
                continue
            qx = queries[i, 0]
            qy = queries[i, 1]
            qz = queries[i, 2]
            for a in range(k):
                row_idx[a] = out_idx[i, a]
                row_d2[a] = out_d2[i, a]
            stack[0] = root
            stack_d[0] = 0.0
            top = 1
            while top > 0:
                top -= 1
                nd = stack[top]
                worst = row_d2[k - 1]
                if stack_d[top] > worst:
                    continue
                left = node_child[nd, 0]
                if left < 0:
                    for j in range(node_range[nd, 0], node_range[nd, 1]):
                        ex = tree_points[j, 0] - qx
                        ey = tree_points[j, 1] - qy
                        ez = tree_points[j, 2] - qz
                        d2 = ex * ex + ey * ey + ez * ez
                        if d2 <= worst:
                            _insert(row_idx, row_d2, d2, perm[j])
                            worst = row_d2[k - 1]
                    continue
                right = node_child[nd, 1]
                dl = _box_dist2(node_box, left, qx, qy, qz)
                dr = _box_dist2(node_box, right, qx, qy, qz)
                if dl <= dr:
                    if dr <= worst:
                        stack[top] = right
                        stack_d[top] = dr
                        top += 1
                    stack[top] = left
                    stack_d[top] = dl
                    top += 1
                else:
                    if dl <= worst:
                        stack[top] = left
                        stack_d[top] = dl
                        top += 1
                    stack[top] = right
                    stack_d[top] = dr
                    top += 1
            for a in range(k):
                out_idx[i, a] = row_idx[a]
                out_d2[i, a] = row_d2[a]


@jit
def _normalize3(x, y, z):
    s = np.sqrt(x * x + y * y + z * z)
    return x / s, y / s, z / s


@jit
def _null_vector(m00, m01, m02, m11, m12, m22):
    """Unit vector spanning the null space of a rank-2 symmetric matrix (largest row cross product).

    Returns (x, y, z, ok); ok is False when the matrix has rank < 2 (all cross products vanish).
    """
    # rows r0 = (m00, m01, m02), r1 = (m01, m11, m12), r2 = (m02, m12, m22)
    ax = m01 * m12 - m02 * m11
    ay = m02 * m01 - m00 * m12
    az = m00 * m11 - m01 * m01
    bx = m01 * m22 - m02 * m12
    by = m02 * m02 - m00 * m22
    bz = m00 * m12 - m01 * m02
    cx = m11 * m22 - m12 * m12
    cy = m12 * m02 - m01 * m22
    cz = m01 * m12 - m11 * m02
    na = ax * ax + ay * ay + az * az
    nb = bx * bx + by * by + bz * bz
    nc = cx * cx + cy * cy + cz * cz
    best = na
    x, y, z = ax, ay, az
    if nb > best:
        best = nb
        x, y, z = bx, by, bz
    if nc > best:
        best = nc
        x, y, z = cx, cy, cz
    if not best > 1e-24:
        return 0.0, 0.0, 1.0, False
    x, y, z = _normalize3(x, y, z)
    return x, y, z, True


@jit
def smallest_eigenvector(a00, a01, a02, a11, a12, a22):
    """Unit eigenvector of the smallest eigenvalue of a symmetric 3x3 matrix (closed form).

    Eigenvalues from the trigonometric solution of the characteristic cubic on the matrix scaled to unit
    max entry; the eigenvector is the largest cross product of two rows of ``A - lambda_min I``. When the
    smallest eigenvalue is double (a line), any unit vector orthogonal to the largest eigenvector is
    returned (the one orthogonal to the coordinate axis least aligned with it); a zero or isotropic
    matrix gives (0, 0, 1).
    """
    s = max(abs(a00), abs(a01), abs(a02), abs(a11), abs(a12), abs(a22))
    if not s > 0.0:
        return 0.0, 0.0, 1.0
    a00 /= s
    a01 /= s
    a02 /= s
    a11 /= s
    a12 /= s
    a22 /= s
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    b00 = a00 - q
    b11 = a11 - q
    b22 = a22 - q
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    if not p > 1e-12:
        return 0.0, 0.0, 1.0
    # r = det((A - qI) / p) / 2, clamped to [-1, 1]
    c00 = b00 / p
    c11 = b11 / p
    c22 = b22 / p
    c01 = a01 / p
    c02 = a02 / p
    c12 = a12 / p
    det = c00 * (c11 * c22 - c12 * c12) - c01 * (c01 * c22 - c12 * c02) + c02 * (c01 * c12 - c11 * c02)
    r = det / 2.0
    if r > 1.0:
        r = 1.0
    elif r < -1.0:
        r = -1.0
    phi = np.arccos(r) / 3.0
    lam_max = q + 2.0 * p * np.cos(phi)
    lam_min = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    x, y, z, ok = _null_vector(a00 - lam_min, a01, a02, a11 - lam_min, a12, a22 - lam_min)
    if ok:
        return x, y, z
    # double smallest eigenvalue: orthogonal complement of the largest eigenvector
    vx, vy, vz, ok = _null_vector(a00 - lam_max, a01, a02, a11 - lam_max, a12, a22 - lam_max)
    if not ok:
        return 0.0, 0.0, 1.0
    ax, ay, az = abs(vx), abs(vy), abs(vz)
    if ax <= ay and ax <= az:
        ex, ey, ez = 1.0, 0.0, 0.0
    elif ay <= az:
        ex, ey, ez = 0.0, 1.0, 0.0
    else:
        ex, ey, ez = 0.0, 0.0, 1.0
    x = vy * ez - vz * ey
    y = vz * ex - vx * ez
    z = vx * ey - vy * ex
    return _normalize3(x, y, z)


@pjit
def pca_normals(points, nbr_idx, shadow):
    """Smallest-eigenvector normal of the covariance of each point's valid neighbours, (N, 3) float64.

    Neighbour indices equal to ``shadow`` are padding and skipped. The covariance is centred on the
    neighbourhood mean (two passes, float64).
    """
    n = nbr_idx.shape[0]
    k = nbr_idx.shape[1]
    out = np.empty((n, 3))
    for i in prange(n):
        mx = 0.0
        my = 0.0
        mz = 0.0
        c = 0
        for j in range(k):
            t = nbr_idx[i, j]
            if t == shadow:
                continue
            mx += points[t, 0]
            my += points[t, 1]
            mz += points[t, 2]
            c += 1
        if c == 0:
            out[i, 0] = 0.0
            out[i, 1] = 0.0
            out[i, 2] = 1.0
            continue
        mx /= c
        my /= c
        mz /= c
        sxx = 0.0
        sxy = 0.0
        sxz = 0.0
        syy = 0.0
        syz = 0.0
        szz = 0.0
        for j in range(k):
            t = nbr_idx[i, j]
            if t == shadow:
                continue
            dx = points[t, 0] - mx
            dy = points[t, 1] - my
            dz = points[t, 2] - mz
            sxx += dx * dx
            sxy += dx * dy
            sxz += dx * dz
            syy += dy * dy
            syz += dy * dz
            szz += dz * dz
        x, y, z = smallest_eigenvector(sxx, sxy, sxz, syy, syz, szz)
        out[i, 0] = x
        out[i, 1] = y
        out[i, 2] = z
    return out


@jit
def kdtree_splits(node_child, node_box):
    """Per inner node: split axis (-1 for leaves) and the gap ``(max of left child, min of right child)``
    along it, from the boxes (the axis of largest extent, first on ties, as :func:`kdtree_build` chose)."""
    m = node_child.shape[0]
    dim = np.full(m, -1, np.int64)
    cut = np.zeros((m, 2))
    for nd in range(m):
        left = node_child[nd, 0]
        if left < 0:
            continue
        d = 0
        ext = node_box[nd, 3] - node_box[nd, 0]
        for a in range(1, 3):
            w = node_box[nd, 3 + a] - node_box[nd, a]
            if w > ext:
                ext = w
                d = a
        dim[nd] = d
        cut[nd, 0] = node_box[left, 3 + d]
        cut[nd, 1] = node_box[node_child[nd, 1], d]
    return dim, cut


@jit
def _gap2(v, lo, hi):
    if v < lo:
        t = lo - v
        return t * t
    if v > hi:
        t = v - hi
        return t * t
    return 0.0


@jit
def _nearest_pair(qx, qy, qz, root, perm, tree_points, node_range, node_child, node_dim, node_cut, node_box,
                  stack, stack_e, i1, b1, i2, b2):
    """The two nearest tree points by (d2, index), improving the pair (i1, b1) <= (i2, b2) given.

    The given pair holds real points with their exact squared distances, or the padding index with the squared
    search bound; it only tightens the pruning (points already in it are skipped), so the answer is that of a
    plain search within the bound. Descends to the nearer side of each split first. The far side's lower
    bound raises one axis term of the cell gap (e0, e1, e2) to the squared distance to the split gap, summed in
    the order of the point distances, so a bound never exceeds the computed distance of a point it covers:
    nodes at exactly the second distance are visited and ties go to the smaller index.
    """
    e0 = _gap2(qx, node_box[root, 0], node_box[root, 3])
    e1 = _gap2(qy, node_box[root, 1], node_box[root, 4])
    e2 = _gap2(qz, node_box[root, 2], node_box[root, 5])
    stack[0] = root
    stack_e[0, 0] = e0
    stack_e[0, 1] = e1
    stack_e[0, 2] = e2
    stack_e[0, 3] = e0 + e1 + e2
    top = 1
    while top > 0:
        top -= 1
        if stack_e[top, 3] > b2:
            continue
        nd = stack[top]
        e0 = stack_e[top, 0]
        e1 = stack_e[top, 1]
        e2 = stack_e[top, 2]
        while True:
            left = node_child[nd, 0]
            if left < 0:
                for j in range(node_range[nd, 0], node_range[nd, 1]):
                    ex = tree_points[j, 0] - qx
                    ey = tree_points[j, 1] - qy
                    ez = tree_points[j, 2] - qz
                    d2 = ex * ex + ey * ey + ez * ez
                    if d2 > b2:
                        continue
                    g = perm[j]
                    if g == i1 or g == i2:
                        continue
                    if d2 < b1 or (d2 == b1 and g < i1):
                        i2 = i1
                        b2 = b1
                        i1 = g
                        b1 = d2
                    elif d2 < b2 or g < i2:
                        i2 = g
                        b2 = d2
                break
            d = node_dim[nd]
            v = qx if d == 0 else (qy if d == 1 else qz)
            lo = node_cut[nd, 0]
            hi = node_cut[nd, 1]
            if v - lo < hi - v:  # nearer the left side
                near = left
                far = node_child[nd, 1]
                t = hi - v
            else:
                near = node_child[nd, 1]
                far = left
                t = v - lo
            f0 = e0
            f1 = e1
            f2 = e2
            if t > 0.0:
                c = t * t
                if d == 0:
                    f0 = max(c, e0)
                elif d == 1:
                    f1 = max(c, e1)
                else:
                    f2 = max(c, e2)
            fs = f0 + f1 + f2
            if fs <= b2:
                stack[top] = far
                stack_e[top, 0] = f0
                stack_e[top, 1] = f1
                stack_e[top, 2] = f2
                stack_e[top, 3] = fs
                top += 1
            nd = near
    return i1, b1, i2, b2


# Relative slack of the ICP match certificate below: far above float64 rounding of the distances involved.
_CERT_SLACK = 1e-9


@jit
def _dist2_to(supports, h, qx, qy, qz):
    ex = supports[h, 0] - qx
    ey = supports[h, 1] - qy
    ez = supports[h, 2] - qz
    return ex * ex + ey * ey + ez * ez


@pjit
def kdtree_track_nearest(points, rot, trans, supports, root, perm, tree_points, node_range, node_child, node_dim,
                         node_cut, node_box, depth, bound2, reach2, moved, out_idx, out_dist, anchor, cand, gap):
    """Nearest support of every point moved by ``x -> rot x + trans``, within ``sqrt(bound2)`` (inclusive).

    Writes the moved points to ``moved``, and to ``out_idx``/``out_dist`` the nearest support by (distance,
    index) and its Euclidean distance, or the shadow index Ns and inf when none lies within the bound. One
    cloud (``root``, -1 when empty).

    Made for iterative matching (ICP), where points move a little between calls. A search at position ``a``
    finds the two nearest supports within ``sqrt(reach2)`` (>= the bound) and records ``a`` (``anchor``), them
    (``cand`` (N, 2), padded with Ns) and the distance ``G`` of the second, or the reach when there is none
    (``gap``): no support outside ``cand`` is closer to ``a`` than ``G``. At the next call at ``q``, no
    non-candidate is closer than ``L = G - |q - a|`` (triangle inequality). So if the nearer candidate is
    closer than ``L``, it is the answer; if ``L`` exceeds the bound and no candidate is within it, the answer
    is the shadow; both without a search (with a relative slack against rounding). Otherwise ``q`` is searched,
    the candidates' new distances bounding the search from the start, and becomes the new anchor. The answer
    is always that of a full search; only the time changes. Start with ``gap`` filled with -1 (no record).
    """
    n = points.shape[0]
    shadow = supports.shape[0]
    bound = np.sqrt(bound2)
    nchunks = (n + _QUERY_CHUNK - 1) // _QUERY_CHUNK
    for c in prange(nchunks):
        stack = np.empty(2 * depth + 8, np.int64)
        stack_e = np.empty((2 * depth + 8, 4))
        for i in range(c * _QUERY_CHUNK, min(n, (c + 1) * _QUERY_CHUNK)):
            px = points[i, 0]
            py = points[i, 1]
            pz = points[i, 2]
            qx = rot[0, 0] * px + rot[0, 1] * py + rot[0, 2] * pz + trans[0]
            qy = rot[1, 0] * px + rot[1, 1] * py + rot[1, 2] * pz + trans[1]
            qz = rot[2, 0] * px + rot[2, 1] * py + rot[2, 2] * pz + trans[2]
            moved[i, 0] = qx
            moved[i, 1] = qy
            moved[i, 2] = qz
            i1 = shadow
            i2 = shadow
            b1 = reach2
            b2 = reach2
            g = gap[i]
            if g > 0.0:
                # the candidates at their new distances, in (d2, index) order
                h = cand[i, 0]
                if h < shadow:
                    d2 = _dist2_to(supports, h, qx, qy, qz)
                    if d2 <= reach2:
                        i1 = h
                        b1 = d2
                h = cand[i, 1]
                if h < shadow:
                    d2 = _dist2_to(supports, h, qx, qy, qz)
                    if d2 < b1 or (d2 == b1 and h < i1):
                        i2 = i1
                        b2 = b1
                        i1 = h
                        b1 = d2
                    elif d2 <= reach2:
                        i2 = h
                        b2 = d2
                ax = anchor[i, 0] - qx
                ay = anchor[i, 1] - qy
                az = anchor[i, 2] - qz
                lower = (g * (1.0 - _CERT_SLACK) - np.sqrt(ax * ax + ay * ay + az * az)) * (1.0 - _CERT_SLACK)
                best = np.sqrt(b1)
                if i1 < shadow and best * (1.0 + _CERT_SLACK) < lower:
                    if b1 <= bound2:
                        out_idx[i] = i1
                        out_dist[i] = best
                    else:
                        out_idx[i] = shadow
                        out_dist[i] = np.inf
                    continue
                if lower > bound * (1.0 + _CERT_SLACK) and b1 > bound2:
                    out_idx[i] = shadow
                    out_dist[i] = np.inf
                    continue
            if root >= 0:
                i1, b1, i2, b2 = _nearest_pair(qx, qy, qz, root, perm, tree_points, node_range, node_child, node_dim,
                                               node_cut, node_box, stack, stack_e, i1, b1, i2, b2)
            if b1 <= bound2:
                out_idx[i] = i1
                out_dist[i] = np.sqrt(b1)
            else:
                out_idx[i] = shadow
                out_dist[i] = np.inf
            anchor[i, 0] = qx
            anchor[i, 1] = qy
            anchor[i, 2] = qz
            cand[i, 0] = i1
            cand[i, 1] = i2
            # no support outside cand is closer than the second (or than the reach, when there is none)
            gap[i] = np.sqrt(b2)


@pjit
def kdtree_radius_count(queries, qcloud, roots, tree_points, node_range, node_child, node_box, depth, r2, out):
    """(Nq,) number of tree points of the query's cloud within ``sqrt(r2)`` (inclusive) of each query."""
    nq = queries.shape[0]
    nchunks = (nq + _QUERY_CHUNK - 1) // _QUERY_CHUNK
    for c in prange(nchunks):
        stack = np.empty(2 * depth + 8, np.int64)
        for i in range(c * _QUERY_CHUNK, min(nq, (c + 1) * _QUERY_CHUNK)):
            root = roots[qcloud[i]]
            count = 0
            if root >= 0:
                qx = queries[i, 0]
                qy = queries[i, 1]
                qz = queries[i, 2]
                stack[0] = root
                top = 1
                while top > 0:
                    top -= 1
                    nd = stack[top]
                    if _box_dist2(node_box, nd, qx, qy, qz) > r2:
                        continue
                    left = node_child[nd, 0]
                    if left < 0:
                        for j in range(node_range[nd, 0], node_range[nd, 1]):
                            ex = tree_points[j, 0] - qx
                            ey = tree_points[j, 1] - qy
                            ez = tree_points[j, 2] - qz
                            if ex * ex + ey * ey + ez * ez <= r2:
                                count += 1
                        continue
                    stack[top] = node_child[nd, 1]
                    stack[top + 1] = left
                    top += 2
            out[i] = count
