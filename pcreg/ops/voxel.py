"""A working voxel size estimated from the data: :func:`estimate_voxel_size` (``voxel_size="auto"``)."""

from __future__ import annotations

from typing import Any

import numpy as np

from .._array import to_numpy
from ..validation import check_points, check_scalar

__all__ = ["AUTO_CELLS", "AUTO_POINTS_PER_VOXEL", "estimate_voxel_size"]

AUTO_CELLS = 5000
"""Occupied voxels that :func:`estimate_voxel_size` aims at in each cloud."""
AUTO_POINTS_PER_VOXEL = 1.5
"""The estimated voxel holds at least this many points of each cloud on average."""
_RELATIVE_TOLERANCE = 0.01  # the search stops when its bracket is this narrow (before rounding)
_FINEST = 2.0**-20  # lower end of the search, as a fraction of the cloud's diagonal (int32 voxel keys)


def estimate_voxel_size(*clouds: Any, cells: int = AUTO_CELLS,
                        points_per_voxel: float = AUTO_POINTS_PER_VOXEL) -> float:
    """A voxel size that suits ``clouds``, whatever their unit, extent and density.

    For each cloud of N points: the edge of the axis-aligned grid (anchored at the cloud's minimum corner,
    as :func:`grid_subsample`) on which its points occupy ``min(cells, N / points_per_voxel)`` voxels. A
    dense cloud thus gets about ``cells`` voxels, whatever its unit and extent; a sparse one (a depth frame,
    a cloud already downsampled) a voxel that still merges neighbours, ``points_per_voxel`` points per
    occupied voxel on average, so that every radius derived from it holds points. The result is the largest
    over the clouds (one voxel must suit both clouds of a pair), rounded to 3 significant digits.
    ``voxel_size="auto"`` of every Registrator calls it on the pair's source and target.

    The edge is found to 1 % on the log-log occupancy curve (bracketed from a surface guess, then regula
    falsi): a handful of voxel counts, each a linear pass of the hash kernel of :func:`grid_subsample`.

    Args:
        clouds: one or more (N, 3) arrays or tensors, in one unit.
        cells: occupied voxels to aim at, >= 1.
        points_per_voxel: the least mean number of points per occupied voxel, >= 1.

    Returns:
        The voxel edge, > 0, in the clouds' unit.

    Raises:
        ValueError: no clouds; a cloud with NaN/inf, fewer than 2 points, or all its points at one place;
            bad ``cells`` or ``points_per_voxel``.

    Example:
        >>> import numpy as np
        >>> from pcreg.ops import estimate_voxel_size
        >>> u, v = np.meshgrid(np.linspace(0, 10, 300), np.linspace(0, 10, 300))
        >>> plane = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], axis=1)  # 10 x 10, spacing 0.033
        >>> estimate_voxel_size(plane)  # 5000 voxels of about 100 / 5000 each: sqrt(0.02)
        0.143
        >>> estimate_voxel_size(plane * 1000)  # the same cloud in millimetres (the search stops within 1 %)
        144.0
        >>> u, v = np.meshgrid(np.linspace(0, 10, 50), np.linspace(0, 10, 50))
        >>> sparse = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], axis=1)  # 2500 points, spacing 0.2
        >>> estimate_voxel_size(sparse)  # 1.5 points per voxel: about 1667 voxels of 100 / 1667 each
        0.25
    """
    if not clouds:
        raise ValueError("estimate_voxel_size needs at least one cloud")
    cells = check_scalar(cells, "cells", kind=int, min=1)
    points_per_voxel = check_scalar(points_per_voxel, "points_per_voxel", min=1.0)
    edges = []
    for k, cloud in enumerate(clouds):
        name = "points" if len(clouds) == 1 else f"clouds[{k}]"
        pts = np.ascontiguousarray(to_numpy(check_points(cloud, name, min_points=2))[0], dtype=np.float64)
        diag = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
        if not diag > 0.0:
            raise ValueError(f"{name}: all its points are at one place; estimating a voxel size needs an extent "
                             "(pass voxel_size explicitly)")
        edges.append(_edge_for(pts, diag, min(float(cells), len(pts) / points_per_voxel)))
    return float(f"{max(edges):.3g}")


def _occupied(pts: np.ndarray, voxel: float) -> int:
    """Voxels of edge ``voxel`` (grid at the minimum corner) that hold points of ``pts``."""
    from . import _kernels as K

    offsets = np.array([0, len(pts)], dtype=np.int64)
    return int(K.voxelize(pts, offsets, pts.min(axis=0)[None], voxel, K.table_capacity(len(pts)))[1])


def _edge_for(pts: np.ndarray, diag: float, target: float) -> float:
    """The edge at which ``pts`` occupy ``target`` voxels (to 1 %; ``diag``: their bounding-box diagonal).

    Occupancy falls with the edge roughly as a power law: the root of ``log occupied(v) - log target`` is
    bracketed in ``log v`` by doubling steps from the surface guess ``diag / sqrt(target)``, then found by
    regula falsi with the Illinois modification.
    """
    f = lambda x: np.log(_occupied(pts, float(np.exp(x))) / target)  # noqa: E731
    finest, coarsest = np.log(diag * _FINEST), np.log(diag)
    x = min(max(np.log(diag / np.sqrt(target)), finest), coarsest)
    fx, step = f(x), np.log(2.0)
    if fx > 0:  # too fine: coarsen until at most `target` voxels (one voxel of edge `diag` holds every point)
        lo, f_lo = x, fx
        hi = min(x + step, coarsest)
        f_hi = f(hi)
        while f_hi > 0:
            lo, f_lo = hi, f_hi
            hi = min(hi + step, coarsest)
            f_hi = f(hi)
    else:
        hi, f_hi = x, fx
        lo = max(x - step, finest)
        f_lo = f(lo)
        while f_lo <= 0:
            if lo <= finest:
                return float(np.exp(lo))  # (near-)duplicate points: not even the finest grid separates them
            hi, f_hi = lo, f_lo
            lo = max(lo - step, finest)
            f_lo = f(lo)
    tol, side = np.log1p(_RELATIVE_TOLERANCE), 0
    while hi - lo > tol:
        x = lo + f_lo * (hi - lo) / (f_lo - f_hi)
        x = min(max(x, lo + 0.25 * tol), hi - 0.25 * tol)
        fx = f(x)
        if fx > 0:
            lo, f_lo = x, fx
            f_hi = f_hi / 2 if side == 1 else f_hi  # Illinois: the same end kept twice, halve its value
            side = 1
        else:
            hi, f_hi = x, fx
            f_lo = f_lo / 2 if side == -1 else f_lo
            side = -1
    return float(np.exp(hi))
