"""Attention layers of the coarse matching module (GeoTransformer / CAST).

Everything here is a ``torch.nn.Module`` (with a functional twin where that makes sense) working on batched token
sets ``(B, N, C)``. Masks follow one convention throughout: a boolean mask is ``True`` where a token or a pair is
**padded / blocked**; a float ``attn_mask`` is added to the logits. A query row whose keys are all blocked gets
all-zero attention weights and a zero output (never NaN). Layers follow the device and dtype of their inputs
(and parameters: call ``.to(...)`` on the module as usual).

Contents:

- :func:`masked_attention`, :class:`MultiHeadAttention`: scaled dot-product attention with padding masks,
  attention masks and additive logit biases; self- or cross-attention.
- :class:`TransformerLayer`: attention, then ``LayerNorm(x + attn)``, then ``LayerNorm(x + FFN(x))`` (the
  post-norm layout of GeoTransformer's ``TransformerLayer``; the FFN is ``C -> 2C -> C`` with ReLU).
- :func:`sinusoidal_embedding`, :func:`geometric_structure_indices`, :class:`GeometricStructureEmbedding`:
  GeoTransformer's pairwise-distance and triplet-angle embedding ``(B, N, N, C)``.
- :class:`GeometricSelfAttention`, :class:`RPETransformerLayer`: attention with a relative positional
  embedding, logits ``(q_i . k_j + q_i . W_p r_ij) / sqrt(d_head)``.
- :func:`linear_attention`, :class:`LinearAttention`, :class:`LinearTransformerLayer`: kernelized attention
  with the ``elu(x) + 1`` feature map, linear in the number of tokens.
- :func:`spot_attention`, :class:`SpotGuidedCrossAttention`: CAST's cross-attention where each node attends
  only to its own set of "spot" nodes in the other cloud (fused numba kernels on CPU, a torch path elsewhere).
- :class:`ConsistencyAwareSelfAttention`: CAST's self-attention where every node attends to a shared set of
  seed nodes of its own cloud.
- :func:`select_seeds`, :func:`select_spots`, :func:`spot_neighborhoods`: CAST's seed and spot selection
  (CAST, Huang et al., NeurIPS 2024); the neighbourhoods depend on the geometry only and can be reused.

Examples:
    >>> import torch
    >>> from pcreg.nn.attention import TransformerLayer
    >>> layer = TransformerLayer(32, 4)
    >>> ref, src = torch.randn(2, 10, 32), torch.randn(2, 7, 32)
    >>> layer(ref, src).shape
    torch.Size([2, 10, 32])
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ._common import _check_tensor, _FeedForward, _np, _shape, cpu_op

__all__ = [
    "masked_attention",
    "MultiHeadAttention",
    "TransformerLayer",
    "sinusoidal_embedding",
    "geometric_structure_indices",
    "GeometricStructureEmbedding",
    "GeometricSelfAttention",
    "RPETransformerLayer",
    "linear_attention",
    "LinearAttention",
    "LinearTransformerLayer",
    "gather_tokens",
    "spot_attention",
    "SpotGuidedCrossAttention",
    "ConsistencyAwareSelfAttention",
    "select_seeds",
    "select_spots",
    "spot_neighborhoods",
    "SPOT_BACKENDS",
    "EMPTY_SEEDS",
]


EMPTY_SEEDS = ("zero", "bias")
"""Accepted ``empty_seeds`` of :class:`ConsistencyAwareSelfAttention`: the message of a cloud with no seed."""


# ----------------------------------------------------------------------------------------------------------------
# validation helpers


def _check_bool_mask(mask: Any, name: str, shape: tuple[int, ...], expected: str) -> Tensor | None:
    if mask is None:
        return None
    if not isinstance(mask, Tensor) or mask.dtype != torch.bool:
        raise TypeError(f"{name} must be a bool tensor of shape {expected} (True = padded), got "
                        f"{getattr(mask, 'dtype', type(mask).__name__)}")
    if tuple(mask.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {expected} = {tuple(shape)}, got {_shape(mask)}")
    return mask


def _check_heads(d_model: int, num_heads: int) -> None:
    if not isinstance(d_model, int) or d_model <= 0:
        raise ValueError(f"d_model must be a positive int, got {d_model!r}")
    if not isinstance(num_heads, int) or num_heads <= 0:
        raise ValueError(f"num_heads must be a positive int, got {num_heads!r}")
    if d_model % num_heads != 0:
        raise ValueError(f"d_model ({d_model}) must be divisible by num_heads ({num_heads}); "
                         f"pick e.g. num_heads in {[h for h in range(1, min(d_model, 16) + 1) if d_model % h == 0]}")


def _split_heads(x: Tensor, num_heads: int) -> Tensor:
    """(B, N, C) -> (B, H, N, C / H)."""
    b, n, c = x.shape
    return x.view(b, n, num_heads, c // num_heads).transpose(1, 2)


def _merge_heads(x: Tensor) -> Tensor:
    """(B, H, N, D) -> (B, N, H * D)."""
    b, h, n, d = x.shape
    return x.transpose(1, 2).reshape(b, n, h * d)


def _safe_softmax(logits: Tensor, blocked: Tensor | None) -> Tensor:
    """Softmax over the last dim; blocked entries (and ``-inf`` logits) get weight 0; empty rows are all zero."""
    if blocked is not None:
        logits = logits.masked_fill(blocked, float("-inf"))
    shift = logits.detach().amax(dim=-1, keepdim=True)
    shift = torch.where(torch.isfinite(shift), shift, torch.zeros_like(shift))
    e = torch.exp(logits - shift)
    s = e.sum(dim=-1, keepdim=True)
    return e / torch.where(s > 0, s, torch.ones_like(s))


# ----------------------------------------------------------------------------------------------------------------
# dense multi-head attention


def masked_attention(
    q: Tensor,
    k: Tensor,
    v: Tensor,
    *,
    key_padding_mask: Tensor | None = None,
    attn_mask: Tensor | None = None,
    bias: Tensor | None = None,
    dropout_p: float = 0.0,
    training: bool = False,
    scale: float | None = None,
) -> tuple[Tensor, Tensor]:
    """Scaled dot-product attention over split heads, with masks and an additive logit bias.

    ``logits = scale * q @ k^T + bias + attn_mask`` (float mask), blocked pairs removed, softmax over keys.
    Unlike ``torch.nn.functional.scaled_dot_product_attention``, a row with every key blocked returns zeros.

    Args:
        q: Queries.
        k: Keys.
        v: Values.
        key_padding_mask: True where a key is padding.
        attn_mask: Bool (True = blocked) or float (added to the logits), broadcastable as shown.
        bias: Additive logits, e.g. a relative positional term (already scaled as wanted).
        dropout_p: Dropout on the attention weights (only when ``training``).
        training: Whether dropout is active.
        scale: Logit scale; default ``1 / sqrt(D)``.

    Returns:
        ``(output, weights)``.

    Shape:
        - q: (B, H, N, D); k: (B, H, M, D); v: (B, H, M, Dv)
        - key_padding_mask: (B, M); attn_mask: (B or 1, N, M) or (N, M); bias: broadcastable to (B, H, N, M)
        - output: (B, H, N, Dv); weights: (B, H, N, M)

    Examples:
        >>> import torch
        >>> q, k, v = torch.randn(1, 2, 3, 4), torch.randn(1, 2, 5, 4), torch.randn(1, 2, 5, 4)
        >>> pad = torch.ones(1, 5, dtype=torch.bool)            # every key padded
        >>> out, w = masked_attention(q, k, v, key_padding_mask=pad)
        >>> bool((out == 0).all()), bool((w == 0).all())
        (True, True)
    """
    _check_tensor(q, "q", 4, "(B, H, N, D)")
    b, h, n, d = q.shape
    _check_tensor(k, "k", 4, f"(B, H, M, {d})", last=d)
    _check_tensor(v, "v", 4, "(B, H, M, Dv)")
    m = k.shape[2]
    if k.shape[:2] != (b, h) or v.shape[:3] != k.shape[:3]:
        raise ValueError(f"q, k, v disagree: q {_shape(q)}, k {_shape(k)}, v {_shape(v)}; expected (B, H, N, D), "
                         "(B, H, M, D), (B, H, M, Dv)")
    scale = 1.0 / math.sqrt(d) if scale is None else scale
    logits = torch.matmul(q, k.transpose(-1, -2)) * scale
    blocked = None
    if key_padding_mask is not None:
        _check_bool_mask(key_padding_mask, "key_padding_mask", (b, m), "(B, M)")
        blocked = key_padding_mask[:, None, None, :]
    if attn_mask is not None:
        if not isinstance(attn_mask, Tensor):
            raise TypeError(f"attn_mask must be a tensor, got {type(attn_mask).__name__}")
        am = attn_mask
        if am.ndim == 2:
            am = am[None]
        if am.ndim != 3 or am.shape[0] not in (1, b) or tuple(am.shape[1:]) != (n, m):
            raise ValueError(f"attn_mask must have shape (B or 1, N, M) = ({b} or 1, {n}, {m}) or (N, M), "
                             f"got {_shape(attn_mask)}")
        am = am[:, None]
        if am.dtype == torch.bool:
            blocked = am if blocked is None else (blocked | am)
        else:
            logits = logits + am.to(logits.dtype)
    if bias is not None:
        if not isinstance(bias, Tensor) or bias.ndim != 4:
            raise ValueError(f"bias must be a 4-d tensor broadcastable to (B, H, N, M) = {(b, h, n, m)}, "
                             f"got {_shape(bias)}")
        try:
            torch.broadcast_shapes(tuple(bias.shape), (b, h, n, m))
        except RuntimeError:
            raise ValueError(f"bias must be broadcastable to (B, H, N, M) = {(b, h, n, m)}, got {_shape(bias)}") from None
        logits = logits + bias
    weights = _safe_softmax(logits, blocked)
    attn = F.dropout(weights, p=dropout_p, training=training) if dropout_p > 0 else weights
    return torch.matmul(attn, v), weights


class MultiHeadAttention(nn.Module):
    """Multi-head attention with q/k/v and output projections, for self- or cross-attention.

    The output projection is included here (GeoTransformer keeps it in its ``AttentionLayer``; the computation
    is the same). A query row whose keys are all blocked (in every head) outputs zeros, bias included.

    Args:
        d_model: Feature width C (divisible by ``num_heads``).
        num_heads: Number of heads H.
        dropout: Dropout on the attention weights.

    Shape:
        - query: (B, N, C); key: (B, M, C); value: (B, M, C) (defaults to ``key``)
        - key_padding_mask: (B, M) bool, True = padded
        - attn_mask: (B or 1, N, M) bool (True = blocked) or float (additive)
        - bias: (B, H, N, M) (or broadcastable) additive logits
        - output: (B, N, C); weights (if ``return_weights``): (B, H, N, M)

    Examples:
        >>> import torch
        >>> mha = MultiHeadAttention(16, 4)
        >>> x, y = torch.randn(2, 5, 16), torch.randn(2, 8, 16)
        >>> out, w = mha(x, y, return_weights=True)
        >>> out.shape, w.shape
        (torch.Size([2, 5, 16]), torch.Size([2, 4, 5, 8]))
    """

    def __init__(self, d_model: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        _check_heads(d_model, num_heads)
        self.d_model, self.num_heads, self.dropout = d_model, num_heads, float(dropout)
        self.proj_q = nn.Linear(d_model, d_model)
        self.proj_k = nn.Linear(d_model, d_model)
        self.proj_v = nn.Linear(d_model, d_model)
        self.proj_out = nn.Linear(d_model, d_model)

    def _qkv(self, query: Tensor, key: Tensor | None, value: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        c = self.d_model
        _check_tensor(query, "query", 3, f"(B, N, {c})", last=c)
        key = query if key is None else key
        _check_tensor(key, "key", 3, f"(B, M, {c})", last=c)
        value = key if value is None else value
        _check_tensor(value, "value", 3, f"(B, M, {c})", last=c)
        if key.shape[0] != query.shape[0] or value.shape[:2] != key.shape[:2]:
            raise ValueError(f"batch/token sizes disagree: query {_shape(query)}, key {_shape(key)}, "
                             f"value {_shape(value)}")
        h = self.num_heads
        return (_split_heads(self.proj_q(query), h), _split_heads(self.proj_k(key), h),
                _split_heads(self.proj_v(value), h))

    def _project_out(self, out: Tensor, weights: Tensor | None = None, empty: Tensor | None = None) -> Tensor:
        """Merge heads, apply the output projection, and zero the rows that attended to nothing."""
        out = self.proj_out(_merge_heads(out))
        if empty is None and weights is not None:
            empty = ~(weights.sum(dim=-1) > 0).any(dim=1)  # (B, N): every key blocked in every head
        if empty is not None:
            out = out.masked_fill(empty[..., None], 0.0)
        return out

    def forward(
        self,
        query: Tensor,
        key: Tensor | None = None,
        value: Tensor | None = None,
        *,
        key_padding_mask: Tensor | None = None,
        attn_mask: Tensor | None = None,
        bias: Tensor | None = None,
        return_weights: bool = False,
    ) -> Tensor | tuple[Tensor, Tensor]:
        """Attend from ``query`` to ``key``/``value`` (``key=None``: self-attention). See the class docstring.

        Without masks, bias or returned weights, this runs torch's fused
        ``scaled_dot_product_attention`` (memory O(N + M) instead of O(N·M) on CPU); otherwise
        :func:`masked_attention`.
        """
        q, k, v = self._qkv(query, key, value)
        if key_padding_mask is None and attn_mask is None and bias is None and not return_weights:
            out = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
            return self.proj_out(_merge_heads(out))
        out, w = masked_attention(q, k, v, key_padding_mask=key_padding_mask, attn_mask=attn_mask, bias=bias,
                                  dropout_p=self.dropout, training=self.training)
        out = self._project_out(out, w)
        return (out, w) if return_weights else out


class _PostNormLayer(nn.Module):
    """Shared layout: ``x = LN(x + Dropout(attn)); x = LN(x + FFN(x))``."""

    def __init__(self, d_model: int, dropout: float, ffn_dim: int | None, activation: str) -> None:
        super().__init__()
        self.drop = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(d_model)
        self.ffn = _FeedForward(d_model, ffn_dim, dropout, activation=activation)

    def _finish(self, x: Tensor, message: Tensor) -> Tensor:
        return self.ffn(self.norm(x + self.drop(message)))


class TransformerLayer(_PostNormLayer):
    """Attention + residual + LayerNorm + FFN, in GeoTransformer's post-norm layout.

    ``h = LayerNorm(x + MHA(x, memory)); out = LayerNorm(h + FFN(h))`` with ``FFN = Linear(C, 2C), ReLU,
    Linear(2C, C)``. ``memory=None`` gives self-attention; otherwise cross-attention from ``x`` to ``memory``.

    Args:
        d_model: Feature width C.
        num_heads: Number of heads.
        dropout: Dropout on attention weights and residual branches.
        ffn_dim: FFN hidden width (default ``2 * d_model``).
        activation: ``"relu"`` (GeoTransformer) or ``"gelu"``.

    Shape:
        - x: (B, N, C); memory: (B, M, C); masks and bias as in :class:`MultiHeadAttention`
        - output: (B, N, C)

    Examples:
        >>> import torch
        >>> TransformerLayer(8, 2)(torch.randn(1, 4, 8)).shape
        torch.Size([1, 4, 8])
    """

    def __init__(self, d_model: int, num_heads: int, dropout: float = 0.0, ffn_dim: int | None = None,
                 activation: str = "relu") -> None:
        super().__init__(d_model, dropout, ffn_dim, activation)
        self.attention = MultiHeadAttention(d_model, num_heads, dropout)

    def forward(self, x: Tensor, memory: Tensor | None = None, *, key_padding_mask: Tensor | None = None,
                attn_mask: Tensor | None = None, bias: Tensor | None = None,
                return_weights: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """Update ``x`` by attending to ``memory`` (default: to itself)."""
        res = self.attention(x, memory, key_padding_mask=key_padding_mask, attn_mask=attn_mask, bias=bias,
                             return_weights=return_weights)
        msg, w = res if return_weights else (res, None)
        out = self._finish(x, msg)
        return (out, w) if return_weights else out


# ----------------------------------------------------------------------------------------------------------------
# geometric structure embedding


def sinusoidal_embedding(x: Tensor, dim: int) -> Tensor:
    """Transformer sinusoidal embedding of real values, sin/cos interleaved.

    ``out[..., 2i] = sin(x * w_i)``, ``out[..., 2i + 1] = cos(x * w_i)``, ``w_i = 10000^(-2i / dim)``.

    Args:
        x: Values to embed.
        dim: Embedding width (even).

    Shape:
        - x: (*); output: (*, dim)

    Examples:
        >>> import torch
        >>> sinusoidal_embedding(torch.zeros(3), 4)
        tensor([[0., 1., 0., 1.],
                [0., 1., 0., 1.],
                [0., 1., 0., 1.]])
    """
    if not isinstance(dim, int) or dim <= 0 or dim % 2:
        raise ValueError(f"dim must be a positive even int, got {dim!r}")
    i = torch.arange(0, dim, 2, device=x.device, dtype=x.dtype)
    freq = torch.exp(i * (-math.log(10000.0) / dim))
    ang = x[..., None] * freq
    return torch.stack([torch.sin(ang), torch.cos(ang)], dim=-1).flatten(-2)


def _safe_norm(x: Tensor) -> Tensor:
    sq = (x * x).sum(-1)
    pos = sq > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, sq, torch.ones_like(sq))), torch.zeros_like(sq))


def geometric_structure_indices(
    points: Tensor, sigma_d: float, sigma_a: float, angle_k: int, *, padding_mask: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Rigid-invariant pairwise quantities of GeoTransformer's geometric structure embedding.

    ``d_ij = ||p_i - p_j|| / sigma_d``; for each of the ``angle_k`` nearest neighbours ``x`` of ``p_i`` (self
    excluded), ``a_ijx = angle(x - p_i, p_j - p_i) * 180 / (sigma_a * pi)`` (``sigma_a`` in degrees; the angle is
    0 where ``j == i``). Differentiable in ``points`` (zero-length vectors give zero gradients, not NaN); the
    neighbour choice is piecewise constant. Padded points are never chosen as neighbours while enough valid
    points exist.

    Args:
        points: Point coordinates.
        sigma_d: Distance scale (GeoTransformer: 0.2 on 3DMatch, 4.8 on KITTI).
        sigma_a: Angle scale in degrees (15).
        angle_k: Number of neighbours for the triplet angles (3); clipped to ``N - 1``.
        padding_mask: True where a point is padding.

    Returns:
        ``(d_indices, a_indices)``.

    Shape:
        - points: (B, N, 3); padding_mask: (B, N)
        - d_indices: (B, N, N); a_indices: (B, N, N, k) with ``k = min(angle_k, N - 1)``

    Examples:
        >>> import torch
        >>> d, a = geometric_structure_indices(torch.randn(2, 6, 3), 0.2, 15.0, 3)
        >>> d.shape, a.shape
        (torch.Size([2, 6, 6]), torch.Size([2, 6, 6, 3]))
    """
    _check_tensor(points, "points", 3, "(B, N, 3)", last=3)
    if not points.is_floating_point():
        raise TypeError(f"points must be a floating tensor, got {points.dtype}")
    b, n, _ = points.shape
    _check_bool_mask(padding_mask, "padding_mask", (b, n), "(B, N)")
    for name, val in (("sigma_d", sigma_d), ("sigma_a", sigma_a)):
        if not (isinstance(val, (int, float)) and val > 0 and math.isfinite(val)):
            raise ValueError(f"{name} must be a positive finite number, got {val!r}")
    if not isinstance(angle_k, int) or angle_k < 1:
        raise ValueError(f"angle_k must be a positive int, got {angle_k!r}")
    diff = points[:, None, :, :] - points[:, :, None, :]  # diff[b, i, j] = p_j - p_i
    dist = _safe_norm(diff)
    d_indices = dist / sigma_d
    k = min(angle_k, n - 1)
    with torch.no_grad():
        sel = dist.detach().clone()
        sel.diagonal(dim1=1, dim2=2).fill_(float("inf"))
        if padding_mask is not None:
            sel = sel.masked_fill(padding_mask[:, None, :], float("inf"))
        knn = sel.topk(k, dim=-1, largest=False).indices if k > 0 else sel.new_zeros((b, n, 0), dtype=torch.long)
    ref = torch.gather(diff, 2, knn[..., None].expand(b, n, k, 3))  # (B, N, k, 3): x - p_i
    anc = diff[:, :, :, None, :]  # (B, N, N, 1, 3): p_j - p_i
    refx = ref[:, :, None, :, :]  # (B, N, 1, k, 3)
    sin = _safe_norm(torch.cross(refx.expand(b, n, n, k, 3), anc.expand(b, n, n, k, 3), dim=-1))
    cos = (refx * anc).sum(-1)
    zero = (sin == 0) & (cos == 0)
    one = torch.ones_like(sin)
    angle = torch.where(zero, torch.zeros_like(sin), torch.atan2(torch.where(zero, one, sin), torch.where(zero, one, cos)))
    a_indices = angle * (180.0 / (sigma_a * math.pi))
    return d_indices, a_indices


