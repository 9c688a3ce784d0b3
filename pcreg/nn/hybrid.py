"""The coarse-matching blocks of MT-PCR and of its ablations.

One block updates the superpoint features of both clouds: a *self* stage inside each cloud, then a *cross*
stage between the clouds. The ``block`` parameter picks the variant the paper compares:

| block | self stage | cross stage |
|---|---|---|
| ``"hybrid"`` (MT-PCR) | Mamba over the Z-order serialized superpoints (:class:`~pcreg.nn.mamba.MambaEncoder`, one layer) | Transformer cross-attention |
| ``"geometric"`` (CAST / GeoTransformer) | geometric self-attention with the pairwise structure embedding | Transformer cross-attention |
| ``"transformer"`` | plain multi-head self-attention (no positional information) | Transformer cross-attention |
| ``"mamba"`` | Mamba as in ``"hybrid"`` | none (Mamba only) |

``cross_attention="full"`` is the paper's softmax attention (quadratic in the token count);
``"linear"`` uses the elu+1 kernel of :class:`~pcreg.nn.attention.LinearAttention` (normaliser epsilon
``linear_eps``), which makes the whole hybrid block linear in the number of tokens. There is no order indicator
unless ``order_indicator=True`` (MT-PCR uses none: its code defines one but never applies it).

MT-PCR's code computes its Mamba stage with ``mamba_layer="post-norm"``, ``mamba_init="default"`` and
``cell_alignment="world"`` (see :class:`~pcreg.nn.mamba.MambaEncoder`); the defaults are pcreg's.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from ..serialization.core import CELL_ALIGNMENTS
from ..validation import check_option
from .attention import GeometricStructureEmbedding, LinearTransformerLayer, RPETransformerLayer, TransformerLayer
from .mamba import MAMBA_INITS, MAMBA_LAYERS, MambaEncoder

__all__ = ["BLOCKS", "CROSS_ATTENTIONS", "CoarseMatchingBlock", "CoarseMatchingStack"]

BLOCKS = ("hybrid", "geometric", "transformer", "mamba")
"""Accepted values of ``block``."""

CROSS_ATTENTIONS = ("full", "linear")
"""Accepted values of ``cross_attention``."""


def _check_cloud(feats: Tensor, points: Tensor, name: str, d_model: int) -> None:
    if not isinstance(feats, Tensor) or feats.ndim != 2 or feats.shape[1] != d_model:
        shape = tuple(feats.shape) if isinstance(feats, Tensor) else type(feats).__name__
        raise ValueError(f"{name}_feats must be a tensor of shape (N, {d_model}), got {shape}")
    if not isinstance(points, Tensor) or points.ndim != 2 or points.shape != (feats.shape[0], 3):
        shape = tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__
        raise ValueError(f"{name}_points must be a tensor of shape ({feats.shape[0]}, 3), got {shape}")
    if points.device != feats.device:
        raise ValueError(f"{name}_points is on {points.device} but {name}_feats on {feats.device}; move them together")


class CoarseMatchingBlock(nn.Module):
    """One self + cross block over the superpoints of a pair (batch of one pair, as in CAST).

    Args:
        d_model: feature width C.
        num_heads: attention heads.
        block: ``"hybrid"``, ``"geometric"``, ``"transformer"`` or ``"mamba"`` (see the module docstring).
        cross_attention: ``"full"`` or ``"linear"``.
        order: serialization order of this block's Mamba stage (``"z"`` in MT-PCR; any of
            :data:`pcreg.serialization.ORDERS`); a stack takes it from its ``orders``.
        grid_size: serialization grid of the Mamba stage (MT-PCR: 0.02; None: fit each cloud's extent into
            2**depth cells).
        depth: serialization depth (None with a grid_size: the smallest that holds the cells, MT-PCR's rule).
        order_indicator: PointMamba's per-order scale and shift (off in MT-PCR).
        dropout: dropout of every stage.
        backend: selective-scan backend of the Mamba stage.
        mamba_layer: ``"pre-norm"`` or ``"post-norm"`` (MT-PCR's code), see :class:`~pcreg.nn.mamba.MambaEncoder`.
        mamba_init: ``"rescaled"`` or ``"default"`` (MT-PCR's code).
        cell_alignment: ``"cloud"`` or ``"world"`` (MT-PCR's code), the serialization grid's alignment.
        linear_eps: normaliser epsilon of ``cross_attention="linear"`` (pcreg 1e-6, CAST's linear layer 1e-4).

    Shape:
        - ref_feats (N, C), src_feats (M, C), ref_points (N, 3), src_points (M, 3)
        - ref_embedding (1, N, N, C), src_embedding (1, M, M, C): only for ``block="geometric"``
        - returns (ref_feats, src_feats) with the input shapes.

    Examples:
        >>> import torch
        >>> from pcreg.nn.hybrid import CoarseMatchingBlock
        >>> blk = CoarseMatchingBlock(32, 4, block="hybrid")
        >>> ref, src = blk(torch.randn(50, 32), torch.randn(40, 32), torch.rand(50, 3), torch.rand(40, 3))
        >>> ref.shape, src.shape
        (torch.Size([50, 32]), torch.Size([40, 32]))
    """

    def __init__(
        self,
        d_model: int = 128,
        num_heads: int = 4,
        *,
        block: str = "hybrid",
        cross_attention: str = "full",
        order: str = "z",
        grid_size: float | None = 0.02,
        depth: int | None = 16,
        order_indicator: bool = False,
        dropout: float = 0.0,
        backend: str = "auto",
        mamba_layer: str = "pre-norm",
        mamba_init: str = "rescaled",
        cell_alignment: str = "cloud",
        linear_eps: float = 1e-6,
    ) -> None:
        super().__init__()
        self.d_model = d_model
        self.block = check_option(block, "block", BLOCKS)
        self.cross_attention = check_option(cross_attention, "cross_attention", CROSS_ATTENTIONS)
        if not isinstance(order, str):
            raise TypeError(f"order must be one serialization order (a str), got {order!r}; a stack takes a list "
                            "as orders")
        if block in ("hybrid", "mamba"):
            self.self_stage = MambaEncoder(d_model, num_layers=1, orders=order, grid_size=grid_size, depth=depth,
                                           order_indicator=order_indicator, dropout=dropout, backend=backend,
                                           mamba_layer=mamba_layer, mamba_init=mamba_init,
                                           cell_alignment=cell_alignment)
        else:
            # validated here too, so that a bad value fails whatever the block
            check_option(mamba_layer, "mamba_layer", MAMBA_LAYERS)
            check_option(mamba_init, "mamba_init", MAMBA_INITS)
            check_option(cell_alignment, "cell_alignment", CELL_ALIGNMENTS)
            if block == "geometric":
                self.self_stage = RPETransformerLayer(d_model, num_heads, dropout)
            else:
                self.self_stage = TransformerLayer(d_model, num_heads, dropout)
        if block == "mamba":
            self.cross_stage = None
        elif cross_attention == "full":
            self.cross_stage = TransformerLayer(d_model, num_heads, dropout)
        else:
            self.cross_stage = LinearTransformerLayer(d_model, num_heads, dropout, eps=linear_eps)

    def _self(self, feats: Tensor, points: Tensor, embedding: Tensor | None) -> Tensor:
        if self.block in ("hybrid", "mamba"):
            return self.self_stage(feats, points)
        if self.block == "geometric":
            if embedding is None:
                raise ValueError("block='geometric' needs ref_embedding and src_embedding "
                                 "(GeometricStructureEmbedding of each cloud's points)")
            return self.self_stage(feats[None], embedding)[0]
        return self.self_stage(feats[None])[0]

    def forward(self, ref_feats: Tensor, src_feats: Tensor, ref_points: Tensor, src_points: Tensor,
                ref_embedding: Tensor | None = None, src_embedding: Tensor | None = None) -> tuple[Tensor, Tensor]:
        _check_cloud(ref_feats, ref_points, "ref", self.d_model)
        _check_cloud(src_feats, src_points, "src", self.d_model)
        ref = self._self(ref_feats, ref_points, ref_embedding)
        src = self._self(src_feats, src_points, src_embedding)
        if self.cross_stage is not None:
            ref_new = self.cross_stage(ref[None], src[None])[0]
            src = self.cross_stage(src[None], ref[None])[0]
            ref = ref_new
        return ref, src


class CoarseMatchingStack(nn.Module):
    """A stack of :class:`CoarseMatchingBlock` (3 blocks of width 128 and 4 heads in MT-PCR/CAST).

    For ``block="geometric"`` the pairwise geometric structure embedding of each cloud is computed once
    per forward and shared by the blocks (O(N²·C) memory: the reason the attention baseline is quadratic).

    Args:
        d_model: feature width C.
        num_heads: attention heads.
        num_blocks: number of blocks.
        block: the variant, as in :class:`CoarseMatchingBlock`.
        cross_attention: ``"full"`` or ``"linear"``.
        orders: serialization order per block (a string for all, or a list cycled over the blocks).
        grid_size: serialization grid of the Mamba stages (MT-PCR: 0.02; None: fit each cloud's extent).
        depth: serialization depth (None with a grid_size: the smallest that holds the cells, MT-PCR's rule).
        order_indicator: PointMamba's per-order scale and shift (off in MT-PCR).
        sigma_d: distance scale of the geometric embedding (``block="geometric"`` only).
        sigma_a: angle scale of the geometric embedding, degrees.
        angle_k: neighbours used for the triplet angles.
        dropout: dropout of every stage.
        backend: selective-scan backend of the Mamba stages.
        mamba_layer: ``"pre-norm"`` or ``"post-norm"`` (MT-PCR's code), as in :class:`CoarseMatchingBlock`.
        mamba_init: ``"rescaled"`` or ``"default"`` (MT-PCR's code).
        cell_alignment: ``"cloud"`` or ``"world"`` (MT-PCR's code).
        linear_eps: normaliser epsilon of ``cross_attention="linear"``.

    Shape:
        as :class:`CoarseMatchingBlock` (without the embeddings).

    Examples:
        >>> import torch
        >>> from pcreg.nn.hybrid import CoarseMatchingStack
        >>> stack = CoarseMatchingStack(32, 4, num_blocks=2, block="geometric", sigma_d=0.2)
        >>> ref, src = stack(torch.randn(30, 32), torch.randn(20, 32), torch.rand(30, 3), torch.rand(20, 3))
        >>> ref.shape
        torch.Size([30, 32])
    """

    def __init__(
        self,
        d_model: int = 128,
        num_heads: int = 4,
        *,
        num_blocks: int = 3,
        block: str = "hybrid",
        cross_attention: str = "full",
        orders: str | Sequence[str] = ("z", "z", "z"),
        grid_size: float | None = 0.02,
        depth: int | None = 16,
        order_indicator: bool = False,
        sigma_d: float = 0.2,
        sigma_a: float = 15.0,
        angle_k: int = 3,
        dropout: float = 0.0,
        backend: str = "auto",
        mamba_layer: str = "pre-norm",
        mamba_init: str = "rescaled",
        cell_alignment: str = "cloud",
        linear_eps: float = 1e-6,
    ) -> None:
        super().__init__()
        if not isinstance(num_blocks, int) or num_blocks < 1:
            raise ValueError(f"num_blocks must be a positive int, got {num_blocks!r}")
        order_list = [orders] if isinstance(orders, str) else list(orders)
        if not order_list:
            raise ValueError("orders must name at least one serialization order")
        self.block = check_option(block, "block", BLOCKS)
        self.blocks = nn.ModuleList(
            CoarseMatchingBlock(d_model, num_heads, block=block, cross_attention=cross_attention,
                                order=order_list[i % len(order_list)], grid_size=grid_size, depth=depth,
                                order_indicator=order_indicator, dropout=dropout, backend=backend,
                                mamba_layer=mamba_layer, mamba_init=mamba_init, cell_alignment=cell_alignment,
                                linear_eps=linear_eps)
            for i in range(num_blocks)
        )
        self.embedding = GeometricStructureEmbedding(d_model, sigma_d, sigma_a, angle_k) if block == "geometric" else None

    def forward(self, ref_feats: Tensor, src_feats: Tensor, ref_points: Tensor, src_points: Tensor) -> tuple[Tensor, Tensor]:
        ref_emb = src_emb = None
        if self.embedding is not None:
            ref_emb = self.embedding(ref_points[None].to(ref_feats.dtype))
            src_emb = self.embedding(src_points[None].to(src_feats.dtype))
        for blk in self.blocks:
            ref_feats, src_feats = blk(ref_feats, src_feats, ref_points, src_points, ref_emb, src_emb)
        return ref_feats, src_feats
