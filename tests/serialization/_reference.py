"""Plain, readable reference serializers (pure Python on bits), for checking the numba kernels.

Nothing here is fast; every function works on one point (or a short list) at a time.
"""

from __future__ import annotations

import numpy as np


def morton_ref(point, depth):
    """Interleave the bits of (x, y, z), most significant level first, x first in each triple."""
    code = 0
    for level in range(depth - 1, -1, -1):
        for c in point:
            code = (code << 1) | ((int(c) >> level) & 1)
    return code


def hilbert_ref(point, depth):
    """Skilling's AxesToTranspose on explicit bit lists, as numpy-hilbert-curve / Pointcept run it.

    For every bit level from the most significant down and every axis d: where axis d has a 1 at this
    level, invert the lower bits of axis 0; otherwise exchange the lower bits of axes 0 and d. Then
    interleave the bits level by level (axis 0 first), Gray-decode the string (running XOR) and read it
    as a binary number.
    """
    bits = [[(int(c) >> (depth - 1 - k)) & 1 for k in range(depth)] for c in point]
    for k in range(depth):
        for d in range(3):
            if bits[d][k]:
                for j in range(k + 1, depth):
                    bits[0][j] ^= 1
            else:
                for j in range(k + 1, depth):
                    bits[0][j], bits[d][j] = bits[d][j], bits[0][j]
    code = 0
    running = 0
    for k in range(depth):
        for d in range(3):
            running ^= bits[d][k]
            code = (code << 1) | running
    return code


def axis_ref(point, depth, axes):
    """Lexicographic key: the coordinate of axes[0] most significant."""
    idx = {"x": 0, "y": 1, "z": 2}
    a, b, c = (int(point[idx[ch]]) for ch in axes)
    return (a << (2 * depth)) | (b << depth) | c


def encode_ref(grid, order, depth):
    """Reference codes of an (N, 3) grid for any order name."""
    grid = np.asarray(grid)
    if order.endswith("-trans"):
        grid = grid[:, [1, 0, 2]]
        order = order[: -len("-trans")]
    if order == "z":
        fn = lambda p: morton_ref(p, depth)  # noqa: E731
    elif order == "hilbert":
        fn = lambda p: hilbert_ref(p, depth)  # noqa: E731
    else:
        fn = lambda p: axis_ref(p, depth, order)  # noqa: E731
    return np.array([fn(p) for p in grid], dtype=np.int64)


def full_cube(depth):
    """Every cell of the 2**depth cube, (8**depth, 3) int64."""
    side = np.arange(1 << depth)
    return np.stack(np.meshgrid(side, side, side, indexing="ij"), axis=-1).reshape(-1, 3).astype(np.int64)
