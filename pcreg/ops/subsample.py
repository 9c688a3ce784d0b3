"""Voxel-grid subsampling to barycentres (KPConv's ``grid_subsample``), single clouds or packed batches, and
:func:`downsample`, the same voxelization with one representative input point per voxel."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from .._array import to_numpy
from ..validation import check_points
from . import _kernels as K
from ._prep import check_grid_scale, offsets_of, positive, prepare_lengths, prepare_points

__all__ = ["Subsampled", "downsample", "grid_subsample"]


class Subsampled(NamedTuple):
    """Result of :func:`grid_subsample`.

    Attributes:
        points: (M, 3) voxel barycentres, in the input's float dtype and array kind.
        lengths: (B,) int64 number of voxels of each cloud (``[M]`` for a single cloud).
        inverse: (N,) int64 index into ``points`` of the voxel each input point fell in.
    """

    points: Any
    lengths: Any
    inverse: Any


def grid_subsample(points: Any, voxel_size: float, *, lengths: Any = None) -> Subsampled:
    """Replace the points of each occupied voxel by their barycentre (mean).

    The grid of each cloud is anchored at that cloud's minimum corner: point ``p`` of cloud ``b`` falls in
    voxel ``floor((p - min_b) / voxel_size)``. Barycentres are accumulated in float64 (in input order) and
    returned in the input's float dtype.

    Output order is **first occurrence**: voxels appear in the order in which the input first hits them,
    cloud after cloud, so the output is deterministic (it does not depend on the thread count or on a
    hash table's layout), the voxels of cloud ``b`` form the contiguous block ``lengths[b]``, and the
    voxel of input point 0 is output point 0. Runs serially in O(N) with an open-addressing hash of the
    integer voxel keys.

    Args:
        points: (N, 3) numpy array or torch tensor; a packed batch when ``lengths`` is given.
        voxel_size: voxel edge length, > 0, in the points' unit.
        lengths: (B,) sizes of the packed clouds, summing to N (0 allowed for an empty cloud), or None
            for a single cloud. Voxels never mix points of different clouds.

    Returns:
        ``Subsampled(points, lengths, inverse)``. For torch input all three are tensors on the input's
            device (barycentres in its dtype, the others int64); numpy otherwise.

    Shape:
        - points: (N, 3) -> points (M, 3), M <= N
        - lengths: (B,) -> lengths (B,)
        - inverse: (N,), values in [0, M)

    Raises:
        ValueError: NaN/inf or no points, wrong shape, non-positive ``voxel_size``, ``lengths`` not
            summing to N, or a voxel size too small for the extent (more than 1e9 voxels per axis).
        TypeError: non-numeric input.

    Example:
        >>> import numpy as np
        >>> from pcreg.ops import grid_subsample
        >>> pts = np.array([[0.0, 0, 0], [0.2, 0, 0], [1.2, 0, 0], [0.4, 0.2, 0]])
        >>> out = grid_subsample(pts, 0.5)
        >>> out.points
        array([[0.2       , 0.06666667, 0.        ],
               [1.2       , 0.        , 0.        ]])
        >>> out.inverse
        array([0, 0, 1, 0])
        >>> out.lengths
        array([2])
    """
    prep = prepare_points(points, "points")
    voxel = positive(voxel_size, "voxel_size")
    pts = prep.points
    lens = prepare_lengths(lengths, pts.shape[0], "lengths")
    offsets = offsets_of(lens)
    lo, hi = K.cloud_bounds(pts, offsets)
    check_grid_scale(float((hi - lo).max()), voxel, "voxel_size", "a cloud", 1e9)
    inverse, m, _, _, voxel_offsets = K.voxelize(pts, offsets, lo, voxel, K.table_capacity(pts.shape[0]))
    centres = K.barycenters(pts, inverse, m)
    return Subsampled(
        prep.wrap_float(centres),
        prep.kind.wrap(np.diff(voxel_offsets)),
        prep.kind.wrap(inverse),
    )


def downsample(points: Any, voxel_size: float | None) -> tuple[Any, Any]:
    """Voxel barycentres of ``points`` and, for each voxel, the index of its first input point.

    The barycentres are those of :func:`grid_subsample` (same voxels, same first-occurrence order). The
    representatives let results computed on the downsampled cloud (correspondences, say) index the input
    cloud: voxel ``j`` is represented by input point ``first[j]``, the first input point that fell in it.
    With ``voxel_size=None`` the points are returned as they are (after validation), with the identity
    index map. A single cloud; for a packed batch use :func:`grid_subsample` with ``lengths``.

    Args:
        points: (N, 3) numpy array or torch tensor.
        voxel_size: voxel edge length, > 0, in the points' unit; or None for no downsampling.

    Returns:
        ``(sub_points, first)``: the (M, 3) barycentres in the input's kind and float dtype, and the (M,)
            int64 index of each voxel's first input point (numpy, or a tensor on the input's device).

    Shape:
        - points: (N, 3) -> sub_points (M, 3), M <= N
        - first: (M,), values in [0, N), increasing

    Raises:
        ValueError: NaN/inf or no points, wrong shape, non-positive ``voxel_size`` (see :func:`grid_subsample`).
        TypeError: non-numeric input.

    Example:
        >>> import numpy as np
        >>> from pcreg.ops import downsample
        >>> pts = np.array([[0.1, 0.1, 0.1], [5.2, 0.0, 0.0], [0.3, 0.3, 0.3]])
        >>> sub, first = downsample(pts, 1.0)
        >>> sub.round(2).tolist(), first.tolist()
        ([[0.2, 0.2, 0.2], [5.2, 0.0, 0.0]], [0, 1])
    """
    host, kind = to_numpy(points)
    if voxel_size is None:
        n = check_points(host, "points", dtype=None).shape[0]
        return points, kind.wrap(np.arange(n, dtype=np.int64))
    sub = grid_subsample(points, voxel_size)
    inverse = to_numpy(sub.inverse)[0]
    # Voxels are numbered by first occurrence: voxel j first appears where the running maximum of inverse
    # reaches j, so the representatives are the positions where inverse exceeds every earlier entry.
    new = np.empty(len(inverse), dtype=bool)
    new[0] = True
    new[1:] = inverse[1:] > np.maximum.accumulate(inverse)[:-1]
    return sub.points, kind.wrap(np.flatnonzero(new).astype(np.int64, copy=False))
