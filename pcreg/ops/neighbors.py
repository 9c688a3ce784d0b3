"""Neighbour search: KPConv-style padded radius neighbourhoods and k-nearest neighbours (numba)."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from ..validation import check_same_device, check_scalar
from . import _kernels as K
from ._prep import (
    check_grid_scale,
    cloud_ids,
    offsets_of,
    positive,
    prepare_pair_lengths,
    prepare_points,
)

__all__ = ["Neighbors", "knn", "radius_neighbors"]

# Grid cells are a hair larger than the radius so that floating-point rounding of the cell coordinates
# can never hide a neighbour at distance <= radius outside the 27 visited cells.
_CELL_MARGIN = 1.0 + 1e-6
_MAX_CELLS_PER_AXIS = 1e9
_LEAF_SIZE = 16


class Neighbors(NamedTuple):
    """Neighbour indices and Euclidean distances, both (N, K), nearest first; unpacks as a tuple.

    Attributes:
        indices: (N, K) int64 global indices into the (packed) supports; padding is ``len(supports)``.
        distances: (N, K) Euclidean distances in the inputs' float dtype; padding is ``inf``.
    """

    indices: Any
    distances: Any


class _Grid(NamedTuple):
    offsets: np.ndarray
    origins: np.ndarray
    cell: float
    table: np.ndarray
    keys: np.ndarray
    voxel_offsets: np.ndarray
    start: np.ndarray
    order: np.ndarray
    sorted_points: np.ndarray


def _build_grid(supports: np.ndarray, lengths: np.ndarray, radius: float) -> _Grid:
    offsets = offsets_of(lengths)
    lo, hi = K.cloud_bounds(supports, offsets)
    check_grid_scale(float((hi - lo).max()), radius, "radius", "supports", _MAX_CELLS_PER_AXIS)
    cell = radius * _CELL_MARGIN
    table, keys, voxel_offsets, start, order, sorted_points = K.build_grid(
        supports, offsets, lo, cell, K.table_capacity(supports.shape[0])
    )
    return _Grid(offsets, lo, cell, table, keys, voxel_offsets, start, order, sorted_points)


def _group(queries: np.ndarray, lengths: np.ndarray, g: _Grid):
    """Queries grouped by the grid cell they fall in: (start, order, cells)."""
    return K.group_queries(queries, offsets_of(lengths), g.origins, g.cell, K.table_capacity(queries.shape[0]))


def _count(queries: np.ndarray, groups, g: _Grid, radius: float) -> np.ndarray:
    return K.radius_count(
        queries, *groups, g.origins, g.cell, radius * radius, g.table, g.keys, g.voxel_offsets, g.start, g.sorted_points
    )


def radius_counts(
    queries: np.ndarray, supports: np.ndarray, radius: float, query_lengths: np.ndarray, support_lengths: np.ndarray
) -> np.ndarray:
    """(Nq,) int64 number of supports (of the same cloud) within ``radius`` of each query; inputs validated."""
    g = _build_grid(supports, support_lengths, radius)
    return _count(queries, _group(queries, query_lengths, g), g, radius)


def radius_neighbors(
    queries: Any,
    supports: Any,
    radius: float,
    max_neighbors: int | None,
    *,
    query_lengths: Any = None,
    support_lengths: Any = None,
    return_distances: bool = False,
) -> Any:
    """Supports within ``radius`` of each query, as a KPConv padded index array (nearest first).

    A support ``s`` is a neighbour of query ``q`` when ``||s - q|| <= radius`` (inclusive, computed in
    float64). Each row lists the neighbours sorted by distance, ties broken by the smaller index, so the
    result is unique and deterministic; when more than K neighbours exist, the K nearest are kept. Rows are
    padded with the shadow index ``len(supports)`` (distance ``inf``), which lets KPConv gather from a
    feature array with one extra zero row.

    Packed batches: queries and supports are concatenated clouds described by ``query_lengths`` and
    ``support_lengths`` (one entry per cloud in both); a query of cloud b only sees the supports of cloud
    b. Indices stay global into the packed supports and the padding is the total number of supports.

    Implementation: a uniform grid of cells of edge ``radius`` over the supports (integer cell keys in an
    open-addressing hash, points counting-sorted by cell), each query scanning its 27 surrounding cells;
    queries run in parallel (numba ``prange``), each row computed independently, so the output does not
    depend on the thread count.

    Args:
        queries: (Nq, 3) numpy array or torch tensor.
        supports: (Ns, 3), same kind; tensors must share a device.
        radius: search radius, > 0.
        max_neighbors: K, the number of columns (>= 1), or None for K = the largest neighbour count found.
        query_lengths: (B,) sizes of the packed query clouds, or None (then ``support_lengths`` must be
            None too).
        support_lengths: (B,) sizes of the packed support clouds, or None.
        return_distances: also return the distances.

    Returns:
        ``indices`` (Nq, K) int64, or ``Neighbors(indices, distances)`` when ``return_distances``.
            Torch input gives tensors on the queries' device, numpy input numpy arrays; distances are in
            the inputs' float dtype (float64 for integer input).

    Shape:
        - queries: (Nq, 3), supports: (Ns, 3)
        - indices, distances: (Nq, K), indices in [0, Ns] (Ns = padding)

    Raises:
        ValueError: NaN/inf, empty or misshaped points, non-positive radius or max_neighbors, lengths not
            summing to the number of points or describing different numbers of clouds, tensors on
            different devices, or a radius too small for the supports' extent (> 1e9 cells per axis).
        TypeError: non-numeric input or non-integer max_neighbors.

    Example:
        >>> import numpy as np
        >>> from pcreg.ops import radius_neighbors
        >>> sup = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.3, 0, 0]])
        >>> radius_neighbors(np.array([[0.1, 0, 0], [5.0, 0, 0]]), sup, 0.5, 3)
        array([[0, 2, 3],
               [3, 3, 3]])
    """
    check_same_device(queries=queries, supports=supports)
    q = prepare_points(queries, "queries")
    s = prepare_points(supports, "supports")
    r = positive(radius, "radius")
    k = check_scalar(max_neighbors, "max_neighbors", kind=int, min=1, allow_none=True)
    ql, sl = prepare_pair_lengths(query_lengths, support_lengths, q.points.shape[0], s.points.shape[0])
    g = _build_grid(s.points, sl, r)
    groups = _group(q.points, ql, g)
    if k is None:
        k = int(_count(q.points, groups, g, r).max())
    ns = s.points.shape[0]
    idx = np.full((q.points.shape[0], k), ns, dtype=np.int64)
    d2 = np.full((q.points.shape[0], k), np.inf)
    K.radius_search(
        q.points, *groups, g.origins, g.cell, r * r,
        g.table, g.keys, g.voxel_offsets, g.start, g.order, g.sorted_points,
        idx, d2,
    )
    indices = q.kind.wrap(idx)
    if not return_distances:
        return indices
    return Neighbors(indices, q.wrap_float(np.sqrt(d2), np.result_type(q.dtype, s.dtype)))


def knn_arrays(
    queries: np.ndarray, supports: np.ndarray, k: int, query_lengths: np.ndarray, support_lengths: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """k nearest neighbours on validated float64 arrays: (indices int64, squared distances float64)."""
    perm, tree_points, node_range, node_child, node_box, roots, depth = K.kdtree_build(
        supports, offsets_of(support_lengths), _LEAF_SIZE
    )
    nq = queries.shape[0]
    idx = np.full((nq, k), supports.shape[0], dtype=np.int64)
    d2 = np.full((nq, k), np.inf)
    K.kdtree_knn(
        queries, cloud_ids(query_lengths), roots, perm, tree_points, node_range, node_child, node_box, depth, idx, d2
    )
    return idx, d2


def knn(queries: Any, supports: Any, k: int, *, query_lengths: Any = None, support_lengths: Any = None) -> Neighbors:
    """The ``k`` nearest supports of each query, nearest first.

    Exact search with a kd-tree per support cloud (numba; queries in parallel, each row independent, so
    the result does not depend on the thread count). Rows are sorted by distance, ties broken by the
    smaller index (the answer is unique). When a cloud has fewer than ``k`` supports, rows are padded with
    index ``len(supports)`` and distance ``inf``.

    Args:
        queries: (Nq, 3) numpy array or torch tensor.
        supports: (Ns, 3), same kind; tensors must share a device.
        k: number of neighbours, >= 1 (may exceed the number of supports).
        query_lengths: (B,) sizes of packed query clouds, or None (then ``support_lengths`` must be None).
        support_lengths: (B,) sizes of packed support clouds; a query of cloud b only sees cloud b.

    Returns:
        ``Neighbors(indices, distances)`` (a NamedTuple, so ``idx, dist = knn(...)`` works): indices
            (Nq, k) int64, global into the packed supports; distances (Nq, k) Euclidean (not squared),
            computed in float64 and returned in the inputs' float dtype (float64 for float64 or integer
            numpy input, float32 for float32). Torch input gives tensors on the queries' device.

    Shape:
        - queries: (Nq, 3), supports: (Ns, 3)
        - indices, distances: (Nq, k)

    Raises:
        ValueError: NaN/inf, empty or misshaped points, k < 1, lengths not summing or describing
            different numbers of clouds, tensors on different devices.
        TypeError: non-numeric input or non-integer k.

    Example:
        >>> import numpy as np
        >>> from pcreg.ops import knn
        >>> sup = np.array([[0.0, 0, 0], [1.0, 0, 0], [3.0, 0, 0]])
        >>> idx, dist = knn(np.array([[0.9, 0, 0]]), sup, 2)
        >>> idx, dist.round(3)
        (array([[1, 0]]), array([[0.1, 0.9]]))
    """
    check_same_device(queries=queries, supports=supports)
    q = prepare_points(queries, "queries")
    s = prepare_points(supports, "supports")
    k = check_scalar(k, "k", kind=int, min=1)
    ql, sl = prepare_pair_lengths(query_lengths, support_lengths, q.points.shape[0], s.points.shape[0])
    idx, d2 = knn_arrays(q.points, s.points, k, ql, sl)
    return Neighbors(q.kind.wrap(idx), q.wrap_float(np.sqrt(d2), np.result_type(q.dtype, s.dtype)))
