"""Neighbour search: KPConv-style padded radius neighbourhoods, k-nearest neighbours and a reusable kd-tree."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import numpy as np

from .._array import to_numpy
from ..validation import check_bool, check_same_device, check_scalar
from . import _kernels as K
from ._prep import (
    Prepared,
    check_grid_scale,
    cloud_ids,
    offsets_of,
    positive,
    prepare_lengths,
    prepare_pair_lengths,
    prepare_points,
)

__all__ = ["KDTree", "Neighbors", "knn", "radius_neighbors"]

NEIGHBOR_ORDERS = ("nearest", "index")
"""Values of :func:`radius_neighbors`' ``order``: the K nearest, or the first K by index (``ball_query``)."""

# Grid cells are a hair larger than the radius so that floating-point rounding of the cell coordinates
# can never hide a neighbour at distance <= radius outside the 27 visited cells.
_CELL_MARGIN = 1.0 + 1e-6
_MAX_CELLS_PER_AXIS = 1e9
_LEAF_SIZE = 16


class Neighbors(NamedTuple):
    """Neighbour indices and Euclidean distances, both (N, K); unpacks as a tuple.

    Rows list the nearest first, except after ``radius_neighbors(..., order="index")`` (support order).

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
    extent: float  # largest per-axis extent of a support cloud


def _build_grid(supports: np.ndarray, lengths: np.ndarray, radius: float) -> _Grid:
    offsets = offsets_of(lengths)
    lo, hi = K.cloud_bounds(supports, offsets)
    extent = float((hi - lo).max())
    check_grid_scale(extent, radius, "radius", "supports", _MAX_CELLS_PER_AXIS)
    cell = radius * _CELL_MARGIN
    table, keys, voxel_offsets, start, order, sorted_points = K.build_grid(
        supports, offsets, lo, cell, K.table_capacity(supports.shape[0])
    )
    return _Grid(offsets, lo, cell, table, keys, voxel_offsets, start, order, sorted_points, extent)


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


# Strategy of radius_neighbors(order="nearest"), chosen from the expected number of supports in the radius,
# estimated as pi * (mean number of supports in the radius-sized cell of a support): the uniform-grid
# gather (read every support of the 27 cells, sort them) while it is at most _RINGS_FROM * K, the ring
# search (keep the K nearest so far, skip the cells beyond the K-th) above, on a grid of cells radius / 2
# from _FINE_FROM * K on when the queries are dense enough to share the lookups of the 125 cells.
# All strategies give the same rows; the choice depends only on the data, never on the thread count.
_RINGS_FROM = 1.25
_FINE_FROM = 4.0
_FINE_MIN_QUERIES_PER_CELL = 16.0
STRATEGIES = ("gather", "rings", "rings2")


@functools.lru_cache(maxsize=None)
def _ring_offsets(s: int) -> tuple[np.ndarray, np.ndarray]:
    """Cell offsets within Chebyshev distance s, sorted by ring, that can come within s cells of a cell.

    Returns (offsets (M, 3) int64, ring_end (s + 1,) int64: ring m is ``offsets[ring_end[m - 1]:ring_end[m]]``).
    """
    r = np.arange(-s, s + 1)
    d = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    keep = (np.maximum(np.abs(d) - 1, 0) ** 2).sum(axis=1) <= s * s  # cell-to-cell gap <= s cells
    d = d[keep]
    ring = np.abs(d).max(axis=1)
    o = np.lexsort((d[:, 2], d[:, 1], d[:, 0], ring))
    d, ring = np.ascontiguousarray(d[o], dtype=np.int64), ring[o]
    end = np.searchsorted(ring, np.arange(s + 1), side="right").astype(np.int64)
    d.flags.writeable = False
    end.flags.writeable = False
    return d, end


def _choose_strategy(g: _Grid, groups, num_supports: int, num_queries: int, k: int) -> str:
    """The strategy of :func:`_radius_arrays` for K = k (see ``_RINGS_FROM``)."""
    counts = np.diff(g.start)
    expected = np.pi * float(np.dot(counts, counts)) / max(num_supports, 1)
    if expected <= _RINGS_FROM * k:
        return "gather"
    query_cells = groups[0].shape[0] - 1
    if expected >= _FINE_FROM * k and num_queries >= _FINE_MIN_QUERIES_PER_CELL * query_cells:
        return "rings2"
    return "rings"


def _radius_arrays(queries: np.ndarray, supports: np.ndarray, query_lengths: np.ndarray,
                   support_lengths: np.ndarray, r: float, k: int | None, by_index: bool,
                   strategy: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Rows of :func:`radius_neighbors` on validated float64 arrays: (indices int64, squared distances).

    ``strategy`` (one of ``STRATEGIES``, for tests; None chooses from the data) only changes the speed.
    """
    g = _build_grid(supports, support_lengths, r)
    groups = _group(queries, query_lengths, g)
    # the kernels test d2 <= r2; for floats, d2 < r * r is d2 <= the largest float below r * r
    r2 = float(np.nextafter(r * r, 0.0)) if by_index else r * r
    if k is None:
        k = int(K.radius_count(queries, *groups, g.origins, g.cell, r2, g.table, g.keys, g.voxel_offsets, g.start,
                               g.sorted_points).max()) if by_index else int(_count(queries, groups, g, r).max())
    ns = supports.shape[0]
    nq = queries.shape[0]
    idx = np.full((nq, k), ns, dtype=np.int64)
    d2 = np.full((nq, k), np.inf)
    if k == 0:
        return idx, d2
    if by_index:
        strategy = "gather"
    elif strategy is None:
        strategy = _choose_strategy(g, groups, ns, nq, k)
    elif strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
    if strategy == "gather":
        K.radius_search(
            queries, *groups, g.origins, g.cell, r2,
            g.table, g.keys, g.voxel_offsets, g.start, g.order, g.sorted_points,
            idx, d2, by_index,
        )
        return idx, d2
    # cells of r / 2 need twice as many cells per axis: too many (int32 cell coordinates) -> cells of r
    s = 2 if strategy == "rings2" and g.extent * 2 <= r * _MAX_CELLS_PER_AXIS else 1
    if s > 1:
        cell = g.cell / s
        table, keys, voxel_offsets, start, order, sorted_points = K.build_grid(
            supports, g.offsets, g.origins, cell, K.table_capacity(ns)
        )
        groups = K.group_queries(queries, offsets_of(query_lengths), g.origins, cell, K.table_capacity(nq))
        g = _Grid(g.offsets, g.origins, cell, table, keys, voxel_offsets, start, order, sorted_points, g.extent)
    ring_off, ring_end = _ring_offsets(s)
    K.radius_search_rings(
        queries, *groups, g.origins, g.cell, r2, ring_off, ring_end,
        g.table, g.keys, g.voxel_offsets, g.start, g.order, g.sorted_points, idx, d2,
    )
    return idx, d2


