"""RANSAC on putative correspondences: robust rigid transform from (source index, target index) pairs."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._array import ArrayKind, to_numpy
from ..exceptions import ConvergenceWarning
from ..validation import (check_bool, check_correspondences, check_points, check_random_state, check_same_device,
                          check_scalar)
from ._kernels import FWORK, ransac_block
from ._kabsch import _degeneracy, _kabsch_numpy, _singular_values

__all__ = ["RansacResult", "ransac"]

# Iterations evaluated per parallel block. The adaptive stopping rule is checked between blocks, so results
# depend on this constant (fixed) but never on the number of threads.
_BLOCK = 1024


@dataclass(frozen=True)
class RansacResult:
    """Outcome of :func:`ransac`.

    Attributes:
        transformation: ``T_target_source``, (4, 4) float64 (numpy, or a tensor on the input's device). The
            identity when ``converged`` is False, and then it means nothing.
        inliers: (K,) boolean mask of the correspondences within ``distance_threshold`` under
            ``transformation`` (all False when not converged).
        num_inliers: number of inliers.
        num_iterations: hypotheses drawn (a multiple of the block size of 1024, or ``max_iterations``).
        converged: True when a transform with at least 3 inliers was found.
        inlier_rmse: root mean square residual of the inliers (inf when there are none).
    """

    transformation: Any
    inliers: Any
    num_inliers: int
    num_iterations: int
    converged: bool
    inlier_rmse: float


def _required_iterations(inlier_ratio: float, sample_size: int, confidence: float) -> float:
    """Standard adaptive bound: draws needed to hit an all-inlier sample with probability ``confidence``."""
    if confidence >= 1.0:
        return math.inf
    p_good = inlier_ratio**sample_size
    if p_good <= 0.0:
        return math.inf
    if p_good >= 1.0:
        return 1.0
    return math.ceil(math.log(1.0 - confidence) / math.log1p(-p_good))


def _failure(kind: ArrayKind, K: int, done: int, thr: float) -> RansacResult:
    warnings.warn(
        f"RANSAC found no hypothesis with at least 3 inliers within distance_threshold={thr} in {done} "
        "iterations; the returned identity means nothing (converged=False). Check the threshold (in the "
        "points' units) and the correspondences, relax edge_length_ratio, or raise max_iterations.",
        ConvergenceWarning,
        stacklevel=3,
    )
    return RansacResult(
        transformation=kind.wrap(np.eye(4)),
        inliers=kind.wrap(np.zeros(K, dtype=bool)),
        num_inliers=0,
        num_iterations=done,
        converged=False,
        inlier_rmse=math.inf,
    )


def _residual_mask(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, thr: float):
    d2 = np.square(src @ T[:3, :3].T + T[:3, 3] - tgt).sum(axis=1)
    return d2 < thr * thr, d2


def ransac(
    source: Any,
    target: Any,
    correspondences: Any = None,
    *,
    distance_threshold: float,
    max_iterations: int = 100_000,
    confidence: float = 0.999,
    sample_size: int = 3,
    edge_length_ratio: float | None = 0.9,
    distance_check: bool = True,
    random_state: Any = None,
    refine: bool = True,
    refine_iterations: int = 10,
) -> RansacResult:
    """Estimate ``T_target_source`` from putative correspondences with RANSAC.

    Each iteration draws ``sample_size`` distinct correspondences, optionally rejects the sample with the
    edge-length checker (pairwise distances within the source and within the target must agree up to
    ``edge_length_ratio``, like Open3D's ``CorrespondenceCheckerBasedOnEdgeLength``), fits a transform to it
    by Kabsch, optionally rejects it unless every sampled pair lies within ``distance_threshold``
    (``distance_check``, like Open3D's ``CorrespondenceCheckerBasedOnDistance``), and scores it by its inlier
    count (pairs with residual ``||R s + t - q|| < distance_threshold``). The best hypothesis is the one with
    most inliers, ties going to the earliest iteration. Iterations run in parallel blocks of 1024 and stop
    after the first block at which the standard bound ``log(1 - confidence) / log(1 - w^sample_size)``
    (``w`` the best inlier ratio so far) is met, or at ``max_iterations``.

    Determinism: the sample of iteration ``i`` is a counter-based hash of (seed, i), the seed drawn once from
    ``random_state``, so the same ``random_state`` gives the same result whatever the number of threads.

    With ``refine``, the best hypothesis is re-fitted by Kabsch on all its inliers, and the inliers recomputed,
    up to ``refine_iterations`` times while the inlier set changes; a refit that would lose inliers is
    rejected. When no hypothesis reaches 3 inliers, the result has ``converged=False`` and the identity (which
    then means nothing), and a :class:`~pcreg.exceptions.ConvergenceWarning` is emitted.

    Args:
        source: source points: the whole cloud indexed by ``correspondences[:, 0]``, or, when
            ``correspondences`` is None, the putative matches themselves (row i pairs with target row i).
        target: target points, indexed by ``correspondences[:, 1]`` (or paired row by row).
        correspondences: integer pairs (source index, target index), or None.
        distance_threshold: inlier residual bound, in the units of the points (> 0).
        max_iterations: most hypotheses drawn (>= 1).
        confidence: probability of drawing one all-inlier sample that the adaptive stop asks for, in (0, 1];
            1 disables early stopping.
        sample_size: correspondences per hypothesis (>= 3).
        edge_length_ratio: edge-length checker similarity in (0, 1], or None to disable it.
        distance_check: reject hypotheses under which a sampled pair is not an inlier.
        random_state: None, an int seed or a ``numpy.random.Generator``.
        refine: re-fit the best hypothesis on its inliers.
        refine_iterations: most refits (>= 1).

    Returns:
        :class:`RansacResult` (``transformation``, ``inliers``, ``num_inliers``, ``num_iterations``,
            ``converged``, ``inlier_rmse``). Tensors in give tensors out (transformation float64, inliers bool).

    Shape:
        - source: (N, 3)
        - target: (M, 3)
        - correspondences: (K, 2), or None with N == M == K
        - transformation: (4, 4)
        - inliers: (K,)

    Raises:
        ValueError: bad shapes, NaN/inf, indices out of range, fewer correspondences than ``sample_size``,
            parameters out of range, tensors on different devices.
        TypeError: non-numeric inputs or parameters.

    Example:
        >>> import numpy as np
        >>> from pcreg.geometry import apply_transform, random_transform
        >>> rng = np.random.default_rng(0)
        >>> src = rng.uniform(-1, 1, size=(200, 3))
        >>> T = random_transform(rng=1)
        >>> tgt = apply_transform(src, T)
        >>> tgt[:80] = rng.uniform(-1, 1, size=(80, 3))  # 40% outliers
        >>> res = ransac(src, tgt, distance_threshold=0.05, random_state=0)
        >>> res.converged, res.num_inliers, bool(np.allclose(res.transformation, T))
        (True, 120, True)
    """
    check_same_device(source=source, target=target, correspondences=correspondences)
    kind = ArrayKind.of(source, target)
    source = check_points(to_numpy(source)[0], "source")
    target = check_points(to_numpy(target)[0], "target")
    if correspondences is None:
        if source.shape[0] != target.shape[0]:
            raise ValueError(
                f"without correspondences, source and target must be paired row by row and so have the same "
                f"length, got {source.shape[0]} and {target.shape[0]}; pass correspondences (K, 2) otherwise"
            )
        src, tgt = source, target
    else:
        corr = check_correspondences(correspondences, source.shape[0], target.shape[0])
        src, tgt = source[corr[:, 0]], target[corr[:, 1]]
    thr = check_scalar(distance_threshold, "distance_threshold", min=0.0, include_min=False)
    max_iterations = check_scalar(max_iterations, "max_iterations", kind=int, min=1)
    confidence = check_scalar(confidence, "confidence", min=0.0, max=1.0, include_min=False)
    sample_size = check_scalar(sample_size, "sample_size", kind=int, min=3)
    ratio = check_scalar(edge_length_ratio, "edge_length_ratio", min=0.0, max=1.0, include_min=False, allow_none=True)
    refine_iterations = check_scalar(refine_iterations, "refine_iterations", kind=int, min=1)
    distance_check, refine = check_bool(distance_check, "distance_check"), check_bool(refine, "refine")
    rng = check_random_state(random_state)
    K = src.shape[0]
    if K < sample_size:
        what = "correspondences has" if correspondences is not None else "source and target have"
        raise ValueError(
            f"{what} only {K} pair(s); RANSAC with sample_size={sample_size} needs at least {sample_size}"
        )
    if K >= 2**32:
        raise ValueError(f"RANSAC supports fewer than 2**32 correspondences, got {K}")

    seed = np.uint64(rng.integers(0, 2**63 - 1))
    sx = np.ascontiguousarray(src.T)
    tx = np.ascontiguousarray(tgt.T)
    counts = np.empty(_BLOCK, dtype=np.int64)
    Rs = np.zeros((_BLOCK, 3, 3))
    ts = np.zeros((_BLOCK, 3))
    iwork = np.zeros((_BLOCK, 2 * sample_size), dtype=np.int64)
    fwork = np.zeros((_BLOCK, FWORK))
    edge = 0.0 if ratio is None else ratio
    best_count, best_T = -1, None
    done = 0
    while done < max_iterations:
        n = min(_BLOCK, max_iterations - done)
        ransac_block(
            sx, tx, seed, done, sample_size, thr * thr, edge, distance_check,
            counts[:n], Rs[:n], ts[:n], iwork[:n], fwork[:n],
        )
        j = int(np.argmax(counts[:n]))  # first maximum: the earliest iteration wins ties
        if counts[j] > best_count:
            best_count = int(counts[j])
            best_T = np.eye(4)
            best_T[:3, :3] = Rs[j]
            best_T[:3, 3] = ts[j]
        done += n
        if best_count >= sample_size and done >= _required_iterations(best_count / K, sample_size, confidence):
            break

    if best_count < 3:
        return _failure(kind, K, done, thr)

    T = best_T
    mask, d2 = _residual_mask(src, tgt, T, thr)
    if refine:
        for _ in range(refine_iterations):
            if mask.sum() < 3:
                break
            s_in, t_in = src[mask][None], tgt[mask][None]
            sv, scale = _singular_values(s_in, np.ones(s_in.shape[:2]), np)
            if _degeneracy(sv, scale, float(np.finfo(np.float64).eps))[0]:
                break
            T_new = _kabsch_numpy(s_in, t_in, None)[0]
            mask_new, d2_new = _residual_mask(src, tgt, T_new, thr)
            if mask_new.sum() < mask.sum():
                break
            same = bool(np.array_equal(mask_new, mask))
            T, mask, d2 = T_new, mask_new, d2_new
            if same:
                break
    num = int(mask.sum())
    if num < 3:
        return _failure(kind, K, done, thr)
    rmse = float(np.sqrt(d2[mask].mean()))
    return RansacResult(
        transformation=kind.wrap(T),
        inliers=kind.wrap(mask),
        num_inliers=num,
        num_iterations=done,
        converged=True,
        inlier_rmse=rmse,
    )
