"""Numba kernels of the serializers: Morton, Hilbert (as a finite-state machine), axis orders, quantize, sort.

All kernels take contiguous int64 / float64 numpy arrays that the public functions in :mod:`.core` have
validated, and write into preallocated outputs. The elementwise kernels use ``prange`` over points; each
point's result depends on that point alone, so the output is the same for any number of threads.

Hilbert codes follow Skilling's AxesToTranspose (as in numpy-hilbert-curve and Pointcept), which scans bit
levels from the most significant down and at each level only inverts or swaps the *lower* bits of the axes.
The accumulated effect of the levels above is therefore a signed permutation of the three axes, and the
final Gray decode of the interleaved bit string needs one running parity bit. Encoding is a finite-state
machine whose state is (signed permutation, parity): 48 states are reachable. :func:`hilbert_tables`
builds the one-level transition table in plain Python, then composes it into a three-level table that maps
a 9-bit Morton chunk to a 9-bit Hilbert chunk, so a depth-16 code takes 6 table look-ups per point.
"""

from __future__ import annotations

import functools

import numpy as np

from .._numba import jit, pjit, prange

MAX_DEPTH = 21
_LEVELS_PER_STEP = 3  # levels per table look-up (9-bit chunks, hard-coded in _run_fsm); 21 levels = 7 look-ups

# ---------------------------------------------------------------------------------------------------------
# Morton (Z-order): magic-number bit spreading, x in the most significant bit of each triple.
# ---------------------------------------------------------------------------------------------------------


@jit(inline="always")
def _spread3(v):
    """Spread the low 21 bits of ``v`` so that bit i moves to bit 3i."""
    v &= 0x1FFFFF
    v = (v | (v << 32)) & 0x1F00000000FFFF
    v = (v | (v << 16)) & 0x1F0000FF0000FF
    v = (v | (v << 8)) & 0x100F00F00F00F00F
    v = (v | (v << 4)) & 0x10C30C30C30C30C3
    v = (v | (v << 2)) & 0x1249249249249249
    return v


@jit(inline="always")
def _compact3(v):
    """Inverse of :func:`_spread3`: gather bits 0, 3, 6, ... of ``v`` into its low 21 bits."""
    v &= 0x1249249249249249
    v = (v ^ (v >> 2)) & 0x10C30C30C30C30C3
    v = (v ^ (v >> 4)) & 0x100F00F00F00F00F
    v = (v ^ (v >> 8)) & 0x1F0000FF0000FF
    v = (v ^ (v >> 16)) & 0x1F00000000FFFF
    v = (v ^ (v >> 32)) & 0x1FFFFF
    return v


_CHUNK = 4096  # points per prange chunk of the encoders (a fixed partition: results never depend on threads)


@pjit
def morton_encode_kernel(grid, ia, ib, ic, batch, shift, out):
    """out[i] = morton(grid[i, ia], grid[i, ib], grid[i, ic]) | batch[i] << shift (batch may be empty).

    Returns the bitwise OR of every grid value, per chunk of :data:`_CHUNK` points, so the caller can check
    the range (a negative value sets the sign bit, one ``>= 2**depth`` a bit at or above ``depth``) without
    another pass over the grid.
    """
    n = grid.shape[0]
    g = grid.ravel()  # flat indexing lets LLVM vectorise the strided loads
    has_batch = batch.shape[0] == n
    nchunks = (n + _CHUNK - 1) // _CHUNK
    seen = np.zeros(nchunks, dtype=np.int64)
    for c in prange(nchunks):
        s, e = c * _CHUNK, min(n, (c + 1) * _CHUNK)
        acc = np.int64(0)
        if has_batch:  # two loops rather than a branch per point: the branch-free one vectorises
            for i in range(s, e):
                x, y, z = g[3 * i + ia], g[3 * i + ib], g[3 * i + ic]
                acc |= x | y | z
                out[i] = (_spread3(x) << 2) | (_spread3(y) << 1) | _spread3(z) | (batch[i] << shift)
        else:
            for i in range(s, e):
                x, y, z = g[3 * i + ia], g[3 * i + ib], g[3 * i + ic]
                acc |= x | y | z
                out[i] = (_spread3(x) << 2) | (_spread3(y) << 1) | _spread3(z)
        seen[c] = acc
    return seen


