"""KPConv-FPN backbone of CAST / MT-PCR: blocks, multi-level pyramid preprocessing and the encoder-decoder.

Every layer works on a *packed batch*: the clouds of a batch are concatenated along the first axis and
described by their ``lengths``. Neighbourhoods never cross clouds (:func:`build_pyramid` searches them
per cloud) and the group norms compute their statistics per cloud, so a packed batch gives the same
features as running each cloud alone.

Layout (section 1.1 of the CAST reference): a KPConv block and a residual block at level 0; at each level
i >= 1 a strided residual block (level i - 1 radius, max-pooled shortcut) then two residual blocks, the
channel count doubling per level; a decoder of nearest upsampling, concatenation and a unary block back
to level 1.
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

from .kpconv import KPConv

__all__ = [
    "BackbonePreset",
    "KPConvBlock",
    "KPConvFPN",
    "PRESETS",
    "PackedGroupNorm",
    "Pyramid",
    "ResidualBlock",
    "UnaryBlock",
    "UpsampleBlock",
    "build_pyramid",
    "max_pool",
    "nearest_upsample",
]

_SLOPE = 0.1


# ---------------------------------------------------------------------------------------------------------
# functional pieces


def _cloud_ids(lengths: Tensor | None, n: int, device: torch.device) -> tuple[Tensor, int]:
    if lengths is None:
        return torch.zeros(n, dtype=torch.long, device=device), 1
    lengths = torch.as_tensor(lengths, device=device).long()
    if lengths.ndim != 1 or int(lengths.sum()) != n or bool((lengths < 0).any()):
        raise ValueError(
            f"lengths must be a 1-D array of non-negative cloud sizes summing to the number of rows {n}, got "
            f"{lengths.tolist()}"
        )
    return torch.repeat_interleave(torch.arange(lengths.shape[0], device=device), lengths), lengths.shape[0]


def max_pool(features: Tensor, neighbors: Tensor) -> Tensor:
    """Max of the features over each padded neighbourhood (0 for a neighbourhood with no valid entry).

    Args:
        features: (Ns, C) support features.
        neighbors: (Nq, K) int64 indices into the supports, padded with ``Ns``.

    Returns:
        (Nq, C) pooled features.

    Shape:
        - features: (Ns, C), neighbors: (Nq, K) -> (Nq, C)

    Examples:
        >>> import torch
        >>> from pcreg.nn.backbone import max_pool
        >>> max_pool(torch.tensor([[1.0], [-2.0], [3.0]]), torch.tensor([[0, 1], [1, 3], [3, 3]]))
        tensor([[ 1.],
                [-2.],
                [ 0.]])
    """
    padded = torch.cat([features, features.new_full((1, features.shape[1]), -math.inf)], dim=0)
    pooled = padded[neighbors].max(dim=1).values
    return torch.where(torch.isneginf(pooled), torch.zeros_like(pooled), pooled)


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
        ids, b = _cloud_ids(lengths, n, x.device)
        g = self.num_groups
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
        has_norm: apply the GroupNorm; without it the block is a plain Linear (with bias).
        has_relu: apply the LeakyReLU.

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
                 has_relu: bool = True) -> None:
        super().__init__()
        self.linear = nn.Linear(in_channels, out_channels, bias=not has_norm)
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
                 group_norm: int) -> None:
        super().__init__()
        self.conv = KPConv(in_channels, out_channels, kernel_size, radius=radius, sigma=sigma)
        self.norm = PackedGroupNorm(group_norm, out_channels)

    def forward(self, features: Tensor, query_points: Tensor, support_points: Tensor, neighbors: Tensor,
                query_lengths: Tensor | None = None, influence: Tensor | None = None) -> Tensor:
        x = self.conv(features, query_points, support_points, neighbors, influence)
        return F.leaky_relu(self.norm(x, query_lengths), _SLOPE)


class ResidualBlock(nn.Module):
    """KPConv bottleneck residual block: unary (C_out/4) -> KPConv + norm + act -> unary (C_out), plus shortcut.

    The shortcut is the identity (or a unary projection when C_in != C_out, without activation); a
    strided block (queries are the next, coarser level) first max-pools the input over each query's
    neighbourhood. The sum goes through LeakyReLU(0.1).

    Args:
        in_channels: C_in.
        out_channels: C_out (its quarter must be divisible by ``group_norm``).
        kernel_size: number of kernel points.
        radius: KPConv radius.
        sigma: KPConv influence distance.
        group_norm: number of groups.
        strided: the queries differ from the supports (downsampling).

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
                 group_norm: int, strided: bool = False) -> None:
        super().__init__()
        mid = out_channels // 4
        if mid < 1:
            raise ValueError(f"out_channels must be >= 4 for a residual block, got {out_channels}")
        self.strided = strided
        self.unary1 = UnaryBlock(in_channels, mid, group_norm) if in_channels != mid else None
        self.conv = KPConvBlock(mid, mid, kernel_size, radius=radius, sigma=sigma, group_norm=group_norm)
        self.unary2 = UnaryBlock(mid, out_channels, group_norm, has_relu=False)
        self.shortcut = (UnaryBlock(in_channels, out_channels, group_norm, has_relu=False)
                         if in_channels != out_channels else None)

    def forward(self, features: Tensor, query_points: Tensor, support_points: Tensor, neighbors: Tensor,
                query_lengths: Tensor | None = None, support_lengths: Tensor | None = None,
                influence: Tensor | None = None) -> Tensor:
        x = self.unary1(features, support_lengths) if self.unary1 is not None else features
        x = self.conv(x, query_points, support_points, neighbors, query_lengths, influence)
        x = self.unary2(x, query_lengths)
        short = max_pool(features, neighbors) if self.strided else features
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


