"""The individual loss terms of MT-PCR / CAST: one function and one ``nn.Module`` per term.

Every term takes the ground-truth ``T_target_source`` (labels are built from it here, never by the model),
is differentiable in the network outputs, works in float32 and float64, and returns a scalar that stays
connected to the graph (so ``backward`` works) when it has nothing to average (it is then 0).

- :func:`probabilistic_chamfer_loss` (``L_det``): keypoint detection, a Chamfer distance weighted by the
  predicted uncertainties.
- :func:`matching_nll_loss`: the weighted NLL of a score matrix on the positive node pairs;
  :func:`spot_matching_loss` (its mean over the coarse blocks), :func:`overlap_head_loss` and
  :func:`coarse_matching_loss` (NLL on the final coarse scores plus, on 3DMatch, the overlap-head term).
- :func:`descriptor_loss`: InfoNCE over each keypoint's candidates.
- :func:`correspondence_loss`: mean distance of the virtual correspondences to the anchors.
- :func:`inlier_loss`: BCE of the outlier filter's logits.
- :func:`pose_loss`: clipped translation and rotation errors.

Examples:
    >>> import torch
    >>> from pcreg.losses import pose_loss
    >>> T = torch.eye(4)
    >>> T_est = T.clone(); T_est[0, 3] = 0.1
    >>> pose_loss(T_est, T)                        # 5 * 0.1
    tensor(0.5000)
"""

from __future__ import annotations

from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..validation import check_same_device, check_scalar, check_transform
from ._common import (TRANSFORM_ATOL, check_bool, check_rows, check_tensor, estimated_transform, gt_transform,
                      shape_of, transform_points, zero_like_graph)
from .labels import _check_candidates, _check_radii, candidate_labels

__all__ = [
    "EXCLUDED_LOGIT",
    "probabilistic_chamfer_loss",
    "ProbabilisticChamferLoss",
    "matching_nll_loss",
    "MatchingNLLLoss",
    "spot_matching_loss",
    "SpotMatchingLoss",
    "overlap_head_loss",
    "coarse_matching_loss",
    "CoarseMatchingLoss",
    "descriptor_loss",
    "DescriptorLoss",
    "correspondence_loss",
    "CorrespondenceLoss",
    "inlier_loss",
    "InlierLoss",
    "pose_loss",
    "PoseLoss",
]

EXCLUDED_LOGIT = -1e4
"""Logit given to ambiguous and invalid candidates in :func:`descriptor_loss` (CAST subtracts 1e4)."""