def radius_neighbors(
    queries: Any,
    supports: Any,
    radius: float,
    max_neighbors: int | None,
    *,
    query_lengths: Any = None,
    support_lengths: Any = None,
    return_distances: bool = False,
    order: str = "nearest",
) -> Any:
    """Supports within ``radius`` of each query, as a KPConv padded index array (nearest first by default).

    Two selection rules (``order``), both computed in float64, unique and deterministic:

    - ``"nearest"`` (default): a support ``s`` is a neighbour of query ``q`` when ``||s - q|| <= radius``
      (inclusive). Each row lists the neighbours sorted by distance, ties broken by the smaller index; when
      more than K neighbours exist, the K nearest are kept.
    - ``"index"``: the semantics of pytorch3d's ``ball_query``, which the MT-PCR / CAST code uses for every
      KPConv neighbourhood: a support is a neighbour when ``||s - q||^2 < radius^2`` (**strict**), and a
      row holds the **first K** neighbours in the order of the support cloud (increasing index), whatever
      their distances; so with more than K in the radius the kept ones depend on the order of the supports.
      The query itself counts like any support (when it is one, it is kept only if it is among the first
      K). pytorch3d compares in the points' dtype (float32 there); here it is float64, so a support within
      float32 rounding of the radius may be decided differently.

    Rows are padded with the shadow index ``len(supports)`` (distance ``inf``) after the neighbours found,
    in both orders (``ball_query`` pads with -1, which the authors' ``radius_search_gpu`` turns into this
    same shadow index), which lets KPConv gather from a feature array with one extra zero row.

    Packed batches: queries and supports are concatenated clouds described by ``query_lengths`` and
    ``support_lengths`` (one entry per cloud in both); a query of cloud b only sees the supports of cloud
    b. Indices stay global into the packed supports and the padding is the total number of supports.

    Implementation: a uniform grid of cells of edge ``radius`` over the supports (integer cell keys in an
    open-addressing hash, points counting-sorted by cell), each query scanning its 27 surrounding cells.
    When the radius is expected to hold many more supports than K (from the grid's occupancy), the
    nearest order instead reads the cells ring by ring around the query, skipping those beyond the K-th
    distance found so far, on cells of edge ``radius / 2`` when very crowded: the same rows, faster.
    Queries run in parallel (numba ``prange``), each row computed independently, so the output does not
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
        order: ``"nearest"`` (the K nearest, inclusive radius) or ``"index"`` (the first K in support order,
            strict radius: pytorch3d ``ball_query``, the authors' code); see above.

    Returns:
        ``indices`` (Nq, K) int64, or ``Neighbors(indices, distances)`` when ``return_distances`` (the
            distances of the listed neighbours, in row order). Torch input gives tensors on the queries'
            device, numpy input numpy arrays; distances are in the inputs' float dtype (float64 for
            integer input).

    Shape:
        - queries: (Nq, 3), supports: (Ns, 3)
        - indices, distances: (Nq, K), indices in [0, Ns] (Ns = padding)

    Raises:
        ValueError: NaN/inf, empty or misshaped points, non-positive radius or max_neighbors, lengths not
            summing to the number of points or describing different numbers of clouds, tensors on
            different devices, a radius too small for the supports' extent (> 1e9 cells per axis), or an
            unknown ``order``.
        TypeError: non-numeric input, non-integer max_neighbors, ``return_distances`` not a bool.

    Example:
        >>> import numpy as np
        >>> from pcreg.ops import radius_neighbors
        >>> sup = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.3, 0, 0]])
        >>> radius_neighbors(np.array([[0.1, 0, 0], [5.0, 0, 0]]), sup, 0.5, 3)
        array([[0, 2, 3],
               [3, 3, 3]])

        ``ball_query`` order: the first 2 within the radius by index, not the 2 nearest:

        >>> sup = np.array([[0.4, 0, 0], [0.3, 0, 0], [0.0, 0, 0], [0.5, 0, 0]])
        >>> radius_neighbors(np.zeros((1, 3)), sup, 0.5, 2), radius_neighbors(np.zeros((1, 3)), sup, 0.5, 2,
        ...                                                                    order="index")
        (array([[2, 1]]), array([[0, 1]]))
    """
    check_same_device(queries=queries, supports=supports)
    q = prepare_points(queries, "queries")
    s = prepare_points(supports, "supports")
    r = positive(radius, "radius")
    k = check_scalar(max_neighbors, "max_neighbors", kind=int, min=1, allow_none=True)
    return_distances = check_bool(return_distances, "return_distances")
    if order not in NEIGHBOR_ORDERS:
        raise ValueError(f"order must be one of {NEIGHBOR_ORDERS}, got {order!r}")
    ql, sl = prepare_pair_lengths(query_lengths, support_lengths, q.points.shape[0], s.points.shape[0])
    idx, d2 = _radius_arrays(q.points, s.points, ql, sl, r, k, order == "index")
    indices = q.kind.wrap(idx)
    if not return_distances:
        return indices
    return Neighbors(indices, q.wrap_float(np.sqrt(d2), np.result_type(q.dtype, s.dtype)))


