"""KPConv-FPN backbone of CAST / MT-PCR: blocks, multi-level pyramid preprocessing and the encoder-decoder.

Every layer works on a *packed batch*: the clouds of a batch are concatenated along the first axis and
described by their ``lengths``. Neighbourhoods never cross clouds (:func:`build_pyramid` searches them
per cloud) and the group norms compute their statistics per cloud, so a packed batch gives the same
features as running each cloud alone.

Layout (CAST, Huang et al., NeurIPS 2024; `docs/guide/mtpcr.md`): a KPConv block and a residual block at level 0; at each level
i >= 1 a strided residual block (level i - 1 radius, max-pooled shortcut) then two residual blocks, the
channel count doubling per level; a decoder of nearest upsampling, concatenation and a unary block back
to level 1.

Every place where pcreg's function differs from the authors' code (CAST's ``models/kpconv``, which MT-PCR
uses unchanged, and its ``preprocess``) is a named option whose default is pcreg's behaviour; the values
of the authors' code are :data:`UPSTREAM_OPTIONS` (presets ``"cast-*"`` and ``"mtpcr-*"`` in
:data:`PRESETS`):

| option | pcreg (default) | authors' code |
|---|---|---|
| ``neighbor_order`` | the K nearest within the radius | ``"index"``: the first K by index (``ball_query``) |
| ``subsample_origin`` | voxel grid at each cloud's minimum corner | ``"zero"``: cells ``floor(p / voxel)`` |
| ``bias`` | no bias in Linear layers before a GroupNorm, none in KPConv | ``True``: biases everywhere |
| ``kpconv_normalization`` | divide by the non-padding neighbours | ``"positive"``: by those whose feature sum is > 0 |
| ``pool_padding`` | padding ignored by the strided max-pool | ``"zero"``: padding rows are 0 in the max |
| ``decoder_norm`` | level-1 decoder a plain Linear | ``True``: Linear + GroupNorm + LeakyReLU |
| ``kernel_disposition`` | the shipped kernel points | ``"random"``: turned about z and jittered, per layer |
| ``kpconv_init`` | uniform ``+-sqrt(3 / C_in)`` | ``"torch"``: ``kaiming_uniform_(a=sqrt(5))`` on (P, C_in, C_out) |
| ``kpconv_distance`` | influence distances by ``|o|^2 - 2 o.k + |k|^2`` | ``"direct"``: from the differences |
| ``input_voxel_size`` | level 0 at ``voxel_size`` | MT-PCR: 0.02 (3DMatch), 0.2 (KITTI) |
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from ..config import ConfigSection
from ..ops.neighbors import NEIGHBOR_ORDERS
from ..validation import check_option
from ._common import _np, cpu_op
from .kpconv import _COUNT_MODES, _DISPOSITIONS, _DISTANCE_MODES, _INIT_MODES, KPConv

__all__ = [
    "BackboneConfig",
    "BackbonePreset",
    "KPConvBlock",
    "KPConvFPN",
    "PRESETS",
    "PackedGroupNorm",
    "Pyramid",
    "ResidualBlock",
    "UPSTREAM_OPTIONS",
    "UnaryBlock",
    "UpsampleBlock",
    "build_pyramid",
    "max_pool",
    "nearest_upsample",
]

_SLOPE = 0.1  # LeakyReLU slope, 0.1 in the authors' code too
POOL_PADDINGS = ("ignore", "zero")
POOL_BACKENDS = ("auto", "torch", "numba")
SUBSAMPLE_ORIGINS = ("cloud_min", "zero")

UPSTREAM_OPTIONS: dict[str, Any] = {
    "neighbor_order": "index",
    "subsample_origin": "zero",
    "bias": True,
    "kpconv_normalization": "positive",
    "pool_padding": "zero",
    "decoder_norm": True,
    "kernel_disposition": "random",
    "kpconv_init": "torch",
    "kpconv_distance": "direct",
}
"""The option values of the authors' backbone (CAST ``models/kpconv`` and ``preprocess``, used by MT-PCR).

``PRESETS["3dmatch"].replace(input_voxel_size=0.02, **UPSTREAM_OPTIONS)`` is MT-PCR's 3DMatch backbone
(the ``"mtpcr-3dmatch"`` preset); the data voxel ``input_voxel_size`` is per dataset.
"""


def _check_flag(value: Any, name: str) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be True or False, got {value!r}")
    return bool(value)


# ---------------------------------------------------------------------------------------------------------
# functional pieces


_NATIVE_NORM_CLOUDS = 8
"""Up to this many clouds, :class:`PackedGroupNorm` runs torch's group norm once per cloud."""


def _cloud_sizes(lengths: Tensor | None, n: int) -> list[int]:
    """The validated cloud sizes of a packed batch (one cloud of ``n`` rows when ``lengths`` is None)."""
    if lengths is None:
        return [n]
    sizes = [int(v) for v in torch.as_tensor(lengths).reshape(-1).tolist()]
    if torch.as_tensor(lengths).ndim != 1 or sum(sizes) != n or min(sizes, default=0) < 0:
        raise ValueError(
            f"lengths must be a 1-D array of non-negative cloud sizes summing to the number of rows {n}, got "
            f"{torch.as_tensor(lengths).tolist()}"
        )
    return sizes


def _cloud_ids(lengths: Tensor | None, n: int, device: torch.device) -> tuple[Tensor, int]:
    sizes = _cloud_sizes(lengths, n)
    counts = torch.tensor(sizes, dtype=torch.long, device=device)
    return torch.repeat_interleave(torch.arange(len(sizes), device=device), counts), len(sizes)


@cpu_op("pcreg::max_pool")
def _max_pool_op(features: Tensor, neighbors: Tensor, zero_padding: bool, with_rows: bool) -> tuple[Tensor, Tensor]:
    """Numba max pool of NaN-free features: the pooled (Nq, C) features and, with ``with_rows``, the (Nq, C)
    int64 feature row of each (-1: none; else an empty (0, C) tensor)."""
    from ._pool_kernels import max_pool_forward, max_pool_rows

    f, nb = _np(features), _np(neighbors)
    out = features.new_empty(neighbors.shape[0], features.shape[1])
    max_pool_forward(f, nb, bool(zero_padding), out.numpy())
    rows = torch.empty((out.shape[0] if with_rows else 0, out.shape[1]), dtype=torch.long)
    if with_rows:
        max_pool_rows(f, nb, out.numpy(), rows.numpy())
    return out, rows


@torch.library.register_fake(_max_pool_op)
def _(features, neighbors, zero_padding, with_rows):
    shape = (neighbors.shape[0], features.shape[1])
    return features.new_empty(shape), features.new_empty((shape[0] if with_rows else 0, shape[1]), dtype=torch.long)


