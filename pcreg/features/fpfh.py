"""Fast Point Feature Histograms (FPFH) and radius normals: numba reproductions of Open3D's.

:func:`compute_fpfh` gives the descriptors of Open3D's ``compute_fpfh_feature`` and, without normals, the
normals of its ``estimate_normals``, both with ``KDTreeSearchParamHybrid(radius, max_nn)`` neighbourhoods,
computed by pcreg's own kernels (:mod:`pcreg.features._fpfh_kernels`) on :func:`pcreg.ops.radius_neighbors`
rows; Open3D is not imported (``_o3d_cloud`` serves the ``engine="open3d"`` registrator only).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .._array import ArrayKind, is_tensor, to_numpy
from ..validation import check_points, check_same_device, check_scalar

__all__ = ["compute_fpfh"]

#: Default ratio ``normal_radius / radius`` of :func:`compute_fpfh` (2 voxels against 5 in the usual recipe).
NORMAL_RADIUS_RATIO = 0.4


def _o3d_cloud(points: np.ndarray, normals: np.ndarray | None = None):
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if normals is not None:
        cloud.normals = o3d.utility.Vector3dVector(normals)
    return cloud


def _hybrid(points: np.ndarray, radius: float, max_nn: int):
    """Open3D's hybrid neighbourhoods: at most ``max_nn`` nearest points strictly within ``radius``.

    Returns ``(indices (N, max_nn), counts (N,), squared distances (N, max_nn))``: row i lists its
    ``counts[i]`` neighbours nearest first (the point itself first, ties to the smaller index), then padding.
    """
    from ..ops import radius_neighbors
    from . import _fpfh_kernels as FK

    idx = radius_neighbors(points, points, radius, max_nn)  # inclusive radius; hybrid_rows makes it strict
    counts, d2 = FK.hybrid_rows(points, idx, radius * radius)
    return idx, counts, d2


def _radius_normals(points: np.ndarray, radius: float, max_nn: int) -> np.ndarray:
    """Open3D's normals from at most ``max_nn`` neighbours within ``radius``, oriented outwards.

    The normals of Open3D's ``estimate_normals(KDTreeSearchParamHybrid(radius, max_nn))`` (its default
    fast eigensolver, covariance from raw second moments), computed in numba on the cloud centred on its
    centroid (raw moments lose digits far from the origin); fewer than 3 neighbours give (0, 0, 1).

    Open3D leaves the sign of each normal to its eigen-solver, which is not rotation-covariant: a rotated
    copy of a cloud gets different signs, so different FPFH. Here every normal is flipped to point away
    from the cloud's centroid (``n . (p - c) >= 0``), which rotates with the cloud.
    """
    from . import _fpfh_kernels as FK

    centred = np.ascontiguousarray(points - points.mean(axis=0))
    idx, counts, _ = _hybrid(centred, radius, max_nn)
    normals = FK.hybrid_normals(centred, idx, counts)
    flip = np.einsum("ij,ij->i", normals, centred) < 0
    normals[flip] *= -1.0
    return normals


def _check_normals(normals: Any, n: int) -> np.ndarray:
    normals = check_points(to_numpy(normals)[0], "normals", min_points=0)
    if normals.shape[0] != n:
        raise ValueError(f"normals must have one row per point, shape ({n}, 3), got {normals.shape}")
    norm = np.linalg.norm(normals, axis=1)
    bad = norm < 1e-12
    if bad.any():
        raise ValueError(
            f"normals has {int(bad.sum())} zero-length row(s) (first in row {int(np.flatnonzero(bad)[0])}); "
            "drop those points or pass normals=None to estimate them"
        )
    return normals / norm[:, None]


def compute_fpfh(
    points: Any,
    *,
    radius: float,
    max_nn: int = 100,
    normals: Any = None,
    normal_radius: float | None = None,
    normal_max_nn: int = 30,
) -> Any:
    """Fast Point Feature Histograms of every point (those of Open3D's ``compute_fpfh_feature``).

    Each descriptor histograms the angles between the point's normal and those of at most ``max_nn``
    neighbours within ``radius`` (11 bins for each of 3 angles, 33 in all: the point's own histogram plus
    the distance-weighted mean of its neighbours', so each third sums to 200 where the point has
    neighbours, 0 where it has none). Descriptors are invariant to rigid motions as
    long as the normals rotate with the cloud.

    Without ``normals``, they are estimated as Open3D's ``estimate_normals`` does, from at most
    ``normal_max_nn`` neighbours within ``normal_radius`` (default ``0.4 * radius``: 2 voxels against 5 in
    the usual recipe), and oriented away from the cloud's centroid, a rotation-covariant choice (Open3D's
    own signs are not).

    Neighbourhoods are Open3D's hybrid ones: at most ``max_nn`` nearest points at a distance strictly
    below ``radius``. Everything runs in pcreg's numba kernels (float64, on the cloud centred on its
    centroid) and reproduces Open3D's results (same bins; values equal up to rounding), without importing
    Open3D. The result is deterministic (it does not depend on the number of threads).

    Args:
        points: (N, 3) numpy array or torch tensor (any device; computed on the host).
        radius: feature neighbourhood radius (> 0, points' units); 5 voxel sizes is the usual choice.
        max_nn: most neighbours per feature neighbourhood (>= 1).
        normals: (N, 3) normals of ``points`` (normalised here), or None to estimate them.
        normal_radius: neighbourhood radius of the normal estimate; None for ``0.4 * radius``.
        normal_max_nn: most neighbours of the normal estimate (>= 3).

    Returns:
        (N, 33) float64 descriptors: numpy, or a tensor on the device of ``points``.

    Shape:
        - points: (N, 3)
        - normals: (N, 3)
        - output: (N, 33)

    Raises:
        ValueError: bad shape (with a transposed hint), no points, NaN/inf, radii not > 0, normals of the
            wrong shape or of zero length, tensors on different devices.
        TypeError: non-numeric points or parameters.

    Examples:
        >>> import numpy as np
        >>> from pcreg.features import compute_fpfh
        >>> from pcreg.geometry import apply_transform, random_transform
        >>> rng = np.random.default_rng(0)
        >>> pts = rng.normal(size=(2000, 3))
        >>> pts *= [1.0, 0.6, 0.3] / np.linalg.norm(pts, axis=1, keepdims=True)  # an ellipsoid's surface
        >>> f = compute_fpfh(pts, radius=0.25)
        >>> f.shape
        (2000, 33)
        >>> moved = compute_fpfh(apply_transform(pts, random_transform(rng=1)), radius=0.25)
        >>> bool(np.abs(moved - f).mean() < 0.01)  # rigid invariance (up to rounding at the radius)
        True
    """
    check_same_device(points=points, normals=normals)
    host, kind = to_numpy(points)
    if is_tensor(normals) and not kind.torch:
        kind = ArrayKind(torch=True, device=normals.device)
    pts = check_points(host, "points")
    radius = check_scalar(radius, "radius", min=0.0, include_min=False)
    max_nn = check_scalar(max_nn, "max_nn", kind=int, min=1)
    normal_radius = check_scalar(normal_radius, "normal_radius", min=0.0, include_min=False, allow_none=True)
    normal_max_nn = check_scalar(normal_max_nn, "normal_max_nn", kind=int, min=3)
    if normals is None:
        r = NORMAL_RADIUS_RATIO * radius if normal_radius is None else normal_radius
        nrm = _radius_normals(pts, r, normal_max_nn)
    else:
        nrm = _check_normals(normals, pts.shape[0])
    return kind.wrap(_fpfh(pts, nrm, radius, max_nn))


def _fpfh(points: np.ndarray, normals: np.ndarray, radius: float, max_nn: int) -> np.ndarray:
    """FPFH of validated float64 points with unit normals (no checks): Open3D's, in numba."""
    from . import _fpfh_kernels as FK

    centred = np.ascontiguousarray(points - points.mean(axis=0))
    normals = np.ascontiguousarray(normals, dtype=np.float64)
    idx, counts, d2 = _hybrid(centred, radius, max_nn)
    return FK.fpfh(FK.spfh(centred, normals, idx, counts), idx, d2, counts)
