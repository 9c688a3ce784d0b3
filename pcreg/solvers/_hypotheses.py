"""Local pose hypotheses from weighted correspondences, ranked by their weighted inlier count."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .._array import ArrayKind, to_numpy
from ..validation import check_points, check_same_device, check_scalar, check_weights
from ._kabsch import _degeneracy, _kabsch_numpy, _singular_values

__all__ = ["PoseHypotheses", "local_hypotheses"]

_EPS = float(np.finfo(np.float64).eps)
_SCORE_CHUNK = 1 << 22  # residuals scored per chunk (hypotheses x correspondences), to bound memory


@dataclass(frozen=True)
class PoseHypotheses:
    """Outcome of :func:`local_hypotheses`, best first.

    Attributes:
        transformations: (H, 4, 4) float64 ``T_target_source`` candidates (numpy, or tensors on the input's
            device), sorted by decreasing ``scores``; ties keep the order in which they were generated.
        scores: (H,) float64 weighted inlier counts ``sum_i w_i [||R s_i + t - q_i|| < inlier_threshold]``.
    """

    transformations: Any
    scores: Any


def _inliers(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, thr: float) -> np.ndarray:
    """(H, K) True where pair k (source (K, 3), target (K, 3)) is within ``thr`` under transform h (H, 4, 4)."""
    moved = src @ T[:, :3, :3].transpose(0, 2, 1) + T[:, None, :3, 3]
    return ((moved - tgt) ** 2).sum(-1) < thr * thr


def _scores(src: np.ndarray, tgt: np.ndarray, w: np.ndarray, T: np.ndarray, thr: float) -> np.ndarray:
    """Weighted inlier count (H,) of each transform T (H, 4, 4) over the pairs, weights (K,); chunked."""
    out = np.empty(T.shape[0])
    step = max(1, _SCORE_CHUNK // max(1, src.shape[0]))
    for a in range(0, T.shape[0], step):
        out[a:a + step] = _inliers(src, tgt, T[a:a + step], thr) @ w
    return out


def _solvable(src: np.ndarray, tgt: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(B,) True where the weighted source and target points (B, N, 3) determine a rotation."""
    ok = (w > 0).sum(-1) >= 3
    rows = np.flatnonzero(ok)
    if rows.size == 0:
        return ok
    for x in (src, tgt):
        sv, scale = _singular_values(x[rows], w[rows], np)
        ok[rows] &= _degeneracy(sv, scale, _EPS) == 0
    return ok