@pjit
def morton_decode_kernel(codes, ia, ib, ic, mask, out, batch_out):
    """out[i, ia], out[i, ib], out[i, ic] = morton⁻¹(codes[i] & mask); batch_out[i] = codes[i] >> bits(mask).

    ``batch_out`` of length 0 skips the batch split (fused here to save a pass over the codes).
    """
    o = out.ravel()
    n = codes.shape[0]
    split = batch_out.shape[0] == n
    shift = 0
    while (mask >> shift) & 1:  # mask = 2**(3*depth) - 1
        shift += 1
    for i in prange(n):
        c = codes[i] & mask
        o[3 * i + ia] = _compact3(c >> 2)
        o[3 * i + ib] = _compact3(c >> 1)
        o[3 * i + ic] = _compact3(c)
        if split:
            batch_out[i] = codes[i] >> shift


# ---------------------------------------------------------------------------------------------------------
# Hilbert: finite-state machine over Morton chunks.
# ---------------------------------------------------------------------------------------------------------


def _swap_with_x(w: int, d: int) -> int:
    """Exchange the bit of axis 0 (bit 2 of a triple) with the bit of axis ``d``."""
    if d == 0:
        return w
    other = 2 - d
    if ((w >> 2) & 1) != ((w >> other) & 1):
        w ^= 4 | (1 << other)
    return w


def _lower_level_transform(t: int, w: int) -> int:
    """Apply to triple ``w`` what Skilling's loop does to the lower bits after reading level triple ``t``.

    For axis d = 0, 1, 2 in turn: where t's bit of axis d is set, invert axis 0; otherwise exchange axes 0
    and d.
    """
    for d in range(3):
        if (t >> (2 - d)) & 1:
            w ^= 4
        else:
            w = _swap_with_x(w, d)
    return w


def _one_level_tables() -> tuple[np.ndarray, np.ndarray]:
    """Breadth-first search of the reachable (signed permutation, parity) states.

    Returns ``(enc, dec)`` of shape (S, 8, 2): ``enc[s, morton_triple] = (hilbert_digit, next_state)`` and
    ``dec[s, hilbert_digit] = (morton_triple, next_state)``; state 0 is the start state.
    """
    start = (tuple(range(8)), 0)
    index = {start: 0}
    states = [start]
    enc_rows, dec_rows = [], []
    k = 0
    while k < len(states):
        perm, parity = states[k]
        k += 1
        inv = [0] * 8
        for v in range(8):
            inv[perm[v]] = v
        enc_row, dec_row = [None] * 8, [None] * 8
        for t in range(8):  # t: the level's triple after the transform accumulated from the levels above
            b0 = parity ^ (t >> 2)
            b1 = b0 ^ ((t >> 1) & 1)
            b2 = b1 ^ (t & 1)  # Gray decode: running XOR over the interleaved bit string
            digit = (b0 << 2) | (b1 << 1) | b2
            nxt = (tuple(_lower_level_transform(t, perm[u]) for u in range(8)), b2)
            if nxt not in index:
                index[nxt] = len(states)
                states.append(nxt)
            enc_row[inv[t]] = (digit, index[nxt])
            dec_row[digit] = (inv[t], index[nxt])
        enc_rows.append(enc_row)
        dec_rows.append(dec_row)
    return np.array(enc_rows, dtype=np.int64), np.array(dec_rows, dtype=np.int64)


def _compose(one: np.ndarray, levels: int) -> np.ndarray:
    """Compose a one-level table into a ``levels``-level table packed as ``(out_chunk << 8) | next_state``."""
    n_states = one.shape[0]
    n_in = 1 << (3 * levels)
    state = np.repeat(np.arange(n_states, dtype=np.int64), n_in)
    chunk = np.tile(np.arange(n_in, dtype=np.int64), n_states)
    out = np.zeros_like(chunk)
    for lvl in range(levels - 1, -1, -1):
        sym = (chunk >> (3 * lvl)) & 7
        entry = one[state, sym]
        out = (out << 3) | entry[:, 0]
        state = entry[:, 1]
    if n_states > 256:  # cannot happen (48 states); the packing below keeps the state in 8 bits
        raise RuntimeError(f"Hilbert state machine has {n_states} states, more than 8 bits hold")
    return ((out << 8) | state).astype(np.int32)