def build_pyramid(points: Any, lengths: Any = None, *, num_stages: int, voxel_size: float,
                  radius_multiplier: float, neighbor_limits: Sequence[int]) -> Pyramid:
    """Subsample a packed batch into a KPConv pyramid and compute all neighbour indices (CAST section 1.0).

    Level 0 is ``points`` as given (already voxelized at ``voxel_size`` by the data loader); level i >= 1
    is :func:`~pcreg.ops.grid_subsample` of level i - 1 at ``voxel_size * 2**i``. With
    ``r_i = voxel_size * radius_multiplier * 2**i`` and ``K_i = neighbor_limits[i]``: level-i neighbours
    are the ``K_i`` nearest within ``r_i``; subsampling neighbours (level i + 1 into level i) use ``r_i``
    and ``K_i``; upsampling indices are the nearest level i + 1 point (kNN, k = 1). All searches stay
    within each cloud.

    Args:
        points: (N, 3) numpy array or torch tensor (float); a packed batch when ``lengths`` is given.
        lengths: (B,) cloud sizes summing to N, or None for one cloud.
        num_stages: L >= 1.
        voxel_size: level-0 voxel size, > 0.
        radius_multiplier: neighbour radius in voxels (2.5 on 3DMatch, 3 on KITTI).
        neighbor_limits: L neighbour limits (see :func:`~pcreg.ops.calibrate_neighbor_limits`).

    Returns:
        A :class:`Pyramid` of torch tensors on the input's device (numpy input gives CPU tensors), points
        in the input's float dtype.

    Shape:
        - points: (N, 3), lengths: (B,)
        - Pyramid.points[i]: (N_i, 3), neighbors[i]: (N_i, K_i)

    Raises:
        ValueError: bad points/lengths (from :mod:`pcreg.ops`), ``num_stages`` < 1, or ``neighbor_limits``
            not L positive ints.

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
        sub = grid_subsample(pts_list[-1], voxel_size * 2.0**i, lengths=len_list[-1])
        pts_list.append(sub.points)
        len_list.append(sub.lengths)
    radii = [voxel_size * radius_multiplier * 2.0**i for i in range(num_stages)]
    nbrs, subs, ups = [], [], []
    for i in range(num_stages):
        p, ln = pts_list[i], len_list[i]
        nbrs.append(radius_neighbors(p, p, radii[i], limits[i], query_lengths=ln, support_lengths=ln))
        if i < num_stages - 1:
            q, ql = pts_list[i + 1], len_list[i + 1]
            subs.append(radius_neighbors(q, p, radii[i], limits[i], query_lengths=ql, support_lengths=ln))
            ups.append(knn(p, q, 1, query_lengths=ln, support_lengths=ql).indices)
    return Pyramid(pts_list, len_list, nbrs, subs, ups, radii).to(device)


# ---------------------------------------------------------------------------------------------------------
# presets and network


@dataclass(frozen=True)
class BackbonePreset:
    """Network and pyramid hyperparameters of a KPConv-FPN configuration.

    ``init_radius = voxel_size * radius_multiplier`` and ``init_sigma = voxel_size * sigma_multiplier``,
    so ``dataclasses.replace(preset, voxel_size=...)`` rescales the whole geometry.

    Attributes:
        num_stages: L.
        input_dim: input feature channels (1: the all-ones feature).
        init_dim: channels of the level-0 KPConv block (level i carries ``2 * init_dim * 2**i``).
        output_dim: channels of the decoded level-1 features.
        kernel_size: number of kernel points.
        group_norm: GroupNorm groups.
        voxel_size: level-0 voxel size.
        radius_multiplier: neighbour radius in voxels.
        sigma_multiplier: KPConv sigma in voxels.
        neighbor_limits: per-level neighbour limits.

    Examples:
        >>> from pcreg.nn.backbone import PRESETS
        >>> PRESETS["3dmatch"].init_radius, PRESETS["kitti"].init_sigma
        (0.0625, 0.6)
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
                    group_norm=self.group_norm, num_stages=self.num_stages)

    def pyramid_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :func:`build_pyramid`."""
        return dict(num_stages=self.num_stages, voxel_size=self.voxel_size,
                    radius_multiplier=self.radius_multiplier, neighbor_limits=list(self.neighbor_limits))


PRESETS: dict[str, BackbonePreset] = {
    # CAST config/3dmatch.json
    "3dmatch": BackbonePreset(4, 1, 64, 256, 15, 32, 0.025, 2.5, 2.0, (26, 21, 22, 25)),
    # CAST config/kitti.json
    "kitti": BackbonePreset(5, 1, 64, 256, 15, 32, 0.3, 3.0, 2.0, (35, 35, 36, 37, 41)),
    # small network for CPU training, on LiDAR-scale geometry (replace voxel_size for other data)
    "cpu-small": BackbonePreset(4, 1, 16, 32, 15, 8, 0.3, 3.0, 2.0, (24, 24, 24, 24)),
}
"""Backbone presets by name: CAST's 3DMatch and KITTI configs, and a small one for CPU training."""


