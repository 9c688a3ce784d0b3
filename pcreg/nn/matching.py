"""Matching layers of CAST / MT-PCR: coarse dual-softmax scores, keypoint matching and fine (dense) matching.

Everything here works on **one pair** (unbatched, as CAST): rows are target items (CAST's ``ref``), columns are
source items (CAST's ``src``). Layers follow the device and dtype of their inputs and parameters.

Contents:

- :func:`dual_softmax`, :func:`mutual_nearest`: the coarse score matrix ``S = softmax_row(F_t F_s^T) *
  softmax_col(F_t F_s^T)`` and its mutual-max correspondences (CAST, Huang et al., NeurIPS 2024).
- :func:`matching_confidence`: CAST's per-node confidence, match and geometric compatibility, the inputs of :func:`pcreg.nn.attention.select_seeds` and :func:`pcreg.nn.attention.select_spots`.
- :class:`KeypointMatching`, :class:`KeypointMatches`: the soft virtual correspondence of each target keypoint
  among its source candidates, its matching logits and its correspondence feature (CAST).
- :class:`FineMatching`: CAST's dense soft correspondences among the ``k`` nearest target points of each source
  point, under the initial pose (CAST).

Distances: CAST compares some thresholds with **squared** distances. :func:`matching_confidence` keeps CAST's
squared-distance compatibility (its ``sigma`` is in squared units, as CAST's ``sigma_c``);
:class:`FineMatching` converts CAST's squared-distance prior to a plain distance ``prior_radius`` (see
:data:`FINE_PRIOR_RADIUS_3DMATCH`), or takes it in squared units (``prior_radius_sq``).

CAST's code: the defaults are pcreg's; the options that compute exactly the function of CAST's / MT-PCR's code
are ``KeypointMatching(top_k=4, top_k_scope="union", feature_bias=True)`` and
``FineMatching(prior_radius_sq=radius)`` (the latter differs from the default by at most one float64 rounding).

Examples:
    >>> import torch
    >>> from pcreg.nn.matching import dual_softmax, mutual_nearest
    >>> ft = torch.eye(3) * 5
    >>> fs = torch.eye(3)[[2, 0, 1]] * 5
    >>> mutual_nearest(dual_softmax(ft, fs)).tolist()
    [[0, 1], [1, 2], [2, 0]]
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import torch
from torch import Tensor, nn

from ..validation import check_bool, check_option, check_scalar
from ._common import _check_tensor, _shape
from .attention import _safe_softmax
from .backbone import UnaryBlock

__all__ = [
    "FINE_RADIUS_3DMATCH",
    "FINE_RADIUS_KITTI",
    "FINE_PRIOR_RADIUS_3DMATCH",
    "FINE_PRIOR_RADIUS_KITTI",
    "dual_softmax",
    "mutual_nearest",
    "matching_confidence",
    "KeypointMatches",
    "KeypointMatching",
    "FineMatching",
]

FINE_RADIUS_3DMATCH = 0.15
"""CAST's ``local_matching_radius`` on 3DMatch (m): the Euclidean radius of :class:`FineMatching`'s weights."""

FINE_RADIUS_KITTI = 0.75
"""CAST's ``local_matching_radius`` on KITTI (m)."""

FINE_PRIOR_RADIUS_3DMATCH = math.sqrt(FINE_RADIUS_3DMATCH)
"""Plain-distance prior radius of :class:`FineMatching` on 3DMatch, ``sqrt(0.15)`` ~ 0.387 m.

CAST's prior is ``relu(1 - d^2 / r)`` with the **squared** distance ``d^2`` and ``r = local_matching_radius``;
that is ``relu(1 - (d / sqrt(r))^2)``, so the prior vanishes at ``d = sqrt(r)``, not at ``r``.
"""

FINE_PRIOR_RADIUS_KITTI = math.sqrt(FINE_RADIUS_KITTI)
"""Plain-distance prior radius of :class:`FineMatching` on KITTI, ``sqrt(0.75)`` ~ 0.866 m."""


# ----------------------------------------------------------------------------------------------------------------
# helpers


def _check_rows(x: Tensor, name: str, n: int, expected: str, ref: str) -> None:
    if x.shape[0] != n:
        raise ValueError(f"{name} must have shape {expected} with {n} rows like {ref}, got {_shape(x)}")