class GeometricStructureEmbedding(nn.Module):
    """GeoTransformer's geometric structure embedding of a point set (rotation/translation invariant).

    ``r_ij = W_d s(d_ij) + reduce_x W_a s(a_ijx)`` with ``s`` = :func:`sinusoidal_embedding` of the
    quantities of :func:`geometric_structure_indices`, ``reduce`` = max (or mean) over the ``angle_k`` neighbours.

    Cost: O(B N^2 C) memory for the output and O(B N^2 k C) for the angle embedding before reduction; keep N to
    the coarse level (hundreds of superpoints).

    Args:
        hidden_dim: Embedding width C (even).
        sigma_d: Distance scale.
        sigma_a: Angle scale in degrees.
        angle_k: Number of neighbours for triplet angles.
        reduction_a: ``"max"`` or ``"mean"``.

    Shape:
        - points: (B, N, 3); padding_mask: (B, N) bool, True = padded
        - output: (B, N, N, C)

    Examples:
        >>> import torch
        >>> emb = GeometricStructureEmbedding(16, sigma_d=0.2, sigma_a=15.0, angle_k=3)
        >>> emb(torch.randn(1, 8, 3)).shape
        torch.Size([1, 8, 8, 16])
    """

    def __init__(self, hidden_dim: int, sigma_d: float, sigma_a: float, angle_k: int, reduction_a: str = "max"):
        super().__init__()
        if not isinstance(hidden_dim, int) or hidden_dim <= 0 or hidden_dim % 2:
            raise ValueError(f"hidden_dim must be a positive even int, got {hidden_dim!r}")
        if reduction_a not in ("max", "mean"):
            raise ValueError(f"reduction_a must be 'max' or 'mean', got {reduction_a!r}")
        for name, val in (("sigma_d", sigma_d), ("sigma_a", sigma_a)):
            if not (isinstance(val, (int, float)) and val > 0 and math.isfinite(val)):
                raise ValueError(f"{name} must be a positive finite number, got {val!r}")
        if not isinstance(angle_k, int) or angle_k < 1:
            raise ValueError(f"angle_k must be a positive int, got {angle_k!r}")
        self.hidden_dim, self.sigma_d, self.sigma_a = hidden_dim, float(sigma_d), float(sigma_a)
        self.angle_k, self.reduction_a = angle_k, reduction_a
        self.proj_d = nn.Linear(hidden_dim, hidden_dim)
        self.proj_a = nn.Linear(hidden_dim, hidden_dim)

    def forward(self, points: Tensor, *, padding_mask: Tensor | None = None) -> Tensor:
        """Embed every ordered pair of points (see the class docstring)."""
        d_idx, a_idx = geometric_structure_indices(points, self.sigma_d, self.sigma_a, self.angle_k,
                                                   padding_mask=padding_mask)
        out = self.proj_d(sinusoidal_embedding(d_idx, self.hidden_dim))
        if a_idx.shape[-1] > 0:
            a = self.proj_a(sinusoidal_embedding(a_idx, self.hidden_dim))
            out = out + (a.amax(dim=3) if self.reduction_a == "max" else a.mean(dim=3))
        return out


