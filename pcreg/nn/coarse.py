"""The coarse matching module of MT-PCR: CAST's spot-guided matcher with Mamba superpoint self-attention.

Two levels of one pair take part: the *superpoints* (the coarsest pyramid level) and the *semi-dense nodes*
(level 2, where the coarse correspondences and the keypoints live). After projecting both to ``d_model``
and a linear cross-attention between the clouds' nodes, each of the ``num_blocks`` blocks runs:

1. a :class:`~pcreg.nn.hybrid.CoarseMatchingBlock` on the superpoints: self stage (Mamba over the Z-order
   serialized superpoints in MT-PCR; geometric or plain attention in the ablations), then cross-attention;
2. upsampling fusion: each node adds the (transformed) feature of its nearest superpoint;
3. downsampling fusion: each superpoint adds the inverse-squared-distance weighted mean of its 4 nearest nodes;
4. matching scores ``S`` (:func:`~pcreg.nn.matching.dual_softmax`) between the clouds' nodes, the
   compatibility-weighted confidence (:func:`~pcreg.nn.matching.matching_confidence`), seeds
   (:func:`~pcreg.nn.attention.select_seeds`) and spots (:func:`~pcreg.nn.attention.select_spots`);
5. consistency-aware self-attention of every node to its cloud's seeds, then spot-guided cross-attention of
   every node to its spots in the other cloud.

Distances among nodes are **squared**, as in CAST: the compatibility scale ``sigma_c`` is in squared units
(m² for metric data) and the neighbour orders only depend on the ranking.

The defaults are pcreg's. The authors' code (MT-PCR's ``SpotGuidedGeoMamba``, CAST's
``SpotGuidedGeoTransformer`` with ``block="geometric"``, where the Mamba options do nothing) is computed by the
options of :data:`UPSTREAM_OPTIONS`; each option alone changes only what its name says. What remains different
is floating-point rounding (operation order, fused attention kernels) and ties in neighbour or curve orders.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Sequence

import torch
from torch import Tensor, nn

from ..validation import check_bool, check_option
from .attention import (
    EMPTY_SEEDS,
    ConsistencyAwareSelfAttention,
    LinearTransformerLayer,
    SpotGuidedCrossAttention,
    select_seeds,
    select_spots,
    spot_neighborhoods,
)
from .backbone import UnaryBlock
from .hybrid import CoarseMatchingStack
from .matching import dual_softmax, matching_confidence

__all__ = ["CoarseMatchingOutput", "SpotGuidedCoarseMatching", "squared_distances", "DOWN_K", "DOWN_FUSIONS",
           "DOWN_WEIGHTS", "UPSTREAM_OPTIONS"]

DOWN_K = 4
"""Semi-dense nodes averaged into each superpoint by the downsampling fusion (CAST: 4)."""

DOWN_FUSIONS = ("after-up", "before-up")
"""Accepted ``down_fusion``: which node features the downsampling fusion of a block averages.