def _symmetric(w: Tensor) -> Tensor:
    upper = torch.triu(w)
    return upper + upper.T


def _unary_block(in_channels: int, out_channels: int, group_norm: int, *, bias: bool = False) -> UnaryBlock:
    """A :class:`pcreg.nn.backbone.UnaryBlock` whose Linear optionally has a bias (CAST's ``UnaryBlock`` default).

    pcreg's unary blocks are bias-free, since GroupNorm removes most of a bias; with groups of several channels it
    does not remove all of it, and CAST's code has it, so ``bias=True`` adds ``linear.bias``, initialised like
    ``nn.Linear``'s (``U(-1/sqrt(in), 1/sqrt(in))``). ``bias=False`` builds exactly the plain block (same parameters,
    same random draws).

    Shape:
        - Input: (N, in_channels), optional (B,) lengths -> (N, out_channels)

    Examples:
        >>> _unary_block(8, 4, 2, bias=True).linear.bias.shape
        torch.Size([4])
        >>> _unary_block(8, 4, 2).linear.bias is None
        True
    """
    block = UnaryBlock(in_channels, out_channels, group_norm)
    if check_bool(bias, "bias"):
        lin = block.linear
        bound = 1.0 / math.sqrt(lin.in_features) if lin.in_features else 0.0
        lin.bias = nn.Parameter(torch.empty(lin.out_features, dtype=lin.weight.dtype, device=lin.weight.device))
        nn.init.uniform_(lin.bias, -bound, bound)
    return block


def _check_index(idx: Any, name: str, shape: tuple[int, ...], expected: str, n: int) -> Tensor:
    if not isinstance(idx, Tensor) or idx.dtype not in (torch.int64, torch.int32):
        raise TypeError(f"{name} must be an int64 tensor of shape {expected}, got "
                        f"{getattr(idx, 'dtype', type(idx).__name__)}")
    if tuple(idx.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {expected} = {tuple(shape)}, got {_shape(idx)}")
    idx = idx.long()
    if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) > n):
        raise ValueError(f"{name} must lie in [0, {n}] ({n} = padding), got values in [{int(idx.min())}, "
                         f"{int(idx.max())}]; build it with pcreg.ops neighbour searches padded with {n}")
    return idx


# ----------------------------------------------------------------------------------------------------------------
# coarse scores


def dual_softmax(target_feats: Tensor, source_feats: Tensor) -> Tensor:
    """CAST's dual-softmax score matrix ``S = softmax_row(F_t F_s^T) * softmax_col(F_t F_s^T)``.

    Raw dot products, no normalisation of the features and no temperature (as CAST). Every entry is in
    ``[0, 1]``; each row and each column sums to at most 1.

    Args:
        target_feats: Target node features ``F_t``.
        source_feats: Source node features ``F_s``.

    Returns:
        Scores, rows = target nodes, columns = source nodes.

    Shape:
        - target_feats: (N, C); source_feats: (M, C) -> (N, M)

    Raises:
        TypeError: not floating-point tensors.
        ValueError: not 2-D, or the channel counts differ.

    Examples:
        >>> import torch
        >>> s = dual_softmax(torch.randn(4, 8), torch.randn(6, 8))
        >>> s.shape, bool((s.sum(1) <= 1 + 1e-6).all())
        (torch.Size([4, 6]), True)
    """
    _check_tensor(target_feats, "target_feats", 2, "(N, C)", floating=True)
    c = target_feats.shape[1]
    _check_tensor(source_feats, "source_feats", 2, f"(M, {c})", last=c, floating=True)
    logits = target_feats @ source_feats.T
    if logits.numel() == 0:
        return logits
    return torch.softmax(logits, dim=1) * torch.softmax(logits, dim=0)


