"""Public serializers: quantize points to a grid, encode grid cells along a curve, decode, serialize.

Conventions (they match Pointcept / PTv3 bit for bit for "z", "z-trans", "hilbert" and "hilbert-trans"):

- A grid is an integer array (N, 3) of cells in ``[0, 2**depth)`` with ``1 <= depth <= 21``.
- Codes are int64. In each 3-bit group (one level of the curve) x is the most significant bit, then y, z.
- The "-trans" orders swap x and y before encoding (and back after decoding).
- The axis orders ("xyz", "yxz", "zxy", ...) are plain lexicographic keys: "xyz" is
  ``x << 2*depth | y << depth | z``.
- A batch prefix puts the cloud index above the cell code: ``code | batch << 3*depth``, which keeps each
  cloud contiguous after sorting. It needs ``3*depth + bit_length(max batch) <= 63``.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple, Sequence, Tuple, Union

import numpy as np

from .._array import ArrayKind, to_numpy
from ..validation import check_array, check_grid, check_option, check_points, check_scalar
from . import _kernels as K

if TYPE_CHECKING:
    import torch

Array = Union[np.ndarray, "torch.Tensor"]

__all__ = [
    "ORDERS",
    "CELL_ALIGNMENTS",
    "MAX_DEPTH",
    "Quantization",
    "Serialization",
    "morton_encode",
    "morton_decode",
    "hilbert_encode",
    "hilbert_decode",
    "encode",
    "decode",
    "quantize",
    "serialize",
]

MAX_DEPTH = K.MAX_DEPTH
"""Deepest curve that fits int64 codes: 3 bits per level, 63 bits."""

# name -> (curve, column feeding the x slot, the y slot, the z slot)
_ORDER_SPEC = {
    "z": ("morton", 0, 1, 2),
    "z-trans": ("morton", 1, 0, 2),
    "hilbert": ("hilbert", 0, 1, 2),
    "hilbert-trans": ("hilbert", 1, 0, 2),
    "xyz": ("axis", 0, 1, 2),
    "xzy": ("axis", 0, 2, 1),
    "yxz": ("axis", 1, 0, 2),
    "yzx": ("axis", 1, 2, 0),
    "zxy": ("axis", 2, 0, 1),
    "zyx": ("axis", 2, 1, 0),
}

ORDERS: tuple[str, ...] = tuple(_ORDER_SPEC)
"""Every accepted ``order``: the four Pointcept curves, then the six lexicographic axis orders."""

CELL_ALIGNMENTS: tuple[str, ...] = ("cloud", "world")
"""Accepted ``cell_alignment`` of :func:`quantize` / :func:`serialize`.

- ``"cloud"`` (pcreg's default): ``floor((points - min(points)) / grid_size)``, cells start at each cloud's
  minimum corner, computed in float64.
- ``"world"`` (MT-PCR's and Pointcept's serializer): ``floor(points / grid_size) - min(floor(points / grid_size))``,
  cells are aligned to the multiples of ``grid_size`` in the points' own frame (then shifted so the smallest
  cell index is 0), computed in the points' floating dtype (float32 stays float32, as torch does it).