def _masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``values`` over ``mask``; 0 (graph-connected) when the mask is empty. No host sync."""
    picked = torch.where(mask, values, torch.zeros_like(values))
    return picked.sum() / mask.sum().clamp(min=1).to(values.dtype)


# ----------------------------------------------------------------------------------------------------------------
# keypoint detection


def probabilistic_chamfer_loss(
    target_keypoints: Tensor,
    target_sigma: Tensor,
    source_keypoints: Tensor,
    source_sigma: Tensor,
    T_target_source: Any,
) -> Tensor:
    """``L_det``: a Chamfer distance between the two keypoint sets, weighted by the predicted uncertainties.

    For each target keypoint ``p_i``: ``d_i = min_j ||p_i - T q_j||``, ``sigma_bar = (sigma_i + sigma_j*) / 2``
    with ``j*`` the arg-min, and the term ``log(sigma_bar) + d_i / sigma_bar``; the loss is the mean over the
    target keypoints plus the same mean for the source keypoints (nearest target keypoint). The arg-min is
    not differentiated (the gradient of a min, as CAST). Distances are Euclidean (not squared).

    Args:
        target_keypoints: Target keypoints (target frame).
        target_sigma: Their uncertainties, > 0.
        source_keypoints: Source keypoints (source frame).
        source_sigma: Their uncertainties, > 0.
        T_target_source: Ground-truth rigid transform.

    Returns:
        Scalar loss; 0 when either cloud has no keypoint.

    Shape:
        - target_keypoints: (N, 3); target_sigma: (N,); source_keypoints: (M, 3); source_sigma: (M,)
        - output: ()

    Raises:
        TypeError, ValueError: wrong types or shapes, a non-rigid transform.

    Examples:
        >>> import torch
        >>> p = torch.zeros(1, 3); q = torch.tensor([[1.0, 0.0, 0.0]])
        >>> s = torch.ones(1)
        >>> probabilistic_chamfer_loss(p, s, q, s, torch.eye(4))   # 2 * (log 1 + 1 / 1)
        tensor(2.)
    """
    check_tensor(target_keypoints, "target_keypoints", "(N, 3)", 2, last=3)
    check_tensor(source_keypoints, "source_keypoints", "(M, 3)", 2, last=3)
    check_tensor(target_sigma, "target_sigma", "(N,)", 1)
    check_tensor(source_sigma, "source_sigma", "(M,)", 1)
    check_rows(target_sigma, "target_sigma", target_keypoints.shape[0], "target_keypoints")
    check_rows(source_sigma, "source_sigma", source_keypoints.shape[0], "source_keypoints")
    T = gt_transform(T_target_source, target_keypoints)
    if target_keypoints.shape[0] == 0 or source_keypoints.shape[0] == 0:
        return zero_like_graph(target_keypoints, target_sigma, source_keypoints, source_sigma)
    p = target_keypoints
    q = transform_points(source_keypoints, T)
    with torch.no_grad():
        dist = torch.cdist(p.detach(), q.detach())
        j_star = dist.argmin(dim=1)
        i_star = dist.argmin(dim=0)

    def term(x: Tensor, x_sigma: Tensor, y: Tensor, y_sigma: Tensor, nearest: Tensor) -> Tensor:
        d = torch.linalg.vector_norm(x - y[nearest], dim=-1)
        sigma_bar = (x_sigma + y_sigma[nearest]) / 2
        return (torch.log(sigma_bar) + d / sigma_bar).mean()

    return term(p, target_sigma, q, source_sigma, j_star) + term(q, source_sigma, p, target_sigma, i_star)


class ProbabilisticChamferLoss(nn.Module):
    """Module form of :func:`probabilistic_chamfer_loss` (no hyperparameters).

    Examples:
        >>> import torch
        >>> loss = ProbabilisticChamferLoss()
        >>> p, s = torch.rand(5, 3), torch.rand(5) + 0.1
        >>> bool(torch.isfinite(loss(p, s, p, s, torch.eye(4))))
        True
    """

    def forward(self, target_keypoints: Tensor, target_sigma: Tensor, source_keypoints: Tensor,
                source_sigma: Tensor, T_target_source: Any) -> Tensor:
        """See :func:`probabilistic_chamfer_loss`."""
        return probabilistic_chamfer_loss(target_keypoints, target_sigma, source_keypoints, source_sigma,
                                          T_target_source)


# ----------------------------------------------------------------------------------------------------------------
# node matching (spot and coarse)


def _check_eps(eps: float) -> float:
    return check_scalar(eps, "eps", min=0.0)


def matching_nll_loss(scores: Tensor, weights: Tensor, eps: float = 1e-8) -> Tensor:
    """Weighted negative log-likelihood of matching scores: ``sum(-log(S + eps) * W) / sum(W)``.

    Args:
        scores: Matching probabilities ``S`` (e.g. a dual softmax), rows = target nodes.
        weights: Non-negative weights ``W`` (see :func:`~pcreg.losses.matching_weights`); not differentiated.
        eps: Added inside the log.

    Returns:
        Scalar loss; 0 (still connected to ``scores``'s graph) when ``sum(W) == 0``.

    Shape:
        - scores: (N, M); weights: (N, M)
        - output: ()

    Raises:
        TypeError, ValueError: not 2-D floating tensors of one shape, ``eps < 0``.

    Examples:
        >>> import torch
        >>> S = torch.tensor([[0.5, 0.1], [0.2, 0.25]])
        >>> W = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
        >>> matching_nll_loss(S, W, eps=0.0)       # (log 2 + log 4) / 2 = 1.5 log 2
        tensor(1.0397)
    """
    check_tensor(scores, "scores", "(N, M)", 2)
    check_tensor(weights, "weights", "(N, M)", 2)
    if weights.shape != scores.shape:
        raise ValueError(f"weights must have the shape of scores {shape_of(scores)}, got {shape_of(weights)}")
    eps = _check_eps(eps)
    w = weights.detach().to(scores.dtype)
    total = (-torch.log(scores + eps) * w).sum()
    return total / w.sum().clamp(min=torch.finfo(scores.dtype).tiny)


class MatchingNLLLoss(nn.Module):
    """Module form of :func:`matching_nll_loss`.

    Args:
        eps: Added inside the log.

    Examples:
        >>> import torch
        >>> MatchingNLLLoss()(torch.full((2, 2), 0.5), torch.eye(2)).item() == -torch.log(torch.tensor(0.5)).item()
        True
    """

    def __init__(self, eps: float = 1e-8) -> None:
        super().__init__()
        self.eps = _check_eps(eps)

    def forward(self, scores: Tensor, weights: Tensor) -> Tensor:
        """See :func:`matching_nll_loss`."""
        return matching_nll_loss(scores, weights, self.eps)

    def extra_repr(self) -> str:
        return f"eps={self.eps}"


def spot_matching_loss(spot_scores: Sequence[Tensor], weights: Tensor, eps: float = 1e-8) -> Tensor:
    """``L_spot``: :func:`matching_nll_loss` of each coarse block's scores, averaged over the blocks.

    Args:
        spot_scores: One (N, M) score matrix per coarse block (or a stacked (B, N, M) tensor).
        weights: Positive-pair weights ``W``.
        eps: Added inside the log.

    Returns:
        Scalar loss.

    Shape:
        - spot_scores: B x (N, M); weights: (N, M)
        - output: ()

    Raises:
        ValueError: no block, or a block of another shape.

    Examples:
        >>> import torch
        >>> W = torch.eye(2)
        >>> spot_matching_loss([torch.full((2, 2), 0.5), torch.full((2, 2), 0.25)], W, eps=0.0)  # 1.5 log 2
        tensor(1.0397)
    """
    if isinstance(spot_scores, Tensor):
        if spot_scores.ndim != 3:
            raise ValueError(f"spot_scores must be a sequence of (N, M) tensors or a (B, N, M) tensor, got "
                             f"shape {shape_of(spot_scores)}")
        spot_scores = list(spot_scores.unbind(0))
    spot_scores = list(spot_scores)
    if not spot_scores:
        raise ValueError("spot_scores must hold at least one (N, M) score matrix (one per coarse block), got none")
    losses = [matching_nll_loss(s, weights, eps) for s in spot_scores]
    return torch.stack(losses).mean()


class SpotMatchingLoss(nn.Module):
    """Module form of :func:`spot_matching_loss`.

    Args:
        eps: Added inside the log.

    Examples:
        >>> import torch
        >>> SpotMatchingLoss()([torch.full((3, 3), 0.2)] * 3, torch.eye(3)).shape
        torch.Size([])
    """

    def __init__(self, eps: float = 1e-8) -> None:
        super().__init__()
        self.eps = _check_eps(eps)

    def forward(self, spot_scores: Sequence[Tensor], weights: Tensor) -> Tensor:
        """See :func:`spot_matching_loss`."""
        return spot_matching_loss(spot_scores, weights, self.eps)

    def extra_repr(self) -> str:
        return f"eps={self.eps}"


def overlap_head_loss(target_overlap: Tensor, source_overlap: Tensor, weights: Tensor, eps: float = 1e-8) -> Tensor:
    """CAST's overlap-head term: push the predicted overlap of nodes without a positive pair to 0.

    ``g_t`` is the indicator of the target nodes whose row of ``W`` has no positive, normalised to sum 1
    (``/ (sum + eps)``); ``g_s`` the same for the source nodes (columns). The loss is
    ``sum_i -log(1 - o_t_i + eps) g_t_i + sum_j -log(1 - o_s_j + eps) g_s_j`` (each cloud normalised on its
    own, as CAST's code). Nodes with a positive get no term.

    Args:
        target_overlap: Predicted overlap probabilities of the target nodes, in (0, 1).
        source_overlap: The same for the source nodes.
        weights: Positive-pair weights ``W`` (rows = target nodes).
        eps: Stabiliser inside the log and of the normalisation.

    Returns:
        Scalar loss.

    Shape:
        - target_overlap: (N,); source_overlap: (M,); weights: (N, M)
        - output: ()

    Raises:
        TypeError, ValueError: wrong types or shapes.

    Examples:
        >>> import torch
        >>> W = torch.tensor([[1.0, 0.0], [0.0, 0.0]])      # target 1 and source 1 have no positive
        >>> o = torch.tensor([0.9, 0.5])
        >>> overlap_head_loss(o, o, W, eps=0.0)             # 2 * -log(0.5)
        tensor(1.3863)
    """
    check_tensor(weights, "weights", "(N, M)", 2)
    check_tensor(target_overlap, "target_overlap", "(N,)", 1)
    check_tensor(source_overlap, "source_overlap", "(M,)", 1)
    check_rows(target_overlap, "target_overlap", weights.shape[0], "weights")
    if source_overlap.shape[0] != weights.shape[1]:
        raise ValueError(f"source_overlap must have {weights.shape[1]} entries (one per column of weights), got "
                         f"shape {shape_of(source_overlap)}")
    eps = _check_eps(eps)
    w = weights.detach()

    def one_side(pred: Tensor, has_positive: Tensor) -> Tensor:
        g = (~has_positive).to(pred.dtype)
        g = g / (g.sum() + eps) if eps > 0 else g / g.sum().clamp(min=1)
        return (-torch.log(1 - pred + eps) * g).sum()

    return one_side(target_overlap, (w > 0).any(dim=1)) + one_side(source_overlap, (w > 0).any(dim=0))


def coarse_matching_loss(
    coarse_scores: Tensor,
    weights: Tensor,
    target_overlap: Tensor | None = None,
    source_overlap: Tensor | None = None,
    eps: float = 1e-8,
) -> Tensor:
    """``L_feat`` ("coarse"): :func:`matching_nll_loss` of the final coarse scores, plus the overlap-head term.

    The :func:`overlap_head_loss` is added when both overlaps are given (CAST's 3DMatch setting).

    Args:
        coarse_scores: Final coarse matching scores.
        weights: Positive-pair weights ``W``.
        target_overlap: Overlap-head probabilities of the target nodes, or None (no head).
        source_overlap: The same for the source nodes, or None.
        eps: Added inside the logs.

    Returns:
        Scalar loss.

    Shape:
        - coarse_scores: (N, M); weights: (N, M); target_overlap: (N,); source_overlap: (M,)
        - output: ()

    Raises:
        ValueError: only one of the two overlaps given, or wrong shapes.

    Examples:
        >>> import torch
        >>> S, W = torch.full((2, 2), 0.5), torch.eye(2)
        >>> coarse_matching_loss(S, W)
        tensor(0.6931)
    """
    if (target_overlap is None) != (source_overlap is None):
        raise ValueError("pass both target_overlap and source_overlap (overlap head on) or neither (head off); "
                         f"got target_overlap={'None' if target_overlap is None else shape_of(target_overlap)}, "
                         f"source_overlap={'None' if source_overlap is None else shape_of(source_overlap)}")
    loss = matching_nll_loss(coarse_scores, weights, eps)
    if target_overlap is not None:
        loss = loss + overlap_head_loss(target_overlap, source_overlap, weights, eps)
    return loss


class CoarseMatchingLoss(nn.Module):
    """Module form of :func:`coarse_matching_loss`.

    Args:
        eps: Added inside the logs.

    Examples:
        >>> import torch
        >>> CoarseMatchingLoss()(torch.full((2, 2), 0.5), torch.eye(2), torch.full((2,), 0.5),
        ...                      torch.full((2,), 0.5))            # every node has a positive
        tensor(0.6931)
    """

    def __init__(self, eps: float = 1e-8) -> None:
        super().__init__()
        self.eps = _check_eps(eps)

    def forward(self, coarse_scores: Tensor, weights: Tensor, target_overlap: Tensor | None = None,
                source_overlap: Tensor | None = None) -> Tensor:
        """See :func:`coarse_matching_loss`."""
        return coarse_matching_loss(coarse_scores, weights, target_overlap, source_overlap, self.eps)

    def extra_repr(self) -> str:
        return f"eps={self.eps}"


# ----------------------------------------------------------------------------------------------------------------
# keypoint matching


def descriptor_loss(
    matching_logits: Tensor,
    candidate_points: Tensor,
    candidate_mask: Tensor,
    anchor_points: Tensor,
    T_target_source: Any,
    positive_radius: float,
    negative_radius: float,
) -> Tensor:
    """``L_desc``: InfoNCE (cross-entropy) over each kept keypoint's P candidates.

    Labels come from :func:`~pcreg.losses.candidate_labels`: the positive is the candidate nearest to the
    anchor under ``T``; a row is used only if that distance is ``< positive_radius``; ambiguous candidates
    (other candidates closer than ``negative_radius``) and invalid slots get the logit
    :data:`EXCLUDED_LOGIT` (-1e4), so they drop out of the softmax. The loss is the mean of
    ``-log softmax(logits)[positive]`` over the used rows.

    Args:
        matching_logits: Descriptor logits ``d_t^T W_sym d_cand``.
        candidate_points: Candidates (source frame).
        candidate_mask: True where a slot is valid.
        anchor_points: Kept target keypoints (target frame).
        T_target_source: Ground-truth rigid transform.
        positive_radius: ``r_p`` (0.05 m on 3DMatch, 0.45 m on KITTI).
        negative_radius: ``r_n >= r_p`` (0.06 / 0.6 m).

    Returns:
        Scalar loss; 0 (graph-connected) when no row is used, including ``K = 0``.

    Shape:
        - matching_logits: (K, P); candidate_points: (K, P, 3); candidate_mask: (K, P); anchor_points: (K, 3)
        - output: ()

    Raises:
        TypeError, ValueError: wrong types or shapes, a non-rigid transform, bad radii.

    Examples:
        >>> import torch
        >>> anchors = torch.zeros(1, 3)
        >>> cands = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0]]])
        >>> logits = torch.tensor([[2.0, 0.0]])
        >>> mask = torch.ones(1, 2, dtype=torch.bool)
        >>> descriptor_loss(logits, cands, mask, anchors, torch.eye(4), 0.05, 0.06)   # -log(e^2 / (e^2 + 1))
        tensor(0.1269)
    """
    _check_candidates(candidate_points, candidate_mask, anchor_points)
    check_tensor(matching_logits, "matching_logits", "(K, P)", 2)
    if matching_logits.shape != candidate_mask.shape:
        raise ValueError(f"matching_logits must have shape (K, P) = {tuple(candidate_mask.shape)} like "
                         f"candidate_mask, got {shape_of(matching_logits)}")
    labels = candidate_labels(candidate_points, candidate_mask, anchor_points, T_target_source, positive_radius,
                              negative_radius)
    return _descriptor_loss_from_labels(matching_logits, labels.positive_index, labels.row_mask, labels.excluded)


def _descriptor_loss_from_labels(logits: Tensor, positive: Tensor, row_mask: Tensor, excluded: Tensor) -> Tensor:
    if logits.shape[1] == 0:
        return zero_like_graph(logits)
    masked = logits.masked_fill(excluded, EXCLUDED_LOGIT)
    nll = masked.logsumexp(dim=1) - masked.gather(1, positive[:, None]).squeeze(1)
    return _masked_mean(nll, row_mask)


class DescriptorLoss(nn.Module):
    """Module form of :func:`descriptor_loss`.

    Args:
        positive_radius: ``r_p``.
        negative_radius: ``r_n >= r_p``.

    Examples:
        >>> import torch
        >>> loss = DescriptorLoss(0.05, 0.06)
        >>> loss(torch.zeros(0, 4), torch.zeros(0, 4, 3), torch.zeros(0, 4, dtype=torch.bool),
        ...      torch.zeros(0, 3), torch.eye(4))                 # no keypoint kept
        tensor(0.)
    """

    def __init__(self, positive_radius: float, negative_radius: float) -> None:
        super().__init__()
        self.positive_radius, self.negative_radius = _check_radii(positive_radius, negative_radius)

    def forward(self, matching_logits: Tensor, candidate_points: Tensor, candidate_mask: Tensor,
                anchor_points: Tensor, T_target_source: Any) -> Tensor:
        """See :func:`descriptor_loss`."""
        return descriptor_loss(matching_logits, candidate_points, candidate_mask, anchor_points, T_target_source,
                               self.positive_radius, self.negative_radius)

    def extra_repr(self) -> str:
        return f"positive_radius={self.positive_radius}, negative_radius={self.negative_radius}"


def _residuals(anchor_points: Tensor, virtual_points: Tensor, T: Tensor) -> Tensor:
    return torch.linalg.vector_norm(anchor_points - transform_points(virtual_points, T), dim=-1)


def _check_virtual(anchor_points: Tensor, virtual_points: Tensor) -> None:
    check_tensor(anchor_points, "anchor_points", "(K, 3)", 2, last=3)
    check_tensor(virtual_points, "virtual_points", "(K, 3)", 2, last=3)
    check_rows(virtual_points, "virtual_points", anchor_points.shape[0], "anchor_points")


def correspondence_loss(
    anchor_points: Tensor,
    virtual_points: Tensor,
    T_target_source: Any,
    row_mask: Tensor | None = None,
) -> Tensor:
    """``L_corr``: mean ``||anchor_k - T x_hat_k||`` of the virtual correspondences over the used rows.

    Pass the ``row_mask`` of :func:`~pcreg.losses.candidate_labels` so that the rows agree with
    :func:`descriptor_loss` (None uses every row).

    Args:
        anchor_points: Kept target keypoints (target frame).
        virtual_points: Virtual correspondences ``x_hat`` (source frame).
        T_target_source: Ground-truth rigid transform.
        row_mask: Rows to average over.

    Returns:
        Scalar loss; 0 (graph-connected) when no row is used.

    Shape:
        - anchor_points: (K, 3); virtual_points: (K, 3); row_mask: (K,)
        - output: ()

    Raises:
        TypeError, ValueError: wrong types or shapes, a non-rigid transform.

    Examples:
        >>> import torch
        >>> a = torch.zeros(2, 3); x = torch.tensor([[0.0, 3.0, 4.0], [1.0, 0.0, 0.0]])
        >>> correspondence_loss(a, x, torch.eye(4), torch.tensor([True, False]))
        tensor(5.)
    """
    _check_virtual(anchor_points, virtual_points)
    T = gt_transform(T_target_source, virtual_points)
    k = anchor_points.shape[0]
    if row_mask is None:
        row_mask = torch.ones(k, dtype=torch.bool, device=anchor_points.device)
    check_bool(row_mask, "row_mask", (k,), "(K,)")
    return _masked_mean(_residuals(anchor_points, virtual_points, T), row_mask)


class CorrespondenceLoss(nn.Module):
    """Module form of :func:`correspondence_loss` (no hyperparameters: the rows come as ``row_mask``).

    Examples:
        >>> import torch
        >>> round(CorrespondenceLoss()(torch.zeros(3, 3), torch.ones(3, 3), torch.eye(4)).item() ** 2, 4)
        3.0
    """

    def forward(self, anchor_points: Tensor, virtual_points: Tensor, T_target_source: Any,
                row_mask: Tensor | None = None) -> Tensor:
        """See :func:`correspondence_loss`."""
        return correspondence_loss(anchor_points, virtual_points, T_target_source, row_mask)


def inlier_loss(
    inlier_logits: Tensor,
    anchor_points: Tensor,
    virtual_points: Tensor,
    T_target_source: Any,
    positive_radius: float,
    negative_radius: float,
) -> Tensor:
    """``L_ov``: binary cross-entropy of the outlier filter's logits against the residual labels.

    The residual is ``r_k = ||anchor_k - T x_hat_k||`` (not differentiated); the label is ``r_k <
    positive_radius``; rows with ``positive_radius <= r_k < negative_radius`` get weight 0. As CAST (torch's
    weighted BCE with mean reduction) the weighted sum is divided by K, the number of rows, including the
    zero-weight ones. Computed from logits (``binary_cross_entropy_with_logits``), which equals CAST's BCE on
    ``sigmoid(logits)`` but is stable.

    Args:
        inlier_logits: Pre-sigmoid inlier scores.
        anchor_points: Kept target keypoints (target frame).
        virtual_points: Virtual correspondences (source frame).
        T_target_source: Ground-truth rigid transform.
        positive_radius: ``r_p``.
        negative_radius: ``r_n >= r_p``.

    Returns:
        Scalar loss; 0 (graph-connected) when K = 0.

    Shape:
        - inlier_logits: (K,); anchor_points: (K, 3); virtual_points: (K, 3)
        - output: ()

    Raises:
        TypeError, ValueError: wrong types or shapes, a non-rigid transform, bad radii.

    Examples:
        >>> import torch
        >>> a = torch.zeros(3, 3)
        >>> x = torch.tensor([[0.01, 0, 0], [0.055, 0, 0], [1.0, 0, 0]])   # inlier, ignored, outlier
        >>> logits = torch.zeros(3)
        >>> inlier_loss(logits, a, x, torch.eye(4), 0.05, 0.06)          # 2 * log 2 / 3
        tensor(0.4621)
    """
    _check_virtual(anchor_points, virtual_points)
    check_tensor(inlier_logits, "inlier_logits", "(K,)", 1)
    check_rows(inlier_logits, "inlier_logits", anchor_points.shape[0], "anchor_points")
    positive_radius, negative_radius = _check_radii(positive_radius, negative_radius)
    T = gt_transform(T_target_source, anchor_points)
    if inlier_logits.shape[0] == 0:
        return zero_like_graph(inlier_logits)
    with torch.no_grad():
        res = _residuals(anchor_points.detach(), virtual_points.detach().to(anchor_points.dtype), T)
        label = (res < positive_radius).to(inlier_logits.dtype)
        weight = ((res < positive_radius) | (res >= negative_radius)).to(inlier_logits.dtype)
    return F.binary_cross_entropy_with_logits(inlier_logits, label, weight=weight, reduction="mean")


class InlierLoss(nn.Module):
    """Module form of :func:`inlier_loss`.

    Args:
        positive_radius: ``r_p``.
        negative_radius: ``r_n >= r_p``.

    Examples:
        >>> import torch
        >>> InlierLoss(0.05, 0.06)(torch.zeros(2), torch.zeros(2, 3), torch.zeros(2, 3), torch.eye(4))
        tensor(0.6931)
    """

    def __init__(self, positive_radius: float, negative_radius: float) -> None:
        super().__init__()
        self.positive_radius, self.negative_radius = _check_radii(positive_radius, negative_radius)

    def forward(self, inlier_logits: Tensor, anchor_points: Tensor, virtual_points: Tensor,
                T_target_source: Any) -> Tensor:
        """See :func:`inlier_loss`."""
        return inlier_loss(inlier_logits, anchor_points, virtual_points, T_target_source, self.positive_radius,
                           self.negative_radius)

    def extra_repr(self) -> str:
        return f"positive_radius={self.positive_radius}, negative_radius={self.negative_radius}"


# ----------------------------------------------------------------------------------------------------------------
# pose


def _check_pose_params(translation_weight, rotation_weight, translation_cap, rotation_cap):
    return (check_scalar(translation_weight, "translation_weight", min=0.0),
            check_scalar(rotation_weight, "rotation_weight", min=0.0),
            check_scalar(translation_cap, "translation_cap", min=0.0, include_min=False),
            check_scalar(rotation_cap, "rotation_cap", min=0.0, include_min=False))


def pose_loss(
    T_est: Tensor,
    T_gt: Any,
    translation_weight: float = 5.0,
    rotation_weight: float = 20.0,
    translation_cap: float = 2.0,
    rotation_cap: float = 1.0,
) -> Tensor:
    """``L_pose``: ``w_t min(||t - t_gt||, cap_t) + w_R min(||R^T R_gt - I||_F, cap_R)``.

    The clipping (CAST: caps 2 m and 1) makes the gradient of a term **zero** once its error exceeds the cap:
    a pose that is far off is not pulled back by this loss (the matching losses must do it). ``T_est`` need
    not be exactly rigid (it may come from a float32 SVD); a batch (B, 4, 4) gives the mean over the batch.

    Args:
        T_est: Estimated ``T_target_source``.
        T_gt: Ground-truth rigid transform(s).
        translation_weight: ``w_t`` (5).
        rotation_weight: ``w_R`` (20).
        translation_cap: ``cap_t`` in metres (2).
        rotation_cap: ``cap_R`` (1; ``||R^T R_gt - I||_F = 2 sqrt(2) sin(angle / 2)``, so 1 is about 41 deg).

    Returns:
        Scalar loss.

    Shape:
        - T_est: (4, 4) or (B, 4, 4); T_gt: (4, 4) or the same shape as ``T_est``
        - output: ()

    Raises:
        TypeError, ValueError: wrong types or shapes, a non-rigid ``T_gt``, negative weights.

    Examples:
        >>> import torch
        >>> T = torch.eye(4); far = torch.eye(4); far[:3, 3] = 10.0
        >>> pose_loss(far, T)                          # 5 * min(17.3, 2)
        tensor(10.)
    """
    T_est = estimated_transform(T_est, "T_est")
    tw, rw, tc, rc = _check_pose_params(translation_weight, rotation_weight, translation_cap, rotation_cap)
    if isinstance(T_gt, Tensor) and T_gt.ndim == 3:
        if T_gt.shape != T_est.shape:
            raise ValueError(f"T_gt must have shape (4, 4) or that of T_est {shape_of(T_est)}, got {shape_of(T_gt)}")
        Tg = check_transform(T_gt, "T_gt", batched=True, atol=TRANSFORM_ATOL)
        check_same_device(T_est=T_est, T_gt=Tg)
        Tg = Tg.detach().to(T_est.dtype)
    else:
        Tg = gt_transform(T_gt, T_est, "T_gt")
    R, t = T_est[..., :3, :3], T_est[..., :3, 3]
    Rg, tg = Tg[..., :3, :3], Tg[..., :3, 3]
    t_err = torch.linalg.vector_norm(t - tg, dim=-1)
    eye = torch.eye(3, dtype=T_est.dtype, device=T_est.device)
    r_err = torch.linalg.matrix_norm(R.transpose(-1, -2) @ Rg - eye)
    loss = tw * t_err.clamp(max=tc) + rw * r_err.clamp(max=rc)
    return loss.mean()


class PoseLoss(nn.Module):
    """Module form of :func:`pose_loss`.

    Args:
        translation_weight: ``w_t`` (5).
        rotation_weight: ``w_R`` (20).
        translation_cap: ``cap_t`` (2 m).
        rotation_cap: ``cap_R`` (1).

    Examples:
        >>> import torch
        >>> PoseLoss()(torch.eye(4), torch.eye(4))
        tensor(0.)
    """

    def __init__(self, translation_weight: float = 5.0, rotation_weight: float = 20.0, translation_cap: float = 2.0,
                 rotation_cap: float = 1.0) -> None:
        super().__init__()
        (self.translation_weight, self.rotation_weight, self.translation_cap,
         self.rotation_cap) = _check_pose_params(translation_weight, rotation_weight, translation_cap, rotation_cap)

    def forward(self, T_est: Tensor, T_gt: Any) -> Tensor:
        """See :func:`pose_loss`."""
        return pose_loss(T_est, T_gt, self.translation_weight, self.rotation_weight, self.translation_cap,
                         self.rotation_cap)

    def extra_repr(self) -> str:
        return (f"translation_weight={self.translation_weight}, rotation_weight={self.rotation_weight}, "
                f"translation_cap={self.translation_cap}, rotation_cap={self.rotation_cap}")