@torch.no_grad()
def mutual_nearest(scores: Tensor, *, mask: Tensor | None = None) -> Tensor:
    """Mutual nearest neighbours of a score matrix: entries that are both their row's and their column's max.

    No threshold and no top-k (as CAST's coarse correspondences). Ties are broken deterministically: a row's
    (column's) maximum is its first maximal entry (lowest index), so each row and each column gives at most one
    pair. Rows/columns whose entries are all excluded (``mask``) or ``-inf``/NaN give none.

    Args:
        scores: Score matrix, rows = target, columns = source.
        mask: Optional bool matrix, True where an entry may be matched (others are ignored, also in the maxima).

    Returns:
        ``[target index, source index]`` pairs, sorted by target index.

    Shape:
        - scores, mask: (N, M) -> (C, 2) int64

    Raises:
        TypeError: ``scores`` not floating-point, or ``mask`` not bool.
        ValueError: not 2-D, or ``mask`` of another shape.

    Examples:
        >>> import torch
        >>> s = torch.tensor([[0.9, 0.1], [0.8, 0.2]])
        >>> mutual_nearest(s).tolist()
        [[0, 0]]
    """
    _check_tensor(scores, "scores", 2, "(N, M)", floating=True)
    n, m = scores.shape
    s = scores
    if mask is not None:
        if not isinstance(mask, Tensor) or mask.dtype != torch.bool:
            raise TypeError(f"mask must be a bool tensor of shape (N, M) (True = may match), got "
                            f"{getattr(mask, 'dtype', type(mask).__name__)}")
        if tuple(mask.shape) != (n, m):
            raise ValueError(f"mask must have shape (N, M) = {(n, m)} like scores, got {_shape(mask)}")
        s = s.masked_fill(~mask, float("-inf"))
    s = torch.nan_to_num(s, nan=float("-inf"), posinf=torch.finfo(s.dtype).max, neginf=float("-inf"))
    if n == 0 or m == 0:
        return torch.zeros(0, 2, dtype=torch.long, device=scores.device)
    row_arg = s.argmax(dim=1)  # (N,) first max of each row
    col_arg = s.argmax(dim=0)  # (M,) first max of each column
    rows = torch.arange(n, device=s.device)
    best = s[rows, row_arg]
    keep = (col_arg[row_arg] == rows) & torch.isfinite(best)
    return torch.stack([rows[keep], row_arg[keep]], dim=1)


def _compat(dist_a: Tensor, dist_b: Tensor, match: Tensor, sigma: float) -> Tensor:
    if dist_a.device.type == "cpu" and dist_a.dtype in (torch.float32, torch.float64):
        from ._matching_kernels import mean_compatibility

        out = dist_a.new_empty(dist_a.shape[0])
        mean_compatibility(dist_a.contiguous().numpy(), dist_b.contiguous().numpy(),
                           match.long().contiguous().numpy(), 1.0 / sigma, out.numpy())
        return out
    gathered = dist_b[match][:, match]
    return torch.relu(1.0 - (dist_a - gathered).abs() / sigma).mean(dim=1)