@functools.lru_cache(maxsize=None)
def hilbert_tables() -> tuple[np.ndarray, np.ndarray]:
    """(encode, decode) tables of shape (S * 512,) int32: ``table[state * 512 + chunk]``."""
    enc, dec = _one_level_tables()
    return _compose(enc, _LEVELS_PER_STEP), _compose(dec, _LEVELS_PER_STEP)


@jit(inline="always")
def _run_fsm(m, steps, table):
    """Feed the 9-bit chunks of ``m`` (most significant first) through the machine; return the output."""
    state = 0
    res = 0
    for s in range(steps - 1, -1, -1):
        e = table[(state << 9) | ((m >> (9 * s)) & 511)]
        res = (res << 9) | (e >> 8)
        state = e & 255
    return res


@pjit
def hilbert_encode_kernel(grid, ia, ib, ic, depth, table, batch, shift, out):
    """out[i] = hilbert(grid[i, ia], grid[i, ib], grid[i, ic]) at ``depth`` | batch[i] << shift.

    Returns the per-chunk OR of the grid values, as :func:`morton_encode_kernel`.
    """
    n = grid.shape[0]
    has_batch = batch.shape[0] == n
    steps = (depth + 2) // 3
    pad = 3 * (3 * steps - depth)  # zero levels appended below the last one, dropped from the output
    g = grid.ravel()
    nchunks = (n + _CHUNK - 1) // _CHUNK
    seen = np.zeros(nchunks, dtype=np.int64)
    for c in prange(nchunks):
        acc = np.int64(0)
        for i in range(c * _CHUNK, min(n, (c + 1) * _CHUNK)):
            x, y, z = g[3 * i + ia], g[3 * i + ib], g[3 * i + ic]
            acc |= x | y | z
            m = (_spread3(x) << 2) | (_spread3(y) << 1) | _spread3(z)
            code = _run_fsm(m << pad, steps, table) >> pad
            if has_batch:
                code |= batch[i] << shift
            out[i] = code
        seen[c] = acc
    return seen


@pjit
def hilbert_decode_kernel(codes, ia, ib, ic, depth, table, mask, out, batch_out):
    """Inverse of :func:`hilbert_encode_kernel` on ``codes & mask``; batch split as in the Morton decoder."""
    steps = (depth + 2) // 3
    pad = 3 * (3 * steps - depth)
    o = out.ravel()
    n = codes.shape[0]
    split = batch_out.shape[0] == n
    for i in prange(n):
        m = _run_fsm((codes[i] & mask) << pad, steps, table) >> pad
        o[3 * i + ia] = _compact3(m >> 2)
        o[3 * i + ib] = _compact3(m >> 1)
        o[3 * i + ic] = _compact3(m)
        if split:
            batch_out[i] = codes[i] >> (3 * depth)


# ---------------------------------------------------------------------------------------------------------
# Axis (lexicographic) orders: code = a << 2d | b << d | c.
# ---------------------------------------------------------------------------------------------------------


@pjit
def axis_encode_kernel(grid, ia, ib, ic, depth, batch, shift, out):
    """out[i] = grid[i, ia] << 2*depth | grid[i, ib] << depth | grid[i, ic]; returns the per-chunk OR."""
    n = grid.shape[0]
    g = grid.ravel()
    has_batch = batch.shape[0] == n
    nchunks = (n + _CHUNK - 1) // _CHUNK
    seen = np.zeros(nchunks, dtype=np.int64)
    for c in prange(nchunks):
        s, e = c * _CHUNK, min(n, (c + 1) * _CHUNK)
        acc = np.int64(0)
        if has_batch:
            for i in range(s, e):
                x, y, z = g[3 * i + ia], g[3 * i + ib], g[3 * i + ic]
                acc |= x | y | z
                out[i] = (x << (2 * depth)) | (y << depth) | z | (batch[i] << shift)
        else:
            for i in range(s, e):
                x, y, z = g[3 * i + ia], g[3 * i + ib], g[3 * i + ic]
                acc |= x | y | z
                out[i] = (x << (2 * depth)) | (y << depth) | z
        seen[c] = acc
    return seen


