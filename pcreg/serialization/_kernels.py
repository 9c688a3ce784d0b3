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


@pjit
def morton_encode_kernel(grid, ia, ib, ic, batch, shift, out):
    """out[i] = morton(grid[i, ia], grid[i, ib], grid[i, ic]) | batch[i] << shift (batch may be empty)."""
    n = grid.shape[0]
    g = grid.ravel()  # flat indexing lets LLVM vectorise the strided loads
    has_batch = batch.shape[0] == n
    for i in prange(n):
        code = (_spread3(g[3 * i + ia]) << 2) | (_spread3(g[3 * i + ib]) << 1) | _spread3(g[3 * i + ic])
        if has_batch:
            code |= batch[i] << shift
        out[i] = code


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
    """out[i] = hilbert(grid[i, ia], grid[i, ib], grid[i, ic]) at ``depth`` | batch[i] << shift."""
    n = grid.shape[0]
    has_batch = batch.shape[0] == n
    steps = (depth + 2) // 3
    pad = 3 * (3 * steps - depth)  # zero levels appended below the last one, dropped from the output
    g = grid.ravel()
    for i in prange(n):
        m = (_spread3(g[3 * i + ia]) << 2) | (_spread3(g[3 * i + ib]) << 1) | _spread3(g[3 * i + ic])
        code = _run_fsm(m << pad, steps, table) >> pad
        if has_batch:
            code |= batch[i] << shift
        out[i] = code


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
    n = grid.shape[0]
    g = grid.ravel()
    has_batch = batch.shape[0] == n
    for i in prange(n):
        code = (g[3 * i + ia] << (2 * depth)) | (g[3 * i + ib] << depth) | g[3 * i + ic]
        if has_batch:
            code |= batch[i] << shift
        out[i] = code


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


@jit
def batch_bounds_kernel(points, batch, n_batches):
    """Per-cloud (min, max) of the points, shape (n_batches, 3) each; rows of absent clouds stay +inf/-inf."""
    lo = np.full((n_batches, 3), np.inf)
    hi = np.full((n_batches, 3), -np.inf)
    p = points.ravel()
    n = points.shape[0]
    if batch.shape[0] != n:  # one cloud: branch-free min/max that LLVM vectorises
        lx, ly, lz = np.inf, np.inf, np.inf
        hx, hy, hz = -np.inf, -np.inf, -np.inf
        for i in range(n):
            x, y, z = p[3 * i], p[3 * i + 1], p[3 * i + 2]
            lx, ly, lz = min(lx, x), min(ly, y), min(lz, z)
            hx, hy, hz = max(hx, x), max(hy, y), max(hz, z)
        lo[0, 0], lo[0, 1], lo[0, 2] = lx, ly, lz
        hi[0, 0], hi[0, 1], hi[0, 2] = hx, hy, hz
        return lo, hi
    for i in range(n):
        b = batch[i]
        for j in range(3):
            v = p[3 * i + j]
            if v < lo[b, j]:
                lo[b, j] = v
            if v > hi[b, j]:
                hi[b, j] = v
    return lo, hi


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


_MAX_TIE_BITS = 12


def stable_argsort(keys: np.ndarray, budget: int = 63, out: np.ndarray | None = None) -> np.ndarray:
    """Stable argsort of non-negative int64 ``keys``.

    Packs ``(keys >> shift) << nb | index`` into ``budget`` bits (nb = bits of the largest index) and sorts
    those unique keys with ``np.sort`` (vectorised); the ``shift`` low bits that did not fit are then
    resolved inside each run of equal high bits. When more than 12 bits would not fit it uses the LSD radix
    sort instead. The result is unique (ties keep index order), so it does not depend on the method.
    """
    n = keys.shape[0]
    if out is None:
        out = np.empty(n, dtype=np.int64)
    if n == 0:
        return out
    budget = min(budget, 63)  # the packed keys must stay non-negative int64
    bits = max(1, int(keys.max()).bit_length())
    nb = max(1, int(n - 1).bit_length())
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