class _Tree(NamedTuple):
    """The arrays of :func:`_kernels.kdtree_build` (one tree per packed cloud)."""

    perm: np.ndarray
    tree_points: np.ndarray
    node_range: np.ndarray
    node_child: np.ndarray
    node_box: np.ndarray
    roots: np.ndarray
    depth: int


def _build_tree(supports: np.ndarray, lengths: np.ndarray) -> _Tree:
    return _Tree(*K.kdtree_build(supports, offsets_of(lengths), _LEAF_SIZE))


def _search(t: _Tree, queries: np.ndarray, qcloud: np.ndarray, ns: int, k: int, bound2: float):
    """(indices int64, squared distances float64) of the k nearest within sqrt(bound2); padding (ns, inf)."""
    nq = queries.shape[0]
    idx = np.full((nq, k), ns, dtype=np.int64)
    d2 = np.full((nq, k), bound2)
    K.kdtree_knn(queries, qcloud, t.roots, t.perm, t.tree_points, t.node_range, t.node_child, t.node_box, t.depth,
                 idx, d2)
    if bound2 != np.inf:
        d2[idx == ns] = np.inf
    return idx, d2


def knn_arrays(
    queries: np.ndarray, supports: np.ndarray, k: int, query_lengths: np.ndarray, support_lengths: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """k nearest neighbours on validated float64 arrays: (indices int64, squared distances float64)."""
    return _search(_build_tree(supports, support_lengths), queries, cloud_ids(query_lengths), supports.shape[0], k,
                   np.inf)


class KDTree:
    """Exact nearest-neighbour index over a point cloud or a packed batch, built once and queried many times.

    One kd-tree per cloud (numba; median splits on the widest axis, leaves of 16 points, per-node bounding
    boxes), built in the constructor from a float64 copy of the points, so later changes to the input do not
    affect it. Queries follow :func:`knn` and :func:`radius_neighbors` exactly: rows sorted by distance,
    ties broken by the smaller index (the answer is unique and independent of the number of numba threads),
    padding index ``len(points)`` with distance ``inf``, indices global into the packed points, distances
    Euclidean, computed in float64 and returned in the inputs' float dtype. :func:`knn` is this class built
    and queried once.

    Queries run in parallel (numba ``prange``) and may come from any thread; the index is read-only after
    construction (no attribute can be set) and holds only numpy arrays, no reference to the input.

    Args:
        points: (N, 3) numpy array or torch tensor, the supports (any real dtype; validated: finite, not
            empty).
        lengths: (B,) sizes of packed clouds (summing to N, zeros allowed), or None for one cloud. A tree
            built with ``lengths`` must be queried with ``query_lengths`` (one entry per cloud), and one built
            without must be queried without.

    Shape:
        - points: (N, 3)
        - lengths: (B,)

    Raises:
        ValueError: NaN/inf, empty or misshaped points, lengths not summing to N.
        TypeError: non-numeric input.

    Examples:
        >>> import numpy as np
        >>> from pcreg.ops import KDTree
        >>> tree = KDTree(np.array([[0.0, 0, 0], [1.0, 0, 0], [3.0, 0, 0]]))
        >>> tree
        KDTree(num_points=3, num_clouds=1, dtype=float64)
        >>> idx, dist = tree.knn(np.array([[0.9, 0, 0], [2.2, 0, 0]]), 2)
        >>> idx, dist.round(3)
        (array([[1, 0],
               [2, 1]]), array([[0.1, 0.9],
               [0.8, 1.2]]))

        Neighbours beyond ``max_distance`` become padding (index 3, distance inf):

        >>> tree.knn(np.array([[0.9, 0, 0]]), 2, max_distance=0.5).indices
        array([[1, 3]])
        >>> tree.radius_neighbors(np.array([[0.5, 0, 0]]), 0.5, 3)
        array([[0, 1, 3]])
    """

    __slots__ = ("_tree", "_points", "_lengths", "_batched", "_dtype", "_device_probe", "_splits")

    def __init__(self, points: Any, *, lengths: Any = None) -> None:
        s = prepare_points(points, "points")
        ls = prepare_lengths(lengths, s.points.shape[0], "lengths")
        if np.may_share_memory(s.points, to_numpy(points)[0]):  # float64 input is not copied by the checks
            s = dataclasses.replace(s, points=s.points.copy())
        self._setup(s, ls, lengths is not None, points)

    @classmethod
    def _from_prepared(cls, s: Prepared, lengths: np.ndarray, batched: bool, source: Any = None) -> KDTree:
        """A tree over already validated supports (no second validation pass)."""
        self = object.__new__(cls)
        self._setup(s, lengths, batched, source)
        return self

    def _setup(self, s: Prepared, lengths: np.ndarray, batched: bool, source: Any) -> None:
        put = object.__setattr__
        put(self, "_points", s.points)
        put(self, "_lengths", lengths)
        put(self, "_batched", batched)
        put(self, "_dtype", s.dtype)
        # a 0-element tensor on the input's device, so queries on another device are refused as knn does
        put(self, "_device_probe", source.new_empty(0) if s.kind.torch and source is not None else None)
        tree = _build_tree(s.points, lengths)
        put(self, "_tree", tree)
        put(self, "_splits", K.kdtree_splits(tree.node_child, tree.node_box))  # split axes and gaps

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError(f"KDTree is read-only; build a new one to index other points (tried to set {name!r})")

    def __len__(self) -> int:
        return self._points.shape[0]

    @property
    def num_clouds(self) -> int:
        """Number of packed clouds (1 when built without ``lengths``)."""
        return self._lengths.shape[0]

    @property
    def lengths(self) -> np.ndarray:
        """(B,) int64 sizes of the packed clouds (a copy)."""
        return self._lengths.copy()

    def __repr__(self) -> str:
        return f"KDTree(num_points={len(self)}, num_clouds={self.num_clouds}, dtype={self._dtype})"

    # ---------------------------------------------------------------- queries

    def _prepare_queries(self, queries: Any, query_lengths: Any) -> tuple[Prepared, np.ndarray]:
        check_same_device(queries=queries, supports=self._device_probe)
        q = prepare_points(queries, "queries")
        if self._batched != (query_lengths is not None):
            raise ValueError(
                f"this KDTree was built with lengths ({self.num_clouds} packed clouds); pass query_lengths=..., one "
                "entry per cloud" if self._batched else
                "query_lengths was given but this KDTree was built for one cloud (no lengths); drop query_lengths "
                "or build the tree with lengths=..."
            )
        ql = prepare_lengths(query_lengths, q.points.shape[0], "query_lengths")
        if ql.shape[0] != self.num_clouds:
            raise ValueError(
                f"query_lengths must describe the tree's {self.num_clouds} clouds, got {ql.shape[0]} entries; pass "
                "one entry per cloud (0 for a cloud without queries)"
            )
        return q, ql

    def _neighbors(self, q: Prepared, ql: np.ndarray, k: int, bound2: float) -> Neighbors:
        idx, d2 = _search(self._tree, q.points, cloud_ids(ql), len(self), k, bound2)
        return Neighbors(q.kind.wrap(idx), q.wrap_float(np.sqrt(d2), np.result_type(q.dtype, self._dtype)))

    def knn(self, queries: Any, k: int, *, query_lengths: Any = None, max_distance: float | None = None) -> Neighbors:
        """The ``k`` nearest indexed points of each query, nearest first (the semantics of :func:`knn`).

        Args:
            queries: (Nq, 3) numpy array or torch tensor (on the device of the indexed tensor, if any).
            k: number of neighbours, >= 1 (may exceed the number of points).
            query_lengths: (B,) sizes of packed query clouds, required exactly when the tree was built with
                ``lengths``; a query of cloud b only sees cloud b.
            max_distance: if given (>= 0), neighbours farther than this become padding (index
                ``len(tree)``, distance ``inf``); inclusive, ``d <= max_distance`` is kept. It also prunes the
                search, so small values are faster.

        Returns:
            ``Neighbors(indices, distances)``, (Nq, k) each: int64 global indices and Euclidean distances in
                the inputs' float dtype, tensors on the queries' device for tensor queries.

        Shape:
            - queries: (Nq, 3)
            - indices, distances: (Nq, k)

        Raises:
            ValueError: bad queries or lengths (as :func:`knn`), k < 1, negative max_distance, queries on
                another device than the indexed tensor.
            TypeError: non-numeric input, non-integer k.

        Examples:
            >>> import numpy as np
            >>> from pcreg.ops import KDTree
            >>> tree = KDTree(np.array([[0.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0], [6.0, 0, 0]]), lengths=[2, 2])
            >>> tree.knn(np.array([[0.8, 0, 0], [0.8, 0, 0]]), 1, query_lengths=[1, 1]).indices
            array([[1],
                   [2]])
        """
        q, ql = self._prepare_queries(queries, query_lengths)
        k = check_scalar(k, "k", kind=int, min=1)
        bound2 = np.inf
        if max_distance is not None:
            r = check_scalar(max_distance, "max_distance", min=0.0)
            bound2 = r * r
        return self._neighbors(q, ql, k, bound2)

    def radius_neighbors(
        self,
        queries: Any,
        radius: float,
        max_neighbors: int | None,
        *,
        query_lengths: Any = None,
        return_distances: bool = False,
    ) -> Any:
        """Indexed points within ``radius`` of each query, padded, nearest first (:func:`radius_neighbors`).

        The same answer as :func:`radius_neighbors` (inclusive ``d <= radius``, K nearest kept, ties by
        index, shadow padding ``len(tree)``), found by a radius-bounded tree search instead of a grid built
        per call. For one-off KPConv neighbourhoods the free function is faster; this one reuses the index.

        Args:
            queries: (Nq, 3) numpy array or torch tensor.
            radius: search radius, > 0.
            max_neighbors: K, the number of columns (>= 1), or None for the largest neighbour count found.
            query_lengths: (B,) packed query sizes, exactly when the tree was built with ``lengths``.
            return_distances: also return the distances.

        Returns:
            ``indices`` (Nq, K) int64, or ``Neighbors(indices, distances)`` when ``return_distances``.

        Shape:
            - queries: (Nq, 3)
            - indices, distances: (Nq, K)

        Raises:
            ValueError: bad queries or lengths, non-positive radius or max_neighbors, another device.
            TypeError: non-numeric input, non-integer max_neighbors, ``return_distances`` not a bool.

        Examples:
            >>> import numpy as np
            >>> from pcreg.ops import KDTree
            >>> tree = KDTree(np.array([[0.0, 0, 0], [1.0, 0, 0], [0.3, 0, 0]]))
            >>> tree.radius_neighbors(np.array([[0.1, 0, 0], [5.0, 0, 0]]), 0.5, 3)
            array([[0, 2, 3],
                   [3, 3, 3]])
        """
        q, ql = self._prepare_queries(queries, query_lengths)
        r = positive(radius, "radius")
        k = check_scalar(max_neighbors, "max_neighbors", kind=int, min=1, allow_none=True)
        return_distances = check_bool(return_distances, "return_distances")
        if k is None:
            k = int(self._radius_counts(q.points, ql, r).max(initial=0))
        if k == 0:  # no neighbour anywhere: (Nq, 0), as radius_neighbors gives
            idx = np.empty((q.points.shape[0], 0), dtype=np.int64)
            d2 = np.empty((q.points.shape[0], 0))
            out = Neighbors(q.kind.wrap(idx), q.wrap_float(d2, np.result_type(q.dtype, self._dtype)))
        else:
            out = self._neighbors(q, ql, k, r * r)
        return out if return_distances else out.indices

    def _radius_counts(self, queries: np.ndarray, query_lengths: np.ndarray, radius: float) -> np.ndarray:
        t = self._tree
        out = np.empty(queries.shape[0], dtype=np.int64)
        K.kdtree_radius_count(queries, cloud_ids(query_lengths), t.roots, t.tree_points, t.node_range, t.node_child,
                              t.node_box, t.depth, radius * radius, out)
        return out

    def _track_nearest(self, points: np.ndarray, T: np.ndarray, bound2: float, reach2: float, moved: np.ndarray,
                       out_idx: np.ndarray, out_dist: np.ndarray, anchor: np.ndarray, cand: np.ndarray,
                       gap: np.ndarray) -> None:
        """Nearest indexed point of each of ``points`` moved by ``T``, within ``sqrt(bound2)``, for ICP.

        One cloud, validated float64 arrays, no conversion: ``moved`` (N, 3), ``out_idx`` (N,) int64 and
        ``out_dist`` (N,) are written; ``anchor`` (N, 3), ``cand`` (N, 2) int64 and ``gap`` (N,) are the
        state kept between calls (``gap`` filled with -1 before the first). The answers equal
        ``knn(moved, 1, max_distance=sqrt(bound2))``; see ``_kernels.kdtree_track_nearest`` for how the state
        makes repeated calls on slowly moving points cheap. ``reach2`` >= ``bound2`` is how far searches look.
        """
        t = self._tree
        dim, cut = self._splits
        K.kdtree_track_nearest(points, np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]),
                               self._points, int(t.roots[0]), t.perm, t.tree_points, t.node_range, t.node_child,
                               dim, cut, t.node_box, t.depth, bound2, reach2, moved, out_idx, out_dist, anchor,
                               cand, gap)


def knn(queries: Any, supports: Any, k: int, *, query_lengths: Any = None, support_lengths: Any = None) -> Neighbors:
    """The ``k`` nearest supports of each query, nearest first.

    Exact search with a kd-tree per support cloud (numba; queries in parallel, each row independent, so
    the result does not depend on the thread count). Rows are sorted by distance, ties broken by the
    smaller index (the answer is unique). When a cloud has fewer than ``k`` supports, rows are padded with
    index ``len(supports)`` and distance ``inf``. The tree is built on every call; to query the same
    supports repeatedly, build a :class:`KDTree` once.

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

    Examples:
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
    return KDTree._from_prepared(s, sl, support_lengths is not None)._neighbors(q, ql, k, np.inf)