class GeometricSelfAttention(MultiHeadAttention):
    """Multi-head attention with a relative positional embedding (GeoTransformer's RPE attention).

    ``logits_ij = (q_i . k_j + q_i . p_ij) / sqrt(D)`` per head, with ``p = W_p r`` a linear projection of the
    pairwise embedding ``r`` (e.g. :class:`GeometricStructureEmbedding`). Memory is O(B N M C) for ``p``.

    Args:
        d_model: Feature width C.
        num_heads: Number of heads.
        dropout: Dropout on the attention weights.

    Shape:
        - x: (B, N, C); embedding: (B, N, M, C); key: (B, M, C) (default ``x``, M = N)
        - key_padding_mask: (B, M); attn_mask: (B or 1, N, M)
        - output: (B, N, C); weights: (B, H, N, M)

    Examples:
        >>> import torch
        >>> att = GeometricSelfAttention(16, 4)
        >>> x, r = torch.randn(2, 6, 16), torch.randn(2, 6, 6, 16)
        >>> att(x, r).shape
        torch.Size([2, 6, 16])
    """

    def __init__(self, d_model: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__(d_model, num_heads, dropout)
        self.proj_p = nn.Linear(d_model, d_model)

    def forward(self, x: Tensor, embedding: Tensor, key: Tensor | None = None, *,  # type: ignore[override]
                key_padding_mask: Tensor | None = None, attn_mask: Tensor | None = None,
                return_weights: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """Attend from ``x`` to ``key`` (default ``x``) with the pairwise ``embedding``."""
        q, k, v = self._qkv(x, key, None)
        b, h, n, d = q.shape
        m = k.shape[2]
        _check_tensor(embedding, "embedding", 4, f"(B, N, M, C) = {(b, n, m, self.d_model)}", last=self.d_model)
        if tuple(embedding.shape[:3]) != (b, n, m):
            raise ValueError(f"embedding must have shape (B, N, M, C) = {(b, n, m, self.d_model)}, "
                             f"got {_shape(embedding)}")
        p = self.proj_p(embedding).view(b, n, m, h, d)
        bias = torch.einsum("bhnd,bnmhd->bhnm", q, p) / math.sqrt(d)
        out, w = masked_attention(q, k, v, key_padding_mask=key_padding_mask, attn_mask=attn_mask, bias=bias,
                                  dropout_p=self.dropout, training=self.training)
        out = self._project_out(out, w)
        return (out, w) if return_weights else out


class RPETransformerLayer(_PostNormLayer):
    """:class:`GeometricSelfAttention` + residual + LayerNorm + FFN (post-norm, as :class:`TransformerLayer`).

    This is the superpoint self-attention of each CAST block (the layer MT-PCR replaces with Mamba).

    Args:
        d_model: Feature width C.
        num_heads: Number of heads.
        dropout: Dropout.
        ffn_dim: FFN hidden width (default ``2 * d_model``).
        activation: ``"relu"`` or ``"gelu"``.

    Shape:
        - x: (B, N, C); embedding: (B, N, N, C); key_padding_mask: (B, N)
        - output: (B, N, C)

    Examples:
        >>> import torch
        >>> RPETransformerLayer(8, 2)(torch.randn(1, 5, 8), torch.randn(1, 5, 5, 8)).shape
        torch.Size([1, 5, 8])
    """

    def __init__(self, d_model: int, num_heads: int, dropout: float = 0.0, ffn_dim: int | None = None,
                 activation: str = "relu") -> None:
        super().__init__(d_model, dropout, ffn_dim, activation)
        self.attention = GeometricSelfAttention(d_model, num_heads, dropout)

    def forward(self, x: Tensor, embedding: Tensor, *, key_padding_mask: Tensor | None = None,
                attn_mask: Tensor | None = None, return_weights: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """Self-attention of ``x`` with the pairwise ``embedding``."""
        msg, w = self.attention(x, embedding, key_padding_mask=key_padding_mask, attn_mask=attn_mask,
                                return_weights=True)
        out = self._finish(x, msg)
        return (out, w) if return_weights else out


# ----------------------------------------------------------------------------------------------------------------
# linear attention


def linear_attention(q: Tensor, k: Tensor, v: Tensor, *, key_padding_mask: Tensor | None = None,
                     eps: float = 1e-6) -> Tensor:
    """Kernelized attention with the ``phi(x) = elu(x) + 1`` feature map, O(N + M) in tokens.

    ``out_i = sum_j (phi(q_i) . phi(k_j)) v_j / (sum_j phi(q_i) . phi(k_j) + eps)``, computed as
    ``phi(q_i)^T (sum_j phi(k_j) v_j^T)``. Padded keys have their features (and values) zeroed, so they
    contribute nothing; a query with every key padded gets zeros.

    Args:
        q: Queries.
        k: Keys.
        v: Values.
        key_padding_mask: True where a key is padding.
        eps: Added to the normaliser.

    Shape:
        - q: (B, H, N, D); k: (B, H, M, D); v: (B, H, M, Dv); key_padding_mask: (B, M)
        - output: (B, H, N, Dv)

    Examples:
        >>> import torch
        >>> q, k, v = torch.randn(1, 2, 4, 8), torch.randn(1, 2, 6, 8), torch.randn(1, 2, 6, 8)
        >>> linear_attention(q, k, v).shape
        torch.Size([1, 2, 4, 8])
    """
    _check_tensor(q, "q", 4, "(B, H, N, D)")
    b, h, n, d = q.shape
    _check_tensor(k, "k", 4, f"(B, H, M, {d})", last=d)
    _check_tensor(v, "v", 4, "(B, H, M, Dv)")
    if k.shape[:2] != (b, h) or v.shape[:3] != k.shape[:3]:
        raise ValueError(f"q, k, v disagree: q {_shape(q)}, k {_shape(k)}, v {_shape(v)}")
    fq, fk = F.elu(q) + 1.0, F.elu(k) + 1.0
    if key_padding_mask is not None:
        _check_bool_mask(key_padding_mask, "key_padding_mask", (b, k.shape[2]), "(B, M)")
        keep = (~key_padding_mask)[:, None, :, None].to(fk.dtype)
        fk, v = fk * keep, v * keep
    kv = torch.einsum("bhmd,bhme->bhde", fk, v)
    z = torch.einsum("bhnd,bhd->bhn", fq, fk.sum(dim=2))
    return torch.einsum("bhnd,bhde->bhne", fq, kv) / (z[..., None] + eps)


class LinearAttention(MultiHeadAttention):
    """Multi-head linear attention (:func:`linear_attention`) with q/k/v and output projections.

    Usable as self- or cross-attention (CAST's linear cross-attention of the semi-dense nodes). No attention
    weights are formed, so there is no ``attn_mask``/``bias``; only key padding is supported.

    Args:
        d_model: Feature width C.
        num_heads: Number of heads.
        eps: Normaliser epsilon.

    Shape:
        - query: (B, N, C); key/value: (B, M, C); key_padding_mask: (B, M)
        - output: (B, N, C)

    Examples:
        >>> import torch
        >>> LinearAttention(16, 4)(torch.randn(2, 100, 16), torch.randn(2, 300, 16)).shape
        torch.Size([2, 100, 16])
    """

    def __init__(self, d_model: int, num_heads: int, eps: float = 1e-6) -> None:
        super().__init__(d_model, num_heads, 0.0)
        self.eps = float(eps)

    def forward(self, query: Tensor, key: Tensor | None = None, value: Tensor | None = None, *,  # type: ignore[override]
                key_padding_mask: Tensor | None = None) -> Tensor:
        """Attend from ``query`` to ``key``/``value`` (default: self-attention)."""
        q, k, v = self._qkv(query, key, value)
        out = linear_attention(q, k, v, key_padding_mask=key_padding_mask, eps=self.eps)
        empty = None if key_padding_mask is None else key_padding_mask.all(dim=1)[:, None].expand(-1, q.shape[2])
        return self._project_out(out, empty=empty)


class LinearTransformerLayer(_PostNormLayer):
    """:class:`LinearAttention` + residual + LayerNorm + FFN (post-norm, as :class:`TransformerLayer`).

    CAST's / MT-PCR's ``LinearTransformerLayer`` (the node cross-attention before the coarse blocks) is this
    layer with ``eps=1e-4``: ``phi(q) (phi(K)^T V) / (phi(q) . sum_j phi(k_j) + 1e-4)``, ``phi = elu + 1``, then
    its output Linear, ``LN(x + .)`` and the post-norm FFN ``C -> 2C -> C``.

    Args:
        d_model: Feature width C.
        num_heads: Number of heads.
        dropout: Dropout on the residual branches.
        ffn_dim: FFN hidden width (default ``2 * d_model``).
        activation: ``"relu"`` or ``"gelu"``.
        eps: Normaliser epsilon of :func:`linear_attention` (pcreg: 1e-6; CAST's code: 1e-4).

    Shape:
        - x: (B, N, C); memory: (B, M, C); key_padding_mask: (B, M)
        - output: (B, N, C)

    Examples:
        >>> import torch
        >>> LinearTransformerLayer(8, 2)(torch.randn(1, 5, 8), torch.randn(1, 9, 8)).shape
        torch.Size([1, 5, 8])
        >>> LinearTransformerLayer(8, 2, eps=1e-4).attention.eps
        0.0001
    """

    def __init__(self, d_model: int, num_heads: int, dropout: float = 0.0, ffn_dim: int | None = None,
                 activation: str = "relu", *, eps: float = 1e-6) -> None:
        super().__init__(d_model, dropout, ffn_dim, activation)
        if not (isinstance(eps, (int, float)) and not isinstance(eps, bool) and eps >= 0 and math.isfinite(eps)):
            raise ValueError(f"eps must be a finite number >= 0, got {eps!r}")
        self.attention = LinearAttention(d_model, num_heads, eps=eps)

    def forward(self, x: Tensor, memory: Tensor | None = None, *,
                key_padding_mask: Tensor | None = None) -> Tensor:
        """Update ``x`` by linear attention to ``memory`` (default: itself)."""
        return self._finish(x, self.attention(x, memory, key_padding_mask=key_padding_mask))


# ----------------------------------------------------------------------------------------------------------------
# CAST sparse attention


def gather_tokens(x: Tensor, indices: Tensor) -> Tensor:
    """Per-batch token gather: ``out[b, ...] = x[b, indices[b, ...]]`` (differentiable in ``x``).

    Args:
        x: Token features.
        indices: Long indices into the token axis of ``x``.

    Shape:
        - x: (B, M, C); indices: (B, *) -> output (B, *, C)

    Examples:
        >>> import torch
        >>> x = torch.arange(6.).view(1, 3, 2)
        >>> gather_tokens(x, torch.tensor([[2, 0]]))
        tensor([[[4., 5.],
                 [0., 1.]]])
    """
    _check_tensor(x, "x", 3, "(B, M, C)")
    if not isinstance(indices, Tensor) or indices.dtype not in (torch.int64, torch.int32):
        raise TypeError(f"indices must be an int64/int32 tensor, got {getattr(indices, 'dtype', type(indices))}")
    if indices.ndim < 1 or indices.shape[0] != x.shape[0]:
        raise ValueError(f"indices must have shape (B, ...) with B = {x.shape[0]}, got {_shape(indices)}")
    b = x.shape[0]
    bidx = torch.arange(b, device=x.device).view((b,) + (1,) * (indices.ndim - 1))
    return x[bidx, indices.long()]


def _check_indices(indices: Any, name: str, shape_txt: str, ndim: int, b: int, m: int,
                   padding_mask: Tensor | None, mask_name: str) -> tuple[Tensor, Tensor | None]:
    if not isinstance(indices, Tensor) or indices.dtype not in (torch.int64, torch.int32):
        raise TypeError(f"{name} must be an int64/int32 tensor of shape {shape_txt}, got "
                        f"{getattr(indices, 'dtype', type(indices).__name__)}")
    if indices.ndim != ndim or indices.shape[0] != b:
        raise ValueError(f"{name} must have shape {shape_txt} with B = {b}, got {_shape(indices)}")
    _check_bool_mask(padding_mask, mask_name, tuple(indices.shape), f"{shape_txt} like {name}")
    idx = indices.long()
    if padding_mask is not None:
        idx = idx.masked_fill(padding_mask, 0)
    if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= m):
        raise ValueError(f"{name} must lie in [0, {m}) where not padded, got values in "
                         f"[{int(idx.min())}, {int(idx.max())}]; mark unused slots in {mask_name}")
    return idx, padding_mask


SPOT_BACKENDS = ("auto", "torch", "numba")
"""Accepted values of ``backend`` in :func:`spot_attention`."""


def _spot_inputs(q: Tensor, k: Tensor, v: Tensor) -> tuple:
    b, h, n, d = q.shape
    m = k.shape[1]
    return _np(q), _np(k).reshape(b, m, h, d), _np(v).reshape(b, m, h, -1)


@cpu_op("pcreg::spot_attention_fwd")
def _spot_fwd_op(q: Tensor, k: Tensor, v: Tensor, idx: Tensor, pad: Tensor, scale: float) -> tuple[Tensor, Tensor]:
    """Numba forward; q (B, H, N, D), k (B, M, H * D), v (B, M, H * E), idx (B, N, S) int64, pad bool."""
    from ._spot_kernels import spot_forward

    b, h, n, _ = q.shape
    out = q.new_empty(b, h, n, v.shape[2] // h)
    w = q.new_empty(b, h, n, idx.shape[2])
    spot_forward(*_spot_inputs(q, k, v), _np(idx), _np(pad), float(scale), out.numpy(), w.numpy())
    return out, w


@torch.library.register_fake(_spot_fwd_op)
def _(q, k, v, idx, pad, scale):
    b, h, n, _ = q.shape
    return q.new_empty(b, h, n, v.shape[2] // h), q.new_empty(b, h, n, idx.shape[2])


@cpu_op("pcreg::spot_attention_bwd")
def _spot_bwd_op(q: Tensor, k: Tensor, v: Tensor, idx: Tensor, pad: Tensor, scale: float, w: Tensor,
                 dout: Tensor, dw: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Numba backward: ``(dq, dk, dv)`` in the shapes of ``q``, ``k``, ``v``."""
    from ._spot_kernels import spot_backward

    b, h, n, d = q.shape
    m = k.shape[1]
    dq = torch.empty(b, h, n, d, dtype=torch.float64)
    dk = torch.zeros(b, m, h, d, dtype=torch.float64)
    dv = torch.zeros(b, m, h, v.shape[2] // h, dtype=torch.float64)
    spot_backward(*_spot_inputs(q, k, v), _np(idx), _np(pad), float(scale), _np(w), _np(dout.to(q.dtype)),
                  _np(dw.to(q.dtype)), dq.numpy(), dk.numpy(), dv.numpy())
    return dq.to(q.dtype), dk.view(k.shape).to(k.dtype), dv.view(v.shape).to(v.dtype)


@torch.library.register_fake(_spot_bwd_op)
def _(q, k, v, idx, pad, scale, w, dout, dw):
    return q.new_empty(q.shape), k.new_empty(k.shape), v.new_empty(v.shape)


def _spot_setup_context(ctx, inputs, output):
    q, k, v, idx, pad, scale = inputs
    ctx.save_for_backward(q, k, v, idx, pad, output[1])
    ctx.scale = scale


def _spot_backward(ctx, dout, dw):
    q, k, v, idx, pad, w = ctx.saved_tensors
    dout = torch.zeros(q.shape[:3] + (v.shape[2] // q.shape[1],), dtype=q.dtype) if dout is None else dout
    dw = torch.zeros_like(w) if dw is None else dw
    dq, dk, dv = _spot_bwd_op(q, k, v, idx, pad, ctx.scale, w, dout, dw)
    return dq, dk, dv, None, None, None


torch.library.register_autograd(_spot_fwd_op, _spot_backward, setup_context=_spot_setup_context)


def spot_attention(q: Tensor, k: Tensor, v: Tensor, indices: Tensor, *, padding_mask: Tensor | None = None,
                   scale: float | None = None, dropout_p: float = 0.0, training: bool = False,
                   backend: str = "auto") -> tuple[Tensor, Tensor]:
    """Sparse attention: query ``i`` attends only to the keys ``indices[b, i, :]`` (CAST's spot attention).

    Memory is O(B N S C) instead of O(B N M). Duplicate indices count twice (CAST de-duplicates spots when it
    builds them; :func:`select_spots` does too).

    Two implementations of the same function (``backend``):

    - ``"torch"``: gathers the keys and values of every query, then two einsums (any device, any order of
      derivatives, attention dropout);
    - ``"numba"``: fused CPU kernels (torch operators ``pcreg::spot_attention_fwd`` / ``_bwd``, a hand-written
      backward; first derivatives only, no dropout) that never build the gathered tensors; faster at the
      cpu-small network's training sizes (``benchmarks/bench_training.py``, kernels table). Results agree
      with ``"torch"`` to float rounding;
    - ``"auto"`` (default): ``"numba"`` for float32/float64 CPU tensors when dropout is inactive, else
      ``"torch"``.

    Args:
        q: Queries, heads split.
        k: Keys, heads merged (gathered per query, then split).
        v: Values, heads merged.
        indices: Key indices per query; any value in padded slots.
        padding_mask: True where a slot of ``indices`` is unused.
        scale: Logit scale, default ``1 / sqrt(D)``.
        dropout_p: Dropout on the attention weights (only when ``training``).
        training: Whether dropout is active.
        backend: ``"auto"``, ``"torch"`` or ``"numba"``.

    Returns:
        ``(output, weights)``; a query whose slots are all padded gets zeros (CAST instead adds -1e6 to padded
        logits, which differs only for such rows).

    Shape:
        - q: (B, H, N, D); k: (B, M, H * D); v: (B, M, H * Dv); indices, padding_mask: (B, N, S)
        - output: (B, H, N, Dv); weights: (B, H, N, S)

    Examples:
        >>> import torch
        >>> q, k, v = torch.randn(1, 2, 3, 4), torch.randn(1, 5, 8), torch.randn(1, 5, 8)
        >>> idx = torch.tensor([[[0, 1], [2, 3], [4, 4]]])
        >>> out, w = spot_attention(q, k, v, idx)
        >>> out.shape, w.shape
        (torch.Size([1, 2, 3, 4]), torch.Size([1, 2, 3, 2]))
        >>> ref, _ = spot_attention(q, k, v, idx, backend="torch")
        >>> bool(torch.allclose(out, ref, atol=1e-6))
        True
    """
    if backend not in SPOT_BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(map(repr, SPOT_BACKENDS))}; got {backend!r}")
    _check_tensor(q, "q", 4, "(B, H, N, D)")
    b, h, n, d = q.shape
    _check_tensor(k, "k", 3, f"(B, M, {h * d})", last=h * d)
    _check_tensor(v, "v", 3, "(B, M, H * Dv)")
    m = k.shape[1]
    if k.shape[0] != b or v.shape[:2] != k.shape[:2] or v.shape[2] % h:
        raise ValueError(f"q, k, v disagree: q {_shape(q)}, k {_shape(k)}, v {_shape(v)}")
    idx, padding_mask = _check_indices(indices, "indices", "(B, N, S)", 3, b, m, padding_mask, "padding_mask")
    if idx.shape[1] != n:
        raise ValueError(f"indices must have shape (B, N, S) with N = {n}, got {_shape(indices)}")
    scale = 1.0 / math.sqrt(d) if scale is None else scale
    dropout = dropout_p > 0 and training
    kernel_ok = (all(t.device.type == "cpu" for t in (q, k, v)) and q.dtype in (torch.float32, torch.float64)
                 and k.dtype == q.dtype and v.dtype == q.dtype)
    if backend == "numba" and (not kernel_ok or dropout):
        raise ValueError("backend='numba' needs float32/float64 CPU tensors of one dtype and no active dropout; "
                         "use backend='torch' (or 'auto')")
    if backend == "numba" or (backend == "auto" and kernel_ok and not dropout):
        pad = torch.zeros(idx.shape, dtype=torch.bool) if padding_mask is None else padding_mask
        return _spot_fwd_op(q, k, v, idx, pad, float(scale))
    s = idx.shape[2]
    kg = gather_tokens(k, idx).view(b, n, s, h, d)
    vg = gather_tokens(v, idx).view(b, n, s, h, -1)
    logits = torch.einsum("bhnd,bnshd->bhns", q, kg) * scale
    blocked = None if padding_mask is None else padding_mask[:, None]
    w = _safe_softmax(logits, blocked)
    attn = F.dropout(w, p=dropout_p, training=training) if dropout else w
    return torch.einsum("bhns,bnshe->bhne", attn, vg), w


class SpotGuidedCrossAttention(_PostNormLayer):
    """CAST's spot-guided cross-attention layer: each node attends only to its spot nodes in the other cloud.

    ``h = LayerNorm(x + W_o SpotAttn(x, memory, spots)); out = LayerNorm(h + FFN(h))`` (the post-norm layout of
    :class:`TransformerLayer`; CAST's ``SparseTransformerLayer``). Build spots with :func:`select_spots`.

    Args:
        d_model: Feature width C.
        num_heads: Number of heads (CAST: 4 of 32 channels).
        dropout: Dropout.
        ffn_dim: FFN hidden width (default ``2 * d_model``).
        activation: ``"relu"`` or ``"gelu"``.

    Shape:
        - x: (B, N, C); memory: (B, M, C); spot_indices: (B, N, S) long into ``memory``
        - spot_padding_mask: (B, N, S) bool, True = unused slot
        - output: (B, N, C); weights (if ``return_weights``): (B, H, N, S)

    Examples:
        >>> import torch
        >>> layer = SpotGuidedCrossAttention(16, 4)
        >>> x, y = torch.randn(1, 6, 16), torch.randn(1, 9, 16)
        >>> spots = torch.randint(0, 9, (1, 6, 5))
        >>> layer(x, y, spots).shape
        torch.Size([1, 6, 16])
    """

    def __init__(self, d_model: int, num_heads: int, dropout: float = 0.0, ffn_dim: int | None = None,
                 activation: str = "relu") -> None:
        super().__init__(d_model, dropout, ffn_dim, activation)
        self.attention = MultiHeadAttention(d_model, num_heads, dropout)

    def forward(self, x: Tensor, memory: Tensor, spot_indices: Tensor, spot_padding_mask: Tensor | None = None,
                *, return_weights: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """Update ``x`` from its spot nodes in ``memory``."""
        att = self.attention
        c = att.d_model
        _check_tensor(x, "x", 3, f"(B, N, {c})", last=c)
        _check_tensor(memory, "memory", 3, f"(B, M, {c})", last=c)
        if memory.shape[0] != x.shape[0]:
            raise ValueError(f"x and memory batch sizes disagree: {_shape(x)} vs {_shape(memory)}")
        q = _split_heads(att.proj_q(x), att.num_heads)
        out, w = spot_attention(q, att.proj_k(memory), att.proj_v(memory), spot_indices,
                                padding_mask=spot_padding_mask, dropout_p=att.dropout, training=self.training)
        out = self._finish(x, att._project_out(out, w))
        return (out, w) if return_weights else out


class ConsistencyAwareSelfAttention(_PostNormLayer):
    """CAST's consistency-aware self-attention layer: every node attends to the seed nodes of its own cloud.

    ``h = LayerNorm(x + MHA(x, x[seeds], key_padding_mask=seed_padding_mask)); out = LayerNorm(h + FFN(h))``.
    All nodes of a cloud share one seed set (see :func:`select_seeds`). A cloud with no valid seed gets, with
    ``empty_seeds="zero"`` (default), a zero attention message (the output is then ``LayerNorm(h + FFN(h))``
    with ``h = LayerNorm(x)``); with ``empty_seeds="bias"`` the message is what the output projection makes of
    an empty weighted sum, its bias ``proj_out.bias``: CAST's code, whose seed count is then 0.

    Args:
        d_model: Feature width C.
        num_heads: Number of heads.
        dropout: Dropout.
        ffn_dim: FFN hidden width (default ``2 * d_model``).
        activation: ``"relu"`` or ``"gelu"``.
        empty_seeds: ``"zero"`` or ``"bias"`` (CAST's code), the message of a cloud without seeds.

    Shape:
        - x: (B, N, C); seed_indices: (B, K) long into ``x``; seed_padding_mask: (B, K) bool, True = unused
        - output: (B, N, C); weights (if ``return_weights``): (B, H, N, K)

    Examples:
        >>> import torch
        >>> layer = ConsistencyAwareSelfAttention(16, 4)
        >>> x = torch.randn(2, 10, 16)
        >>> seeds = torch.tensor([[0, 3, 5], [1, 2, 0]])
        >>> pad = torch.tensor([[False, False, False], [False, False, True]])
        >>> layer(x, seeds, pad).shape
        torch.Size([2, 10, 16])
    """

    def __init__(self, d_model: int, num_heads: int, dropout: float = 0.0, ffn_dim: int | None = None,
                 activation: str = "relu", *, empty_seeds: str = "zero") -> None:
        super().__init__(d_model, dropout, ffn_dim, activation)
        if empty_seeds not in EMPTY_SEEDS:
            raise ValueError(f"empty_seeds must be one of {', '.join(map(repr, EMPTY_SEEDS))}; got {empty_seeds!r}")
        self.empty_seeds = empty_seeds
        self.attention = MultiHeadAttention(d_model, num_heads, dropout)

    def forward(self, x: Tensor, seed_indices: Tensor, seed_padding_mask: Tensor | None = None, *,
                return_weights: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """Update ``x`` from its seed nodes."""
        att = self.attention
        c = att.d_model
        _check_tensor(x, "x", 3, f"(B, N, {c})", last=c)
        idx, _ = _check_indices(seed_indices, "seed_indices", "(B, K)", 2, x.shape[0], x.shape[1],
                                seed_padding_mask, "seed_padding_mask")
        seeds = gather_tokens(x, idx)
        if self.empty_seeds == "bias":
            q, k, v = att._qkv(x, seeds, None)
            out, w = masked_attention(q, k, v, key_padding_mask=seed_padding_mask, dropout_p=att.dropout,
                                      training=self.training)
            msg = att.proj_out(_merge_heads(out))  # an all-padded cloud: zero sum, so the bias
        else:
            msg, w = att(x, seeds, key_padding_mask=seed_padding_mask, return_weights=True)
        out = self._finish(x, msg)
        return (out, w) if return_weights else out


# ----------------------------------------------------------------------------------------------------------------
# seed and spot selection (no gradients)


@torch.no_grad()
def select_seeds(confidence: Tensor, compatibility: Tensor, num_seeds: int = 48, threshold: float = 0.3, *,
                 criterion: str = "below", padding_mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """CAST's seed selection for :class:`ConsistencyAwareSelfAttention`.

    Candidates are the nodes whose compatibility is below (``criterion="below"``, exactly what the CAST code
    does) or at/above (``"above"``, the stated intent of "consistent seeds"; the paper could not be checked)
    ``threshold * max(compatibility)``; the seeds are the at most ``num_seeds`` candidates of highest
    confidence. Each cloud of the batch gets its own count; unused slots are flagged in the padding mask.

    CAST's code (``seeding``) computes ``topk(candidate * confidence, min(#candidates, num_seeds))`` with the
    minimum count over the batch (one pair per batch there). That is the same seed set: a candidate's
    confidence is > 0 (its compatibility is at least ``1/N``, from ``j = i``, and its dual-softmax score is
    positive), so no non-candidate (score 0) enters, and when fewer than ``num_seeds`` nodes qualify both keep
    exactly those (here with padded slots). Seeds are listed by decreasing confidence in both (ties:
    ``torch.topk``'s choice). No candidate at all (every node at or above the threshold) gives no seed: see
    ``empty_seeds`` of :class:`ConsistencyAwareSelfAttention` for what the attention then does.

    Args:
        confidence: Matching confidence per node (CAST: ``max_j S_ij * c_i``).
        compatibility: Geometric compatibility per node.
        num_seeds: Maximum number of seeds K (48).
        threshold: Fraction of the maximum compatibility (0.3).
        criterion: ``"below"`` (CAST code) or ``"above"``.
        padding_mask: True where a node is padding (never a seed, ignored in the maximum).

    Returns:
        ``(seed_indices, seed_padding_mask)``.

    Shape:
        - confidence, compatibility, padding_mask: (B, N)
        - seed_indices, seed_padding_mask: (B, min(num_seeds, N))

    Examples:
        >>> import torch
        >>> conf = torch.tensor([[0.9, 0.8, 0.7, 0.1]])
        >>> comp = torch.tensor([[1.0, 0.1, 0.9, 0.2]])
        >>> idx, pad = select_seeds(conf, comp, num_seeds=3, criterion="above")
        >>> idx[~pad].tolist()
        [0, 2]
    """
    _check_tensor(confidence, "confidence", 2, "(B, N)")
    b, n = confidence.shape
    _check_tensor(compatibility, "compatibility", 2, f"(B, N) = {(b, n)}")
    if compatibility.shape != confidence.shape:
        raise ValueError(f"compatibility must have shape (B, N) = {(b, n)}, got {_shape(compatibility)}")
    _check_bool_mask(padding_mask, "padding_mask", (b, n), "(B, N)")
    if criterion not in ("below", "above"):
        raise ValueError(f"criterion must be 'below' or 'above', got {criterion!r}")
    if not isinstance(num_seeds, int) or num_seeds < 1:
        raise ValueError(f"num_seeds must be a positive int, got {num_seeds!r}")
    valid = torch.ones_like(confidence, dtype=torch.bool) if padding_mask is None else ~padding_mask
    cmax = compatibility.masked_fill(~valid, float("-inf")).amax(dim=1, keepdim=True)
    cand = compatibility < threshold * cmax if criterion == "below" else compatibility >= threshold * cmax
    cand = cand & valid
    score = confidence.masked_fill(~cand, float("-inf"))
    top = score.topk(min(num_seeds, n), dim=1)
    return top.indices, ~torch.isfinite(top.values)


@torch.no_grad()
def spot_neighborhoods(dist: Tensor, *, k: int = 12, spot_k: int = 12) -> tuple[Tensor, Tensor]:
    """The two neighbourhoods of a cloud that :func:`select_spots` uses, from its pairwise distances.

    They depend on the geometry only, so a network that selects spots in several blocks computes them once.

    Args:
        dist: Pairwise distances of the cloud's nodes (squared or not: only their order matters).
        k: Candidate neighbours of a node when the cloud is the ref side (self excluded).
        spot_k: Nodes per spot when the cloud is the src side (the node itself included).

    Returns:
        ``(ref_neighbors, src_neighbors)``: indices of the ``min(k, N - 1)`` nearest other nodes and of the
        ``min(spot_k, N)`` nearest nodes, nearest first.

    Shape:
        - dist: (B, N, N) -> (B, N, min(k, N - 1)), (B, N, min(spot_k, N))

    Examples:
        >>> import torch
        >>> pts = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [3, 0, 0]]])
        >>> ref, src = spot_neighborhoods(torch.cdist(pts, pts), k=1, spot_k=2)
        >>> ref.tolist(), src.tolist()
        ([[[1], [0], [1]]], [[[0, 1], [1, 0], [2, 1]]])
    """
    _check_tensor(dist, "dist", 3, "(B, N, N)")
    b, n, n2 = dist.shape
    if n2 != n:
        raise ValueError(f"dist must have shape (B, N, N), got {_shape(dist)}")
    for name, val in (("k", k), ("spot_k", spot_k)):
        if not isinstance(val, int) or val < 1:
            raise ValueError(f"{name} must be a positive int, got {val!r}")
    return _ref_neighbors(dist, k), _src_neighbors(dist, spot_k)


def _ref_neighbors(dist: Tensor, k: int) -> Tensor:
    """Indices (B, N, min(k, N - 1)) of each node's nearest other nodes (self excluded), nearest first."""
    d = dist.clone()
    d.diagonal(dim1=1, dim2=2).fill_(float("inf"))
    return d.topk(min(k, dist.shape[1] - 1), dim=2, largest=False).indices


def _src_neighbors(dist: Tensor, spot_k: int) -> Tensor:
    """Indices (B, N, min(spot_k, N)) of each node's nearest nodes (itself included), nearest first."""
    return dist.topk(min(spot_k, dist.shape[1]), dim=2, largest=False).indices


@torch.no_grad()
def select_spots(confidence: Tensor, matches: Tensor, dist_ref: Tensor, dist_src: Tensor, *, k: int = 12,
                 spots: int = 4, spot_k: int = 12,
                 neighbors: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor]:
    """CAST's spot selection for :class:`SpotGuidedCrossAttention` (ref -> src; swap arguments for src -> ref).

    For ref node ``i``: among its ``k`` nearest ref neighbours (self excluded) keep the ``spots`` most confident
    and add ``i`` itself; map each to its match in src; the spots of ``i`` are the ``spot_k`` nearest src nodes
    (match included) of each of those matches, de-duplicated. Distances may be squared (as in CAST); only
    their order matters. Padded nodes can be excluded by giving them infinite distance.

    Args:
        confidence: Matching confidence of each ref node.
        matches: Index of each ref node's match in src.
        dist_ref: Pairwise ref distances.
        dist_src: Pairwise src distances.
        k: Candidate neighbours (12).
        spots: Neighbours kept by confidence (4).
        spot_k: Src neighbours per match (12).
        neighbors: ``(ref_neighbors, src_neighbors)``, the ref cloud's first and the src cloud's second
            output of :func:`spot_neighborhoods` with the same ``k`` and ``spot_k``, to reuse them across
            calls; None computes them from the distances.

    Returns:
        ``(spot_indices, spot_padding_mask)`` with ``S = min((spots + 1) * spot_k, M)`` slots: a node's spots
        in increasing index order, then padded slots.

    Shape:
        - confidence, matches: (B, N); dist_ref: (B, N, N); dist_src: (B, M, M)
        - neighbors: (B, N, min(k, N - 1)) and (B, M, min(spot_k, M))
        - spot_indices, spot_padding_mask: (B, N, S)

    Examples:
        >>> import torch
        >>> ref, src = torch.randn(1, 20, 3), torch.randn(1, 30, 3)
        >>> idx, pad = select_spots(torch.rand(1, 20), torch.randint(0, 30, (1, 20)),
        ...                         torch.cdist(ref, ref), torch.cdist(src, src), k=5, spots=2, spot_k=4)
        >>> idx.shape
        torch.Size([1, 20, 12])
    """
    _check_tensor(confidence, "confidence", 2, "(B, N)")
    b, n = confidence.shape
    _check_tensor(dist_ref, "dist_ref", 3, f"(B, N, N) = {(b, n, n)}")
    if tuple(dist_ref.shape) != (b, n, n):
        raise ValueError(f"dist_ref must have shape (B, N, N) = {(b, n, n)}, got {_shape(dist_ref)}")
    _check_tensor(dist_src, "dist_src", 3, "(B, M, M)")
    m = dist_src.shape[1]
    if dist_src.shape[0] != b or dist_src.shape[2] != m:
        raise ValueError(f"dist_src must have shape (B, M, M) with B = {b}, got {_shape(dist_src)}")
    idx_m, _ = _check_indices(matches, "matches", "(B, N)", 2, b, m, None, "-")
    if idx_m.shape[1] != n:
        raise ValueError(f"matches must have shape (B, N) = {(b, n)}, got {_shape(matches)}")
    for name, val in (("k", k), ("spots", spots), ("spot_k", spot_k)):
        if not isinstance(val, int) or val < (0 if name == "spots" else 1):
            raise ValueError(f"{name} must be a positive int, got {val!r}")
    kk = min(k, n - 1)
    if neighbors is None:
        nbr, src_nbr = _ref_neighbors(dist_ref, k), _src_neighbors(dist_src, spot_k)
    else:
        nbr, src_nbr = neighbors
        want = ((b, n, kk), (b, m, min(spot_k, m)))
        if not all(isinstance(t, Tensor) and tuple(t.shape) == w for t, w in zip((nbr, src_nbr), want)):
            got = [_shape(t) for t in neighbors] if isinstance(neighbors, (tuple, list)) else type(neighbors)
            raise ValueError(f"neighbors must be spot_neighborhoods' (ref, src) outputs of shapes {want} for "
                             f"k={k}, spot_k={spot_k}, got {got}")
    conf_nbr = torch.gather(confidence[:, None, :].expand(b, n, n), 2, nbr)
    ns = min(spots, kk)
    best = torch.gather(nbr, 2, conf_nbr.topk(ns, dim=2).indices)  # (B, N, ns)
    self_idx = torch.arange(n, device=nbr.device).view(1, n, 1).expand(b, n, 1)
    anchors = torch.cat([self_idx, best], dim=2)  # (B, N, ns + 1)
    anchor_match = torch.gather(idx_m[:, None, :].expand(b, n, n), 2, anchors)
    cand = gather_tokens(src_nbr, anchor_match).reshape(b, n, -1)  # (B, N, (ns + 1) * spot_k)
    s = min((spots + 1) * spot_k, m)
    if cand.shape[2] == s:  # de-duplicate by sorting each row: a repeat of its left neighbour is padding
        order = cand.sort(dim=2).values
        repeat = torch.zeros_like(order, dtype=torch.bool)
        repeat[..., 1:] = order[..., 1:] == order[..., :-1]
        first = (repeat.long() * s + torch.arange(s, device=cand.device)).argsort(dim=2)  # distinct first
        return torch.gather(order, 2, first), torch.gather(repeat, 2, first)
    hit = torch.zeros(b, n, m, device=cand.device, dtype=torch.float32)
    hit.scatter_(2, cand, 1.0)
    top = hit.topk(s, dim=2)
    order = top.indices.masked_fill(top.values <= 0, m).sort(dim=2).values  # spots by index, then padding
    return order.clamp_max(m - 1), order >= m