def _max_pool_setup_context(ctx, inputs, output):
    ctx.num_rows = inputs[0].shape[0]
    ctx.save_for_backward(output[1])
    ctx.mark_non_differentiable(output[1])


def _max_pool_backward(ctx, grad, _):
    (rows,) = ctx.saved_tensors
    if grad is None:
        return None, None, None, None
    taken = rows >= 0  # each pooled value's gradient goes to the row it came from
    channels = rows.shape[1]
    flat = (rows * channels + torch.arange(channels))[taken]
    df = grad.new_zeros(ctx.num_rows * channels).index_add_(0, flat, grad[taken])
    return df.view(ctx.num_rows, channels), None, None, None


torch.library.register_autograd(_max_pool_op, _max_pool_backward, setup_context=_max_pool_setup_context)


def max_pool(features: Tensor, neighbors: Tensor, padding: str = "ignore", *, backend: str = "auto") -> Tensor:
    """Max of the features over each padded neighbourhood.

    Args:
        features: (Ns, C) support features.
        neighbors: (Nq, K) int64 indices into the supports, padded with ``Ns``.
        padding: ``"ignore"`` (default): the max over the valid entries only (0 for a neighbourhood with
            none); ``"zero"`` (the authors' ``maxpool``): padding slots hold a zero row, so a row with
            padding pools ``max(0, max over its valid entries)`` per channel.
        backend: ``"auto"`` (default: ``"numba"`` for float32/float64 CPU features, else ``"torch"``),
            ``"torch"`` (gather an (Nq, K, C) tensor, then reduce it) or ``"numba"`` (one pass over the
            neighbour rows, nothing of size (Nq, K, C) built; several times faster on a CPU; features
            holding a NaN take the torch path, which propagates it). Both give the same values; the
            gradient goes to one maximum of each neighbourhood (numba: the first, in neighbour order).

    Returns:
        (Nq, C) pooled features.

    Shape:
        - features: (Ns, C), neighbors: (Nq, K) -> (Nq, C)

    Raises:
        ValueError: unknown ``padding`` or ``backend``; ``backend="numba"`` with features that are not
            float32/float64 CPU tensors.

    Examples:
        >>> import torch
        >>> from pcreg.nn.backbone import max_pool
        >>> f, nb = torch.tensor([[1.0], [-2.0], [3.0]]), torch.tensor([[0, 1], [1, 3], [3, 3]])
        >>> max_pool(f, nb).flatten(), max_pool(f, nb, padding="zero").flatten()
        (tensor([ 1., -2.,  0.]), tensor([1., 0., 0.]))
    """
    zero = check_option(padding, "padding", POOL_PADDINGS) == "zero"
    native = features.device.type == "cpu" and features.dtype in (torch.float32, torch.float64)
    if check_option(backend, "backend", POOL_BACKENDS) == "numba" and not native:
        raise ValueError(f"backend='numba' of max_pool needs float32/float64 CPU features, got "
                         f"{str(features.dtype).removeprefix('torch.')} on {features.device}; cast them "
                         "(.float()) or use backend='torch' (or 'auto')")
    if backend != "torch" and native and not bool(torch.isnan(features).any()):  # NaN: torch's max propagates it
        with_rows = torch.is_grad_enabled() and features.requires_grad
        return _max_pool_op(features, neighbors.long(), zero, with_rows)[0]
    fill = 0.0 if zero else -math.inf
    padded = torch.cat([features, features.new_full((1, features.shape[1]), fill)], dim=0)
    pooled = padded[neighbors].max(dim=1).values
    return pooled if zero else torch.where(torch.isneginf(pooled), torch.zeros_like(pooled), pooled)


def nearest_upsample(features: Tensor, indices: Tensor) -> Tensor:
    """Copy to each fine point the features of its nearest coarse point.

    Args:
        features: (Nc, C) coarse features.
        indices: (Nf,) or (Nf, k) int64; column 0 is the nearest coarse point of each fine point.

    Returns:
        (Nf, C) features.

    Shape:
        - features: (Nc, C), indices: (Nf, k) -> (Nf, C)

    Examples:
        >>> import torch
        >>> from pcreg.nn.backbone import nearest_upsample
        >>> nearest_upsample(torch.tensor([[1.0], [2.0]]), torch.tensor([[1], [1], [0]])).flatten()
        tensor([2., 2., 1.])
    """
    idx = indices[:, 0] if indices.ndim == 2 else indices
    return features[idx.long()]


# ---------------------------------------------------------------------------------------------------------
# blocks


