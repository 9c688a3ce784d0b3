"""Iterative closest point: local rigid refinement, point-to-point or point-to-plane."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._array import ArrayKind, to_numpy
from .._numba import jit
from ..exceptions import ConvergenceWarning
from ..geometry import _axis_angle_to_rotation_np, _invert_impl
from ..validation import check_option, check_points, check_same_device, check_scalar, check_transform
from ._kabsch import _degeneracy, _singular_values, _transform_from_moments

__all__ = ["IcpResult", "icp"]

_METHODS = ("point_to_point", "point_to_plane")
# The matching searches look this many max_correspondence_distance far, so that a source point with no target
# that close is known to stay unmatched while it moves less than the difference (see KDTree._track_nearest)
_REACH = 1.5


@dataclass(frozen=True)
class IcpResult:
    """Outcome of :func:`icp`.

    Attributes:
        transformation: refined ``T_target_source``, (4, 4) float64 (numpy, or a tensor on the input's device).
        fitness: fraction of source points whose nearest target point (under ``transformation``) is closer
            than ``max_correspondence_distance`` (Open3D's fitness).
        inlier_rmse: root mean square distance of those pairs (Open3D's inlier_rmse); inf when there are
            none (Open3D reports 0 there).
        num_iterations: number of transform updates made.
        converged: True when the tolerance was met within ``max_iterations``.
        correspondences: (M, 2) int64 (source index, target index) pairs within the distance under
            ``transformation``.
    """

    transformation: Any
    fitness: float
    inlier_rmse: float
    num_iterations: int
    converged: bool
    correspondences: Any


# Matched pairs are those with distance < max_correspondence_distance. The kernels below reduce them in a fixed
# (serial, index) order, so the result does not depend on the number of numba threads.


@jit
def _centroid_pass(moved, dist, max_dist):
    """Count, sum of squared distances, centroid and max |coordinate| of the matched moved points."""
    cnt = 0
    sd2 = 0.0
    sx = 0.0
    sy = 0.0
    sz = 0.0
    amax = 0.0
    for i in range(moved.shape[0]):
        d = dist[i]
        if d < max_dist:
            cnt += 1
            sd2 += d * d
            x = moved[i, 0]
            y = moved[i, 1]
            z = moved[i, 2]
            sx += x
            sy += y
            sz += z
            amax = max(amax, abs(x), abs(y), abs(z))
    c = np.zeros(3)
    if cnt > 0:
        c[0] = sx / cnt
        c[1] = sy / cnt
        c[2] = sz / cnt
    return cnt, sd2, c, amax


@jit
def _point_to_point_moments(moved, target, idx, dist, max_dist, cp):
    """Target centroid, centred source covariance Cpp and cross-covariance H = sum (p - p̄)(q - q̄)^T.

    The target centroid comes from a first pass; the second accumulates the centred products in scalars.
    """
    cnt = 0
    tx = 0.0
    ty = 0.0
    tz = 0.0
    for i in range(moved.shape[0]):
        if dist[i] < max_dist:
            j = idx[i]
            cnt += 1
            tx += target[j, 0]
            ty += target[j, 1]
            tz += target[j, 2]
    cq = np.zeros(3)
    if cnt > 0:
        cq[0] = tx / cnt
        cq[1] = ty / cnt
        cq[2] = tz / cnt
    c0 = cp[0]
    c1 = cp[1]
    c2 = cp[2]
    d0 = cq[0]
    d1 = cq[1]
    d2 = cq[2]
    h00 = h01 = h02 = h10 = h11 = h12 = h20 = h21 = h22 = 0.0
    s00 = s01 = s02 = s11 = s12 = s22 = 0.0
    for i in range(moved.shape[0]):
        if dist[i] < max_dist:
            j = idx[i]
            px = moved[i, 0] - c0
            py = moved[i, 1] - c1
            pz = moved[i, 2] - c2
            qx = target[j, 0] - d0
            qy = target[j, 1] - d1
            qz = target[j, 2] - d2
            h00 += px * qx
            h01 += px * qy
            h02 += px * qz
            h10 += py * qx
            h11 += py * qy
            h12 += py * qz
            h20 += pz * qx
            h21 += pz * qy
            h22 += pz * qz
            s00 += px * px
            s01 += px * py
            s02 += px * pz
            s11 += py * py
            s12 += py * pz
            s22 += pz * pz
    H = np.array([[h00, h01, h02], [h10, h11, h12], [h20, h21, h22]])
    Cpp = np.array([[s00, s01, s02], [s01, s11, s12], [s02, s12, s22]])
    return cq, Cpp, H


@jit
def _point_to_plane_system(moved, target, normals, idx, dist, max_dist, c):
    """Unscaled normal equations A (6, 6), b (6,) of J = [(p - c) x n, n], r = (p - q) . n; and sum |p - c|^2.

    Accumulated in scalars (the 21 entries of the upper triangle of A), one pass over the matched pairs.
    """
    c0 = c[0]
    c1 = c[1]
    c2 = c[2]
    a00 = a01 = a02 = a03 = a04 = a05 = 0.0
    a11 = a12 = a13 = a14 = a15 = 0.0
    a22 = a23 = a24 = a25 = 0.0
    a33 = a34 = a35 = 0.0
    a44 = a45 = 0.0
    a55 = 0.0
    b0 = b1 = b2 = b3 = b4 = b5 = 0.0
    ss = 0.0
    for i in range(moved.shape[0]):
        if dist[i] < max_dist:
            j = idx[i]
            mx = moved[i, 0]
            my = moved[i, 1]
            mz = moved[i, 2]
            px = mx - c0
            py = my - c1
            pz = mz - c2
            nx = normals[j, 0]
            ny = normals[j, 1]
            nz = normals[j, 2]
            r = (mx - target[j, 0]) * nx + (my - target[j, 1]) * ny + (mz - target[j, 2]) * nz
            ss += px * px + py * py + pz * pz
            j0 = py * nz - pz * ny
            j1 = pz * nx - px * nz
            j2 = px * ny - py * nx
            a00 += j0 * j0
            a01 += j0 * j1
            a02 += j0 * j2
            a03 += j0 * nx
            a04 += j0 * ny
            a05 += j0 * nz
            a11 += j1 * j1
            a12 += j1 * j2
            a13 += j1 * nx
            a14 += j1 * ny
            a15 += j1 * nz
            a22 += j2 * j2
            a23 += j2 * nx
            a24 += j2 * ny
            a25 += j2 * nz
            a33 += nx * nx
            a34 += nx * ny
            a35 += nx * nz
            a44 += ny * ny
            a45 += ny * nz
            a55 += nz * nz
            b0 -= j0 * r
            b1 -= j1 * r
            b2 -= j2 * r
            b3 -= nx * r
            b4 -= ny * r
            b5 -= nz * r
    A = np.array([
        [a00, a01, a02, a03, a04, a05],
        [a01, a11, a12, a13, a14, a15],
        [a02, a12, a22, a23, a24, a25],
        [a03, a13, a23, a33, a34, a35],
        [a04, a14, a24, a34, a44, a45],
        [a05, a15, a25, a35, a45, a55],
    ])
    return A, np.array([b0, b1, b2, b3, b4, b5]), ss


def _point_to_plane_step(c: np.ndarray, A: np.ndarray, b: np.ndarray, ss: float, count: int) -> np.ndarray:
    """One linearised point-to-plane update (4, 4): minimise sum(((R p + t - q) . n)^2) for small rotations.

    The rotation is linearised about the centroid ``c`` of the matched source points with its columns scaled by
    their RMS radius, so the 6x6 normal equations are well balanced; they are solved in float64 by an
    eigen-decomposition that leaves directions the data does not constrain (e.g. sliding along a plane)
    unchanged (minimum-norm step). ``A``, ``b`` are the unscaled normal equations, ``ss`` the sum of squared
    radii.
    """
    scale = max(math.sqrt(ss / count), 1e-12)
    D = np.array([1.0 / scale] * 3 + [1.0] * 3)
    A = A * D[:, None] * D[None, :]
    b = b * D
    lam, V = np.linalg.eigh(A)
    keep = lam > 1e-12 * max(lam[-1], 1e-300)
    x = V[:, keep] @ ((V[:, keep].T @ b) / lam[keep])
    omega, tau = x[:3] / scale, x[3:]
    R = _axis_angle_to_rotation_np(omega)
    # p -> R (p - c) + c + tau
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = c + tau - R @ c
    return T


def _surely_not_degenerate(Cpp: np.ndarray, count: int, amax: float) -> bool:
    """True when the matched source points are far from coincident or collinear (cheap test on the covariance).

    Singular values of the centred points are the square roots of the eigenvalues of ``Cpp``; float64 rounding
    of ``Cpp`` perturbs those by at most about ``count * eps * trace``, far below the margins used here. When
    this returns False the exact SVD test of :func:`pcreg.solvers.kabsch` decides.
    """
    lam = np.linalg.eigvalsh(Cpp)  # ascending
    scale2 = count * amax * amax
    return bool(lam[2] > 1e-20 * scale2 and lam[1] > 1e-6 * lam[2])


def _motion_size(delta: np.ndarray, scale: float) -> float:
    """Rotation angle (radians) plus translation length over ``scale`` of a rigid (4, 4) motion."""
    cos = min(max((delta[0, 0] + delta[1, 1] + delta[2, 2] - 1.0) / 2.0, -1.0), 1.0)
    return math.acos(cos) + math.sqrt(delta[0, 3] ** 2 + delta[1, 3] ** 2 + delta[2, 3] ** 2) / scale


def icp(
    source: Any,
    target: Any,
    init: Any = None,
    *,
    max_correspondence_distance: float,
    method: str = "point_to_point",
    max_iterations: int = 50,
    tolerance: float = 1e-6,
    target_normals: Any = None,
    normals_k: int = 16,
) -> IcpResult:
    """Refine ``T_target_source`` by iterative closest point, starting from ``init``.

    Each iteration matches every transformed source point to its nearest target point
    (:func:`pcreg.ops.knn`), keeps the pairs closer than ``max_correspondence_distance``, and updates the
    transform: by Kabsch on the pairs (``"point_to_point"``), or by one linearised small-angle least-squares
    step on the point-to-plane residuals ``(R s + t - q) . n_q`` (``"point_to_plane"``; 6x6 normal equations in
    float64, with a minimum-norm solution along unconstrained directions). It stops, converged, when the
    update is small (rotation angle in radians plus translation over ``max_correspondence_distance`` below
    ``tolerance``) or when the inlier RMSE changes by less than ``tolerance`` relative to itself with the
    inlier count unchanged, either against the iteration before or against the one before that (the
    objective has stopped falling: the correspondences flip between two sets, and the pose may still creep
    along a direction the residuals do not see), or when the estimate comes back to where it was two
    iterations before (a 2-cycle). Running out of ``max_iterations``, or losing the correspondences needed for an
    update (fewer than 3, or a degenerate set), gives ``converged=False`` and a
    :class:`~pcreg.exceptions.ConvergenceWarning`; the transform reached so far is returned.

    Implementation: the target is indexed once per call (a :class:`pcreg.ops.KDTree`; normals estimated once).
    Each iteration is one parallel numba pass that moves the source points and finds their nearest targets,
    then one serial pass that reduces the pairs to the 3x3 (Kabsch) or 6x6 (point-to-plane) system, so the
    result does not depend on the number of numba threads. The matching remembers, per source point, the two
    nearest targets where it was last searched: while the point has moved less than their distance gap allows,
    the triangle inequality proves the nearer one still nearest and the tree is not searched; otherwise it is,
    bounded by the remembered pair. The matches are exactly those of :func:`pcreg.ops.knn` at every iteration;
    only the time changes (late iterations, which move little, cost a fraction of a search).

    Args:
        source: source points.
        target: target points.
        init: initial ``T_target_source`` (rigid, checked), None for the identity.
        max_correspondence_distance: pairs farther apart than this are ignored (> 0, points' units).
        method: ``"point_to_point"`` or ``"point_to_plane"``.
        max_iterations: most updates (>= 1).
        tolerance: convergence tolerance (> 0), see above.
        target_normals: target normals for ``"point_to_plane"`` (normalised here); None estimates them with
            :func:`pcreg.ops.estimate_normals` from ``normals_k`` neighbours.
        normals_k: neighbours for the normal estimate (>= 3).

    Returns:
        :class:`IcpResult` (``transformation``, ``fitness``, ``inlier_rmse``, ``num_iterations``,
            ``converged``, ``correspondences``), with fitness and RMSE measured at the returned transformation.
            Tensors in give tensors out (transformation float64, correspondences int64).

    Shape:
        - source: (N, 3)
        - target: (M, 3)
        - init: (4, 4)
        - target_normals: (M, 3)
        - transformation: (4, 4); correspondences: (C, 2)

    Raises:
        ValueError: bad shapes, NaN/inf, non-rigid ``init``, unknown ``method``, parameters out of range,
            zero normals, tensors on different devices.
        TypeError: non-numeric inputs or parameters.

    Example:
        >>> import numpy as np
        >>> from pcreg.geometry import apply_transform, random_transform
        >>> rng = np.random.default_rng(0)
        >>> u, v = rng.uniform(-1, 1, size=(2, 2000))
        >>> src = np.stack([u, v, 0.3 * np.sin(3 * u) * np.cos(2 * v)], axis=1)  # a wavy surface
        >>> T = random_transform(rng=1, max_angle=5.0, max_translation=0.05)
        >>> res = icp(src, apply_transform(src, T), max_correspondence_distance=0.2)
        >>> res.converged, bool(np.abs(res.transformation - T).max() < 1e-4)
        (True, True)
    """
    check_same_device(source=source, target=target, init=init, target_normals=target_normals)
    kind = ArrayKind.of(source, target)
    src = check_points(to_numpy(source)[0], "source")
    tgt = check_points(to_numpy(target)[0], "target")
    T = np.eye(4) if init is None else check_transform(to_numpy(init)[0], "init")
    T = np.array(T, dtype=np.float64)
    max_dist = check_scalar(max_correspondence_distance, "max_correspondence_distance", min=0.0, include_min=False)
    method = check_option(method, "method", _METHODS)
    max_iterations = check_scalar(max_iterations, "max_iterations", kind=int, min=1)
    tolerance = check_scalar(tolerance, "tolerance", min=0.0, include_min=False)
    normals_k = check_scalar(normals_k, "normals_k", kind=int, min=3)

    from .. import ops

    normals = None
    if method == "point_to_plane":
        if target_normals is None:
            normals, _ = to_numpy(ops.estimate_normals(tgt, k=normals_k))
            normals = np.asarray(normals, dtype=np.float64)
        else:
            normals = check_points(to_numpy(target_normals)[0], "target_normals")
            if normals.shape != tgt.shape:
                raise ValueError(
                    f"target_normals must have one row per target point, shape {tgt.shape}, got {normals.shape}"
                )
        norm = np.linalg.norm(normals, axis=1)
        if (norm < 1e-12).any():
            i = int(np.flatnonzero(norm < 1e-12)[0])
            raise ValueError(
                f"target_normals has {int((norm < 1e-12).sum())} zero-length normal(s) (first in row {i}); "
                "drop those points or pass target_normals=None to estimate them"
            )
        normals = normals / norm[:, None]
    elif target_normals is not None:
        raise ValueError("target_normals is only used with method='point_to_plane'; drop it or change method")

    n_src = src.shape[0]
    src = np.ascontiguousarray(src, dtype=np.float64)
    tgt = np.ascontiguousarray(tgt, dtype=np.float64)
    tree = ops.KDTree(tgt)
    # search bound, inclusive; pairs count when strictly closer (d < max_dist), as in Open3D
    bound2 = max_dist * max_dist * (1.0 + 1e-12)
    moved = np.empty_like(src)
    idx = np.full(n_src, -1, dtype=np.int64)
    dist = np.empty(n_src)
    # where each point was last searched, its nearest candidates there, and how far the others are at least
    anchor = np.empty_like(src)
    cand = np.empty((n_src, 2), dtype=np.int64)
    gap = np.full(n_src, -1.0)

    def match(T):
        tree._track_nearest(src, T, bound2, _REACH**2 * bound2, moved, idx, dist, anchor, cand, gap)
        count, sd2, cp, amax = _centroid_pass(moved, dist, max_dist)
        rmse = math.sqrt(sd2 / count) if count else math.inf
        return count, rmse, cp, amax

    count, rmse, cp, amax = match(T)
    converged = False
    failure = None
    iterations = 0
    eps = float(np.finfo(np.float64).eps)
    T_before_last = None
    rmse_before_last, count_before_last = math.nan, -1
    while iterations < max_iterations:
        if count < 3:
            failure = f"only {count} source point(s) lie within max_correspondence_distance={max_dist} of the target"
            break
        if method == "point_to_point":
            cq, Cpp, H = _point_to_point_moments(moved, tgt, idx, dist, max_dist, cp)
            if not _surely_not_degenerate(Cpp, count, amax):
                p = moved[dist < max_dist]
                sv, scale = _singular_values(p[None], np.ones((1, p.shape[0])), np)
                if _degeneracy(sv, scale, eps)[0]:
                    failure = f"the {count} matched source points are collinear or coincident"
                    break
            delta = _transform_from_moments(cp[None], cq[None], H[None])[0]
        else:
            A, b, ss = _point_to_plane_system(moved, tgt, normals, idx, dist, max_dist, cp)
            delta = _point_to_plane_step(cp, A, b, ss, count)
        T_last, T = T, delta @ T
        iterations += 1
        prev_rmse, prev_count = rmse, count
        count, rmse, cp, amax = match(T)
        step = _motion_size(delta, max_dist)
        same_rmse = count == prev_count and abs(prev_rmse - rmse) <= tolerance * max(prev_rmse, 1e-300)
        same_rmse_2 = count == count_before_last and abs(rmse_before_last - rmse) <= tolerance * max(rmse, 1e-300)
        cycle = T_before_last is not None and _motion_size(T @ _invert_impl(T_before_last), max_dist) < tolerance
        if step < tolerance or same_rmse or same_rmse_2 or cycle:
            converged = True
            break
        T_before_last = T_last
        rmse_before_last, count_before_last = prev_rmse, prev_count

    rows = np.flatnonzero(dist < max_dist)
    cols = idx[rows]
    if not converged:
        why = failure or f"the tolerance {tolerance} was not met in max_iterations={max_iterations} iterations"
        warnings.warn(
            f"ICP did not converge: {why}; the returned transformation is the last estimate (converged=False). "
            "Start closer (init), raise max_correspondence_distance or max_iterations.",
            ConvergenceWarning,
            stacklevel=2,
        )
    corr = np.stack([rows, cols], axis=1).astype(np.int64)
    return IcpResult(
        transformation=kind.wrap(T),
        fitness=float(rows.size / n_src),
        inlier_rmse=rmse,
        num_iterations=iterations,
        converged=converged,
        correspondences=kind.wrap(corr),
    )
