"""Correspondences from descriptors: nearest neighbours in feature space, with a mutual filter."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from .._array import ArrayKind, to_numpy
from ..validation import check_array, check_bool, check_same_device, check_scalar

__all__ = ["mutual_matches"]

logger = logging.getLogger(__name__)


def _check_descriptors(x: Any, name: str) -> np.ndarray:
    x = check_array(to_numpy(x)[0], name, kind="float")
    if x.ndim != 2:
        hint = f"; for a single descriptor pass {name}[None, :]" if x.ndim == 1 else ""
        raise ValueError(f"{name} must have shape (N, C), got {tuple(x.shape)}{hint}")
    if x.shape[0] == 0 or x.shape[1] == 0:
        raise ValueError(f"{name} must hold at least one descriptor of at least one channel, got shape {x.shape}")
    return x


def _nearest(tree: Any, queries: np.ndarray) -> np.ndarray:
    return np.asarray(tree.query(queries, k=1, workers=-1)[1], dtype=np.int64)


def _match(fs: np.ndarray, ft: np.ndarray, mutual: bool, min_mutual: int) -> tuple[np.ndarray, bool]:
    """(K, 2) matches of validated descriptors and whether the mutual filter was applied."""
    from scipy.spatial import cKDTree

    # Measured on FPFH of 3k-10k points (33-D): cKDTree with all workers beats Open3D's KDTreeFlann, its
    # tensor NearestNeighborSearch and blocked brute force (BLAS), by 1.3-8x.
    forward = _nearest(cKDTree(ft, balanced_tree=False), fs)
    rows = np.arange(fs.shape[0], dtype=np.int64)
    if not mutual:
        return np.stack([rows, forward], axis=1), False
    # The reverse nearest neighbour is needed only for target points that some source point chose.
    hit = np.unique(forward)
    backward = np.full(ft.shape[0], -1, dtype=np.int64)
    backward[hit] = _nearest(cKDTree(fs, balanced_tree=False), ft[hit])
    keep = backward[forward] == rows
    if int(keep.sum()) >= min_mutual:
        return np.stack([rows[keep], forward[keep]], axis=1), True
    logger.warning(
        "only %d mutual matches (< min_mutual=%d): falling back to all %d one-way matches",
        int(keep.sum()), min_mutual, fs.shape[0],
    )
    return np.stack([rows, forward], axis=1), False


def mutual_matches(
    features_source: Any,
    features_target: Any,
    *,
    mutual: bool = True,
    min_mutual: int = 9,
) -> Any:
    """Match descriptors by nearest neighbour in feature space (Euclidean), optionally mutual only.

    Every source descriptor is paired with its nearest target descriptor (exact search, a kd-tree). With
    ``mutual``, a pair (i, j) is kept only when source ``i`` is also the nearest neighbour of target ``j``
    (the cross-check): fewer, much cleaner matches, and the result is symmetric (swapping the inputs
    swaps the columns). Mutual pairs can be very few on clouds that overlap little; when fewer than
    ``min_mutual`` survive, the filter is dropped and every one-way match is returned instead (logged as a
    warning; RANSAC on 3-point samples needs some slack: the default 9 is three samples' worth, the rule
    Open3D's feature-matching RANSAC applies too). Set ``min_mutual=0`` to never fall back.

    Ties (equal distances) go to one fixed candidate, so results are deterministic and do not depend on
    the number of threads.

    Args:
        features_source: (N, C) source descriptors, numpy or torch.
        features_target: (M, C) target descriptors, same C.
        mutual: keep mutual nearest neighbours only.
        min_mutual: fewest mutual matches accepted before falling back to one-way matches (>= 0).

    Returns:
        (K, 2) int64 (source index, target index) pairs sorted by source index; numpy, or a tensor on the
        inputs' device. Without ``mutual`` (or after the fallback) K = N.

    Shape:
        - features_source: (N, C)
        - features_target: (M, C)
        - output: (K, 2), K <= N

    Raises:
        ValueError: not 2-D, empty, NaN/inf, different C, ``min_mutual`` < 0, tensors on different devices.
        TypeError: non-numeric descriptors, a non-bool ``mutual``.

    Examples:
        >>> import numpy as np
        >>> from pcreg.features import mutual_matches
        >>> fs = np.array([[0.0, 0.0], [1.0, 0.0], [5.0, 5.0]])
        >>> ft = np.array([[1.1, 0.0], [0.1, 0.0], [0.2, 0.0]])
        >>> mutual_matches(fs, ft, mutual=False).tolist()
        [[0, 1], [1, 0], [2, 0]]
        >>> mutual_matches(fs, ft, min_mutual=0).tolist()
        [[0, 1], [1, 0]]
    """
    check_same_device(features_source=features_source, features_target=features_target)
    kind = ArrayKind.of(features_source, features_target)
    fs = _check_descriptors(features_source, "features_source")
    ft = _check_descriptors(features_target, "features_target")
    if fs.shape[1] != ft.shape[1]:
        raise ValueError(
            f"features_source and features_target must have the same number of channels, got "
            f"{fs.shape[1]} and {ft.shape[1]}; compute both with the same descriptor settings"
        )
    mutual = check_bool(mutual, "mutual")
    min_mutual = check_scalar(min_mutual, "min_mutual", kind=int, min=0)
    return kind.wrap(_match(fs, ft, mutual, min_mutual)[0])
