"""KPConv neighbour-limit calibration: per-level K that covers a quantile of radius neighbourhoods."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from .._array import is_tensor
from ..validation import check_bool, check_scalar
from . import _kernels as K
from ._prep import check_grid_scale, offsets_of, positive, prepare_lengths, prepare_points
from .neighbors import radius_counts

__all__ = ["calibrate_neighbor_limits"]


def _batches(clouds: Any) -> Iterable[tuple[Any, Any]]:
    """Yield (points, lengths-or-None) from an array, or an iterable (or a callable returning one) of items."""
    if is_tensor(clouds) or isinstance(clouds, np.ndarray):
        yield clouds, None
        return
    if callable(clouds) and not hasattr(clouds, "__iter__"):
        clouds = clouds()
    if isinstance(clouds, (str, bytes, Mapping)) or not hasattr(clouds, "__iter__"):
        raise TypeError(
            "clouds must be an iterable of (N, 3) arrays, (points, lengths) tuples or {'points', 'lengths'} "
            f"mappings (or a callable returning one), got {type(clouds).__name__}"
        )
    for item in clouds:
        if isinstance(item, tuple) and len(item) == 2:
            yield item[0], item[1]
        elif isinstance(item, Mapping):
            if "points" not in item:
                raise TypeError(f"clouds items that are mappings need a 'points' key, got keys {sorted(item)[:8]}")
            yield item["points"], item.get("lengths")
        else:
            yield item, None


def _level_pyramid(points: np.ndarray, lengths: np.ndarray, voxel_size: float, num_levels: int, voxelize_input: bool):
    """[(points, lengths)] per level; level i >= 1 subsamples level i - 1 at voxel_size * 2**i."""
    levels = []
    for i in range(num_levels):
        if i > 0 or voxelize_input:
            voxel = voxel_size * 2.0**i
            offsets = offsets_of(lengths)
            lo, hi = K.cloud_bounds(points, offsets)
            check_grid_scale(float((hi - lo).max()), voxel, "voxel_size", "a cloud", 1e9)
            inverse, m, _, _, voxel_offsets = K.voxelize(points, offsets, lo, voxel, K.table_capacity(points.shape[0]))
            points = K.barycenters(points, inverse, m)
            lengths = np.diff(voxel_offsets)
        levels.append((points, lengths))
    return levels


def calibrate_neighbor_limits(
    clouds: Any,
    voxel_size: float,
    num_levels: int,
    *,
    radius_multiplier: float = 2.5,
    keep_ratio: float = 0.8,
    max_clouds: int | None = None,
    voxelize_input: bool = False,
) -> list[int]:
    """Per-level neighbour limits K_i for a KPConv pyramid, calibrated on sample clouds.

    The procedure of KPConv / GeoTransformer / CAST (``calibrate_neighbors_stack_mode``):

    1. For each sample cloud build the pyramid: level 0 is the cloud as given (already voxelized at
       ``voxel_size``, as a KPConv data loader delivers it; ``voxelize_input=True`` grid-subsamples it
       first), level i >= 1 is :func:`~pcreg.ops.grid_subsample` of level i - 1 at ``voxel_size * 2**i``.
    2. At level i, count for every point the points of the same level within
       ``r_i = voxel_size * radius_multiplier * 2**i`` (the point itself included), and add the counts to
       the histogram ``h_i`` (``h_i[c]`` = number of neighbourhoods with exactly c points).
    3. The limit is the smallest count covering ``keep_ratio`` of all neighbourhoods:
       ``K_i = min { c : sum_{j <= c} h_i[j] >= keep_ratio * sum_j h_i[j] }``.

    Neighbourhoods larger than K_i are truncated to their K_i nearest points by
    :func:`~pcreg.ops.radius_neighbors` with ``max_neighbors=K_i``. The histogram is exact (counts are
    not clipped), so the limits do not depend on a histogram size.

    Args:
        clouds: one (N, 3) array, or an iterable (list, generator, data loader; or a callable returning
            one) whose items are (N, 3) arrays/tensors, ``(points, lengths)`` tuples (packed batches) or
            mappings with a ``"points"`` key and an optional ``"lengths"`` key.
        voxel_size: level-0 voxel size, > 0 (3DMatch: 0.025 m).
        num_levels: number of pyramid levels, >= 1 (3DMatch: 4).
        radius_multiplier: radius / voxel size at every level, > 0 (CAST: 2.5 on 3DMatch, 3.0 on KITTI).
        keep_ratio: fraction of neighbourhoods the limit must cover, in (0, 1].
        max_clouds: stop after this many clouds (a packed batch counts as its number of clouds; the batch
            that reaches the limit is used whole), or None for all.
        voxelize_input: grid-subsample level 0 at ``voxel_size`` first (for raw, not yet voxelized scans).

    Returns:
        ``[K_0, ..., K_{num_levels-1}]`` as Python ints, each >= 1.

    Shape:
        clouds: items (N, 3), or ((N, 3), (B,)).

    Raises:
        ValueError: no clouds, invalid clouds (see :func:`~pcreg.ops.grid_subsample`), non-positive
            parameters, ``keep_ratio`` outside (0, 1].
        TypeError: ``clouds`` is not an array or an iterable of them; ``voxelize_input`` not a bool.

    Example:
        >>> import numpy as np
        >>> from pcreg.ops import calibrate_neighbor_limits, grid_subsample
        >>> rng = np.random.default_rng(0)
        >>> clouds = [grid_subsample(rng.uniform(0, 1, (3000, 3)), 0.05).points for _ in range(2)]
        >>> limits = calibrate_neighbor_limits(clouds, 0.05, 3, radius_multiplier=2.5)
        >>> len(limits), all(isinstance(v, int) and v >= 1 for v in limits)
        (3, True)
    """
    voxel = positive(voxel_size, "voxel_size")
    levels = check_scalar(num_levels, "num_levels", kind=int, min=1)
    mult = positive(radius_multiplier, "radius_multiplier")
    keep = check_scalar(keep_ratio, "keep_ratio", min=0.0, max=1.0, include_min=False)
    limit = check_scalar(max_clouds, "max_clouds", kind=int, min=1, allow_none=True)
    voxelize_input = check_bool(voxelize_input, "voxelize_input")
    hists = [np.zeros(1, dtype=np.int64) for _ in range(levels)]
    seen = 0
    for points, lengths in _batches(clouds):
        prep = prepare_points(points, "clouds item")
        lens = prepare_lengths(lengths, prep.points.shape[0], "lengths")
        for i, (pts, lns) in enumerate(_level_pyramid(prep.points, lens, voxel, levels, voxelize_input)):
            counts = radius_counts(pts, pts, voxel * mult * 2.0**i, lns, lns)
            h = np.bincount(counts)
            if h.shape[0] > hists[i].shape[0]:
                h, hists[i] = hists[i], h
            hists[i][: h.shape[0]] += h
        seen += int(lens.shape[0])
        if limit is not None and seen >= limit:
            break
    if seen == 0:
        raise ValueError("clouds is empty; pass at least one (N, 3) cloud to calibrate on")
    out = []
    for h in hists:
        cum = np.cumsum(h)
        out.append(max(1, int(np.searchsorted(cum, keep * cum[-1], side="left"))))
    return out