The two can put a point in different cells (the grids are offset by ``min mod grid_size``), so the curve orders
can differ; the same cells always give the same codes.
"""

_EMPTY = np.zeros(0, dtype=np.int64)


# ---------------------------------------------------------------------------------------------------------
# private validation helpers
# ---------------------------------------------------------------------------------------------------------


def _check_depth(depth: Any, name: str = "depth") -> int:
    try:
        return check_scalar(depth, name, kind=int, min=1, max=MAX_DEPTH)
    except TypeError as exc:
        raise TypeError(f"{exc}; pass an int from 1 to {MAX_DEPTH}") from None
    except ValueError as exc:
        raise ValueError(
            f"{exc}; int64 codes hold 3 bits per level, so depth is 1..{MAX_DEPTH}: "
            "for a cloud that needs more levels use a coarser grid_size"
        ) from None


def _check_order(order: Any, name: str = "order") -> str:
    if not isinstance(order, str):
        raise TypeError(f"{name} must be a str, one of {', '.join(map(repr, ORDERS))}; got {order!r}")
    return check_option(order, name, ORDERS)


def _check_orders(order: Any) -> tuple[str, ...]:
    if isinstance(order, str):
        return (_check_order(order),)
    if isinstance(order, (list, tuple)):
        if not order:
            raise ValueError(f"order must name at least one order, got an empty {type(order).__name__}; e.g. order=('z', 'z-trans')")
        return tuple(_check_order(o, f"order[{i}]") for i, o in enumerate(order))
    raise TypeError(f"order must be a str or a list/tuple of str from {', '.join(map(repr, ORDERS))}; got {order!r}")


def _check_grid(grid: Any, depth: int, name: str = "grid") -> tuple[np.ndarray, ArrayKind, bool]:
    """(int64 grid, kind, whether its values were range-checked here).

    A C-contiguous int64 (N, 3) array skips the value scan: the encoders OR every value they read and
    :func:`_check_seen` checks that instead (one pass over the grid, not three).
    """
    arr, kind = to_numpy(grid)
    if isinstance(arr, np.ndarray) and arr.dtype == np.int64 and arr.ndim == 2 and arr.shape[1] == 3 and arr.flags.c_contiguous:
        return arr, kind, False
    return check_grid(arr, depth, name), kind, True


def _check_seen(seen: np.ndarray, grid: np.ndarray, depth: int, name: str = "grid") -> None:
    """Raise check_grid's error if the OR of the grid values (per chunk, from an encoder) is out of range."""
    if seen.size:
        acc = int(np.bitwise_or.reduce(seen))
        if acc < 0 or acc >> depth:
            check_grid(grid, depth, name)  # raises, naming the value and its row


def _check_codes(codes: Any, name: str = "codes") -> tuple[np.ndarray, ArrayKind]:
    arr, kind = to_numpy(codes)
    arr = check_array(arr, name, ndim=1, kind="int")
    if arr.size and int(arr.min()) < 0:
        row = int(np.flatnonzero(arr < 0)[0])
        raise ValueError(f"{name} must be non-negative int64 codes, got {int(arr[row])} (index {row}); pass codes made by encode")
    return arr, kind


def _check_batch(batch: Any, n: int, name: str = "batch") -> np.ndarray:
    arr, _ = to_numpy(batch)
    arr = check_array(arr, name, kind="int")
    if arr.ndim != 1 or arr.shape[0] != n:
        raise ValueError(
            f"{name} must be a per-point cloud index of shape ({n},), got shape {tuple(arr.shape)}; "
            "for lengths per cloud use np.repeat(np.arange(len(lengths)), lengths)"
        )
    if n and int(arr.min()) < 0:
        row = int(np.flatnonzero(arr < 0)[0])
        raise ValueError(f"{name} must be non-negative cloud indices, got {int(arr[row])} (point {row})")
    return arr


def _check_batch_budget(batch: np.ndarray, depth: int, name: str = "batch") -> None:
    if batch.size == 0:
        return
    bmax = int(batch.max())
    bits = bmax.bit_length()
    if 3 * depth + bits > 63:
        max_depth = (63 - bits) // 3
        fix = f"lower depth to {max_depth} (or use a coarser grid_size)" if max_depth >= 1 else "renumber the clouds"
        raise ValueError(
            f"{name} prefix does not fit int64 codes: 3*depth + bit_length(max {name}) = 3*{depth} + {bits} = "
            f"{3 * depth + bits} > 63 (max {name} {bmax}); {fix}, or encode at most "
            f"{1 << (63 - 3 * depth)} clouds at a time"
        )


# ---------------------------------------------------------------------------------------------------------
# numpy cores (validated inputs)
# ---------------------------------------------------------------------------------------------------------


