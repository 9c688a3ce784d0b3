"""Correspondence metrics: inlier ratio, feature-match recall, patch inlier ratio, patch-matching recall.

Correspondences are given as two aligned point arrays: row k of ``source_points`` is matched to row k of
``target_points`` (gather them from index pairs with ``source[corr[:, 0]]``, ``target[corr[:, 1]]``). The
residual of a correspondence under the ground truth is $r_k = \\lVert T_{gt}\\, p_k - q_k \\rVert$.
Inputs may be numpy arrays or torch tensors; results are Python floats.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from ._checks import _host_float, as_transforms, check_scenes, check_threshold, scene_mean
from ..validation import check_array, check_points, check_scalar

__all__ = ["inlier_ratio", "feature_match_recall", "patch_inlier_ratio", "patch_matching_recall"]


def _residuals(source_points: Any, target_points: Any, T_gt: Any, src_name: str, tgt_name: str) -> np.ndarray:
    p = check_points(_host_float(source_points, src_name), src_name, min_points=0)
    q = check_points(_host_float(target_points, tgt_name), tgt_name, min_points=0)
    if p.shape[0] != q.shape[0]:
        raise ValueError(
            f"{src_name} and {tgt_name} must hold one row per correspondence, got {p.shape[0]} and {q.shape[0]} rows"
        )
    T, batched = as_transforms(T_gt, "T_gt")
    if batched:
        raise ValueError(f"T_gt must be one (4, 4) transform for this pair, got shape {T.shape}")
    T = T[0]
    return np.linalg.norm(p @ T[:3, :3].T + T[:3, 3] - q, axis=1)


def inlier_ratio(
    source_points: Any,
    target_points: Any,
    T_gt: Any,
    *,
    threshold: float = 0.1,
    scores: Any = None,
    top_k: int | None = None,
    min_relative_score: float | None = None,
) -> float:
    r"""Inlier ratio (IR): the fraction of correspondences whose residual under the ground truth is below a threshold.

    $\mathrm{IR} = \frac{1}{|C|}\sum_{k \in C} \mathbb{1}\big[\lVert T_{gt}\, p_k - q_k \rVert < \tau\big]$,
    with $\tau$ = ``threshold`` (0.1 m on 3DMatch) and $C$ all correspondences, or, with ``scores``, CAST's
    IR@n selection: the ``top_k`` = n most confident correspondences, of which only those with
    ``score > min_relative_score * max(score)`` are kept (CAST: n ∈ {250, 500, 1000, 2500, 5000} and 0.1).
    Both selections commute (the maximum score is always among the top n). When fewer than ``top_k``
    correspondences exist, all are used.

    An empty selection (no correspondences, or none above the relative score) has IR = 0.0, so
    `feature_match_recall` counts the pair as a failure.

    Args:
        source_points: source end of each correspondence (K, 3).
        target_points: target end of each correspondence (K, 3).
        T_gt: ground-truth transform (4, 4), ``target ≈ T_gt · source``.
        threshold: inlier distance (input units), > 0.
        scores: confidence of each correspondence (K,); needed by ``top_k`` and ``min_relative_score``.
        top_k: keep the ``top_k`` highest-scoring correspondences (ties keep the earlier rows).
        min_relative_score: keep correspondences with ``score > min_relative_score * max(score)``; in [0, 1];
            scores must then be non-negative.

    Returns:
        float in [0, 1].

    Shape:
        source_points, target_points: (K, 3). T_gt: (4, 4). scores: (K,).

    Raises:
        ValueError: wrong shapes (with a transpose hint), row counts that differ, NaN/inf, non-rigid T_gt,
            threshold <= 0, top_k < 1, ``top_k``/``min_relative_score`` without ``scores``, negative scores
            with ``min_relative_score``.

    Examples:
        >>> import numpy as np
        >>> src = np.zeros((5, 3))
        >>> tgt = np.array([[0.0, 0, 0], [0.05, 0, 0], [0.2, 0, 0], [0, 0.5, 0], [0, 0, 0.09]])
        >>> inlier_ratio(src, tgt, np.eye(4), threshold=0.1)
        0.6
    """
    threshold = check_threshold(threshold, "threshold")
    res = _residuals(source_points, target_points, T_gt, "source_points", "target_points")
    k = res.shape[0]
    if top_k is not None:
        top_k = check_scalar(top_k, "top_k", kind=int, min=1)
    if min_relative_score is not None:
        min_relative_score = check_scalar(min_relative_score, "min_relative_score", kind=float, min=0.0, max=1.0)
    if scores is None:
        if top_k is not None or min_relative_score is not None:
            raise ValueError(
                "top_k and min_relative_score select correspondences by confidence: pass scores=(K,) as well"
            )
        keep = np.arange(k)
    else:
        s = check_array(_host_float(scores, "scores"), "scores", kind="float")
        if s.ndim != 1 or s.shape[0] != k:
            raise ValueError(f"scores must have one value per correspondence, shape ({k},), got {tuple(s.shape)}")
        keep = np.argsort(-s, kind="stable")
        if top_k is not None:
            keep = keep[:top_k]
        if min_relative_score is not None and k:
            if (s < 0).any():
                raise ValueError(
                    f"min_relative_score compares scores with a fraction of their maximum, so scores must be "
                    f"non-negative, got a minimum of {float(s.min())}"
                )
            keep = keep[s[keep] > min_relative_score * s.max()]
    if keep.size == 0:
        return 0.0
    return float(np.mean(res[keep] < threshold))


def _threshold_recall(values: Any, threshold: Any, scenes: Any, name: str) -> float:
    threshold = check_threshold(threshold, "threshold", max=1.0)
    v = check_array(_host_float(values, name), name, ndim=1, kind="float")
    if v.shape[0] == 0:
        raise ValueError(f"{name} is empty; pass one value per pair")
    if (v < 0).any() or (v > 1).any():
        bad = int(np.flatnonzero((v < 0) | (v > 1))[0])
        raise ValueError(f"{name} must be ratios in [0, 1], got {float(v[bad])} at index {bad}")
    scene_list = None if scenes is None else check_scenes(scenes, v.shape[0])
    return scene_mean(v > threshold, scene_list)


def feature_match_recall(inlier_ratios: Any, threshold: float = 0.05, *, scenes: Sequence[Any] | None = None) -> float:
    r"""Feature-match recall (FMR): the fraction of pairs whose inlier ratio exceeds ``threshold``.

    $\mathrm{FMR} = \frac{1}{B}\sum_b \mathbb{1}[\mathrm{IR}_b > \tau_2]$, $\tau_2$ = 0.05. With ``scenes``, the
    mean is taken per scene and then over scenes (GeoTransformer's ``eval.py``; CAST's
    ``evaluate_IR_FMR.py`` averages over pairs). Note: CAST's training-time evaluator used IR > 0.1 until
    commit 56ed94e (Feb 2025), and the MT-PCR fork still does; pass ``threshold=0.1`` to reproduce it.
    GeoTransformer compares with ``>=``; ties at exactly 0.05 are the only difference.

    Args:
        inlier_ratios: one inlier ratio per pair (B,), in [0, 1] (see `inlier_ratio`).
        threshold: $\tau_2$, in (0, 1].
        scenes: optional scene label per pair.

    Returns:
        float in [0, 1].

    Shape:
        inlier_ratios: (B,).

    Raises:
        ValueError: empty input, values outside [0, 1], NaN, threshold outside (0, 1], scene count mismatch.

    Examples:
        >>> feature_match_recall([0.5, 0.04, 0.06, 0.0])
        0.5
    """
    return _threshold_recall(inlier_ratios, threshold, scenes, "inlier_ratios")


def patch_inlier_ratio(source_nodes: Any, target_nodes: Any, T_gt: Any, *, radius: float = 0.15) -> float:
    r"""Patch inlier ratio (PIR): the fraction of coarse node correspondences that are true under the ground truth.

    $\mathrm{PIR} = \frac{1}{K}\sum_k \mathbb{1}\big[\lVert T_{gt}\, p_k - q_k \rVert < \rho\big]$ over the
    node correspondences $(p_k, q_k)$. This is CAST's definition: a node correspondence counts when its
    ground-truth node overlap $o = \mathrm{relu}(1 - \tfrac{3}{4}d + d^3/16)$, $d = \min(\lVert T_{gt} p - q
    \rVert / \sigma_r, 2)$, exceeds the acceptance overlap 0, which holds exactly when the distance is below
    $\rho = 2\sigma_r$: 0.15 m on 3DMatch ($\sigma_r$ = 0.075 m, the default) and 2.4 m on KITTI
    ($\sigma_r$ = 1.2 m). (GeoTransformer's PIR instead uses the point-level overlap of two patches.)

    No correspondence gives PIR = 0.0.

    Args:
        source_nodes: source node of each coarse correspondence (K, 3).
        target_nodes: target node of each coarse correspondence (K, 3).
        T_gt: ground-truth transform (4, 4).
        radius: $\rho = 2\sigma_r$, > 0.

    Returns:
        float in [0, 1].

    Shape:
        source_nodes, target_nodes: (K, 3). T_gt: (4, 4).

    Raises:
        ValueError: wrong shapes, row counts that differ, NaN/inf, non-rigid T_gt, radius <= 0.

    Examples:
        >>> import numpy as np
        >>> nodes = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]])
        >>> shifted = nodes + np.array([[0.1], [0.1], [0.3], [0.3]]) * [1.0, 0, 0]   # 0.1, 0.1, 0.3, 0.3 m off
        >>> patch_inlier_ratio(nodes, shifted, np.eye(4), radius=0.15)
        0.5
    """
    radius = check_threshold(radius, "radius")
    res = _residuals(source_nodes, target_nodes, T_gt, "source_nodes", "target_nodes")
    return float(np.mean(res < radius)) if res.size else 0.0


def patch_matching_recall(patch_inlier_ratios: Any, threshold: float = 0.2, *, scenes: Sequence[Any] | None = None) -> float:
    r"""Patch-matching recall (PMR): the fraction of pairs whose patch inlier ratio exceeds ``threshold``.

    $\mathrm{PMR} = \frac{1}{B}\sum_b \mathbb{1}[\mathrm{PIR}_b > 0.2]$ (per scene, then over scenes, when
    ``scenes`` is given).

    Args:
        patch_inlier_ratios: one PIR per pair (B,), in [0, 1] (see `patch_inlier_ratio`).
        threshold: in (0, 1].
        scenes: optional scene label per pair.

    Returns:
        float in [0, 1].

    Shape:
        patch_inlier_ratios: (B,).

    Raises:
        ValueError: empty input, values outside [0, 1], NaN, threshold outside (0, 1], scene count mismatch.

    Examples:
        >>> patch_matching_recall([0.9, 0.1, 0.25])
        0.6666666666666666
    """
    return _threshold_recall(patch_inlier_ratios, threshold, scenes, "patch_inlier_ratios")
