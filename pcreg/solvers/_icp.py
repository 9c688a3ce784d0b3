"""Iterative closest point: local rigid refinement, point-to-point or point-to-plane."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._array import ArrayKind, is_tensor, to_numpy
from ..exceptions import ConvergenceWarning
from ..validation import check_option, check_points, check_same_device, check_scalar, check_transform
from ._kabsch import _degeneracy, _kabsch_numpy, _singular_values

__all__ = ["IcpResult", "icp"]

_METHODS = ("point_to_point", "point_to_plane")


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


def _point_to_plane_step(p: np.ndarray, q: np.ndarray, n: np.ndarray) -> np.ndarray:
    """One linearised point-to-plane update (4, 4): minimise sum(((R p + t - q) . n)^2) for small rotations.

    The rotation is linearised about the centroid of ``p`` with its columns scaled by the cloud's RMS radius,
    so the 6x6 normal equations are well balanced; they are solved in float64 by an eigen-decomposition that
    leaves directions the data does not constrain (e.g. sliding along a plane) unchanged (minimum-norm step).
    """
    from ..geometry import _axis_angle_to_rotation_np

    c = p.mean(axis=0)
    pc = p - c
    scale = max(float(np.sqrt((pc * pc).sum(axis=1).mean())), 1e-12)
    r = ((p - q) * n).sum(axis=1)
    J = np.concatenate([np.cross(pc, n) / scale, n], axis=1)
    A = J.T @ J
    b = -J.T @ r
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
    inlier count unchanged. Running out of ``max_iterations``, or losing the correspondences needed for an
    update (fewer than 3, or a degenerate set), gives ``converged=False`` and a
    :class:`~pcreg.exceptions.ConvergenceWarning`; the transform reached so far is returned.

    The nearest-neighbour index over ``target`` is rebuilt by each :func:`pcreg.ops.knn` call (a kd-tree,
    O(M log M) per iteration).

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
    first = next((x for x in (source, target) if is_tensor(x)), None)
    kind = ArrayKind(torch=True, device=first.device) if first is not None else ArrayKind()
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

    def match(T):
        moved = src @ T[:3, :3].T + T[:3, 3]
        idx, dist = ops.knn(moved, tgt, 1)
        idx = np.asarray(idx)[:, 0]
        d = np.asarray(dist, dtype=np.float64)[:, 0]
        mask = d < max_dist
        rows = np.flatnonzero(mask)
        rmse = float(np.sqrt(np.mean(d[rows] ** 2))) if rows.size else math.inf
        return moved, rows, idx[rows], rmse

    moved, rows, cols, rmse = match(T)
    converged = False
    failure = None
    iterations = 0
    eps = float(np.finfo(np.float64).eps)
    while iterations < max_iterations:
        if rows.size < 3:
            failure = (
                f"only {rows.size} source point(s) lie within max_correspondence_distance={max_dist} of the target"
            )
            break
        p, q = moved[rows], tgt[cols]
        if method == "point_to_point":
            sv, scale = _singular_values(p[None], np.ones((1, p.shape[0])), np)
            if _degeneracy(sv, scale, eps)[0]:
                failure = f"the {rows.size} matched source points are collinear or coincident"
                break
            delta = _kabsch_numpy(p[None], q[None], None)[0]
        else:
            delta = _point_to_plane_step(p, q, normals[cols])
        T = delta @ T
        iterations += 1
        prev_rmse, prev_count = rmse, rows.size
        moved, rows, cols, rmse = match(T)
        cos = np.clip((np.trace(delta[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
        step = float(np.arccos(cos)) + float(np.linalg.norm(delta[:3, 3])) / max_dist
        same_rmse = rows.size == prev_count and abs(prev_rmse - rmse) <= tolerance * max(prev_rmse, 1e-300)
        if step < tolerance or same_rmse:
            converged = True
            break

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
