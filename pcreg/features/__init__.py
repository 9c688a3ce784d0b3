"""Hand-crafted local descriptors and matching in feature space.

- :func:`compute_fpfh`: Fast Point Feature Histograms (33 bins; numba kernels that reproduce Open3D's
  ``compute_fpfh_feature``), with radius normals (as Open3D's) when none are given.
- :func:`mutual_matches`: nearest neighbours in feature space, (source index, target index) pairs, with an
  optional mutual (cross-check) filter.

numpy arrays or torch tensors in, the same kind out. Nothing here imports Open3D.

Examples:
    >>> import numpy as np
    >>> from pcreg.features import compute_fpfh, mutual_matches
    >>> rng = np.random.default_rng(0)
    >>> pts = rng.normal(size=(400, 3))
    >>> pts /= np.linalg.norm(pts, axis=1, keepdims=True)  # a sphere
    >>> f = compute_fpfh(pts, radius=0.5)
    >>> f.shape, f.dtype
    ((400, 33), dtype('float64'))
    >>> mutual_matches(f, f).shape[1]
    2
"""

from __future__ import annotations

from .fpfh import compute_fpfh
from .matching import mutual_matches

__all__ = ["compute_fpfh", "mutual_matches"]