def _encode_np(grid: np.ndarray, order: str, depth: int, batch: np.ndarray, out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(codes, per-chunk OR of the grid values read) of a validated-shape int64 grid."""
    curve, ia, ib, ic = _ORDER_SPEC[order]
    if out is None:
        out = np.empty(grid.shape[0], dtype=np.int64)
    shift = 3 * depth
    if curve == "morton":
        seen = K.morton_encode_kernel(grid, ia, ib, ic, batch, shift, out)
    elif curve == "hilbert":
        seen = K.hilbert_encode_kernel(grid, ia, ib, ic, depth, K.hilbert_tables()[0], batch, shift, out)
    else:
        seen = K.axis_encode_kernel(grid, ia, ib, ic, depth, batch, shift, out)
    return out, seen


def _decode_np(codes: np.ndarray, order: str, depth: int, batch_out: np.ndarray = _EMPTY) -> np.ndarray:
    """Grid cells of ``codes``; also fills ``batch_out`` with the batch prefixes when it has length N."""
    curve, ia, ib, ic = _ORDER_SPEC[order]
    out = np.empty((codes.shape[0], 3), dtype=np.int64)
    mask = (1 << (3 * depth)) - 1
    if curve == "morton":
        K.morton_decode_kernel(codes, ia, ib, ic, mask, out, batch_out)
    elif curve == "hilbert":
        K.hilbert_decode_kernel(codes, ia, ib, ic, depth, K.hilbert_tables()[1], mask, out, batch_out)
    else:
        K.axis_decode_kernel(codes, ia, ib, ic, depth, out, batch_out)
    return out


# ---------------------------------------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------------------------------------


def encode(grid: Any, order: str = "z", depth: int = 16, batch: Any = None) -> Array:
    """Encode integer grid cells as int64 codes along a space-filling curve or an axis order.

    Args:
        grid: integer cells in ``[0, 2**depth)``, numpy array or torch tensor.
        order: one of :data:`ORDERS`: ``"z"`` (Morton), ``"z-trans"``, ``"hilbert"``, ``"hilbert-trans"``
            (the "-trans" variants swap x and y first), or a lexicographic axis order such as ``"xyz"``
            (``x << 2*depth | y << depth | z``).
        depth: levels of the curve, 1..21; the cube has side ``2**depth``.
        batch: optional per-point cloud index; it is put above the cell code (``code | batch << 3*depth``)
            so each cloud stays contiguous once sorted. Needs ``3*depth + bit_length(max batch) <= 63``.

    Returns:
        int64 codes, the same kind as ``grid`` (a torch tensor on ``grid``'s device for tensor input).

    Shape:
        - grid: (N, 3)
        - batch: (N,)
        - return: (N,)

    Raises:
        TypeError: ``grid`` or ``batch`` not integer, ``depth`` not an int, ``order`` not a str.
        ValueError: negative cells, cells ``>= 2**depth``, depth outside 1..21, unknown order, batch prefix
            beyond 63 bits.

    Example:
        >>> import numpy as np
        >>> from pcreg.serialization import encode
        >>> encode(np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1]]), "z", depth=4).tolist()
        [4, 2, 1]
        >>> encode(np.array([[1, 2, 3]]), "z", depth=16, batch=np.array([3])).tolist()
        [844424930131997]
    """
    order = _check_order(order)
    depth = _check_depth(depth)
    grid, kind, checked = _check_grid(grid, depth)
    if batch is None:
        b = _EMPTY
    else:
        b = _check_batch(batch, grid.shape[0])
        _check_batch_budget(b, depth)
    codes, seen = _encode_np(grid, order, depth, b)
    if not checked:
        _check_seen(seen, grid, depth)
    return kind.wrap(codes)


def decode(codes: Any, order: str = "z", depth: int = 16) -> Tuple[Array, Array]:
    """Invert :func:`encode`: split int64 codes into grid cells and the batch prefix.

    Always returns a pair ``(grid, batch)``; ``batch`` is ``codes >> 3*depth``, which is all zeros for
    codes encoded without a batch.

    Args:
        codes: non-negative int64 codes, numpy array or torch tensor.
        order: the order they were encoded with, one of :data:`ORDERS`.
        depth: the depth they were encoded at, 1..21.

    Returns:
        ``(grid, batch)``: int64 cells and int64 cloud indices, the same kind as ``codes``.

    Shape:
        - codes: (N,)
        - return: grid (N, 3), batch (N,)

    Raises:
        TypeError: non-integer codes, ``depth`` not an int.
        ValueError: negative codes, codes not 1-D, depth outside 1..21, unknown order.

    Example:
        >>> import numpy as np
        >>> from pcreg.serialization import decode
        >>> grid, batch = decode(np.array([844424930131997]), "z", depth=16)
        >>> grid.tolist(), batch.tolist()
        ([[1, 2, 3]], [3])
    """
    order = _check_order(order)
    depth = _check_depth(depth)
    codes, kind = _check_codes(codes)
    batch = np.empty(codes.shape[0], dtype=np.int64)
    grid = _decode_np(codes, order, depth, batch)
    return kind.wrap(grid), kind.wrap(batch)


def _plain_decode(codes: Any, order: str, depth: Any):
    depth = _check_depth(depth)
    codes, kind = _check_codes(codes)
    if codes.size and int(codes.max()) >> (3 * depth):
        row = int(np.flatnonzero(codes >> (3 * depth))[0])
        raise ValueError(
            f"codes must be < 8**depth = {1 << (3 * depth)} at depth={depth}, got {int(codes[row])} (index {row}); "
            f"codes with a batch prefix decode with decode(codes, {order!r}, depth), which returns (grid, batch)"
        )
    return kind.wrap(_decode_np(codes, order, depth))


def morton_encode(grid: Any, depth: int) -> Array:
    """Morton (Z-order) codes of integer grid cells; x is the most significant bit of each triple.

    Args:
        grid: integer cells in ``[0, 2**depth)``, numpy array or torch tensor.
        depth: levels, 1..21.

    Returns:
        int64 codes in ``[0, 8**depth)``, the same kind as ``grid``.

    Shape:
        - grid: (N, 3)
        - return: (N,)

    Example:
        >>> import numpy as np
        >>> from pcreg.serialization import morton_encode
        >>> morton_encode(np.array([[3, 5, 7], [15, 0, 9]]), depth=4).tolist()
        [239, 2853]
    """
    return encode(grid, "z", depth)


def morton_decode(codes: Any, depth: int) -> Array:
    """Grid cells of Morton codes (inverse of :func:`morton_encode`).

    Args:
        codes: int64 codes in ``[0, 8**depth)`` (no batch prefix; use :func:`decode` for those).
        depth: levels, 1..21.

    Returns:
        int64 cells, the same kind as ``codes``.

    Shape:
        - codes: (N,)
        - return: (N, 3)

    Example:
        >>> import numpy as np
        >>> from pcreg.serialization import morton_decode
        >>> morton_decode(np.array([239]), depth=4).tolist()
        [[3, 5, 7]]
    """
    return _plain_decode(codes, "z", depth)


def hilbert_encode(grid: Any, depth: int) -> Array:
    """Hilbert codes of integer grid cells (Skilling's algorithm, bit-identical to Pointcept's).

    The curve depends on ``depth``: the same cell has different codes at different depths.

    Args:
        grid: integer cells in ``[0, 2**depth)``, numpy array or torch tensor.
        depth: levels, 1..21.

    Returns:
        int64 codes in ``[0, 8**depth)``, the same kind as ``grid``.

    Shape:
        - grid: (N, 3)
        - return: (N,)

    Example:
        >>> import numpy as np
        >>> from pcreg.serialization import hilbert_encode
        >>> hilbert_encode(np.array([[3, 5, 7], [15, 0, 9]]), depth=4).tolist()
        [391, 3580]
    """
    return encode(grid, "hilbert", depth)


def hilbert_decode(codes: Any, depth: int) -> Array:
    """Grid cells of Hilbert codes (inverse of :func:`hilbert_encode` at the same depth).

    Args:
        codes: int64 codes in ``[0, 8**depth)`` (no batch prefix; use :func:`decode` for those).
        depth: levels, 1..21.

    Returns:
        int64 cells, the same kind as ``codes``.

    Shape:
        - codes: (N,)
        - return: (N, 3)

    Example:
        >>> import numpy as np
        >>> from pcreg.serialization import hilbert_decode
        >>> hilbert_decode(np.array([391]), depth=4).tolist()
        [[3, 5, 7]]
    """
    return _plain_decode(codes, "hilbert", depth)


class Quantization(NamedTuple):
    """Result of :func:`quantize`.

    Attributes:
        grid: int64 cells (N, 3) in ``[0, 2**depth)``, the kind of the input points.
        depth: the depth the cells fit in (given, or the smallest that fits).
        grid_size: the cell side, in the units of the points.
        origin: float64 corner of cell (0, 0, 0): the minimum of the points, shape (3,) without a batch,
            or one row per cloud id, shape (B, 3) with ``B = max(batch) + 1`` (NaN rows for absent ids).
    """

    grid: Array
    depth: int
    grid_size: float
    origin: Array


def _ceil_sig(x: float, digits: int = 4) -> float:
    """``x`` rounded *up* to ``digits`` significant digits (a grid_size suggestion that surely fits)."""
    if x <= 0 or not np.isfinite(x):
        return x
    scale = 10.0 ** (digits - 1 - int(np.floor(np.log10(x))))
    return float(np.ceil(x * scale * (1 + 1e-12)) / scale)


def _check_alignment(cell_alignment: Any) -> str:
    if not isinstance(cell_alignment, str):
        raise TypeError(
            f"cell_alignment must be a str, one of {', '.join(map(repr, CELL_ALIGNMENTS))}; got {cell_alignment!r}"
        )
    return check_option(cell_alignment, "cell_alignment", CELL_ALIGNMENTS)


def _world_cells(native: Any, pts: np.ndarray, grid_size: float, b: np.ndarray, n_batches: int):
    """``floor(p / g)`` in the points' float dtype, shifted by its per-cloud minimum: (grid, cell minimum per cloud).

    The cell minimum has one row per cloud id (zeros for absent ids, flagged by the caller).
    """
    work = np.float32 if isinstance(native, np.ndarray) and native.dtype == np.float32 else np.float64
    p = pts.astype(work, copy=False)
    with np.errstate(over="ignore", invalid="ignore"):
        scaled = np.floor(p / work(grid_size))
    big = float(np.abs(scaled).max()) if scaled.size else 0.0
    if not big < 2.0**62:
        row = int(np.flatnonzero(~(np.abs(scaled) < 2.0**62).all(axis=1))[0])
        raise ValueError(
            f"grid_size={grid_size:g} with cell_alignment='world' gives the cell index {big:g} (point {row}), "
            "beyond int64; use a larger grid_size or cell_alignment='cloud'"
        )
    cells = scaled.astype(np.int64)
    if b.shape[0] != cells.shape[0]:
        low = cells.min(axis=0)[None, :]
        return cells - low, low
    low = np.zeros((n_batches, 3), dtype=np.int64)
    seen = np.zeros(n_batches, dtype=bool)
    seen[b] = True
    low[seen] = np.iinfo(np.int64).max
    np.minimum.at(low, b, cells)
    return cells - low[b], low


def _quantize_np(points: Any, grid_size: Any, depth: Any, batch: Any, cell_alignment: Any = "cloud", materialize: bool = True):
    """Validated numpy quantization: (grid, depth, grid_size, origin, batch or _EMPTY, kind).

    With ``materialize=False`` and ``cell_alignment="cloud"`` the grid is not computed: ``grid`` is None
    and a 7th item ``(points, lo)`` gives what :func:`_kernels.quantize_encode_kernel` needs to encode the
    same cells directly (7th item None when the grid was materialized anyway).
    """
    native, kind = to_numpy(points)
    fast = (
        isinstance(native, np.ndarray) and native.dtype == np.float64 and native.ndim == 2
        and native.shape[1] == 3 and native.shape[0] >= 1 and native.flags.c_contiguous
    )
    # the common case skips check_points' finiteness scan: the bounds pass below counts NaN/inf itself
    pts = native if fast else check_points(native, "points")
    n = pts.shape[0]
    alignment = _check_alignment(cell_alignment)
    if depth is not None:
        depth = _check_depth(depth)
    if grid_size is not None:
        grid_size = check_scalar(grid_size, "grid_size", kind=float, min=0.0, include_min=False)
    elif depth is None:
        raise ValueError(
            "grid_size and depth are both None; pass grid_size (the cell side in point units, e.g. 0.02) "
            "or depth (to fit the cloud's extent into 2**depth cells per axis)"
        )
    if alignment == "world" and grid_size is None:
        raise ValueError(
            "cell_alignment='world' aligns the cells to multiples of grid_size, so it needs one; pass grid_size "
            "(e.g. 0.02, MT-PCR's) or use cell_alignment='cloud' to fit the extent into 2**depth cells"
        )
    if batch is None:
        b = _EMPTY
        n_batches = 1
    else:
        b = _check_batch(batch, n)
        n_batches = int(b.max()) + 1
        if n_batches > 4 * n + 1024:
            raise ValueError(
                f"batch ids go up to {n_batches - 1} for only {n} points; renumber the clouds 0..B-1, "
                "e.g. batch = np.unique(batch, return_inverse=True)[1]"
            )
    lo, hi, nonfinite = K.batch_bounds_kernel(pts, b, n_batches)
    if nonfinite:
        check_points(native, "points")  # raises, with the count and the first row
    present = np.isfinite(lo[:, 0])
    extent = float((hi[present] - lo[present]).max())
    if grid_size is None:
        grid_size = extent / ((1 << depth) - 1) if extent > 0 else 1.0
    if alignment == "world":
        grid, low = _world_cells(native, pts, grid_size, b, n_batches)
        top = float(grid.max())
    else:
        # the largest cell index is reached at each cloud's maximum, by the same floating-point expression
        top = float(np.floor((hi[present] - lo[present]) / grid_size).max())
    needed = max(1, int(top).bit_length()) if top < 2.0**62 else 63
    if depth is None:
        if needed > MAX_DEPTH:
            raise ValueError(
                f"grid_size={grid_size:g} puts the points in cells up to index {top:.0f} along the widest axis (extent {extent:g}), "
                f"which needs depth {needed} > {MAX_DEPTH}; use grid_size >= {_ceil_sig(extent / ((1 << MAX_DEPTH) - 1)):g}"
            )
        depth = needed
    elif needed > depth:
        raise ValueError(
            f"grid_size={grid_size:g} puts the points in cells up to index {top:.0f} along the widest axis (extent {extent:g}), "
            f"more than the 2**depth = {1 << depth} cells of depth={depth}; "
            + (f"increase depth to {needed}, " if needed <= MAX_DEPTH else "")
            + f"use grid_size >= {_ceil_sig(extent / ((1 << depth) - 1)):g}, or pass grid_size=None"
        )
    if alignment == "world":
        corner = low.astype(np.float64) * grid_size
        origin = corner[0].copy() if batch is None else np.where(present[:, None], corner, np.nan)
        return (grid, depth, grid_size, origin, b, kind) + (() if materialize else (None,))
    origin = lo[0].copy() if batch is None else np.where(present[:, None], lo, np.nan)
    if not materialize:
        return None, depth, grid_size, origin, b, kind, (pts, lo)
    grid = np.empty((n, 3), dtype=np.int64)
    K.quantize_kernel(pts, b, lo, grid_size, grid)
    return grid, depth, grid_size, origin, b, kind


def quantize(
    points: Any,
    grid_size: float | None = None,
    depth: int | None = None,
    batch: Any = None,
    *,
    cell_alignment: str = "cloud",
) -> Quantization:
    """Quantize points to integer grid cells: ``grid = floor((points - origin) / grid_size)``.

    ``origin`` is the minimum of the points over the whole cloud, or per cloud when ``batch`` is given, so
    every cloud starts at cell 0. With ``cell_alignment="world"`` (MT-PCR's serializer) the cells are instead
    ``floor(points / grid_size) - min(floor(points / grid_size))`` (per cloud), computed in the points'
    floating dtype: the grid lines sit at the multiples of ``grid_size`` and ``origin`` is the corner
    ``grid_size * min(floor(points / grid_size))``. The two alignments can put a point in different cells.

    Args:
        points: real coordinates, numpy array or torch tensor; NaN and inf are rejected.
        grid_size: cell side in the units of the points. None (then ``depth`` is required) fits the widest
            extent into ``2**depth`` cells: ``grid_size = extent / (2**depth - 1)`` (1.0 if the extent is 0).
        depth: None picks the smallest depth that holds the cells, ``max(1, bit_length(grid.max()))``. Given,
            it is checked that the cells fit (the error says which grid_size or depth would).
        batch: optional per-point cloud index (non-negative ints); one grid_size serves every cloud.
        cell_alignment: ``"cloud"`` (cells start at each cloud's minimum, float64 arithmetic) or ``"world"``
            (cells at the multiples of ``grid_size``, shifted to start at 0; needs a ``grid_size``); see
            :data:`CELL_ALIGNMENTS`.

    Returns:
        :class:`Quantization` ``(grid, depth, grid_size, origin)``; ``grid`` and ``origin`` are the kind
        of ``points`` (int64 and float64 tensors on its device for tensor input).

    Shape:
        - points: (N, 3)
        - batch: (N,)
        - grid: (N, 3)
        - origin: (3,), or (B, 3) with a batch

    Raises:
        TypeError: non-numeric points or batch, bad grid_size/depth types.
        ValueError: wrong shape, NaN/inf, non-positive grid_size, cells that need more than ``depth`` (or 21)
            levels, both grid_size and depth None, an unknown ``cell_alignment`` or ``"world"`` without a
            grid_size.

    Example:
        >>> import numpy as np
        >>> from pcreg.serialization import quantize
        >>> q = quantize(np.array([[0.0, 0.0, 0.0], [0.05, 0.01, 0.1]]), grid_size=0.02)
        >>> q.grid.tolist(), q.depth
        ([[0, 0, 0], [2, 0, 5]], 3)
        >>> pts = np.array([[0.03, 0.0, 0.0], [0.045, 0.0, 0.0]])
        >>> quantize(pts, grid_size=0.02).grid[:, 0].tolist()  # cells [0.03, 0.05), ...: one cell
        [0, 0]
        >>> quantize(pts, grid_size=0.02, cell_alignment="world").grid[:, 0].tolist()  # [0.02, 0.04), [0.04, 0.06)
        [0, 1]
    """
    grid, depth, grid_size, origin, _, kind = _quantize_np(points, grid_size, depth, batch, cell_alignment)
    return Quantization(kind.wrap(grid), depth, grid_size, kind.wrap(origin))


@dataclass(frozen=True, eq=False, repr=False)
class Serialization:
    """Result of :func:`serialize`: codes and permutations for ``k`` orders of ``N`` points.

    Attributes:
        codes: int64 codes, one row per order, with the batch prefix when a batch was given.
        order: the sorting permutations: ``x_serialized = x[order[i]]`` lists the points along order i.
        inverse: their inverses: ``x = x_serialized[inverse[i]]``, i.e. ``inverse[i][order[i]] = arange(N)``.
        depth: the depth of the codes.
        orders: the order names, one per row.
        grid_size: the cell side used to quantize.

    Shape:
        codes, order, inverse: (k, N), the kind of the input points (int64).
    """

    codes: Array
    order: Array
    inverse: Array
    depth: int
    orders: tuple[str, ...]
    grid_size: float

    def __repr__(self) -> str:
        k, n = tuple(self.codes.shape)
        return f"Serialization(orders={self.orders}, points={n}, depth={self.depth}, grid_size={self.grid_size:g})"


def serialize(
    points: Any,
    order: str | Sequence[str] = "z",
    grid_size: float | None = None,
    depth: int | None = 16,
    batch: Any = None,
    *,
    cell_alignment: str = "cloud",
) -> Serialization:
    """Quantize points, encode them along one or several orders and sort them (stably).

    Args:
        points: real coordinates, numpy array or torch tensor.
        order: one name from :data:`ORDERS` or a list/tuple of them (one row of the result each).
        grid_size: cell side in point units. The default None fits the cloud's widest extent into
            ``2**depth`` cells per axis (see :func:`quantize`); pass e.g. 0.02 for a metric grid (then
            ``depth=None`` picks the smallest depth that holds it).
        depth: curve depth, 1..21 (default 16), or None with a ``grid_size``.
        batch: optional per-point cloud index; codes carry it as a prefix so every cloud stays contiguous
            (cloud 0 first) in each order, and each cloud is quantized from its own minimum.
        cell_alignment: ``"cloud"`` or ``"world"`` (MT-PCR: ``floor(p / grid_size) - min``), see
            :func:`quantize`.

    Returns:
        :class:`Serialization`; the arrays are numpy for numpy input and int64 tensors on the input's
        device for tensor input. Sorting is stable: equal codes (points in one cell) keep their input order.

    Note:
        MT-PCR's serializer (Pointcept's) is ``cell_alignment="world"`` with ``depth=None`` (its depth is
        ``bit_length(grid.max())``; pcreg never goes below 1, which changes no code since all cells are then
        0) and sorts with ``torch.argsort``, which is not stable: the two orders can differ only among points
        with equal codes, i.e. in one grid cell. torch's CUDA sort is stable above 32 elements (bitonic sort
        up to 32), its CPU sort gives no tie guarantee. For ``"z"`` the codes do not depend on ``depth`` as
        long as the cells fit, for the Hilbert orders they do.

    Shape:
        - points: (N, 3)
        - batch: (N,)
        - codes, order, inverse: (k, N), k = number of orders (1 for a single str)

    Raises:
        TypeError, ValueError: as :func:`quantize` and :func:`encode`, and for an unknown or empty order.

    Example:
        >>> import numpy as np
        >>> from pcreg.serialization import serialize
        >>> pts = np.random.default_rng(0).random((1000, 3))
        >>> s = serialize(pts, order=("z", "hilbert"), depth=8)
        >>> s.codes.shape, s.orders
        ((2, 1000), ('z', 'hilbert'))
        >>> along = pts[s.order[1]]  # the points in Hilbert order
        >>> bool((along[s.inverse[1]] == pts).all())
        True
    """
    orders = _check_orders(order)
    grid, depth, grid_size, _, b, kind, fused = _quantize_np(points, grid_size, depth, batch, cell_alignment, materialize=False)
    _check_batch_budget(b, depth)
    n = b.shape[0] if b.shape[0] else (grid.shape[0] if grid is not None else fused[0].shape[0])
    k = len(orders)
    codes = np.empty((k, n), dtype=np.int64)
    perm = np.empty((k, n), dtype=np.int64)
    inverse = np.empty((k, n), dtype=np.int64)
    for i, name in enumerate(orders):
        curve, ia, ib, ic = _ORDER_SPEC[name]
        bits = None
        if grid is None and curve == "morton" and b.shape[0] == 0:
            # one pass from the points to the codes: the cells quantize would give, never stored; every code
            # is then below 2**(3 * depth), which spares the radix sort its search for the largest (where that
            # bound keeps it on its fastest path: 3 * depth - 8 top bits + index bits <= 63)
            K.quantize_morton_kernel(fused[0], fused[1], grid_size, ia, ib, ic, codes[i])
            bits = 3 * depth if 3 * depth - 8 + max(1, (n - 1).bit_length()) <= 63 else None
        else:
            if grid is None:
                grid = np.empty((n, 3), dtype=np.int64)
                K.quantize_kernel(fused[0], b, fused[1], grid_size, grid)
            _encode_np(grid, name, depth, b, out=codes[i])
        # perm[i] and inverse[i] double as the sort's scratch arrays before they are filled
        K.stable_argsort(codes[i], out=perm[i], scratch=inverse[i], bits=bits)
        K.inverse_permutation_kernel(perm[i], inverse[i])
    return Serialization(kind.wrap(codes), kind.wrap(perm), kind.wrap(inverse), depth, orders, grid_size)