@pjit
def axis_decode_kernel(codes, ia, ib, ic, depth, out, batch_out):
    m = (np.int64(1) << depth) - 1
    o = out.ravel()
    n = codes.shape[0]
    split = batch_out.shape[0] == n
    for i in prange(n):
        c = codes[i]
        o[3 * i + ia] = (c >> (2 * depth)) & m
        o[3 * i + ib] = (c >> depth) & m
        o[3 * i + ic] = c & m
        if split:
            batch_out[i] = c >> (3 * depth)


# ---------------------------------------------------------------------------------------------------------
# Quantization.
# ---------------------------------------------------------------------------------------------------------


@jit(inline="always")
def _nonfinite(x):
    """1 if ``x`` is NaN or infinite (x - x is NaN exactly then), else 0; branch-free."""
    return np.int64((x - x) != 0.0)


@jit
def batch_bounds_kernel(points, batch, n_batches):
    """Per-cloud (min, max) of the points, shape (n_batches, 3) each, and the count of NaN/inf values.

    Rows of absent clouds stay +inf/-inf. The count lets the caller skip a separate finiteness scan.
    """
    lo = np.full((n_batches, 3), np.inf)
    hi = np.full((n_batches, 3), -np.inf)
    p = points.ravel()
    n = points.shape[0]
    bad = np.int64(0)
    if batch.shape[0] != n:  # one cloud: branch-free min/max that LLVM vectorises
        lx, ly, lz = np.inf, np.inf, np.inf
        hx, hy, hz = -np.inf, -np.inf, -np.inf
        for i in range(n):
            x, y, z = p[3 * i], p[3 * i + 1], p[3 * i + 2]
            lx, ly, lz = min(lx, x), min(ly, y), min(lz, z)
            hx, hy, hz = max(hx, x), max(hy, y), max(hz, z)
            bad += _nonfinite(x) + _nonfinite(y) + _nonfinite(z)
        lo[0, 0], lo[0, 1], lo[0, 2] = lx, ly, lz
        hi[0, 0], hi[0, 1], hi[0, 2] = hx, hy, hz
        return lo, hi, bad
    for i in range(n):
        b = batch[i]
        for j in range(3):
            v = p[3 * i + j]
            bad += _nonfinite(v)
            if v < lo[b, j]:
                lo[b, j] = v
            if v > hi[b, j]:
                hi[b, j] = v
    return lo, hi, bad