class PackedGroupNorm(nn.Module):
    """GroupNorm over the points of each cloud of a packed batch (``nn.GroupNorm`` per cloud).

    With one cloud it equals ``nn.GroupNorm`` applied to the (1, C, N) view of the features, the
    convention of the KPConv backbones; with several, statistics never mix clouds.

    Args:
        num_groups: G, dividing ``num_channels``.
        num_channels: C.
        eps: added to the variance.

    Shape:
        - Input: (N, C) features, optional (B,) lengths
        - Output: (N, C)

    Examples:
        >>> import torch
        >>> from pcreg.nn.backbone import PackedGroupNorm
        >>> norm = PackedGroupNorm(2, 4)
        >>> norm(torch.randn(10, 4), torch.tensor([6, 4])).shape
        torch.Size([10, 4])
    """

    def __init__(self, num_groups: int, num_channels: int, eps: float = 1e-5) -> None:
        super().__init__()
        if num_groups < 1 or num_channels % num_groups:
            raise ValueError(f"num_groups ({num_groups}) must be >= 1 and divide num_channels ({num_channels})")
        self.num_groups = num_groups
        self.num_channels = num_channels
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(num_channels))
        self.bias = nn.Parameter(torch.zeros(num_channels))

    def forward(self, x: Tensor, lengths: Tensor | None = None) -> Tensor:
        n, c = x.shape
        if c != self.num_channels:
            raise ValueError(f"PackedGroupNorm expects {self.num_channels} channels, got input {tuple(x.shape)}")
        g = self.num_groups
        sizes = _cloud_sizes(lengths, n)
        # torch's fused group norm (the same statistics): one call when the clouds have one size, else one per cloud
        if n and min(sizes) == max(sizes):
            y = F.group_norm(x.reshape(len(sizes), sizes[0], c).transpose(1, 2), g, self.weight, self.bias, self.eps)
            return y.transpose(1, 2).reshape(n, c)
        if len(sizes) <= _NATIVE_NORM_CLOUDS:
            parts = [F.group_norm(part.T[None], g, self.weight, self.bias, self.eps)[0].T
                     for part in x.split(sizes) if part.shape[0]]
            return torch.cat(parts, 0) if parts else x * self.weight
        ids, b = _cloud_ids(lengths, n, x.device)
        xg = x.reshape(n, g, c // g)
        count = torch.zeros(b, dtype=x.dtype, device=x.device).index_add_(0, ids, x.new_ones(n)) * (c // g)
        count = count.clamp(min=1)[:, None]
        mean = torch.zeros(b, g, dtype=x.dtype, device=x.device).index_add_(0, ids, xg.sum(-1)) / count
        centred = xg - mean[ids][:, :, None]
        var = torch.zeros(b, g, dtype=x.dtype, device=x.device).index_add_(0, ids, (centred**2).sum(-1)) / count
        y = centred / torch.sqrt(var[ids][:, :, None] + self.eps)
        return y.reshape(n, c) * self.weight + self.bias

    def extra_repr(self) -> str:
        return f"{self.num_groups}, {self.num_channels}, eps={self.eps}"


class UnaryBlock(nn.Module):
    """Point-wise Linear, then (optionally) per-cloud GroupNorm and LeakyReLU(0.1).

    Args:
        in_channels: C_in.
        out_channels: C_out.
        group_norm: number of groups.
        has_norm: apply the GroupNorm; without it the block is a plain Linear (always with a bias).
        has_relu: apply the LeakyReLU.
        bias: give the Linear a bias also when a GroupNorm follows it (default False: the norm's shift
            makes it redundant; the authors' ``UnaryBlock`` has one, ``bias=True``).

    Shape:
        - Input: (N, C_in), optional (B,) lengths
        - Output: (N, C_out)

    Examples:
        >>> import torch
        >>> from pcreg.nn.backbone import UnaryBlock
        >>> UnaryBlock(8, 16, group_norm=4)(torch.randn(5, 8)).shape
        torch.Size([5, 16])
    """

    def __init__(self, in_channels: int, out_channels: int, group_norm: int, *, has_norm: bool = True,
                 has_relu: bool = True, bias: bool = False) -> None:
        super().__init__()
        self.linear = nn.Linear(in_channels, out_channels, bias=_check_flag(bias, "bias") or not has_norm)
        self.norm = PackedGroupNorm(group_norm, out_channels) if has_norm else None
        self.has_relu = has_relu

    def forward(self, x: Tensor, lengths: Tensor | None = None) -> Tensor:
        x = self.linear(x)
        if self.norm is not None:
            x = self.norm(x, lengths)
        return F.leaky_relu(x, _SLOPE) if self.has_relu else x


class KPConvBlock(nn.Module):
    """KPConv, per-cloud GroupNorm and LeakyReLU(0.1).

    Args:
        in_channels: C_in.
        out_channels: C_out.
        kernel_size: number of kernel points.
        radius: KPConv radius.
        sigma: KPConv influence distance.
        group_norm: number of groups.
        bias: KPConv bias (the authors' code: True).
        kpconv_normalization: the KPConv's ``neighbor_count``: ``"valid"`` (default) or ``"positive"``
            (the authors' code); see :func:`pcreg.nn.kpconv.kernel_point_conv`.
        kernel_disposition: ``"fixed"`` (default) or ``"random"`` (the authors' code); see
            :class:`pcreg.nn.KPConv`.
        kpconv_init: the KPConv's ``init``: ``"fan_in"`` (default) or ``"torch"`` (the authors' code).
        kpconv_distance: the KPConv's ``distance``: ``"expanded"`` (default) or ``"direct"`` (the authors').

    Shape:
        - Input: features (Ns, C_in), query_points (Nq, 3), support_points (Ns, 3), neighbors (Nq, K),
          optional query lengths (B,), optional precomputed kernel influence (Nq, K, P)
          (:meth:`pcreg.nn.KPConv.influence`)
        - Output: (Nq, C_out)

    Examples:
        >>> import torch
        >>> from pcreg.nn.backbone import KPConvBlock
        >>> from pcreg.ops import radius_neighbors
        >>> pts = torch.rand(40, 3, generator=torch.Generator().manual_seed(0))
        >>> block = KPConvBlock(1, 8, 15, radius=0.3, sigma=0.2, group_norm=4)
        >>> block(torch.ones(40, 1), pts, pts, radius_neighbors(pts, pts, 0.3, 16)).shape
        torch.Size([40, 8])
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 15, *, radius: float, sigma: float,
                 group_norm: int, bias: bool = False, kpconv_normalization: str = "valid",
                 kernel_disposition: str = "fixed", kpconv_init: str = "fan_in",
                 kpconv_distance: str = "expanded") -> None:
        super().__init__()
        self.conv = KPConv(in_channels, out_channels, kernel_size, radius=radius, sigma=sigma,
                           bias=_check_flag(bias, "bias"),
                           neighbor_count=check_option(kpconv_normalization, "kpconv_normalization", _COUNT_MODES),
                           init=check_option(kpconv_init, "kpconv_init", _INIT_MODES),
                           distance=check_option(kpconv_distance, "kpconv_distance", _DISTANCE_MODES),
                           kernel_disposition=check_option(kernel_disposition, "kernel_disposition", _DISPOSITIONS))
        self.norm = PackedGroupNorm(group_norm, out_channels)

    def forward(self, features: Tensor, query_points: Tensor, support_points: Tensor, neighbors: Tensor,
                query_lengths: Tensor | None = None, influence: Tensor | None = None) -> Tensor:
        x = self.conv(features, query_points, support_points, neighbors, influence)
        return F.leaky_relu(self.norm(x, query_lengths), _SLOPE)


class ResidualBlock(nn.Module):
    """KPConv bottleneck residual block: unary (C_out/4) -> KPConv + norm + act -> unary (C_out), plus shortcut.

    The shortcut is the identity (or a unary projection when C_in != C_out, without activation); a
    strided block (queries are the next, coarser level) first max-pools the input over each query's
    neighbourhood (:func:`max_pool`). The sum goes through LeakyReLU(0.1). The first unary is left out
    when C_in = C_out / 4. This is the layout of the authors' ``ResidualBlock``.

    Args:
        in_channels: C_in.
        out_channels: C_out (its quarter must be divisible by ``group_norm``).
        kernel_size: number of kernel points.
        radius: KPConv radius.
        sigma: KPConv influence distance.
        group_norm: number of groups.
        strided: the queries differ from the supports (downsampling).
        bias: biases in the three Linear layers and the KPConv (the authors' code: True).
        kpconv_normalization: the KPConv's normalisation (see :class:`KPConvBlock`).
        kernel_disposition: the KPConv's kernel points (see :class:`KPConvBlock`).
        kpconv_init: the KPConv's initialisation (see :class:`KPConvBlock`).
        kpconv_distance: the KPConv's influence distances (see :class:`KPConvBlock`).
        pool_padding: the strided shortcut's :func:`max_pool` ``padding``: ``"ignore"`` (default) or
            ``"zero"`` (the authors' code).

    Shape:
        - Input: features (Ns, C_in), query_points (Nq, 3), support_points (Ns, 3), neighbors (Nq, K),
          optional query_lengths and support_lengths (B,), optional precomputed kernel influence
          (Nq, K, P) of its KPConv (:meth:`pcreg.nn.KPConv.influence`)
        - Output: (Nq, C_out)

    Examples:
        >>> import torch
        >>> from pcreg.nn.backbone import ResidualBlock
        >>> from pcreg.ops import radius_neighbors
        >>> pts = torch.rand(40, 3, generator=torch.Generator().manual_seed(0))
        >>> block = ResidualBlock(8, 16, 15, radius=0.3, sigma=0.2, group_norm=4, strided=True)
        >>> q = pts[:10]
        >>> block(torch.randn(40, 8), q, pts, radius_neighbors(q, pts, 0.3, 16)).shape
        torch.Size([10, 16])
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 15, *, radius: float, sigma: float,
                 group_norm: int, strided: bool = False, bias: bool = False, kpconv_normalization: str = "valid",
                 kernel_disposition: str = "fixed", kpconv_init: str = "fan_in", kpconv_distance: str = "expanded",
                 pool_padding: str = "ignore") -> None:
        super().__init__()
        mid = out_channels // 4
        if mid < 1:
            raise ValueError(f"out_channels must be >= 4 for a residual block, got {out_channels}")
        bias = _check_flag(bias, "bias")
        self.strided = strided
        self.pool_padding = check_option(pool_padding, "pool_padding", POOL_PADDINGS)
        self.unary1 = UnaryBlock(in_channels, mid, group_norm, bias=bias) if in_channels != mid else None
        self.conv = KPConvBlock(mid, mid, kernel_size, radius=radius, sigma=sigma, group_norm=group_norm, bias=bias,
                                kpconv_normalization=kpconv_normalization, kernel_disposition=kernel_disposition,
                                kpconv_init=kpconv_init, kpconv_distance=kpconv_distance)
        self.unary2 = UnaryBlock(mid, out_channels, group_norm, has_relu=False, bias=bias)
        self.shortcut = (UnaryBlock(in_channels, out_channels, group_norm, has_relu=False, bias=bias)
                         if in_channels != out_channels else None)

    def forward(self, features: Tensor, query_points: Tensor, support_points: Tensor, neighbors: Tensor,
                query_lengths: Tensor | None = None, support_lengths: Tensor | None = None,
                influence: Tensor | None = None) -> Tensor:
        x = self.unary1(features, support_lengths) if self.unary1 is not None else features
        x = self.conv(x, query_points, support_points, neighbors, query_lengths, influence)
        x = self.unary2(x, query_lengths)
        short = max_pool(features, neighbors, self.pool_padding) if self.strided else features
        if self.shortcut is not None:
            short = self.shortcut(short, query_lengths)
        return F.leaky_relu(x + short, _SLOPE)


class UpsampleBlock(nn.Module):
    """Nearest upsampling through precomputed indices (see :func:`nearest_upsample`).

    Shape:
        - Input: features (Nc, C), indices (Nf, k)
        - Output: (Nf, C)

    Examples:
        >>> import torch
        >>> from pcreg.nn.backbone import UpsampleBlock
        >>> UpsampleBlock()(torch.eye(2), torch.tensor([[1], [0], [1]]))
        tensor([[0., 1.],
                [1., 0.],
                [0., 1.]])
    """

    def forward(self, features: Tensor, indices: Tensor) -> Tensor:
        return nearest_upsample(features, indices)


# ---------------------------------------------------------------------------------------------------------
# pyramid


@dataclass
class Pyramid:
    """Multi-level packed-batch geometry consumed by :class:`KPConvFPN` (built by :func:`build_pyramid`).

    All tensors share one device; indices are int64 and global into the packed level, padded with the
    level's number of points.

    Attributes:
        points: per level, (N_i, 3) packed points.
        lengths: per level, (B,) int64 cloud sizes.
        neighbors: per level, (N_i, K_i) radius neighbours within level i.
        subsampling: per level i < L - 1, (N_{i+1}, K_i) neighbours of level i + 1 points in level i.
        upsampling: per level i < L - 1, (N_i, 1) nearest level i + 1 point of each level i point.
        radii: per level, the neighbour radius.
    """

    points: list[Tensor]
    lengths: list[Tensor]
    neighbors: list[Tensor]
    subsampling: list[Tensor]
    upsampling: list[Tensor]
    radii: list[float]

    @property
    def num_stages(self) -> int:
        """The number of levels L."""
        return len(self.points)

    def to(self, device: Any) -> Pyramid:
        """A copy with every tensor moved to ``device``."""
        move = lambda ts: [t.to(device) for t in ts]  # noqa: E731
        return Pyramid(move(self.points), move(self.lengths), move(self.neighbors), move(self.subsampling),
                       move(self.upsampling), list(self.radii))


def _subsample_zero_origin(points: Tensor, voxel_size: float, lengths: Tensor) -> tuple[Tensor, Tensor]:
    """Voxel barycentres with the grid anchored at the coordinate origin: voxel ``floor(p / voxel_size)``.

    MinkowskiEngine's quantization (the authors' ``grid_subsample_gpu``); first-occurrence order, per cloud,
    accumulated in float64 like :func:`pcreg.ops.grid_subsample` (which anchors each cloud's grid at its
    minimum corner instead).
    """
    from ..ops import _kernels as K
    from ..ops._prep import check_grid_scale, offsets_of, prepare_lengths, prepare_points

    prep = prepare_points(points, "points")
    pts = prep.points
    lens = prepare_lengths(lengths, pts.shape[0], "lengths")
    check_grid_scale(float(np.abs(pts).max(initial=0.0)), voxel_size, "voxel_size",
                     "points (voxel grid at the origin, subsample_origin='zero')", 1e9)
    origins = np.zeros((lens.shape[0], 3))
    inverse, m, _, _, voxel_offsets = K.voxelize(pts, offsets_of(lens), origins, float(voxel_size),
                                                 K.table_capacity(pts.shape[0]))
    centres = K.barycenters(pts, inverse, m)
    return prep.wrap_float(centres), torch.from_numpy(np.diff(voxel_offsets))


def build_pyramid(points: Any, lengths: Any = None, *, num_stages: int, voxel_size: float,
                  radius_multiplier: float, neighbor_limits: Sequence[int], neighbor_order: str = "nearest",
                  subsample_origin: str = "cloud_min") -> Pyramid:
    """Subsample a packed batch into a KPConv pyramid and compute all neighbour indices (CAST's data preparation).

    Level 0 is ``points`` as given (already voxelized by the data loader, at ``voxel_size`` or at the
    data voxel :attr:`BackboneConfig.input_voxel_size`); level i >= 1 is the voxel barycentres of level
    i - 1 at ``voxel_size * 2**i``. With ``r_i = voxel_size * radius_multiplier * 2**i`` and
    ``K_i = neighbor_limits[i]``: level-i neighbours are level-i points within ``r_i``, at most ``K_i``;
    subsampling neighbours (level i + 1 queries into level i) use ``r_i`` and ``K_i``; upsampling indices
    are the nearest level i + 1 point of each level i point (kNN, k = 1). All searches stay within each
    cloud; every index array is padded with its level's number of points. This is the level structure of
    the authors' ``preprocess`` (their ``init_radius`` is ``voxel_size * radius_multiplier``).

    Args:
        points: (N, 3) numpy array or torch tensor (float); a packed batch when ``lengths`` is given.
        lengths: (B,) cloud sizes summing to N, or None for one cloud.
        num_stages: L >= 1.
        voxel_size: the model voxel, > 0: level i >= 1 is at ``voxel_size * 2**i``.
        radius_multiplier: neighbour radius in voxels (2.5 on 3DMatch, 3 on KITTI).
        neighbor_limits: L neighbour limits (see :func:`~pcreg.ops.calibrate_neighbor_limits`).
        neighbor_order: which neighbours every radius search keeps (:func:`~pcreg.ops.radius_neighbors`'
            ``order``): ``"nearest"`` (default): the ``K_i`` nearest within ``r_i`` (inclusive);
            ``"index"`` (the authors' code, pytorch3d ``ball_query``): the first ``K_i`` in the level's
            point order within ``r_i`` (strict), so the result depends on the order of the points.
        subsample_origin: where the voxel grid of levels >= 1 is anchored: ``"cloud_min"`` (default,
            :func:`~pcreg.ops.grid_subsample`): at each cloud's minimum corner, so the pyramid moves with
            a translated cloud; ``"zero"`` (the authors' code, MinkowskiEngine): at the coordinate origin,
            voxel ``floor(p / voxel)``. Both put voxels in first-occurrence order (MinkowskiEngine's order
            is its own, which matters only with ``neighbor_order="index"``).

    Returns:
        A :class:`Pyramid` of torch tensors on the input's device (numpy input gives CPU tensors), points
        in the input's float dtype.

    Shape:
        - points: (N, 3), lengths: (B,)
        - Pyramid.points[i]: (N_i, 3), neighbors[i]: (N_i, K_i), subsampling[i]: (N_{i+1}, K_i),
          upsampling[i]: (N_i, 1)

    Raises:
        ValueError: bad points/lengths (from :mod:`pcreg.ops`), ``num_stages`` < 1, ``neighbor_limits``
            not L positive ints, or an unknown ``neighbor_order`` / ``subsample_origin``.

    Examples:
        >>> import numpy as np
        >>> from pcreg.nn.backbone import build_pyramid
        >>> pts = np.random.default_rng(0).uniform(0, 4, (2000, 3))
        >>> pyr = build_pyramid(pts, [1000, 1000], num_stages=3, voxel_size=0.25, radius_multiplier=2.5,
        ...                     neighbor_limits=[20, 20, 20])
        >>> [tuple(p.shape) for p in pyr.points][0], pyr.lengths[1].shape, pyr.neighbors[0].shape[1]
        ((2000, 3), torch.Size([2]), 20)
    """
    from ..ops import grid_subsample, knn, radius_neighbors

    if isinstance(num_stages, bool) or not isinstance(num_stages, (int, np.integer)) or num_stages < 1:
        raise ValueError(f"num_stages must be an int >= 1, got {num_stages!r}")
    limits = list(neighbor_limits)
    if len(limits) != num_stages or any(isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1
                                        for k in limits):
        raise ValueError(
            f"neighbor_limits must be {num_stages} positive ints (one per stage), got {list(neighbor_limits)}"
        )
    for name, v in (("voxel_size", voxel_size), ("radius_multiplier", radius_multiplier)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not v > 0 \
                or not math.isfinite(v):
            raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
    order = check_option(neighbor_order, "neighbor_order", NEIGHBOR_ORDERS)
    origin = check_option(subsample_origin, "subsample_origin", SUBSAMPLE_ORIGINS)
    if isinstance(points, Tensor):
        device = points.device
        pts = points.detach().cpu()
    else:
        device = torch.device("cpu")
        pts = torch.from_numpy(np.asarray(points))
    if not pts.is_floating_point():
        pts = pts.double()
    lens = torch.as_tensor(np.asarray([pts.shape[0]] if lengths is None else
                                      (lengths.cpu().numpy() if isinstance(lengths, Tensor) else lengths)),
                           dtype=torch.long)
    pts_list, len_list = [pts], [lens]
    for i in range(1, num_stages):
        if origin == "zero":
            sub_points, sub_lengths = _subsample_zero_origin(pts_list[-1], voxel_size * 2.0**i, len_list[-1])
        else:
            sub = grid_subsample(pts_list[-1], voxel_size * 2.0**i, lengths=len_list[-1])
            sub_points, sub_lengths = sub.points, sub.lengths
        pts_list.append(sub_points)
        len_list.append(sub_lengths)
    radii = [voxel_size * radius_multiplier * 2.0**i for i in range(num_stages)]
    nbrs, subs, ups = [], [], []
    for i in range(num_stages):
        p, ln = pts_list[i], len_list[i]
        nbrs.append(radius_neighbors(p, p, radii[i], limits[i], query_lengths=ln, support_lengths=ln, order=order))
        if i < num_stages - 1:
            q, ql = pts_list[i + 1], len_list[i + 1]
            subs.append(radius_neighbors(q, p, radii[i], limits[i], query_lengths=ql, support_lengths=ln,
                                         order=order))
            ups.append(knn(p, q, 1, query_lengths=ln, support_lengths=ql).indices)
    return Pyramid(pts_list, len_list, nbrs, subs, ups, radii).to(device)


# ---------------------------------------------------------------------------------------------------------
# presets and network


def _positive_number(value: Any, name: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not value > 0 \
            or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


@dataclass(frozen=True)
class BackboneConfig(ConfigSection):
    """Network and pyramid hyperparameters of a KPConv-FPN configuration (the ``backbone`` section of MT-PCR).

    ``init_radius = voxel_size * radius_multiplier`` and ``init_sigma = voxel_size * sigma_multiplier``,
    so ``config.replace(voxel_size=...)`` rescales the whole geometry. Level ``i`` of the pyramid has the
    voxel :attr:`voxel_sizes` ``[i]`` (level 0: :attr:`level0_voxel_size`; level i >= 1:
    ``voxel_size * 2**i``, subsampled from level i - 1), the neighbour and KPConv radius
    ``init_radius * 2**i`` (:attr:`radii`) and the KPConv sigma ``init_sigma * 2**i``; a strided block
    that pools level i into level i + 1 works at the level-i radius. This is the authors' ``preprocess``,
    whose ``init_radius`` / ``init_sigma`` are configured directly (0.0625 / 0.05 on 3DMatch,
    0.9 / 0.6 on KITTI).

    Every option after ``max_points`` has pcreg's behaviour as default; :data:`UPSTREAM_OPTIONS` holds the
    values that compute the authors' function. :meth:`model_kwargs` passes the network options to
    :class:`KPConvFPN`, :meth:`pyramid_kwargs` the pyramid options to :func:`build_pyramid`;
    ``max_points`` and ``input_voxel_size`` describe level 0, which the data loader makes
    (:meth:`pcreg.models.MTPCR.preprocess`).

    Attributes:
        num_stages: L.
        input_dim: input feature channels (1: the all-ones feature).
        init_dim: channels of the level-0 KPConv block (level i carries ``2 * init_dim * 2**i``).
        output_dim: channels of the decoded level-1 features.
        kernel_size: number of kernel points.
        group_norm: GroupNorm groups.
        voxel_size: the model voxel: levels >= 1 and all radii and sigmas derive from it.
        radius_multiplier: neighbour radius in voxels.
        sigma_multiplier: KPConv sigma in voxels.
        neighbor_limits: per-level neighbour limits.
        max_points: at most this many level-0 points per cloud (a seeded random subset; None: all), used by
            :meth:`pcreg.models.MTPCR.preprocess`.
        input_voxel_size: the data voxel of level 0, > 0, or None (default) for ``voxel_size``. Used by
            :mod:`pcreg.models` to voxelize the input; levels >= 1 and the radii do not depend on it. The
            authors' MT-PCR voxelizes 3DMatch at 0.02 and KITTI at 0.2 while the model voxel is 0.025 /
            0.3 (CAST: the same 0.025 / 0.3 for both).
        neighbor_order: ``"nearest"`` (default) or ``"index"`` (the authors' ``ball_query``); see
            :func:`build_pyramid`.
        subsample_origin: ``"cloud_min"`` (default) or ``"zero"`` (the authors' MinkowskiEngine grid); see
            :func:`build_pyramid`.
        bias: False (default): no bias in the Linear layers followed by a GroupNorm nor in the KPConvs
            (the level-1 decoder's plain Linear keeps its bias); True (the authors' code): biases in
            every Linear and KPConv (new ``bias`` entries in the state dict).
        kpconv_normalization: what each KPConv divides its sum by: ``"valid"`` (default): the number of
            non-padding neighbours; ``"positive"`` (the authors' code): the number of neighbours whose input
            feature row sums to > 0, at least 1.
        pool_padding: the strided blocks' max-pool shortcut: ``"ignore"`` (default): over the valid
            neighbours only; ``"zero"`` (the authors' code): padding slots count as zero rows.
        decoder_norm: False (default): the level-1 decoder is a plain Linear (with bias); True (the
            authors' code): Linear + GroupNorm + LeakyReLU like the other decoders.
        kernel_disposition: ``"fixed"`` (default): every KPConv uses the shipped disposition; ``"random"``
            (the authors' code): each KPConv turns it by a random angle about z and jitters it with
            N(0, 0.01) noise (:func:`pcreg.nn.kpconv.random_kernel_points`), drawn from torch's global
            generator at construction (``torch.manual_seed`` first for a reproducible model); the kernel
            points are a buffer of each KPConv in either case, so a checkpoint carries them.
        kpconv_init: KPConv weight initialisation: ``"fan_in"`` (default) or ``"torch"`` (the authors'
            ``kaiming_uniform_(a=sqrt(5))``); see :class:`pcreg.nn.KPConv`. Only the initial weights differ.
        kpconv_distance: ``"expanded"`` (default) or ``"direct"`` (the authors' rounding); see
            :func:`pcreg.nn.kpconv.kernel_influence`.

    Examples:
        >>> from pcreg.nn.backbone import PRESETS, UPSTREAM_OPTIONS
        >>> PRESETS["3dmatch"].init_radius, PRESETS["kitti"].init_sigma
        (0.0625, 0.6)
        >>> cfg = PRESETS["3dmatch"].replace(input_voxel_size=0.02, **UPSTREAM_OPTIONS)
        >>> cfg.voxel_sizes, cfg.radii
        ((0.02, 0.05, 0.1, 0.2), (0.0625, 0.125, 0.25, 0.5))
    """

    num_stages: int
    input_dim: int
    init_dim: int
    output_dim: int
    kernel_size: int
    group_norm: int
    voxel_size: float
    radius_multiplier: float
    sigma_multiplier: float
    neighbor_limits: tuple[int, ...]
    max_points: int | None = 30000
    input_voxel_size: float | None = None
    neighbor_order: str = "nearest"
    subsample_origin: str = "cloud_min"
    bias: bool = False
    kpconv_normalization: str = "valid"
    pool_padding: str = "ignore"
    decoder_norm: bool = False
    kernel_disposition: str = "fixed"
    kpconv_init: str = "fan_in"
    kpconv_distance: str = "expanded"

    def validate(self) -> None:
        """Raise ValueError / TypeError naming the first bad option."""
        name = type(self).__name__
        if self.max_points is not None and (isinstance(self.max_points, bool) or not isinstance(self.max_points, int)
                                            or self.max_points < 16):
            raise ValueError(f"{name}.max_points must be None or an int >= 16, got {self.max_points!r}")
        if self.input_voxel_size is not None:
            _positive_number(self.input_voxel_size, f"{name}.input_voxel_size (None: voxel_size)")
        for field, options in (("neighbor_order", NEIGHBOR_ORDERS), ("subsample_origin", SUBSAMPLE_ORIGINS),
                               ("kpconv_normalization", _COUNT_MODES), ("pool_padding", POOL_PADDINGS),
                               ("kernel_disposition", _DISPOSITIONS), ("kpconv_init", _INIT_MODES),
                               ("kpconv_distance", _DISTANCE_MODES)):
            check_option(getattr(self, field), f"{name}.{field}", options)
        for field in ("bias", "decoder_norm"):
            object.__setattr__(self, field, _check_flag(getattr(self, field), f"{name}.{field}"))

    @property
    def level0_voxel_size(self) -> float:
        """Voxel of the level-0 points (the input voxelization): ``input_voxel_size``, else ``voxel_size``."""
        return self.voxel_size if self.input_voxel_size is None else self.input_voxel_size

    @property
    def voxel_sizes(self) -> tuple[float, ...]:
        """The voxel of each level: :attr:`level0_voxel_size`, then ``voxel_size * 2**i``."""
        return (self.level0_voxel_size, *(self.voxel_size * 2.0**i for i in range(1, self.num_stages)))

    @property
    def radii(self) -> tuple[float, ...]:
        """The neighbour (and KPConv) radius of each level, ``init_radius * 2**i``."""
        return tuple(self.init_radius * 2.0**i for i in range(self.num_stages))

    @property
    def init_radius(self) -> float:
        """Level-0 neighbour (and KPConv) radius."""
        return self.voxel_size * self.radius_multiplier

    @property
    def init_sigma(self) -> float:
        """Level-0 KPConv sigma."""
        return self.voxel_size * self.sigma_multiplier

    def model_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :class:`KPConvFPN`."""
        return dict(input_dim=self.input_dim, output_dim=self.output_dim, init_dim=self.init_dim,
                    kernel_size=self.kernel_size, init_radius=self.init_radius, init_sigma=self.init_sigma,
                    group_norm=self.group_norm, num_stages=self.num_stages, bias=self.bias,
                    kpconv_normalization=self.kpconv_normalization, pool_padding=self.pool_padding,
                    decoder_norm=self.decoder_norm, kernel_disposition=self.kernel_disposition,
                    kpconv_init=self.kpconv_init, kpconv_distance=self.kpconv_distance)

    def pyramid_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :func:`build_pyramid`."""
        return dict(num_stages=self.num_stages, voxel_size=self.voxel_size,
                    radius_multiplier=self.radius_multiplier, neighbor_limits=list(self.neighbor_limits),
                    neighbor_order=self.neighbor_order, subsample_origin=self.subsample_origin)


BackbonePreset = BackboneConfig
"""The former name of :class:`BackboneConfig`."""


def _presets() -> dict[str, BackboneConfig]:
    # CAST config/3dmatch.json and config/kitti.json (MT-PCR's are the same but for the data voxel)
    m3 = BackboneConfig(4, 1, 64, 256, 15, 32, 0.025, 2.5, 2.0, (26, 21, 22, 25))
    kitti = BackboneConfig(5, 1, 64, 256, 15, 32, 0.3, 3.0, 2.0, (35, 35, 36, 37, 41))
    return {
        "3dmatch": m3,
        "kitti": kitti,
        # small network for CPU training, on LiDAR-scale geometry (replace voxel_size for other data)
        "cpu-small": BackboneConfig(4, 1, 16, 32, 15, 8, 0.3, 3.0, 2.0, (24, 24, 24, 24), max_points=4000),
        # the authors' backbones: CAST voxelizes the data at the model voxel, MT-PCR at 0.02 / 0.2
        "cast-3dmatch": m3.replace(**UPSTREAM_OPTIONS),
        "cast-kitti": kitti.replace(**UPSTREAM_OPTIONS),
        "mtpcr-3dmatch": m3.replace(input_voxel_size=0.02, **UPSTREAM_OPTIONS),
        "mtpcr-kitti": kitti.replace(input_voxel_size=0.2, **UPSTREAM_OPTIONS),
    }


PRESETS: dict[str, BackboneConfig] = _presets()
"""Backbone presets by name.

- ``"3dmatch"``, ``"kitti"``: CAST's (and MT-PCR's) 3DMatch and KITTI numbers with pcreg's variant of every
  option;
- ``"cpu-small"``: the small network of the shipped weights (KITTI geometry, 0.3 voxels);
- ``"cast-3dmatch"``, ``"cast-kitti"``, ``"mtpcr-3dmatch"``, ``"mtpcr-kitti"``: the same numbers with
  :data:`UPSTREAM_OPTIONS`, the authors' backbone function; MT-PCR's data voxel is 0.02 / 0.2.
"""


class KPConvFPN(nn.Module):
    """The multi-level KPConv encoder-decoder of CAST / MT-PCR (the backbone of `docs/guide/mtpcr.md`).

    Level 0: KPConvBlock(input_dim -> init_dim), ResidualBlock(init_dim -> 2 init_dim). Level i >= 1:
    strided ResidualBlock(C -> C) at the level i - 1 radius, then ResidualBlock(C -> 2C) and
    ResidualBlock(2C -> 2C) at the level i radius (radius and sigma double per level). Decoder: from the
    coarsest level down to level 1, nearest upsampling, concatenation ``[upsampled coarse, encoder
    features of the level]`` and a UnaryBlock (Linear + GroupNorm + LeakyReLU) to that level's width; the
    level-1 decoder is a plain Linear to ``output_dim`` unless ``decoder_norm``. The module tree follows the
    authors' ``KPConvFPN`` (their ``encoder1_1``, ``encoder1_2``, ``encoder``, ``decoder`` are
    ``stem_conv``, ``stem_res``, ``encoders`` and ``decoders`` in reverse order); their keypoint detector
    and descriptor live in :class:`pcreg.nn.keypoints.KeypointDetector`.

    Args:
        input_dim: input feature channels.
        output_dim: channels of the level-1 output (the authors' code: the level-1 width ``4 init_dim``).
        init_dim: channels of the level-0 KPConv block.
        kernel_size: number of kernel points.
        init_radius: level-0 radius.
        init_sigma: level-0 KPConv sigma.
        group_norm: GroupNorm groups (must divide ``init_dim // 2`` and every width, and ``output_dim``
            with ``decoder_norm``).
        num_stages: L >= 3.
        bias: biases in every Linear and KPConv (an option of :class:`BackboneConfig`; the authors' values of
            this and the next options are :data:`UPSTREAM_OPTIONS`).
        kpconv_normalization: see :class:`BackboneConfig`.
        pool_padding: see :class:`BackboneConfig`.
        decoder_norm: see :class:`BackboneConfig`.
        kernel_disposition: see :class:`BackboneConfig`.
        kpconv_init: see :class:`BackboneConfig`.
        kpconv_distance: see :class:`BackboneConfig`.

    Shape:
        - Input: features (N_0, input_dim), a :class:`Pyramid` with L levels
        - Output: list of L - 1 tensors, entry j for level j + 1: (N_1, output_dim), then (N_i, C_i) decoded
          for 2 <= i <= L - 2, and the encoder features (N_{L-1}, C_{L-1}) of the coarsest level
          (the superpoints), C_i = 2 * init_dim * 2**i

    Examples:
        >>> import numpy as np, torch
        >>> from pcreg.nn.backbone import KPConvFPN, PRESETS, build_pyramid
        >>> preset = PRESETS["cpu-small"]
        >>> pts = np.random.default_rng(0).uniform(0, 20, (500, 3))
        >>> pyr = build_pyramid(pts, **preset.pyramid_kwargs())
        >>> net = KPConvFPN.from_preset("cpu-small")
        >>> feats = net(torch.ones(500, 1), pyr)
        >>> [f.shape[1] for f in feats]
        [32, 128, 256]
    """

    def __init__(self, input_dim: int, output_dim: int, init_dim: int, kernel_size: int, init_radius: float,
                 init_sigma: float, group_norm: int, num_stages: int = 4, *, bias: bool = False,
                 kpconv_normalization: str = "valid", pool_padding: str = "ignore", decoder_norm: bool = False,
                 kernel_disposition: str = "fixed", kpconv_init: str = "fan_in",
                 kpconv_distance: str = "expanded") -> None:
        super().__init__()
        if isinstance(num_stages, bool) or not isinstance(num_stages, int) or num_stages < 3:
            raise ValueError(f"num_stages must be an int >= 3 (level 1 is decoded from level 2), got {num_stages!r}")
        if init_dim % 2 or (init_dim // 2) % group_norm or init_dim % group_norm:
            raise ValueError(
                f"group_norm ({group_norm}) must divide init_dim ({init_dim}) and the bottleneck width "
                f"init_dim // 2 ({init_dim // 2})"
            )
        bias = _check_flag(bias, "bias")
        decoder_norm = _check_flag(decoder_norm, "decoder_norm")
        if decoder_norm and output_dim % group_norm:
            raise ValueError(f"group_norm ({group_norm}) must divide output_dim ({output_dim}) with decoder_norm=True")
        self.num_stages = num_stages
        self.input_dim = input_dim
        self.output_dim = output_dim
        widths = [2 * init_dim * 2**i for i in range(num_stages)]
        self.widths = widths
        conv_opts = dict(bias=bias, kpconv_normalization=kpconv_normalization, kernel_disposition=kernel_disposition,
                         kpconv_init=kpconv_init, kpconv_distance=kpconv_distance)
        pool_padding = check_option(pool_padding, "pool_padding", POOL_PADDINGS)

        def res(cin: int, cout: int, level: int, strided: bool = False) -> ResidualBlock:
            return ResidualBlock(cin, cout, kernel_size, radius=init_radius * 2**level,
                                 sigma=init_sigma * 2**level, group_norm=group_norm, strided=strided,
                                 pool_padding=pool_padding, **conv_opts)

        self.stem_conv = KPConvBlock(input_dim, init_dim, kernel_size, radius=init_radius, sigma=init_sigma,
                                     group_norm=group_norm, **conv_opts)
        self.stem_res = res(init_dim, widths[0], 0)
        self.encoders = nn.ModuleList()
        for i in range(1, num_stages):
            c = widths[i - 1]
            self.encoders.append(nn.ModuleList([res(c, c, i - 1, strided=True), res(c, 2 * c, i),
                                                res(2 * c, 2 * c, i)]))
        self.upsample = UpsampleBlock()
        self.decoders = nn.ModuleList()  # decoders[j] produces level j + 1
        for lvl in range(1, num_stages - 1):
            cin = widths[lvl + 1] + widths[lvl]
            plain = lvl == 1 and not decoder_norm
            self.decoders.append(UnaryBlock(cin, output_dim if lvl == 1 else widths[lvl], group_norm,
                                            has_norm=not plain, has_relu=not plain, bias=bias))

    @classmethod
    def from_preset(cls, preset: str | BackboneConfig) -> KPConvFPN:
        """Build the network of a preset (a key of :data:`PRESETS`) or of a :class:`BackboneConfig`.

        Examples:
            >>> from pcreg.nn.backbone import KPConvFPN
            >>> KPConvFPN.from_preset("kitti").widths
            [128, 256, 512, 1024, 2048]
        """
        if isinstance(preset, str):
            if preset not in PRESETS:
                raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
            preset = PRESETS[preset]
        if not isinstance(preset, BackboneConfig):
            raise TypeError(f"preset must be a name or a BackboneConfig (BackbonePreset), got {type(preset).__name__}")
        return cls(**preset.model_kwargs())

    def forward(self, features: Tensor, pyramid: Pyramid) -> list[Tensor]:
        """Encode and decode; returns the features of levels 1..L-1 (fine first, superpoints last)."""
        if not isinstance(pyramid, Pyramid):
            raise TypeError(f"pyramid must be a Pyramid (see build_pyramid), got {type(pyramid).__name__}")
        if pyramid.num_stages != self.num_stages:
            raise ValueError(f"pyramid has {pyramid.num_stages} levels but the network has {self.num_stages} stages")
        n0 = pyramid.points[0].shape[0]
        if not isinstance(features, Tensor) or features.ndim != 2 or features.shape != (n0, self.input_dim):
            got = tuple(features.shape) if isinstance(features, Tensor) else type(features).__name__
            raise ValueError(f"features must be a ({n0}, {self.input_dim}) tensor (level-0 points x input_dim), "
                             f"got {got}")
        dtype = features.dtype
        pts = [p.to(dtype) for p in pyramid.points]
        lens, nbrs = pyramid.lengths, pyramid.neighbors

        def influence(conv: KPConv, shared: tuple[KPConv, Tensor] | None, q: Tensor, s: Tensor,
                      nb: Tensor) -> tuple[KPConv, Tensor]:
            # convolutions on the same neighbourhoods with the same kernel points, sigma and distance rule share
            # one kernel influence (with random dispositions, or loaded ones, each layer has its own kernel)
            if shared is not None and shared[0].same_influence(conv):
                return shared
            return conv, conv.influence(q, s, nb)

        sh = influence(self.stem_conv.conv, None, pts[0], pts[0], nbrs[0])
        x = self.stem_conv(features, pts[0], pts[0], nbrs[0], lens[0], sh[1])
        sh = influence(self.stem_res.conv.conv, sh, pts[0], pts[0], nbrs[0])
        x = self.stem_res(x, pts[0], pts[0], nbrs[0], lens[0], lens[0], sh[1])
        enc = [x]
        for i, (down, res1, res2) in enumerate(self.encoders, start=1):
            x = down(x, pts[i], pts[i - 1], pyramid.subsampling[i - 1], lens[i], lens[i - 1])
            sh = influence(res1.conv.conv, None, pts[i], pts[i], nbrs[i])
            x = res1(x, pts[i], pts[i], nbrs[i], lens[i], lens[i], sh[1])
            sh = influence(res2.conv.conv, sh, pts[i], pts[i], nbrs[i])
            x = res2(x, pts[i], pts[i], nbrs[i], lens[i], lens[i], sh[1])
            enc.append(x)
        outs = [enc[-1]]
        x = enc[-1]
        for lvl in range(self.num_stages - 2, 0, -1):
            x = torch.cat([self.upsample(x, pyramid.upsampling[lvl]), enc[lvl]], dim=1)
            x = self.decoders[lvl - 1](x, lens[lvl])
            outs.append(x)
        return outs[::-1]
