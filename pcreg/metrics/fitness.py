"""Alignment quality without ground truth: fitness and inlier RMSE of an estimated pose (Open3D's
``evaluate_registration``), as the Registrators report them."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ._checks import _host_float, as_transforms, check_threshold
from ..validation import check_points

__all__ = ["evaluate_registration"]


def evaluate_registration(
    source: Any, target: Any, transformation: Any, max_correspondence_distance: float
) -> tuple[float, float, np.ndarray]:
    r"""Fitness, inlier RMSE and nearest-neighbour pairs of ``source`` moved by ``transformation`` onto ``target``.

    Each source point $p_i$ is moved by the estimate, $p_i' = R p_i + t$, and paired with its nearest target
    point $q_{j(i)}$ (exact k-d tree search, :func:`pcreg.ops.knn`). The pairs closer than $d$ =
    ``max_correspondence_distance`` are the inliers $I$:

    $\mathrm{fitness} = |I| / N$, $\qquad \mathrm{inlier\_rmse} = \sqrt{\tfrac{1}{|I|}\sum_{i \in I}
    \lVert p_i' - q_{j(i)} \rVert^2}$ (``inf`` when $I$ is empty),

    the quantities of Open3D's ``evaluate_registration`` and of :class:`~pcreg.registration.RegistrationResult`.
    No ground truth is needed: this measures how well the clouds agree under the estimate, not its error.

    Args:
        source: source points (N, 3); numpy or torch (computed in float64 on the host).
        target: target points (M, 3).
        transformation: the estimate ``T_target_source`` (4, 4), rigid.
        max_correspondence_distance: inlier distance ``d`` (> 0, strict: a pair at exactly ``d`` is an outlier).

    Returns:
        ``(fitness, inlier_rmse, pairs)``: fitness in [0, 1] (float), inlier RMSE (float, ``inf`` without
            inliers), and the (K, 2) int64 numpy array of inlier pairs (source index, target index), in source
            order.

    Shape:
        source: (N, 3), target: (M, 3), transformation: (4, 4) -> pairs (K, 2), K <= N.

    Raises:
        ValueError: wrong shapes (with a transpose hint), no points, NaN/inf, a non-rigid or batched
            transformation, ``max_correspondence_distance <= 0``.

    Examples:
        >>> import numpy as np
        >>> from pcreg.metrics import evaluate_registration
        >>> source = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
        >>> target = source[:2] + [0.0, 0.0, 0.1]
        >>> fitness, rmse, pairs = evaluate_registration(source, target, np.eye(4), 0.5)
        >>> round(fitness, 4), round(rmse, 4), pairs.tolist()
        (0.6667, 0.1, [[0, 0], [1, 1]])
    """
    from ..ops import knn

    src = check_points(_host_float(source, "source"), "source")
    tgt = check_points(_host_float(target, "target"), "target")
    T, batched = as_transforms(transformation, "transformation")
    if batched:
        raise ValueError(f"transformation must be one (4, 4) transform, got shape {T.shape}")
    T = T[0]
    distance = check_threshold(max_correspondence_distance, "max_correspondence_distance")
    idx, dist = knn(src @ T[:3, :3].T + T[:3, 3], tgt, 1)
    d = np.asarray(dist, dtype=np.float64)[:, 0]
    rows = np.flatnonzero(d < distance)
    rmse = float(np.sqrt(np.mean(d[rows] ** 2))) if rows.size else math.inf
    pairs = np.stack([rows, np.asarray(idx)[rows, 0]], axis=1)
    return rows.size / len(src), rmse, pairs