- ``"after-up"`` (pcreg): the node features after this block's upsampling fusion.
- ``"before-up"`` (the authors' code): the node features the block started with (the previous block's
  spot-guided output, or the node cross-attention's for the first block).
"""

DOWN_WEIGHTS = ("clamp", "eps")
"""Accepted ``down_weights``: the inverse squared distance weights of the downsampling fusion.

- ``"clamp"`` (pcreg): ``1 / max(d², 1e-12)``, with ``d²`` from :func:`squared_distances`.
- ``"eps"`` (the authors' code): ``1 / (||node - superpoint||² + 1e-8)``, from the coordinate differences.

Both are then normalised to sum to 1 over the :data:`DOWN_K` nearest nodes.
"""

UPSTREAM_OPTIONS: dict[str, Any] = {
    "mamba_layer": "post-norm",
    "mamba_init": "default",
    "cell_alignment": "world",
    "down_fusion": "before-up",
    "linear_eps": 1e-4,
    "fusion_bias": True,
    "down_weights": "eps",
    "empty_seeds": "bias",
    "seed_criterion": "below",
}
"""Keyword arguments of :class:`SpotGuidedCoarseMatching` that compute the authors' coarse module.

With ``block="hybrid"`` (and the other defaults: 3 blocks of width 128, 4 heads, ``orders="z"``,
``grid_size=0.02``, ``sigma_c=0.15``, 48 seeds at 0.3, spots 12/4/12) this is MT-PCR's ``SpotGuidedGeoMamba``;
with ``block="geometric"`` CAST's ``SpotGuidedGeoTransformer`` (the Mamba options then do nothing).
MT-PCR's serializer picks its depth adaptively (``depth=None``), which gives the same Z-order codes as
``depth=16``.
"""


class CoarseMatchingOutput(NamedTuple):
    """What :class:`SpotGuidedCoarseMatching` returns (rows: target nodes, columns: source nodes).

    Attributes:
        target_feats: (N, d_model) final target node features.
        source_feats: (M, d_model) final source node features.
        spot_scores: one (N, M) dual-softmax score matrix per block.
        target_compatibility: (N, num_blocks) compatibility of each target node, per block.
        source_compatibility: (M, num_blocks).
    """

    target_feats: Tensor
    source_feats: Tensor
    spot_scores: tuple[Tensor, ...]
    target_compatibility: Tensor
    source_compatibility: Tensor


def _unary(cin: int, cout: int, group_norm: int, bias: bool) -> UnaryBlock:
    """A :class:`~pcreg.nn.backbone.UnaryBlock`; ``bias`` adds a bias to its Linear (CAST's ``UnaryBlock``).

    The bias is drawn like ``nn.Linear``'s, ``U(-1/sqrt(cin), 1/sqrt(cin))``, after the weight; without it the
    block (parameters and random draws) is the plain one.
    """
    block = UnaryBlock(cin, cout, group_norm)
    if bias:
        lin = block.linear
        lin.bias = nn.Parameter(torch.empty(cout, dtype=lin.weight.dtype, device=lin.weight.device))
        bound = 1.0 / math.sqrt(cin) if cin else 0.0
        nn.init.uniform_(lin.bias, -bound, bound)
    return block


def _unary_chain(cin: int, cout: int, group_norm: int, n: int, bias: bool = False) -> nn.ModuleList:
    return nn.ModuleList(_unary(cin if i == 0 else cout, cout, group_norm, bias) for i in range(n))


def _run(chain: nn.ModuleList, x: Tensor) -> Tensor:
    for layer in chain:
        x = layer(x)
    return x


def squared_distances(x: Tensor, y: Tensor) -> Tensor:
    """Pairwise squared Euclidean distances, clamped at 0.

    Shape:
        x: (N, 3), y: (M, 3) -> (N, M)

    Examples:
        >>> import torch
        >>> squared_distances(torch.zeros(1, 3), torch.tensor([[1.0, 2.0, 2.0]])).item()
        9.0
    """
    d = (x * x).sum(-1)[:, None] + (y * y).sum(-1)[None, :] - 2.0 * x @ y.T
    return d.clamp_min_(0.0)



class SpotGuidedCoarseMatching(nn.Module):
    """CAST's spot-guided coarse matcher with MT-PCR's Mamba superpoint self-attention (one pair).

    Args:
        superpoint_dim: channels of the superpoint features (the backbone's coarsest level).
        node_dim: channels of the semi-dense node features (the backbone's level 2).
        d_model: hidden width (CAST: 128).
        num_heads: attention heads (4).
        num_blocks: blocks (3).
        block: superpoint self stage, ``"hybrid"`` (MT-PCR: Mamba then cross-attention), ``"mamba"``,
            ``"transformer"`` or ``"geometric"`` (CAST); see :mod:`pcreg.nn.hybrid`.
        cross_attention: superpoint cross-attention, ``"full"`` or ``"linear"``.
        orders: serialization order of each block's Mamba stage (a string, or a list cycled over the blocks).
        grid_size: serialization cell (MT-PCR: 0.02 m; None fits each cloud into ``2**depth`` cells).
        depth: Z-order depth (None with a grid_size: the smallest that holds the cells, MT-PCR's adaptive rule;
            for ``"z"`` every depth that holds the cells gives the same codes).
        order_indicator: PointMamba's per-order affine (off in MT-PCR).
        sigma_c: compatibility scale on squared distances (CAST: 0.15 m² on 3DMatch, 1.8 m² on KITTI).
        num_seeds: seeds per cloud (48).
        seed_threshold: compatibility fraction of the seed criterion (0.3).
        seed_criterion: ``"above"`` (seeds among consistent nodes) or ``"below"`` (CAST's code, see
            :func:`~pcreg.nn.attention.select_seeds`).
        spot_neighbors: candidate neighbours of the spot selection (12; CAST's ``k``).
        spots: confident neighbours per node (4).
        spot_k: nodes per spot (12).
        sigma_d: geometric-embedding distance scale (``block="geometric"`` only).
        sigma_a: geometric-embedding angle scale, degrees.
        angle_k: geometric-embedding angle neighbours.
        group_norm: GroupNorm groups of the fusion unary blocks (must divide ``d_model``).
        dropout: dropout of every attention layer.
        backend: selective-scan backend of the Mamba stages.
        mamba_layer: ``"pre-norm"`` or ``"post-norm"`` (the authors' code), the Mamba layer's layout; see
            :class:`~pcreg.nn.mamba.MambaEncoder`.
        mamba_init: ``"rescaled"`` or ``"default"`` (the authors' code), the Mamba layers' initialisation.
        cell_alignment: ``"cloud"`` or ``"world"`` (the authors' code), the serialization grid; see
            :func:`pcreg.serialization.quantize`.
        down_fusion: ``"after-up"`` or ``"before-up"`` (the authors' code), see :data:`DOWN_FUSIONS`.
        linear_eps: normaliser epsilon of the node linear cross-attention (and of ``cross_attention="linear"``):
            pcreg 1e-6, the authors' code 1e-4.
        fusion_bias: give the Linear of every fusion unary block a bias (the authors' ``UnaryBlock``: True).
        down_weights: ``"clamp"`` or ``"eps"`` (the authors' code), see :data:`DOWN_WEIGHTS`.
        empty_seeds: ``"zero"`` or ``"bias"`` (the authors' code), the consistency-aware message of a cloud
            without seeds (see :class:`~pcreg.nn.attention.ConsistencyAwareSelfAttention`).

    Shape:
        - target_superpoints (Nc, 3), target_superpoint_feats (Nc, superpoint_dim), same for source (Mc, ...)
        - target_nodes (N, 3), target_node_feats (N, node_dim), same for source (M, ...)
        - returns :class:`CoarseMatchingOutput`

    Examples:
        >>> import torch
        >>> m = SpotGuidedCoarseMatching(16, 8, d_model=16, num_heads=2, num_blocks=2, group_norm=4)
        >>> out = m(torch.rand(6, 3), torch.randn(6, 16), torch.rand(5, 3), torch.randn(5, 16),
        ...         torch.rand(30, 3), torch.randn(30, 8), torch.rand(25, 3), torch.randn(25, 8))
        >>> out.target_feats.shape, out.spot_scores[0].shape, out.source_compatibility.shape
        (torch.Size([30, 16]), torch.Size([30, 25]), torch.Size([25, 2]))
        >>> mtpcr = SpotGuidedCoarseMatching(1024, 512, **UPSTREAM_OPTIONS)  # the authors' MT-PCR module
        >>> mtpcr.fusion_bias, mtpcr.down_fusion
        (True, 'before-up')
    """

    def __init__(
        self,
        superpoint_dim: int,
        node_dim: int,
        *,
        d_model: int = 128,
        num_heads: int = 4,
        num_blocks: int = 3,
        block: str = "hybrid",
        cross_attention: str = "full",
        orders: str | Sequence[str] = ("z", "z", "z"),
        grid_size: float | None = 0.02,
        depth: int | None = 16,
        order_indicator: bool = False,
        sigma_c: float = 0.15,
        num_seeds: int = 48,
        seed_threshold: float = 0.3,
        seed_criterion: str = "above",
        spot_neighbors: int = 12,
        spots: int = 4,
        spot_k: int = 12,
        sigma_d: float = 0.2,
        sigma_a: float = 15.0,
        angle_k: int = 3,
        group_norm: int = 32,
        dropout: float = 0.0,
        backend: str = "auto",
        mamba_layer: str = "pre-norm",
        mamba_init: str = "rescaled",
        cell_alignment: str = "cloud",
        down_fusion: str = "after-up",
        linear_eps: float = 1e-6,
        fusion_bias: bool = False,
        down_weights: str = "clamp",
        empty_seeds: str = "zero",
    ) -> None:
        super().__init__()
        if d_model % group_norm:
            raise ValueError(f"group_norm ({group_norm}) must divide d_model ({d_model})")
        if seed_criterion not in ("above", "below"):
            raise ValueError(f"seed_criterion must be 'above' or 'below', got {seed_criterion!r}")
        if not sigma_c > 0:
            raise ValueError(f"sigma_c must be > 0 (squared distance units), got {sigma_c!r}")
        self.down_fusion = check_option(down_fusion, "down_fusion", DOWN_FUSIONS)
        self.down_weights = check_option(down_weights, "down_weights", DOWN_WEIGHTS)
        self.empty_seeds = check_option(empty_seeds, "empty_seeds", EMPTY_SEEDS)
        self.fusion_bias = check_bool(fusion_bias, "fusion_bias")
        self.d_model = d_model
        self.block = block
        self.sigma_c = float(sigma_c)
        self.num_seeds, self.seed_threshold, self.seed_criterion = num_seeds, seed_threshold, seed_criterion
        self.spot_neighbors, self.spots, self.spot_k = spot_neighbors, spots, spot_k
        self.superpoint_proj = nn.Linear(superpoint_dim, d_model)
        self.node_proj = nn.Linear(node_dim, d_model)
        self.node_cross = LinearTransformerLayer(d_model, num_heads, dropout, eps=linear_eps)
        # the superpoint blocks (and the geometric embedding of the "geometric" baseline) run one at a time,
        # interleaved with the node stages below
        self.superpoint_stack = CoarseMatchingStack(
            d_model, num_heads, num_blocks=num_blocks, block=block, cross_attention=cross_attention, orders=orders,
            grid_size=grid_size, depth=depth, order_indicator=order_indicator, sigma_d=sigma_d, sigma_a=sigma_a,
            angle_k=angle_k, dropout=dropout, backend=backend, mamba_layer=mamba_layer, mamba_init=mamba_init,
            cell_alignment=cell_alignment, linear_eps=linear_eps,
        )
        bias = self.fusion_bias
        self.up_inner = nn.ModuleList(_unary_chain(d_model, d_model, group_norm, 2, bias) for _ in range(num_blocks))
        self.up_outer = nn.ModuleList(_unary(d_model, d_model, group_norm, bias) for _ in range(num_blocks))
        self.down_inner = nn.ModuleList(_unary_chain(d_model, d_model, group_norm, 2, bias) for _ in range(num_blocks))
        self.down_outer = nn.ModuleList(_unary(d_model, d_model, group_norm, bias) for _ in range(num_blocks))
        self.seed_attention = nn.ModuleList(ConsistencyAwareSelfAttention(d_model, num_heads, dropout,
                                                                          empty_seeds=self.empty_seeds)
                                            for _ in range(num_blocks))
        self.spot_attention = nn.ModuleList(SpotGuidedCrossAttention(d_model, num_heads, dropout)
                                            for _ in range(num_blocks))

    @torch.no_grad()
    def _down_weights(self, superpoints: Tensor, nodes: Tensor) -> tuple[Tensor, Tensor]:
        """Indices (Nc, k) of each superpoint's nearest nodes and their normalised 1/d² weights."""
        d2 = squared_distances(superpoints, nodes)
        kk = min(DOWN_K, nodes.shape[0])
        dist, idx = d2.topk(kk, dim=1, largest=False)
        if self.down_weights == "eps":
            w = 1.0 / ((nodes[idx] - superpoints[:, None, :]).pow(2).sum(-1) + 1e-8)
        else:
            w = 1.0 / dist.clamp_min(1e-12)
        return idx, w / w.sum(1, keepdim=True)

    def forward(self, target_superpoints: Tensor, target_superpoint_feats: Tensor, source_superpoints: Tensor,
                source_superpoint_feats: Tensor, target_nodes: Tensor, target_node_feats: Tensor,
                source_nodes: Tensor, source_node_feats: Tensor) -> CoarseMatchingOutput:
        """Match the semi-dense nodes of a pair (see the class docstring for shapes)."""
        for name, pts, feats in (("target_superpoints", target_superpoints, target_superpoint_feats),
                                 ("source_superpoints", source_superpoints, source_superpoint_feats),
                                 ("target_nodes", target_nodes, target_node_feats),
                                 ("source_nodes", source_nodes, source_node_feats)):
            if not isinstance(pts, Tensor) or pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 1:
                raise ValueError(f"{name} must be a non-empty (n, 3) tensor, got "
                                 f"{tuple(pts.shape) if isinstance(pts, Tensor) else type(pts).__name__}")
            if not isinstance(feats, Tensor) or feats.ndim != 2 or feats.shape[0] != pts.shape[0]:
                raise ValueError(f"the features of {name} must be ({pts.shape[0]}, C), got "
                                 f"{tuple(feats.shape) if isinstance(feats, Tensor) else type(feats).__name__}")
        dtype = target_node_feats.dtype
        with torch.no_grad():
            pts = [p.detach().to(dtype) for p in (target_superpoints, source_superpoints, target_nodes, source_nodes)]
            t_sp, s_sp, t_nd, s_nd = pts
            d_t, d_s = squared_distances(t_nd, t_nd), squared_distances(s_nd, s_nd)
            up_t = squared_distances(t_nd, t_sp).argmin(1)
            up_s = squared_distances(s_nd, s_sp).argmin(1)
            down_t, wdown_t = self._down_weights(t_sp, t_nd)
            down_s, wdown_s = self._down_weights(s_sp, s_nd)
            near_t = spot_neighborhoods(d_t[None], k=self.spot_neighbors, spot_k=self.spot_k)
            near_s = spot_neighborhoods(d_s[None], k=self.spot_neighbors, spot_k=self.spot_k)
        emb_t = emb_s = None
        if self.superpoint_stack.embedding is not None:
            emb_t, emb_s = self.superpoint_stack.embedding(t_sp[None]), self.superpoint_stack.embedding(s_sp[None])

        sp_t = self.superpoint_proj(target_superpoint_feats)
        sp_s = self.superpoint_proj(source_superpoint_feats)
        f_t = self.node_proj(target_node_feats)
        f_s = self.node_proj(source_node_feats)
        f_t, f_s = self.node_cross(f_t[None], f_s[None])[0], self.node_cross(f_s[None], f_t[None])[0]

        scores, compat_t, compat_s = [], [], []
        for b, blk in enumerate(self.superpoint_stack.blocks):
            sp_t, sp_s = blk(sp_t, sp_s, t_sp, s_sp, emb_t, emb_s)
            # upsampling fusion: nodes take their superpoint's feature
            g_t = self.up_outer[b](_run(self.up_inner[b], sp_t[up_t]) + f_t)
            g_s = self.up_outer[b](_run(self.up_inner[b], sp_s[up_s]) + f_s)
            if self.down_fusion == "after-up":
                f_t, f_s = g_t, g_s
            # downsampling fusion: superpoints take their nearest nodes' weighted mean
            sp_t = self.down_outer[b](_run(self.down_inner[b], (f_t[down_t] * wdown_t[..., None]).sum(1)) + sp_t)
            sp_s = self.down_outer[b](_run(self.down_inner[b], (f_s[down_s] * wdown_s[..., None]).sum(1)) + sp_s)
            f_t, f_s = g_t, g_s
            s = dual_softmax(f_t, f_s)
            scores.append(s)
            conf_t, c_t, m_t, conf_s, c_s, m_s = matching_confidence(s, d_t, d_s, self.sigma_c)
            compat_t.append(c_t)
            compat_s.append(c_s)
            f_t, f_s = self._sparse_attention(b, f_t, f_s, conf_t.detach(), c_t, m_t, conf_s.detach(), c_s, m_s,
                                              d_t, d_s, near_t, near_s)
        return CoarseMatchingOutput(f_t, f_s, tuple(scores), torch.stack(compat_t, 1), torch.stack(compat_s, 1))

    def _sparse_attention(self, b: int, f_t: Tensor, f_s: Tensor, conf_t: Tensor, c_t: Tensor, m_t: Tensor,
                          conf_s: Tensor, c_s: Tensor, m_s: Tensor, d_t: Tensor, d_s: Tensor,
                          near_t: tuple[Tensor, Tensor], near_s: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
        seeds = [select_seeds(conf[None], c[None].detach(), self.num_seeds, self.seed_threshold,
                              criterion=self.seed_criterion) for conf, c in ((conf_t, c_t), (conf_s, c_s))]
        f_t = self.seed_attention[b](f_t[None], *seeds[0])[0]
        f_s = self.seed_attention[b](f_s[None], *seeds[1])[0]
        spots_t = select_spots(conf_t[None], m_t[None], d_t[None], d_s[None], k=self.spot_neighbors,
                               spots=self.spots, spot_k=self.spot_k, neighbors=(near_t[0], near_s[1]))
        spots_s = select_spots(conf_s[None], m_s[None], d_s[None], d_t[None], k=self.spot_neighbors,
                               spots=self.spots, spot_k=self.spot_k, neighbors=(near_s[0], near_t[1]))
        new_t = self.spot_attention[b](f_t[None], f_s[None], *spots_t)[0]
        new_s = self.spot_attention[b](f_s[None], f_t[None], *spots_s)[0]
        return new_t, new_s
