"""Point cloud operators for KPConv-style pipelines: grid subsampling (and :func:`downsample`, which also
keeps one representative input point per voxel), radius and k-nearest neighbours (and :class:`KDTree`, a
reusable index), normals, neighbour-limit calibration, and a voxel size estimated from the data
(:func:`estimate_voxel_size`). Numba kernels, numpy or torch in, the same kind out.

Every function but :func:`downsample` accepts a single cloud or a *packed batch* (clouds concatenated along
the first axis with a ``lengths`` array of their sizes); neighbourhoods and voxels never mix clouds, and indices are
global into the packed array. Index outputs are int64 (numpy, or torch on the input's device); float
outputs keep the input's float dtype. Results are deterministic and do not depend on the number of
numba threads.

Example:
    >>> import numpy as np
    >>> from pcreg.ops import grid_subsample, radius_neighbors
    >>> pts = np.random.default_rng(0).uniform(0, 1, (1000, 3))
    >>> sub = grid_subsample(pts, 0.1)
    >>> nbrs = radius_neighbors(sub.points, sub.points, 0.25, 32)
    >>> nbrs.shape[1]
    32
"""

from __future__ import annotations

from .calibration import calibrate_neighbor_limits
from .neighbors import KDTree, Neighbors, knn, radius_neighbors
from .normals import estimate_normals
from .subsample import Subsampled, downsample, grid_subsample
from .voxel import estimate_voxel_size

__all__ = [
    "KDTree",
    "Neighbors",
    "Subsampled",
    "calibrate_neighbor_limits",
    "downsample",
    "estimate_normals",
    "estimate_voxel_size",
    "grid_subsample",
    "knn",
    "radius_neighbors",
]