class KPConvFPN(nn.Module):
    """The multi-level KPConv encoder-decoder of CAST / MT-PCR (section 1.1 of the reference).

    Level 0: KPConvBlock(input_dim -> init_dim), ResidualBlock(init_dim -> 2 init_dim). Level i >= 1:
    strided ResidualBlock(C -> C) at the level i - 1 radius, then ResidualBlock(C -> 2C) and
    ResidualBlock(2C -> 2C) at the level i radius (radius and sigma double per level). Decoder: from the
    coarsest level down to level 1, nearest upsampling, concatenation with the encoder features of the
    level and a UnaryBlock to that level's width; the level-1 decoder is a plain Linear to ``output_dim``.

    Args:
        input_dim: input feature channels.
        output_dim: channels of the level-1 output.
        init_dim: channels of the level-0 KPConv block.
        kernel_size: number of kernel points.
        init_radius: level-0 radius.
        init_sigma: level-0 KPConv sigma.
        group_norm: GroupNorm groups (must divide ``init_dim // 2`` and every width).
        num_stages: L >= 3.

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
                 init_sigma: float, group_norm: int, num_stages: int = 4) -> None:
        super().__init__()
        if isinstance(num_stages, bool) or not isinstance(num_stages, int) or num_stages < 3:
            raise ValueError(f"num_stages must be an int >= 3 (level 1 is decoded from level 2), got {num_stages!r}")
        if init_dim % 2 or (init_dim // 2) % group_norm or init_dim % group_norm:
            raise ValueError(
                f"group_norm ({group_norm}) must divide init_dim ({init_dim}) and the bottleneck width "
                f"init_dim // 2 ({init_dim // 2})"
            )
        self.num_stages = num_stages
        self.input_dim = input_dim
        self.output_dim = output_dim
        widths = [2 * init_dim * 2**i for i in range(num_stages)]
        self.widths = widths

        def res(cin: int, cout: int, level: int, strided: bool = False) -> ResidualBlock:
            return ResidualBlock(cin, cout, kernel_size, radius=init_radius * 2**level,
                                 sigma=init_sigma * 2**level, group_norm=group_norm, strided=strided)

        self.stem_conv = KPConvBlock(input_dim, init_dim, kernel_size, radius=init_radius, sigma=init_sigma,
                                     group_norm=group_norm)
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
            last = lvl == 1
            self.decoders.append(UnaryBlock(cin, output_dim if last else widths[lvl], group_norm,
                                            has_norm=not last, has_relu=not last))

    @classmethod
    def from_preset(cls, preset: str | BackbonePreset) -> KPConvFPN:
        """Build the network of a preset: ``"3dmatch"``, ``"kitti"``, ``"cpu-small"`` or a :class:`BackbonePreset`.

        Examples:
            >>> from pcreg.nn.backbone import KPConvFPN
            >>> KPConvFPN.from_preset("kitti").widths
            [128, 256, 512, 1024, 2048]
        """
        if isinstance(preset, str):
            if preset not in PRESETS:
                raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
            preset = PRESETS[preset]
        if not isinstance(preset, BackbonePreset):
            raise TypeError(f"preset must be a name or a BackbonePreset, got {type(preset).__name__}")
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
        # convolutions on the same neighbourhoods with the same radius and sigma share one kernel influence
        shared = self.stem_conv.conv.influence(pts[0], pts[0], nbrs[0])
        x = self.stem_conv(features, pts[0], pts[0], nbrs[0], lens[0], shared)
        x = self.stem_res(x, pts[0], pts[0], nbrs[0], lens[0], lens[0], shared)
        enc = [x]
        for i, (down, res1, res2) in enumerate(self.encoders, start=1):
            x = down(x, pts[i], pts[i - 1], pyramid.subsampling[i - 1], lens[i], lens[i - 1])
            shared = res1.conv.conv.influence(pts[i], pts[i], nbrs[i])
            x = res1(x, pts[i], pts[i], nbrs[i], lens[i], lens[i], shared)
            x = res2(x, pts[i], pts[i], nbrs[i], lens[i], lens[i], shared)
            enc.append(x)
        outs = [enc[-1]]
        x = enc[-1]
        for lvl in range(self.num_stages - 2, 0, -1):
            x = torch.cat([self.upsample(x, pyramid.upsampling[lvl]), enc[lvl]], dim=1)
            x = self.decoders[lvl - 1](x, lens[lvl])
            outs.append(x)
        return outs[::-1]