def local_hypotheses(
    source: Any,
    target: Any,
    weights: Any = None,
    *,
    inlier_threshold: float,
    neighbors: int = 16,
    num_hypotheses: int = 24,
    refine_iterations: int = 3,
) -> PoseHypotheses:
    """Candidate poses from spatially local groups of correspondences (local-to-global registration).

    One weighted Kabsch solve over all pairs can be pulled off by a consistent group of wrong matches (a
    facade matched one window over). Local-to-global registration (GeoTransformer's LGR) instead solves many
    small local problems and lets all the correspondences vote. Here:

    1. each pair ``i`` and its ``neighbors - 1`` nearest pairs (by target position) give a local weighted
       Kabsch solve, and all pairs together give the global one; groups whose points are coincident or
       collinear are skipped;
    2. every candidate is scored by its weighted inlier count over *all* pairs;
    3. the best ``num_hypotheses`` are refined: refit by weighted Kabsch on their inliers, at most
       ``refine_iterations`` times, a refit being kept only if it does not lower the score;
    4. they are returned sorted by score, best first.

    Choosing among them is left to the caller: the best score, or a check against the clouds (how
    :class:`pcreg.models.MTPCR` uses it, with the overlap of its dense points).

    Args:
        source: source points of the pairs (row i pairs with target row i).
        target: target points.
        weights: non-negative confidence of each pair (None: all ones).
        inlier_threshold: residual bound of an inlier, in the points' unit (> 0).
        neighbors: pairs per local group, the pair itself included (>= 3; capped at the number of pairs).
        num_hypotheses: candidates refined and returned (>= 1; fewer when fewer were solvable).
        refine_iterations: most refits per candidate (>= 0).

    Returns:
        :class:`PoseHypotheses`. Tensors in give float64 tensors out on the same device (no gradients).

    Shape:
        - source: (K, 3)
        - target: (K, 3)
        - weights: (K,)
        - transformations: (H, 4, 4), H <= num_hypotheses
        - scores: (H,)

    Raises:
        ValueError: fewer than 3 pairs, mismatched shapes, NaN/inf, negative weights, bad parameters, or no
            group (not even all pairs together) that determines a rotation.
        TypeError: non-numeric inputs or parameters.

    Example:
        >>> import numpy as np
        >>> from pcreg.geometry import apply_transform, random_transform
        >>> from pcreg.solvers import kabsch
        >>> rng = np.random.default_rng(0)
        >>> src = rng.uniform(-1, 1, size=(200, 3))
        >>> T = random_transform(rng=1)
        >>> tgt = apply_transform(src, T)
        >>> tgt[:80] += 0.5  # 40 % of the pairs shifted together
        >>> bool(np.allclose(kabsch(src, tgt), T))  # one global solve is pulled off
        False
        >>> hyp = local_hypotheses(src, tgt, inlier_threshold=0.05)
        >>> float(hyp.scores[0]), bool(np.allclose(hyp.transformations[0], T))
        (120.0, True)
    """
    check_same_device(source=source, target=target, weights=weights)
    kind = ArrayKind.of(source, target, weights)
    src = check_points(to_numpy(source)[0], "source", min_points=3).astype(np.float64)
    tgt = check_points(to_numpy(target)[0], "target", min_points=3).astype(np.float64)
    if src.shape != tgt.shape:
        raise ValueError(f"source and target must have the same shape (row i of source pairs with row i of "
                         f"target), got {src.shape} and {tgt.shape}")
    K = src.shape[0]
    w = np.ones(K) if weights is None else np.asarray(check_weights(to_numpy(weights)[0], K, "weights"),
                                                      dtype=np.float64)
    if w.ndim != 1:
        raise ValueError(f"weights must have shape ({K},), got {w.shape}")
    thr = check_scalar(inlier_threshold, "inlier_threshold", min=0.0, include_min=False)
    neighbors = check_scalar(neighbors, "neighbors", kind=int, min=3)
    num_hypotheses = check_scalar(num_hypotheses, "num_hypotheses", kind=int, min=1)
    refine_iterations = check_scalar(refine_iterations, "refine_iterations", kind=int, min=0)

    from ..ops import knn

    k = min(neighbors, K)
    groups = np.asarray(knn(tgt, tgt, k).indices)  # (K, k), the pair itself first
    # a tiny floor keeps groups of zero-weight pairs solvable (they then score by geometry alone)
    floor = max(float(w.max()), 1.0) * 1e-9
    gs, gt, gw = src[groups], tgt[groups], w[groups] + floor
    ok = _solvable(gs, gt, gw)
    T = _kabsch_numpy(gs[ok], gt[ok], gw[ok])
    if _solvable(src[None], tgt[None], (w + floor)[None])[0]:
        T = np.concatenate([_kabsch_numpy(src[None], tgt[None], (w + floor)[None]), T])
    if T.shape[0] == 0:
        raise ValueError("no group of pairs determines a rotation (all are coincident or collinear); pass at "
                         "least 3 non-collinear pairs")
    scores = _scores(src, tgt, w, T, thr)
    top = np.argsort(-scores, kind="stable")[:num_hypotheses]
    T, scores = T[top], scores[top]
    inside = _inliers(src, tgt, T, thr)  # (H, K), kept in step with T and scores
    active = np.ones(T.shape[0], dtype=bool)  # refined together; a candidate stops at its first rejected refit
    for _ in range(refine_iterations):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        Ti = T[idx]
        wi = w * inside[idx]  # (h, K) inlier weights
        ok = _solvable(np.broadcast_to(src, (idx.size, K, 3)), np.broadcast_to(tgt, (idx.size, K, 3)), wi)
        T_new = np.empty_like(Ti)
        T_new[ok] = _kabsch_numpy(np.broadcast_to(src, (int(ok.sum()), K, 3)),
                                  np.broadcast_to(tgt, (int(ok.sum()), K, 3)), wi[ok])
        inside_new = np.zeros((idx.size, K), dtype=bool)
        inside_new[ok] = _inliers(src, tgt, T_new[ok], thr)
        s_new = np.where(ok, inside_new @ w, -np.inf)
        keep = s_new >= scores[idx]
        moved_on = keep & ~np.all(np.isclose(T_new, Ti, rtol=0.0, atol=1e-12), axis=(1, 2))
        T[idx[keep]], scores[idx[keep]], inside[idx[keep]] = T_new[keep], s_new[keep], inside_new[keep]
        active[idx[~moved_on]] = False
    order = np.argsort(-scores, kind="stable")
    return PoseHypotheses(transformations=kind.wrap(T[order]), scores=kind.wrap(scores[order]))
