"""CAST's attentive keypoint detector and descriptor (RSKDD / USIP style; CAST, Huang et al., NeurIPS 2024).

One keypoint per semi-dense (level-2) node: a convex combination of the node's ``k`` nearest level-1 points
(CAST: k = 32; the caller builds the neighbour indices, e.g. with :func:`pcreg.ops.knn`), with a scalar
uncertainty ``sigma > 0`` and a descriptor. Works on one cloud (unbatched, as CAST); the layers follow the
device and dtype of their inputs and parameters.

Examples:
    >>> import torch
    >>> from pcreg.ops import knn
    >>> from pcreg.nn.keypoints import KeypointDetector
    >>> points = torch.rand(60, 3)
    >>> nodes = points[:10]
    >>> det = KeypointDetector(8, embed_dim=16, descriptor_dim=16, group_norm=4)
    >>> kp, sigma, desc = det(nodes, points, torch.randn(60, 8), knn(nodes, points, 6).indices)
    >>> kp.shape, sigma.shape, desc.shape
    (torch.Size([10, 3]), torch.Size([10]), torch.Size([10, 16]))
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..validation import check_bool, check_scalar
from ._common import _check_tensor, _shape
from .attention import _safe_softmax
from .backbone import UnaryBlock
from .matching import _unary_block

__all__ = ["SIGMA_FLOOR", "KeypointDetector"]

SIGMA_FLOOR = 0.001
"""Added to the softplus of CAST's uncertainty head, so every keypoint's ``sigma >= 0.001``."""


def _safe_norm(x: Tensor) -> Tensor:
    """Euclidean norm over the last axis with a zero (not NaN) gradient at 0."""
    sq = (x * x).sum(dim=-1)
    pos = sq > 0
    return torch.where(pos, sq.clamp_min(torch.finfo(x.dtype).tiny).sqrt(), torch.zeros_like(sq))


class KeypointDetector(nn.Module):
    """CAST's keypoint detector and descriptor extractor (``KeypointDetector`` + ``DescExtractor``).

    For node ``n`` with neighbours ``x_1..x_k`` (level-1 points, features ``f_j``):

    - grouped input ``g_j = [x_j - n, ||x_j - n||, f_j]`` (C + 4 values) through ``Unary(C + 4 -> embed)``
      and ``Unary(embed -> embed)``: the embedding ``E_j``;
    - ``w = softmax_j(max_c E_jc)``; keypoint ``sum_j w_j x_j`` (a convex combination of the neighbours);
    - ``sigma = softplus(Linear(Unary(sum_j w_j E_j))) + 0.001`` (:data:`SIGMA_FLOOR`);
    - descriptor ``relu(max_j Unary(Unary([max_j f_j, f_j, w_j E_j])))`` (``2C + embed -> descriptor_dim ->
      descriptor_dim``).

    Padded neighbour slots (index ``Nd``) are excluded everywhere (softmax, maxima, normalisation). A node with no
    valid neighbour gets ``keypoint = node``, a finite sigma (that of a zero attentive feature) and a zero
    descriptor.

    Normalisation: the unary blocks on grouped ``(M, k, C)`` inputs normalise **per node** over its valid
    neighbours (the statistics of CAST's ``GroupNorm`` on the ``(M, C, k)`` view, padding left out); the sigma
    head's block on ``(M, embed)`` normalises over all nodes (CAST's ``(1, C, M)`` view). Unary blocks are
    Linear (bias-free) + GroupNorm + LeakyReLU(0.1) (:class:`pcreg.nn.backbone.UnaryBlock`).

    CAST's code: this module is CAST's ``backbone.detector`` and ``backbone.desc_extractor`` together (CAST keeps
    them inside its backbone and gathers the ``k`` nearest points itself; here the caller passes the indices).
    Given all ``k`` neighbours (no padding) it computes the same function, except that CAST's sigma head's unary
    block has a Linear **bias** (its other detector and descriptor blocks are bias-free): ``sigma_bias=True``
    adds it (parameter ``sigma_unary.linear.bias``).

    Args:
        feature_dim: C, the level-1 feature width (CAST: 256).
        embed_dim: Width of the embedding ``E`` (CAST: 64).
        descriptor_dim: Width of the descriptors (CAST: 64).
        group_norm: Groups of every GroupNorm (dividing ``embed_dim`` and ``descriptor_dim``; CAST: 32).
        sigma_bias: Give the sigma head's unary Linear a bias (CAST: True). Default False.

    Shape:
        - nodes: (M, 3); points: (Nd, 3); feats: (Nd, C)
        - neighbor_indices: (M, k) int64 into ``points``, padded with Nd
        - output: ``(keypoints (M, 3), sigma (M,), descriptors (M, descriptor_dim))``

    Examples:
        >>> import torch
        >>> det = KeypointDetector(4, embed_dim=8, descriptor_dim=8, group_norm=2)
        >>> pts = torch.rand(12, 3)
        >>> idx = torch.tensor([[0, 1, 2, 12], [12, 12, 12, 12]])   # second node: no valid neighbour
        >>> kp, sigma, desc = det(pts[:2], pts, torch.randn(12, 4), idx)
        >>> bool(torch.equal(kp[1], pts[1])), bool((sigma > 0).all()), desc[1].abs().sum().item()
        (True, True, 0.0)
    """

    def __init__(self, feature_dim: int, *, embed_dim: int = 64, descriptor_dim: int = 64,
                 group_norm: int = 32, sigma_bias: bool = False) -> None:
        super().__init__()
        self.feature_dim = check_scalar(feature_dim, "feature_dim", kind=int, min=1)
        self.embed_dim = check_scalar(embed_dim, "embed_dim", kind=int, min=1)
        self.descriptor_dim = check_scalar(descriptor_dim, "descriptor_dim", kind=int, min=1)
        g = check_scalar(group_norm, "group_norm", kind=int, min=1)
        if embed_dim % g or descriptor_dim % g:
            raise ValueError(f"group_norm ({g}) must divide embed_dim ({embed_dim}) and descriptor_dim "
                             f"({descriptor_dim})")
        self.sigma_bias = check_bool(sigma_bias, "sigma_bias")
        c, e, d = self.feature_dim, self.embed_dim, self.descriptor_dim
        self.embed1 = UnaryBlock(c + 4, e, g)
        self.embed2 = UnaryBlock(e, e, g)
        self.sigma_unary = _unary_block(e, e, g, bias=self.sigma_bias)
        self.sigma_linear = nn.Linear(e, 1)
        self.desc1 = UnaryBlock(2 * c + e, d, g)
        self.desc2 = UnaryBlock(d, d, g)

    def extra_repr(self) -> str:
        extra = ", sigma_bias=True" if self.sigma_bias else ""
        return f"{self.feature_dim}, embed_dim={self.embed_dim}, descriptor_dim={self.descriptor_dim}{extra}"

    def forward(self, nodes: Tensor, points: Tensor, feats: Tensor,
                neighbor_indices: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Detect one keypoint per node; see the class docstring."""
        c = self.feature_dim
        _check_tensor(nodes, "nodes", 2, "(M, 3)", last=3)
        _check_tensor(points, "points", 2, "(Nd, 3)", last=3)
        _check_tensor(feats, "feats", 2, f"(Nd, {c})", last=c)
        for name, x in (("nodes", nodes), ("points", points), ("feats", feats)):
            if not x.is_floating_point():
                raise TypeError(f"{name} must be a floating-point tensor, got dtype {x.dtype}; use .float()")
        m, nd = nodes.shape[0], points.shape[0]
        if feats.shape[0] != nd:
            raise ValueError(f"feats must have shape (Nd, {c}) with Nd = {nd} rows like points, got {_shape(feats)}")
        idx = neighbor_indices
        if not isinstance(idx, Tensor) or idx.dtype not in (torch.int64, torch.int32):
            raise TypeError(f"neighbor_indices must be an int64 tensor of shape (M, k), got "
                            f"{getattr(idx, 'dtype', type(idx).__name__)}")
        if idx.ndim != 2 or idx.shape[0] != m:
            raise ValueError(f"neighbor_indices must have shape (M, k) with M = {m} rows like nodes, got "
                             f"{_shape(idx)}")
        idx = idx.long()
        if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) > nd):
            raise ValueError(f"neighbor_indices must lie in [0, {nd}] ({nd} = padding), got values in "
                             f"[{int(idx.min())}, {int(idx.max())}]; build them with pcreg.ops.knn(nodes, points, k)")
        k = idx.shape[1]
        valid = idx < nd  # (M, k)
        lengths = valid.sum(dim=1)
        has = lengths > 0

        xyz = torch.cat([points, points.new_zeros(1, 3)], dim=0)[idx]  # (M, k, 3)
        x1 = torch.cat([feats, feats.new_zeros(1, c)], dim=0)[idx]  # (M, k, C)
        rel = xyz - nodes[:, None]
        grouped = torch.cat([rel, _safe_norm(rel)[..., None], x1], dim=-1)  # (M, k, C + 4)

        e_flat = self.embed2(self.embed1(grouped[valid], lengths), lengths)  # (V, E)
        emb = grouped.new_zeros(m, k, self.embed_dim).index_put((valid,), e_flat)
        w = _safe_softmax(emb.max(dim=-1).values, ~valid)  # (M, k); rows without valid slot: zeros
        keypoints = torch.where(has[:, None], torch.einsum("mk,mkc->mc", w, xyz), nodes)

        att_map = emb * w[..., None]  # (M, k, E)
        sigma = F.softplus(self.sigma_linear(self.sigma_unary(att_map.sum(dim=1)))).squeeze(-1) + SIGMA_FLOOR

        neg = torch.tensor(float("-inf"), dtype=x1.dtype, device=x1.device)
        pooled = torch.where(valid[..., None], x1, neg).max(dim=1).values  # (M, C)
        pooled = torch.where(has[:, None], pooled, torch.zeros_like(pooled))
        desc_in = torch.cat([pooled[:, None].expand(m, k, c), x1, att_map], dim=-1)
        d_flat = self.desc2(self.desc1(desc_in[valid], lengths), lengths)  # (V, D)
        d_map = desc_in.new_full((m, k, self.descriptor_dim), float("-inf")).index_put((valid,), d_flat)
        desc = d_map.max(dim=1).values
        desc = torch.where(has[:, None], desc, torch.zeros_like(desc))
        return keypoints, sigma, torch.relu(desc)