@pjit
def quantize_kernel(points, batch, origin, grid_size, out):
    """out[i, j] = floor((points[i, j] - origin[batch[i], j]) / grid_size)."""
    n = points.shape[0]
    p = points.ravel()
    o = out.ravel()
    if batch.shape[0] != n:
        # contiguous blocks of the flat array against a tiled origin: this loop vectorises, the
        # stride-3 one does not
        block = 768
        tile = np.empty(block)
        for k in range(block):
            tile[k] = origin[0, k % 3]
        m = p.shape[0]
        for blk in prange((m + block - 1) // block):
            s = blk * block
            for k in range(min(block, m - s)):
                o[s + k] = np.int64(np.floor((p[s + k] - tile[k]) / grid_size))
    else:
        for i in prange(n):
            b = batch[i]
            for j in range(3):
                o[3 * i + j] = np.int64(np.floor((p[3 * i + j] - origin[b, j]) / grid_size))


@pjit
def quantize_morton_kernel(points, origin, grid_size, ia, ib, ic, out):
    """morton(quantize(points)) for one cloud, without the (N, 3) grid in memory.

    Per chunk of :data:`_CHUNK` points the cells go to a small buffer with the quotient of
    :func:`quantize_kernel` (so the cells are the same, bit for bit), then are encoded from it. The caller
    guarantees ``origin`` is the cloud's minimum and every cell is below ``2**21``: the quotients are then in
    ``[0, 2**21)``, where truncation to int32 is the floor and vectorises (a float64 -> int64 conversion does
    not, without AVX-512).
    """
    n = points.shape[0]
    p = points.ravel()
    tile = np.empty(3 * _CHUNK)
    for k in range(3 * _CHUNK):
        tile[k] = origin[0, k % 3]
    nchunks = (n + _CHUNK - 1) // _CHUNK
    for c in prange(nchunks):
        s, e = c * _CHUNK, min(n, (c + 1) * _CHUNK)
        cells = np.empty(3 * _CHUNK, dtype=np.int32)
        for k in range(3 * (e - s)):
            cells[k] = np.int32((p[3 * s + k] - tile[k]) / grid_size)
        for i in range(e - s):
            x, y, z = np.int64(cells[3 * i + ia]), np.int64(cells[3 * i + ib]), np.int64(cells[3 * i + ic])
            out[s + i] = (_spread3(x) << 2) | (_spread3(y) << 1) | _spread3(z)


# ---------------------------------------------------------------------------------------------------------
# Stable argsort of non-negative int64 keys (LSD radix sort) and permutation inverse.
# ---------------------------------------------------------------------------------------------------------

_RADIX_BITS = 11


@jit
def stable_argsort_kernel(keys, bits):
    """Permutation that sorts non-negative ``keys`` (< 2**bits), ties kept in index order (stable).

    Least-significant-digit radix sort on (key, index) pairs stored interleaved, so each pass scatters one
    stream per bucket. Passes whose digit is the same for every key are skipped.
    """
    n = keys.shape[0]
    radix = _RADIX_BITS
    nb = 1 << radix
    mask = nb - 1
    passes = max(1, (bits + radix - 1) // radix)
    hist = np.zeros((passes, nb), dtype=np.int64)
    for i in range(n):
        k = keys[i]
        for p in range(passes):
            hist[p, (k >> (p * radix)) & mask] += 1
    a = np.empty(2 * n, dtype=np.int64)
    b = np.empty(2 * n, dtype=np.int64)
    for i in range(n):
        a[2 * i] = keys[i]
        a[2 * i + 1] = i
    offs = np.empty(nb, dtype=np.int64)
    for p in range(passes):
        total = 0
        single = False
        for q in range(nb):
            c = hist[p, q]
            single = single or c == n
            offs[q] = total
            total += c
        if single:  # every key has the same digit here: the pass would not move anything
            continue
        shift = p * radix
        for i in range(n):
            k = a[2 * i]
            d = (k >> shift) & mask
            j = offs[d]
            offs[d] = j + 1
            b[2 * j] = k
            b[2 * j + 1] = a[2 * i + 1]
        a, b = b, a
    out = np.empty(n, dtype=np.int64)
    for i in range(n):
        out[i] = a[2 * i + 1]
    return out


@pjit
def pack_keys_kernel(keys, shift, nb, out):
    """out[i] = (keys[i] >> shift) << nb | i: unique keys whose sort is a stable argsort of keys >> shift."""
    for i in prange(keys.shape[0]):
        out[i] = ((keys[i] >> shift) << nb) | i


@jit
def unpack_and_fix_ties_kernel(packed, keys, shift, nb, out):
    """Indices from sorted packed keys; within runs of equal ``keys >> shift``, stable-sort by the low bits.

    Runs shorter than 32 use insertion sort, longer ones a counting sort on the ``shift`` low bits, so the
    cost stays linear whatever the distribution.
    """
    n = packed.shape[0]
    imask = (np.int64(1) << nb) - 1
    for i in range(n):
        out[i] = packed[i] & imask
    if shift == 0:
        return
    lmask = (np.int64(1) << shift) - 1
    nbuckets = 1 << shift
    count = np.zeros(nbuckets + 1, dtype=np.int64)
    tmp = np.empty(n, dtype=np.int64)
    start = 0
    while start < n:
        top = packed[start] >> nb
        end = start + 1
        while end < n and (packed[end] >> nb) == top:
            end += 1
        length = end - start
        if length > 1:
            if length < 32:  # stable insertion sort by the low bits
                for a in range(start + 1, end):
                    v = out[a]
                    lv = keys[v] & lmask
                    b = a - 1
                    while b >= start and (keys[out[b]] & lmask) > lv:
                        out[b + 1] = out[b]
                        b -= 1
                    out[b + 1] = v
            else:  # stable counting sort by the low bits
                count[:] = 0
                for a in range(start, end):
                    count[(keys[out[a]] & lmask) + 1] += 1
                for q in range(nbuckets):
                    count[q + 1] += count[q]
                for a in range(start, end):
                    v = out[a]
                    d = keys[v] & lmask
                    tmp[count[d]] = v
                    count[d] += 1
                for a in range(length):
                    out[start + a] = tmp[a]
        start = end


_MSD_TOP_BITS = 8  # first pass: 256 buckets (their write streams stay in L1)
_MSD_MAX_BITS = 13  # widest digit of the in-cache passes
_MSD_EXTRA_BITS = 2  # digit width = log2(node size) + 2: about 4 buckets per key, so buckets hold 0-1 keys
_MSD_LEAF = 16  # buckets up to this size are finished by insertion sort


@jit(inline="always")
def _insertion_sort(w, s, e):
    for x in range(s + 1, e):
        v = w[x]
        y = x - 1
        while y >= s and w[y] > v:
            w[y + 1] = w[y]
            y -= 1
        w[y + 1] = v


@jit
def msd_argsort_kernel(keys, bits, nb, order, a, b):
    """Stable argsort of non-negative ``keys`` (< 2**bits) into ``order``, by most-significant-digit radix.

    The first pass scatters ``(key & low) << nb | index`` by the top 8 bits (``low`` = the other
    ``bits - 8`` bits, which must fit with the ``nb`` index bits in 63), so every later key is unique and
    its plain order is the stable order. Each bucket is then scattered by its next digit, sized to give
    about four buckets per key, and finished by an insertion sort over the whole bucket range (the digit
    buckets are already in order, so only keys sharing a digit move); buckets larger than 16 after a digit
    recurse instead. ``a`` and ``b`` are scratch arrays of ``len(keys)``; ``a`` may be ``order`` itself: a range
    of ``order`` is written only once its keys are final, and no later pass reads that range of ``a``/``b``.
    """
    n = keys.shape[0]
    imask = (np.int64(1) << nb) - 1
    r1 = min(_MSD_TOP_BITS, bits)
    low = bits - r1
    lmask = (np.int64(1) << low) - 1
    nt = 1 << r1
    cnt = np.zeros(nt + 1, dtype=np.int64)
    for i in range(n):
        cnt[(keys[i] >> low) + 1] += 1
    for q in range(nt):
        cnt[q + 1] += cnt[q]
    offs = cnt[:nt].copy()
    for i in range(n):
        k = keys[i]
        d = k >> low
        j = offs[d]
        offs[d] = j + 1
        a[j] = ((k & lmask) << nb) | i
    nbmax = 1 << _MSD_MAX_BITS
    # (start, end, in b?, unsorted low bits); each node pushes at most nbmax children, depth <= 63
    stack = np.empty((nt + 64 * nbmax, 4), dtype=np.int64)
    top = 0
    for q in range(nt):
        s, e = cnt[q], cnt[q + 1]
        if e - s > _MSD_LEAF and low > 0:
            stack[top, 0], stack[top, 1], stack[top, 2], stack[top, 3] = s, e, 0, low
            top += 1
        else:
            if low > 0:
                _insertion_sort(a, s, e)
            for x in range(s, e):
                order[x] = a[x] & imask
    h = np.zeros(nbmax + 1, dtype=np.int64)
    while top > 0:
        top -= 1
        s, e, inb, rem = stack[top, 0], stack[top, 1], stack[top, 2], stack[top, 3]
        if inb == 0:
            src, dst = a, b
        else:
            src, dst = b, a
        m = e - s
        lg = 0
        while (np.int64(1) << (lg + 1)) <= m:
            lg += 1
        r = min(lg + _MSD_EXTRA_BITS, _MSD_MAX_BITS, rem)
        sh = nb + rem - r
        dm = (np.int64(1) << r) - 1
        nbk = 1 << r
        for q in range(nbk + 1):
            h[q] = 0
        for x in range(s, e):
            h[((src[x] >> sh) & dm) + 1] += 1
        nrem = rem - r
        mx = 0
        for q in range(1, nbk + 1):
            mx = max(mx, h[q])
        if mx == m:  # one digit value: nothing moves
            if nrem > 0:
                stack[top, 0], stack[top, 1], stack[top, 2], stack[top, 3] = s, e, inb, nrem
                top += 1
            else:
                for x in range(s, e):
                    order[x] = src[x] & imask
            continue
        h[0] = s
        for q in range(nbk):
            h[q + 1] += h[q]
        for x in range(s, e):
            v = src[x]
            d = (v >> sh) & dm
            j = h[d]
            h[d] = j + 1
            dst[j] = v
        if nrem > 0 and mx > _MSD_LEAF:
            cs = s
            for q in range(nbk):
                ce = h[q]  # after the scatter h[q] is the end of bucket q
                if ce - cs > _MSD_LEAF:  # recursed into: its range of order is written when it is final
                    stack[top, 0], stack[top, 1], stack[top, 2], stack[top, 3] = cs, ce, 1 - inb, nrem
                    top += 1
                else:
                    if ce - cs > 1:
                        _insertion_sort(dst, cs, ce)
                    for x in range(cs, ce):
                        order[x] = dst[x] & imask
                cs = ce
        else:
            if nrem > 0:
                _insertion_sort(dst, s, e)
            for x in range(s, e):
                order[x] = dst[x] & imask


_MAX_TIE_BITS = 12


def stable_argsort(
    keys: np.ndarray,
    budget: int = 63,
    out: np.ndarray | None = None,
    scratch: np.ndarray | None = None,
    bits: int | None = None,
) -> np.ndarray:
    """Stable argsort of non-negative int64 ``keys``.

    With the default ``budget`` (63 bits) and when ``bits(max key) - 8 + bits(N - 1) <= 63`` it runs
    :func:`msd_argsort_kernel`, with ``out`` as one of its scratch arrays (``scratch``: an optional int64 array
    of ``len(keys)``, distinct from ``keys`` and ``out``, as the other, to reuse memory between calls).
    Otherwise it packs ``(keys >> shift) << nb | index`` into ``budget`` bits (nb = bits of the largest
    index) and sorts those unique keys with ``np.sort`` (vectorised); the ``shift`` low bits that did not
    fit are then resolved inside each run of equal high bits. When more than 12 bits would not fit it uses
    the LSD radix sort instead. The result is unique (ties keep index order), so it does not depend on the
    method. ``bits``: a known bound on the keys' bit length (every key < ``2**bits``; a larger bound than needed
    costs nothing but must hold), which saves the pass that finds the largest key.
    """
    n = keys.shape[0]
    if out is None:
        out = np.empty(n, dtype=np.int64)
    if n == 0:
        return out
    if bits is None:
        bits = max(1, int(keys.max()).bit_length())
    nb = max(1, int(n - 1).bit_length())
    if budget >= 63 and bits - min(_MSD_TOP_BITS, bits) + nb <= 63:
        if scratch is None or scratch.shape[0] != n:
            scratch = np.empty(n, dtype=np.int64)
        msd_argsort_kernel(keys, bits, nb, out, out, scratch)
        return out
    budget = min(budget, 63)  # the packed keys must stay non-negative int64
    shift = max(0, bits + nb - budget)
    if shift > _MAX_TIE_BITS or nb >= budget:
        out[:] = stable_argsort_kernel(keys, bits)
        return out
    packed = np.empty(n, dtype=np.int64)
    pack_keys_kernel(keys, shift, nb, packed)
    packed.sort()
    unpack_and_fix_ties_kernel(packed, keys, shift, nb, out)
    return out


@jit
def inverse_permutation_kernel(order, out):
    for i in range(order.shape[0]):
        out[order[i]] = i
