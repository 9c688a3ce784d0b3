"""Surface normals by PCA of k-nearest-neighbour neighbourhoods."""

from __future__ import annotations

from typing import Any

import numpy as np

from .._array import is_tensor, to_numpy
from ..validation import check_array, check_same_device, check_scalar
from . import _kernels as K
from ._prep import cloud_ids, offsets_of, prepare_lengths, prepare_points
from .neighbors import knn_arrays

__all__ = ["estimate_normals"]


def estimate_normals(points: Any, k: int = 16, *, lengths: Any = None, viewpoint: Any = None) -> Any:
    """Unit normals from the principal axes of each point's k-nearest-neighbour neighbourhood.

    For every point, the covariance of its ``k`` nearest neighbours (the point itself included, same
    cloud only) is formed in float64 and the normal is the eigenvector of its smallest eigenvalue
    (closed-form 3x3 symmetric solver in numba). Degenerate neighbourhoods get a deterministic unit
    vector: collinear points a vector perpendicular to the line, coincident points ``(0, 0, 1)``.

    Orientation (the sign of each normal):

    - with ``viewpoint``: towards it, ``n . (viewpoint - p) >= 0`` (pass the sensor position for scans);
    - without: outwards from the centroid ``c`` of the point's cloud, ``n . (p - c) >= 0``, the usual
      choice for scanned objects; for point-to-plane ICP the sign does not matter.

    Args:
        points: (N, 3) numpy array or torch tensor; a packed batch when ``lengths`` is given.
        k: neighbourhood size, >= 3; clouds with fewer points use all of theirs.
        lengths: (B,) sizes of packed clouds, or None for one cloud. Neighbourhoods never cross clouds.
        viewpoint: (3,) point the normals should face, or (B, 3) one per cloud; None for the centroid rule.

    Returns:
        (N, 3) unit normals in the input's float dtype and array kind (device included).

    Shape:
        - points: (N, 3) -> normals (N, 3)
        - viewpoint: (3,) or (B, 3)

    Raises:
        ValueError: NaN/inf, empty or misshaped points, k < 3, lengths not summing to N, a viewpoint of
            the wrong shape, tensors on different devices.
        TypeError: non-numeric input or non-integer k.

    Example:
        >>> import numpy as np
        >>> from pcreg.ops import estimate_normals
        >>> g = np.stack(np.meshgrid(np.arange(5.0), np.arange(5.0)), -1).reshape(-1, 2)
        >>> plane = np.c_[g, np.zeros(25)]
        >>> estimate_normals(plane, 8, viewpoint=[0.0, 0.0, -1.0])[0]
        array([ 0.,  0., -1.])
    """
    if is_tensor(viewpoint):
        check_same_device(points=points, viewpoint=viewpoint)
    prep = prepare_points(points, "points")
    k = check_scalar(k, "k", kind=int, min=3)
    pts = prep.points
    n = pts.shape[0]
    lens = prepare_lengths(lengths, n, "lengths")
    idx, _ = knn_arrays(pts, pts, k, lens, lens)
    normals = K.pca_normals(pts, idx, n)
    cid = cloud_ids(lens)
    if viewpoint is None:
        offsets = offsets_of(lens)
        sums = np.add.reduceat(pts, offsets[:-1][lens > 0], axis=0) if n else np.zeros((0, 3))
        centroids = np.zeros((lens.shape[0], 3))
        centroids[lens > 0] = sums / lens[lens > 0, None]
        facing = np.einsum("ij,ij->i", normals, pts - centroids[cid])
    else:
        vp, _ = to_numpy(viewpoint)
        vp = check_array(vp, "viewpoint", ndim=(1, 2))
        nb = lens.shape[0]
        if vp.shape == (3,):
            vp = np.broadcast_to(vp, (nb, 3))
        elif vp.shape != (nb, 3):
            raise ValueError(
                f"viewpoint must have shape (3,) or (B, 3) with B = {nb} clouds, got {tuple(vp.shape)}"
                + ("; it looks transposed: pass viewpoint.T" if vp.shape == (3, nb) else "")
            )
        facing = np.einsum("ij,ij->i", normals, vp[cid] - pts)
    normals[facing < 0] *= -1.0
    return prep.wrap_float(normals)