def matching_confidence(scores: Tensor, target_dist_sq: Tensor, source_dist_sq: Tensor, sigma: float
                        ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """CAST's matching confidence and geometric compatibility of every node (CAST).

    Target side: ``m_i = argmax_j S_ij``, ``c_i = mean_j relu(1 - |D_t(i, j) - D_s(m_i, m_j)| / sigma)`` over
    **all** target nodes ``j``, and ``conf_i = max_j S_ij * c_i``. The source side is symmetric (``argmax`` over
    the rows of each column, distances swapped).

    Like CAST, the distances are **squared** distances and ``sigma`` is in squared units (CAST's ``sigma_c``:
    0.15 m^2 on 3DMatch, 1.8 m^2 on KITTI). The compatibilities and matches carry no gradient (CAST computes them
    under ``no_grad``); the confidences keep the gradient of ``max_j S_ij`` (as CAST: only ``c`` is detached).
    Argmax ties go to the lowest index.

    Args:
        scores: Score matrix ``S`` (e.g. :func:`dual_softmax`), rows = target, columns = source.
        target_dist_sq: Squared pairwise distances ``D_t`` of the target nodes.
        source_dist_sq: Squared pairwise distances ``D_s`` of the source nodes.
        sigma: Compatibility scale, in squared distance units, > 0.

    Returns:
        ``(target_conf, target_compat, target_match, source_conf, source_compat, source_match)``.

    Shape:
        - scores: (N, M); target_dist_sq: (N, N); source_dist_sq: (M, M)
        - target_conf, target_compat, target_match: (N,) (match int64 into the source nodes)
        - source_conf, source_compat, source_match: (M,) (match int64 into the target nodes)

    Raises:
        TypeError: non-tensor or non-float input.
        ValueError: mismatched shapes, ``sigma <= 0``, or exactly one of N, M zero (nothing to match against).

    Examples:
        >>> import torch
        >>> pts = torch.rand(5, 3)
        >>> d = torch.cdist(pts, pts) ** 2
        >>> tc, tk, tm, sc, sk, sm = matching_confidence(torch.eye(5), d, d, 0.15)
        >>> tm.tolist(), bool(torch.allclose(tk, torch.ones(5)))
        ([0, 1, 2, 3, 4], True)
    """
    _check_tensor(scores, "scores", 2, "(N, M)", floating=True)
    n, m = scores.shape
    _check_tensor(target_dist_sq, "target_dist_sq", 2, f"(N, N) = {(n, n)}", floating=True)
    if tuple(target_dist_sq.shape) != (n, n):
        raise ValueError(f"target_dist_sq must have shape (N, N) = {(n, n)} (N = scores rows), got "
                         f"{_shape(target_dist_sq)}")
    _check_tensor(source_dist_sq, "source_dist_sq", 2, f"(M, M) = {(m, m)}", floating=True)
    if tuple(source_dist_sq.shape) != (m, m):
        raise ValueError(f"source_dist_sq must have shape (M, M) = {(m, m)} (M = scores columns), got "
                         f"{_shape(source_dist_sq)}")
    sigma = check_scalar(sigma, "sigma", min=0.0, include_min=False)
    if (n == 0) != (m == 0):
        raise ValueError(f"scores must have at least one row and one column (or none of both), got {_shape(scores)}")
    if n == 0:
        e = scores.new_zeros(0)
        i = torch.zeros(0, dtype=torch.long, device=scores.device)
        return e, e, i, e, e, i
    target_max, target_match = scores.max(dim=1)
    source_max, source_match = scores.max(dim=0)
    with torch.no_grad():
        td, sd = target_dist_sq.to(scores.dtype), source_dist_sq.to(scores.dtype)
        target_compat = _compat(td, sd, target_match, sigma)
        source_compat = _compat(sd, td, source_match, sigma)
    return (target_max * target_compat, target_compat, target_match,
            source_max * source_compat, source_compat, source_match)


# ----------------------------------------------------------------------------------------------------------------
# keypoint matching


class KeypointMatches(NamedTuple):
    """Output of :class:`KeypointMatching` (one row per target keypoint).

    Attributes:
        virtual_points: (K, 3) virtual correspondences ``x_hat = sum_p softmax(a)_p * candidate_points_p``
            (source frame); zeros for a keypoint without valid candidate.
        virtual_sigma: (K,) the softmax-weighted candidate uncertainty ``sigma_hat``.
        matching_logits: (K, P) ``d^T W_sym d_cand`` for the descriptor loss; 0 in invalid slots.
        features: (K, feature_dim) the correspondence feature ``Unary([d, d_hat, sigma, sigma_hat, logit])``.
    """

    virtual_points: Tensor
    virtual_sigma: Tensor
    matching_logits: Tensor
    features: Tensor


class KeypointMatching(nn.Module):
    """CAST's sparse keypoint matching: a soft virtual correspondence of each target keypoint (CAST).

    One pcreg module for two of CAST's: its ``KeypointMatching`` and the ``corres_embedding`` unary block that CAST
    applies to its output at model level (here :attr:`feature`).

    For anchor descriptor ``d`` (a target keypoint) and its ``P`` candidate source keypoints:

    - attention logits ``a_p = proj_q(d) . proj_k(d_p)`` (bias-free projections, no scaling, no temperature);
      invalid slots are excluded (weight 0; CAST, given a mask, subtracts 1e12 instead, the same unless a row has
      no valid slot; its assembled model passes no mask);
    - ``top_k`` limits the softmax to the best candidates (CAST's ``num_neighbors``: 4). ``top_k=None`` keeps
      every valid slot. With ``top_k_scope="row"`` an int keeps each row's own ``top_k`` best slots (the intent;
      ties: ``torch.topk``'s choice). CAST's code writes ``mask[:, topk_idx] = 0``, which keeps, **in every row**,
      the *union over all rows* of the rows' top-``top_k`` column positions: ``top_k_scope="union"`` computes
      exactly that (the rows' top-``top_k`` taken on the logits with invalid slots at ``-inf``; a slot is kept if
      it is valid and its column is in the union). For more than a handful of keypoints the union is (nearly)
      every column, so ``None`` and ``"union"`` then agree; with few keypoints they do not. Column positions
      carry meaning only if every row orders its candidates the same way (CAST: by distance to the matched source
      node, nearest first);
    - ``w = softmax(a)``; virtual point ``x_hat = sum w x_p``, aggregated descriptor ``d_hat = sum w d_p`` and
      uncertainty ``sigma_hat = sum w sigma_p``;
    - matching logits ``d^T W_sym d_p`` with ``W_sym = triu(W) + triu(W)^T`` (diagonal counted twice, as CAST),
      ``W ~ N(0, 0.1^2)`` learnable; ``learnable=False`` is CAST's non-learnable matcher: identity projections and a
      frozen ``W = 0.5 I`` (so ``W_sym = I``; ``W`` stays in the state dict, as CAST's);
    - the correspondence feature is ``UnaryBlock(2D + 3 -> feature_dim)`` of ``[d, d_hat, sigma, sigma_hat,
      d^T W_sym d_hat]``: the last value is the matching logit of the *aggregated* descriptor, as CAST. Its group
      norm uses the statistics of all K rows (CAST's ``GroupNorm`` on the ``(1, C, K)`` view). Its Linear is
      bias-free unless ``feature_bias=True`` (CAST's ``corres_embedding`` has a bias).

    A keypoint without any valid candidate gets zero weights: ``x_hat = 0``, ``d_hat = 0``, ``sigma_hat = 0``
    (drop it with ``candidate_mask.any(1)``). ``K = 0`` gives empty outputs.

    Args:
        descriptor_dim: D, the keypoint descriptor width (CAST: 64).
        top_k: Number of candidates kept in the softmax, or None (see above; CAST: 4).
        top_k_scope: ``"row"`` (default) or ``"union"`` (CAST's code), how an int ``top_k`` selects.
        feature_dim: Width of the output correspondence feature (CAST: 64).
        group_norm: Groups of the feature's GroupNorm (dividing ``feature_dim``; CAST: 32).
        learnable: Learnable projections and ``W`` (default; CAST's ``learnable_matcher``: True), or CAST's fixed
            matcher.
        feature_bias: Give the correspondence feature's Linear a bias (CAST: True). Default False.

    Shape:
        - anchor_descriptors: (K, D); anchor_sigma: (K,)
        - candidate_points: (K, P, 3); candidate_descriptors: (K, P, D); candidate_sigma: (K, P)
        - candidate_mask: (K, P) bool, True = valid
        - output: :class:`KeypointMatches` of (K, 3), (K,), (K, P), (K, feature_dim)

    Examples:
        >>> import torch
        >>> km = KeypointMatching(16, group_norm=4)
        >>> k, p = 5, 7
        >>> out = km(torch.randn(k, 16), torch.rand(k), torch.randn(k, p, 3), torch.randn(k, p, 16),
        ...          torch.rand(k, p), torch.ones(k, p, dtype=torch.bool))
        >>> out.virtual_points.shape, out.matching_logits.shape, out.features.shape
        (torch.Size([5, 3]), torch.Size([5, 7]), torch.Size([5, 64]))
        >>> cast = KeypointMatching(16, top_k=4, top_k_scope="union", group_norm=4, feature_bias=True)
        >>> sorted(k for k in cast.state_dict() if k.startswith("feature.linear"))
        ['feature.linear.bias', 'feature.linear.weight']
    """

    def __init__(self, descriptor_dim: int = 64, *, top_k: int | None = None, top_k_scope: str = "row",
                 feature_dim: int = 64, group_norm: int = 32, learnable: bool = True,
                 feature_bias: bool = False) -> None:
        super().__init__()
        self.descriptor_dim = check_scalar(descriptor_dim, "descriptor_dim", kind=int, min=1)
        self.top_k = check_scalar(top_k, "top_k", kind=int, min=1, allow_none=True)
        self.top_k_scope = check_option(top_k_scope, "top_k_scope", ("row", "union"))
        self.feature_dim = check_scalar(feature_dim, "feature_dim", kind=int, min=1)
        group_norm = check_scalar(group_norm, "group_norm", kind=int, min=1)
        if feature_dim % group_norm:
            raise ValueError(f"group_norm ({group_norm}) must divide feature_dim ({feature_dim})")
        self.learnable = check_bool(learnable, "learnable")
        self.feature_bias = check_bool(feature_bias, "feature_bias")
        d = self.descriptor_dim
        if self.learnable:
            self.proj_q = nn.Linear(d, d, bias=False)
            self.proj_k = nn.Linear(d, d, bias=False)
            self.W = nn.Parameter(torch.randn(d, d) * 0.1)
        else:
            self.proj_q = nn.Identity()
            self.proj_k = nn.Identity()
            self.W = nn.Parameter(torch.eye(d) * 0.5, requires_grad=False)
        self.feature = _unary_block(2 * d + 3, feature_dim, group_norm, bias=self.feature_bias)

    def extra_repr(self) -> str:
        extra = "" if self.top_k_scope == "row" else f", top_k_scope={self.top_k_scope!r}"
        extra += "" if self.learnable else ", learnable=False"
        extra += ", feature_bias=True" if self.feature_bias else ""
        return f"descriptor_dim={self.descriptor_dim}, top_k={self.top_k}, feature_dim={self.feature_dim}{extra}"

    def forward(self, anchor_descriptors: Tensor, anchor_sigma: Tensor, candidate_points: Tensor,
                candidate_descriptors: Tensor, candidate_sigma: Tensor, candidate_mask: Tensor) -> KeypointMatches:
        """Match each anchor (target keypoint) against its candidates; see the class docstring."""
        d = self.descriptor_dim
        _check_tensor(anchor_descriptors, "anchor_descriptors", 2, f"(K, {d})", last=d, floating=True)
        k = anchor_descriptors.shape[0]
        _check_tensor(anchor_sigma, "anchor_sigma", 1, "(K,)", floating=True)
        _check_rows(anchor_sigma, "anchor_sigma", k, "(K,)", "anchor_descriptors")
        _check_tensor(candidate_points, "candidate_points", 3, "(K, P, 3)", last=3, floating=True)
        _check_rows(candidate_points, "candidate_points", k, "(K, P, 3)", "anchor_descriptors")
        p = candidate_points.shape[1]
        _check_tensor(candidate_descriptors, "candidate_descriptors", 3, f"(K, P, {d})", last=d, floating=True)
        if tuple(candidate_descriptors.shape[:2]) != (k, p):
            raise ValueError(f"candidate_descriptors must have shape (K, P, {d}) = {(k, p, d)}, got "
                             f"{_shape(candidate_descriptors)}")
        _check_tensor(candidate_sigma, "candidate_sigma", 2, f"(K, P) = {(k, p)}", floating=True)
        if tuple(candidate_sigma.shape) != (k, p):
            raise ValueError(f"candidate_sigma must have shape (K, P) = {(k, p)}, got {_shape(candidate_sigma)}")
        if not isinstance(candidate_mask, Tensor) or candidate_mask.dtype != torch.bool:
            raise TypeError(f"candidate_mask must be a bool tensor of shape (K, P) (True = valid), got "
                            f"{getattr(candidate_mask, 'dtype', type(candidate_mask).__name__)}")
        if tuple(candidate_mask.shape) != (k, p):
            raise ValueError(f"candidate_mask must have shape (K, P) = {(k, p)}, got {_shape(candidate_mask)}")

        valid = candidate_mask
        logits = torch.einsum("kd,kpd->kp", self.proj_q(anchor_descriptors), self.proj_k(candidate_descriptors))
        blocked = ~valid
        if self.top_k is not None and self.top_k < p and k > 0:
            masked = logits.detach().masked_fill(blocked, float("-inf"))
            top = masked.topk(self.top_k, dim=1).indices
            if self.top_k_scope == "row":
                keep = torch.zeros_like(valid).scatter_(1, top, True)
            else:  # CAST's mask[:, topk_idx]: every row keeps the union of the rows' top columns
                columns = torch.zeros(p, dtype=torch.bool, device=valid.device)
                columns[top.flatten()] = True
                keep = columns.expand(k, p)
            blocked = blocked | ~keep
        w = _safe_softmax(logits, blocked)  # (K, P)
        virtual_points = torch.einsum("kp,kpc->kc", w, candidate_points)
        d_hat = torch.einsum("kp,kpd->kd", w, candidate_descriptors)
        sigma_hat = (w * candidate_sigma).sum(dim=1)
        w_sym = _symmetric(self.W)
        proj = anchor_descriptors @ w_sym  # (K, D)
        matching_logits = torch.einsum("kd,kpd->kp", proj, candidate_descriptors).masked_fill(~valid, 0.0)
        logit = (proj * d_hat).sum(dim=1)
        feat_in = torch.cat([anchor_descriptors, d_hat, anchor_sigma[:, None], sigma_hat[:, None], logit[:, None]],
                            dim=1)
        return KeypointMatches(virtual_points, sigma_hat, matching_logits, self.feature(feat_in))


# ----------------------------------------------------------------------------------------------------------------
# fine matching


class FineMatching(nn.Module):
    """CAST's fine (dense) matching: a soft correspondence among the ``k`` nearest target points (CAST).

    Both clouds' features go through one shared ``Linear(feature_dim -> descriptor_dim)`` (:attr:`proj`). CAST
    applies this Linear at model level (its ``descriptor``) and passes the descriptors to its ``FineMatching``; the
    function is the same. For a source point ``s`` (already moved by the initial pose) and its neighbours ``t_1..t_k``:

    - prior ``omega_j = relu(1 - (||s - t_j|| / prior_radius)^2)``. CAST writes ``relu(1 - d^2 / r)`` with the
      **squared** distance and ``r = radius``, i.e. ``prior_radius = sqrt(radius)`` (the default; see
      :data:`FINE_PRIOR_RADIUS_3DMATCH`). In floating point ``sqrt(r)^2`` may differ from ``r`` by one unit in
      the last place (float64: ``sqrt(0.15)^2 = 0.15000000000000002``; in float32 they agree);
      ``prior_radius_sq=radius`` divides by ``r`` itself, exactly as CAST;
    - attention ``softmax_j((f_s^T W_sym f_j) * omega_j)``: ``omega`` *multiplies* the logits (a neighbour beyond
      the prior radius gets logit 0, it is not masked), padded slots are excluded; ``W_sym = triu(W) +
      triu(W)^T``, ``W ~ N(0, 0.1^2)`` learnable;
    - correspondence ``c = sum_j a_j t_j`` and weight ``relu(1 - ||s - c|| / radius)`` (Euclidean, plain radius).

    A source point without any valid neighbour gets ``c = s`` and weight 0. With ``k = 1`` the single neighbour
    is the correspondence and the weight is the plain-distance one above (CAST's code has a separate ``k == 1``
    branch with the weight ``relu(1 - d^2 / radius)``; its configurations use ``k = 6``).

    Args:
        feature_dim: F, the width of the input (level-1) features (CAST: 256).
        descriptor_dim: Width of the dense descriptors (CAST: 32).
        k: Neighbours per source point (CAST: 6); ``neighbor_indices`` must have ``k`` columns.
        radius: CAST's ``local_matching_radius`` in metres (:data:`FINE_RADIUS_3DMATCH` = 0.15,
            :data:`FINE_RADIUS_KITTI` = 0.75), > 0.
        prior_radius: Plain-distance radius of the prior; default ``sqrt(radius)`` (CAST's squared-distance
            prior).
        prior_radius_sq: The prior's scale in squared units, ``omega = relu(1 - d^2 / prior_radius_sq)``, used as
            given (CAST: ``radius``); exclusive with ``prior_radius``. Default None: ``prior_radius ** 2``.

    Shape:
        - source_points: (S, 3); source_feats: (S, F); target_points: (T, 3); target_feats: (T, F)
        - neighbor_indices: (S, k) int64 into ``target_points``, padded with T
        - output: ``(correspondences (S, 3), weights (S,))``

    Examples:
        >>> import torch
        >>> from pcreg.ops import knn
        >>> fm = FineMatching(8, 4, k=3, radius=0.15)
        >>> tgt = torch.rand(20, 3)
        >>> idx = knn(tgt[:5], tgt, 3).indices
        >>> corr, w = fm(tgt[:5], torch.randn(5, 8), tgt, torch.randn(20, 8), idx)
        >>> corr.shape, w.shape
        (torch.Size([5, 3]), torch.Size([5]))
        >>> FineMatching(8, 4, k=3, radius=0.15, prior_radius_sq=0.15).prior_radius_sq  # CAST's prior, exactly
        0.15
    """

    def __init__(self, feature_dim: int, descriptor_dim: int = 32, *, k: int = 6, radius: float,
                 prior_radius: float | None = None, prior_radius_sq: float | None = None) -> None:
        super().__init__()
        self.feature_dim = check_scalar(feature_dim, "feature_dim", kind=int, min=1)
        self.descriptor_dim = check_scalar(descriptor_dim, "descriptor_dim", kind=int, min=1)
        self.k = check_scalar(k, "k", kind=int, min=1)
        self.radius = check_scalar(radius, "radius", min=0.0, include_min=False)
        if prior_radius_sq is not None:
            if prior_radius is not None:
                raise ValueError(f"pass prior_radius ({prior_radius!r}) or prior_radius_sq ({prior_radius_sq!r}), "
                                 "not both")
            self.prior_radius_sq = check_scalar(prior_radius_sq, "prior_radius_sq", min=0.0, include_min=False)
            self.prior_radius = math.sqrt(self.prior_radius_sq)
        else:
            if prior_radius is None:
                prior_radius = math.sqrt(self.radius)
            self.prior_radius = check_scalar(prior_radius, "prior_radius", min=0.0, include_min=False)
            self.prior_radius_sq = self.prior_radius**2
        self.proj = nn.Linear(self.feature_dim, self.descriptor_dim)
        self.W = nn.Parameter(torch.randn(self.descriptor_dim, self.descriptor_dim) * 0.1)

    def extra_repr(self) -> str:
        return (f"{self.feature_dim}, {self.descriptor_dim}, k={self.k}, radius={self.radius}, "
                f"prior_radius={self.prior_radius:.4g}")

    def forward(self, source_points: Tensor, source_feats: Tensor, target_points: Tensor, target_feats: Tensor,
                neighbor_indices: Tensor) -> tuple[Tensor, Tensor]:
        """Soft correspondences and weights of the source points; see the class docstring."""
        f = self.feature_dim
        _check_tensor(source_points, "source_points", 2, "(S, 3)", last=3, floating=True)
        s = source_points.shape[0]
        _check_tensor(source_feats, "source_feats", 2, f"(S, {f})", last=f, floating=True)
        _check_rows(source_feats, "source_feats", s, f"(S, {f})", "source_points")
        _check_tensor(target_points, "target_points", 2, "(T, 3)", last=3, floating=True)
        t = target_points.shape[0]
        _check_tensor(target_feats, "target_feats", 2, f"(T, {f})", last=f, floating=True)
        _check_rows(target_feats, "target_feats", t, f"(T, {f})", "target_points")
        idx = _check_index(neighbor_indices, "neighbor_indices", (s, self.k), f"(S, k) = ({s}, {self.k})", t)

        valid = idx < t  # (S, k)
        tp = torch.cat([target_points, target_points.new_zeros(1, 3)], dim=0)[idx]  # (S, k, 3)
        ft = self.proj(target_feats)
        ft = torch.cat([ft, ft.new_zeros(1, ft.shape[1])], dim=0)[idx]  # (S, k, Dd)
        fs = self.proj(source_feats)
        d_sq = ((tp - source_points[:, None]) ** 2).sum(dim=-1)
        omega = torch.relu(1.0 - d_sq / self.prior_radius_sq)
        logits = torch.einsum("sc,skc->sk", fs @ _symmetric(self.W), ft) * omega
        attn = _safe_softmax(logits, ~valid)
        corr = torch.einsum("sk,skc->sc", attn, tp)
        has = valid.any(dim=1)
        corr = torch.where(has[:, None], corr, source_points)
        weights = torch.relu(1.0 - torch.linalg.vector_norm(source_points - corr, dim=-1) / self.radius)
        weights = torch.where(has, weights, torch.zeros_like(weights))
        return corr, weights
