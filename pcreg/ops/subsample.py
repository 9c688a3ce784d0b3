"""Voxel-grid subsampling to barycentres (KPConv's ``grid_subsample``), single clouds or packed batches."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from . import _kernels as K
from ._prep import check_grid_scale, offsets_of, positive, prepare_lengths, prepare_points

__all__ = ["Subsampled", "grid_subsample"]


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
