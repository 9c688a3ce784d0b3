"""Ground-truth labels of the MT-PCR / CAST losses, built from geometry and ``T_target_source`` (no gradient).

- :func:`node_overlap`: CAST's node "overlap" kernel ``o_ij`` between target and source semi-dense nodes.
- :func:`matching_weights`: the positive pairs of the spot and coarse NLL losses, weighted by ``o_ij``.
- :func:`candidate_labels`: for each kept keypoint, its positive candidate, whether the row is used, and the
  ambiguous or invalid candidates (shared by :func:`~pcreg.losses.descriptor_loss` and
  :func:`~pcreg.losses.correspondence_loss`, so both use the same rows).

Examples:
    >>> import torch
    >>> from pcreg.losses import node_overlap, matching_weights
    >>> nodes = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    >>> o = node_overlap(nodes, nodes, torch.eye(4), sigma=0.1)
    >>> o
    tensor([[1., 0.],
            [0., 1.]])
    >>> matching_weights(o, positive_overlap=0.1)
    tensor([[1., 0.],
            [0., 1.]])
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
from torch import Tensor

from ..validation import check_scalar
from ._common import check_bool, check_rows, check_tensor, gt_transform, transform_points

__all__ = ["node_overlap", "matching_weights", "CandidateLabels", "candidate_labels"]

#: The overlap kernel is cut at ``d = ||p - T q|| / sigma = 2`` (where it reaches 0).
OVERLAP_SUPPORT = 2.0


@torch.no_grad()
def node_overlap(target_nodes: Tensor, source_nodes: Tensor, T_target_source: Any, sigma: float) -> Tensor:
    """CAST's ground-truth node overlap: a smooth distance kernel between target and source nodes.

    With ``d_ij = min(||p_i - T q_j|| / sigma, 2)``, ``o_ij = relu(1 - 0.75 d + d^3 / 16) = (1 - d/2)^2 (1 + d/4)``:
    1 at ``d = 0``, 5/16 at ``d = 1`` and 0 from ``d = 2`` (distance ``2 sigma``) on. This is a kernel, not
    GeoTransformer's patch-overlap ratio. Computed without gradient.

    Args:
        target_nodes: Target nodes ``p`` (target frame).
        source_nodes: Source nodes ``q`` (source frame).
        T_target_source: Ground-truth rigid transform (torch or numpy).
        sigma: Kernel scale in metres (``sigma_r``: 0.075 on 3DMatch, 1.2 on KITTI).

    Returns:
        The overlap matrix, rows = target nodes, columns = source nodes, in ``[0, 1]``.

    Shape:
        - target_nodes: (N, 3); source_nodes: (M, 3); T_target_source: (4, 4)
        - output: (N, M)

    Raises:
        TypeError: non-tensor or integer points.
        ValueError: wrong shapes, a non-rigid transform, ``sigma <= 0``.

    Examples:
        >>> import torch
        >>> p = torch.zeros(1, 3)
        >>> q = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
        >>> node_overlap(p, q, torch.eye(4), sigma=1.0)     # d = 0, 1, 2
        tensor([[1.0000, 0.3125, 0.0000]])
    """
    check_tensor(target_nodes, "target_nodes", "(N, 3)", 2, last=3)
    check_tensor(source_nodes, "source_nodes", "(M, 3)", 2, last=3)
    sigma = check_scalar(sigma, "sigma", min=0.0, include_min=False)
    T = gt_transform(T_target_source, target_nodes)
    p = target_nodes.detach()
    q = transform_points(source_nodes.detach().to(p.dtype), T)
    d = (torch.cdist(p, q) / sigma).clamp(max=OVERLAP_SUPPORT)
    return torch.relu(1.0 - 0.75 * d + d**3 / 16.0)


@torch.no_grad()
def matching_weights(overlap: Tensor, positive_overlap: float) -> Tensor:
    """Positive pairs of the spot / coarse NLL losses: ``o_ij`` where it is a mutual maximum above a threshold.

    ``W_ij = o_ij`` if ``o_ij > positive_overlap`` and ``o_ij`` is the maximum of its row and of its column
    (one arg-max per row and per column, the first on ties, as CAST), else 0. Computed without gradient.

    Args:
        overlap: Node overlap matrix (see :func:`node_overlap`).
        positive_overlap: Threshold (0.1 on 3DMatch, 0.2 on KITTI).

    Returns:
        The weight matrix, same shape, dtype and device as ``overlap``.

    Shape:
        - overlap: (N, M)
        - output: (N, M)

    Raises:
        TypeError, ValueError: not a 2-D floating tensor, threshold not a number in [0, 1).

    Examples:
        >>> import torch
        >>> o = torch.tensor([[0.9, 0.5], [0.8, 0.05]])
        >>> matching_weights(o, 0.1)        # 0.5 is its column's max but not its row's
        tensor([[0.9000, 0.0000],
                [0.0000, 0.0000]])
    """
    check_tensor(overlap, "overlap", "(N, M)", 2)
    positive_overlap = check_scalar(positive_overlap, "positive_overlap", min=0.0, max=1.0, include_max=False)
    o = overlap.detach()
    if o.numel() == 0:
        return torch.zeros_like(o)
    row_max = torch.zeros_like(o, dtype=torch.bool).scatter_(1, o.argmax(dim=1, keepdim=True), True)
    col_max = torch.zeros_like(o, dtype=torch.bool).scatter_(0, o.argmax(dim=0, keepdim=True), True)
    keep = (o > positive_overlap) & row_max & col_max
    return torch.where(keep, o, torch.zeros_like(o))


class CandidateLabels(NamedTuple):
    """Labels of the keypoint candidates (returned by :func:`candidate_labels`).

    Attributes:
        distances: ``||anchor_k - T c_kp||`` per candidate, ``inf`` at invalid slots; (K, P).
        positive_index: The candidate nearest to the anchor under ``T`` (0 for a row without a valid
            candidate); (K,) int64.
        row_mask: True where the positive is closer than ``positive_radius`` (the rows the descriptor and
            correspondence losses use); (K,) bool.
        excluded: True for the candidates removed from the softmax: invalid slots and the non-positive
            candidates closer than ``negative_radius`` (ambiguous); (K, P) bool.
    """

    distances: Tensor
    positive_index: Tensor
    row_mask: Tensor
    excluded: Tensor


def _check_radii(positive_radius: float, negative_radius: float) -> tuple[float, float]:
    positive_radius = check_scalar(positive_radius, "positive_radius", min=0.0, include_min=False)
    negative_radius = check_scalar(negative_radius, "negative_radius", min=0.0, include_min=False)
    if negative_radius < positive_radius:
        raise ValueError(f"negative_radius ({negative_radius}) must be >= positive_radius ({positive_radius}); "
                         "CAST uses 0.05 / 0.06 m (3DMatch) and 0.45 / 0.6 m (KITTI)")
    return positive_radius, negative_radius


def _check_candidates(candidate_points: Tensor, candidate_mask: Tensor, anchor_points: Tensor) -> None:
    check_tensor(anchor_points, "anchor_points", "(K, 3)", 2, last=3)
    check_tensor(candidate_points, "candidate_points", "(K, P, 3)", 3, last=3)
    check_rows(candidate_points, "candidate_points", anchor_points.shape[0], "anchor_points")
    check_bool(candidate_mask, "candidate_mask", tuple(candidate_points.shape[:2]), "(K, P)")


@torch.no_grad()
def candidate_labels(
    candidate_points: Tensor,
    candidate_mask: Tensor,
    anchor_points: Tensor,
    T_target_source: Any,
    positive_radius: float,
    negative_radius: float,
) -> CandidateLabels:
    """Which candidate is each keypoint's match, which rows count, which candidates are ambiguous.

    The distance of candidate ``c_kp`` (source frame) to anchor ``a_k`` (target frame) is ``||a_k - T c_kp||``.
    The positive is the nearest valid candidate; a row is used if that distance is ``< positive_radius``; the
    other candidates closer than ``negative_radius`` are ambiguous and, with the invalid slots, excluded from
    the softmax. Computed without gradient.

    Args:
        candidate_points: Source keypoint candidates of each kept target keypoint (source frame).
        candidate_mask: True where a candidate slot is valid.
        anchor_points: The kept target keypoints (target frame).
        T_target_source: Ground-truth rigid transform.
        positive_radius: ``r_p`` in metres (0.05 on 3DMatch, 0.45 on KITTI).
        negative_radius: ``r_n >= r_p`` (0.06 / 0.6).

    Returns:
        A :class:`CandidateLabels`.

    Shape:
        - candidate_points: (K, P, 3); candidate_mask: (K, P); anchor_points: (K, 3)
        - outputs: distances (K, P), positive_index (K,), row_mask (K,), excluded (K, P)

    Raises:
        TypeError, ValueError: wrong types or shapes, a non-rigid transform, bad radii.

    Examples:
        >>> import torch
        >>> anchors = torch.zeros(1, 3)
        >>> cands = torch.tensor([[[0.01, 0, 0], [0.055, 0, 0], [1.0, 0, 0]]])
        >>> lab = candidate_labels(cands, torch.ones(1, 3, dtype=torch.bool), anchors, torch.eye(4), 0.05, 0.06)
        >>> lab.positive_index, lab.row_mask, lab.excluded
        (tensor([0]), tensor([True]), tensor([[False,  True, False]]))
    """
    _check_candidates(candidate_points, candidate_mask, anchor_points)
    positive_radius, negative_radius = _check_radii(positive_radius, negative_radius)
    T = gt_transform(T_target_source, anchor_points)
    k, p = candidate_points.shape[:2]
    cand = candidate_points.detach().to(anchor_points.dtype)
    moved = cand.reshape(-1, 3) @ T[:3, :3].transpose(0, 1) + T[:3, 3]
    dist = torch.linalg.vector_norm(anchor_points.detach()[:, None, :] - moved.reshape(k, p, 3), dim=-1)
    dist = dist.masked_fill(~candidate_mask, float("inf"))
    if p == 0:
        positive = torch.zeros(k, dtype=torch.long, device=dist.device)
        return CandidateLabels(dist, positive, torch.zeros(k, dtype=torch.bool, device=dist.device),
                               torch.ones_like(candidate_mask))
    best, positive = dist.min(dim=1)
    row_mask = best < positive_radius
    is_positive = torch.zeros_like(candidate_mask).scatter_(1, positive[:, None], True)
    excluded = ~candidate_mask | ((dist < negative_radius) & ~is_positive)
    return CandidateLabels(dist, positive, row_mask, excluded)


