#!/usr/bin/env python
"""Run the authors' MT-PCR or CAST network on the CPU in float64: the upstream half of the parity harness.

pcreg never contains or imports the authors' code. This module imports it from a folder that the user names
(a checkout of ``an1iu/MT-PCR`` or ``RenlangHuang/CAST``). It runs that code on the CPU in float64 and
returns everything the parity script needs to compare pcreg with it stage by stage: the output dict, the
point pyramid exactly as upstream built it, and the intermediate tensors of every stage.

Upstream needs CUDA-only packages. This module provides small pure-torch stand-ins for them. They are
written here from the packages' documented semantics, and no upstream or library code is copied. They are
put into :data:`sys.modules` only while the upstream modules are imported, then taken out again:

* ``pytorch3d.ops``: :func:`knn_points`, :func:`knn_gather`, :func:`ball_query`, :func:`packed_to_padded`
  (plus :func:`padded_to_packed`);
* ``MinkowskiEngine``: ``utils.batched_coordinates``, ``utils.sparse_quantize``, ``SparseTensor`` with
  ``SparseTensorQuantizationMode`` (upstream uses UNWEIGHTED_AVERAGE voxel pooling);
* ``mamba_ssm``: ``ops.selective_scan_interface.{selective_scan_fn, selective_scan_ref, mamba_inner_fn,
  mamba_inner_ref}``, ``ops.triton.selective_state_update.selective_state_update``,
  ``ops.triton.layer_norm.{RMSNorm, layer_norm_fn, rms_norm_fn}``, ``ops.triton.layernorm_gated.{RMSNorm,
  LayerNorm}``, and ``ops.triton.ssd_combined`` (Mamba-2 only: those functions raise);
* ``causal_conv1d``: ``causal_conv1d_fn`` and ``causal_conv1d_update``.

Upstream never imports ``triton`` itself, so there is no stand-in for it. ``IPython`` (``from IPython
import embed`` in ``models/mamba/rpe_mamba.py``) and ``matplotlib`` (``models/kpconv/kernel_points.py``)
get stubs only when they are not installed. einops and addict are needed from PyPI. munch is optional:
without it the config is wrapped in a small attribute dict.

While upstream runs, :func:`upstream_runtime` does three things and undoes them afterwards:

* ``Tensor.cuda`` and ``Module.cuda`` become no-ops. ``models/utils.py:59`` hard-codes ``.cuda()``.
* The default dtype is set to the model's dtype. ``torch.eye(4)`` in ``weighted_svd`` would otherwise be
  float32 and lose the float64 pose.
* With ``keep_float64=True`` (the default), ``Tensor.float()`` returns a float64 tensor unchanged. Only
  the Mamba mixer calls it on float64 data: ``A_log.float()``, ``D.float()`` and ``dt_proj.bias.float()``
  in ``models/mamba/vanilla_mamba.py``. There it means "at least fp32", and with real mamba-ssm it
  upcasts half precision.

Example:
    >>> from scripts.upstream_runner import build_upstream_model, run_upstream, synthetic_pair
    >>> model, cfg = build_upstream_model("/tmp/up/mtpcr", "mtpcr", "3dmatch")   # doctest: +SKIP
    >>> ref, src, T = synthetic_pair("3dmatch", 2000)                           # doctest: +SKIP
    >>> run = run_upstream(model, ref, src, T)                                  # doctest: +SKIP
    >>> run.output["refined_transform"].shape                                   # doctest: +SKIP
    torch.Size([4, 4])

Command line (smoke run)::

    OMP_NUM_THREADS=1 .venv/bin/python scripts/upstream_runner.py --upstream /tmp/up/mtpcr --kind mtpcr \\
        --preset 3dmatch --width reduced
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import dataclasses
import enum
import importlib
import importlib.machinery
import importlib.util
import json
import math
import random
import sys
import time
import types
from pathlib import Path
from typing import Any, Iterator, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

__all__ = [
    "KINDS",
    "PRESETS",
    "REDUCED_OVERRIDES",
    "UpstreamRun",
    "ball_query",
    "build_upstream_model",
    "causal_conv1d_fn",
    "flatten_stages",
    "knn_gather",
    "knn_points",
    "load_upstream",
    "load_upstream_config",
    "load_upstream_file",
    "mamba_inner_fn",
    "packed_to_padded",
    "run_upstream",
    "save_upstream_checkpoint",
    "selective_scan_fn",
    "standin_modules",
    "state_dict_layout",
    "synthetic_pair",
    "upstream_runtime",
    "write_state_dict_notes",
]

KINDS = {"mtpcr": ("models.models.mtpcr", "MTPCR"), "cast": ("models.models.cast", "CAST")}
"""Upstream kind -> (module that defines the network, class name)."""

PRESETS = ("3dmatch", "kitti")

REDUCED_OVERRIDES = {"hidden_dim": 32, "output_dim": 32, "desc_dim": 16, "num_heads": 4}
"""``cfg.model`` overrides of ``width="reduced"``.

These shrink the coarse module (Mamba/Transformer, fusion, overlap head: 128 -> 32), the coarse output
projection (256 -> 32) and the fine descriptor (32 -> 16). The backbone cannot shrink without editing
upstream. Every GroupNorm there has 32 groups hard-coded (``group_norm=32`` defaults in
``models/kpconv/modules.py``). ``encoder1_2`` is ``ResidualBlock(init_dim, 2*init_dim)`` with
``init_dim/2`` middle channels, so ``init_dim`` must be a multiple of 64. ``input_dim_f`` and
``input_dim_c`` (512 and 1024/2048) are tied to ``init_dim``. ``kernel_size`` (15) selects the kernel
disposition file. So ``init_dim``, the KPConv widths and the keypoint and correspondence widths (``init_dim``)
stay at full size. ``order_indicator`` is ``Linear(128, 256)``, GELU, ``Linear(256, 128)`` whatever
``hidden_dim`` is. It is defined but never called, and it stays 128 wide.
"""

_UPSTREAM_PREFIX = "models"


# ----------------------------------------------------------------------------------------------------------
# pytorch3d.ops stand-ins
# ----------------------------------------------------------------------------------------------------------

KNN = collections.namedtuple("KNN", ["dists", "idx", "knn"])
"""pytorch3d's ``_KNN`` result: ``dists``, ``idx``, ``knn`` (None unless ``return_nn``)."""


def _lengths_or_full(lengths: torch.Tensor | None, batch: int, size: int, device) -> list[int]:
    if lengths is None:
        return [size] * batch
    return [int(v) for v in torch.as_tensor(lengths).reshape(-1).tolist()]


def _sq_dists(q: torch.Tensor, s: torch.Tensor, norm: int = 2) -> torch.Tensor:
    """(c, D), (m, D) -> (c, m) distances, summed over d = 0..D-1 in order as pytorch3d's kernels do."""
    diff = q[:, None, :] - s[None, :, :]
    if norm == 1:
        out = diff[..., 0].abs()
        for d in range(1, diff.shape[-1]):
            out = out + diff[..., d].abs()
        return out
    out = diff[..., 0] * diff[..., 0]
    for d in range(1, diff.shape[-1]):
        out = out + diff[..., d] * diff[..., d]
    return out


def _chunk(rows: int, cols: int, dim: int) -> int:
    return max(1, min(rows, (1 << 22) // max(1, cols * dim)))


def knn_points(p1, p2, lengths1=None, lengths2=None, norm=2, K=1, version=-1, return_nn=False,
               return_sorted=True):
    """pytorch3d ``knn_points``: the K nearest points of ``p2`` for each point of ``p1``.

    ``dists`` holds **squared** distances for ``norm=2`` and L1 distances for ``norm=1``. Rows are sorted
    ascending, and ties go to the lower index. pytorch3d leaves the order of ties unspecified. Where
    ``p2[n]`` has fewer than K points (``lengths2``) or ``p1[n]`` has fewer than P1 points
    (``lengths1``), ``dists`` and ``idx`` are padded with 0, and ``knn`` is padded with 0 through
    :func:`knn_gather`. ``version`` is ignored. ``return_sorted=False`` still returns sorted rows, which is
    one valid answer.

    Shape:
        p1: (N, P1, D), p2: (N, P2, D) -> dists (N, P1, K), idx (N, P1, K) int64, knn (N, P1, K, D) or None.
    """
    if p1.shape[0] != p2.shape[0]:
        raise ValueError("pts1 and pts2 must have the same batch dimension.")
    if p1.shape[2] != p2.shape[2]:
        raise ValueError("pts1 and pts2 must have the same point dimension.")
    if norm not in (1, 2):
        raise ValueError("Support for 1 or 2 norm.")
    n_batch, n1, dim = p1.shape
    n2 = p2.shape[1]
    len1 = _lengths_or_full(lengths1, n_batch, n1, p1.device)
    len2 = _lengths_or_full(lengths2, n_batch, n2, p1.device)
    dists = p1.new_zeros((n_batch, n1, K))
    idx = torch.zeros((n_batch, n1, K), dtype=torch.int64, device=p1.device)
    for b in range(n_batch):
        l1, l2 = len1[b], len2[b]
        k = min(K, l2)
        if l1 == 0 or k == 0:
            continue
        s = p2[b, :l2]
        step = _chunk(l1, l2, dim)
        for start in range(0, l1, step):
            d = _sq_dists(p1[b, start:start + step], s, norm)
            if k == 1:
                order = torch.argmin(d, dim=1, keepdim=True)  # first minimum on ties
            else:
                order = torch.sort(d, dim=1, stable=True).indices[:, :k]
            idx[b, start:start + step, :k] = order
            dists[b, start:start + step, :k] = torch.gather(d, 1, order)
    knn = knn_gather(p2, idx, torch.tensor(len2, device=p1.device)) if return_nn else None
    return KNN(dists=dists, idx=idx, knn=knn)


def knn_gather(x, idx, lengths=None):
    """pytorch3d ``knn_gather``: ``out[n, l, k] = x[n, idx[n, l, k]]``.

    Slots ``k >= lengths[n]`` are set to 0. The mask goes by slot, not by index value, as in pytorch3d.
    ``lengths`` defaults to ``x.shape[1]``.

    Shape:
        x: (N, M, U), idx: (N, L, K) -> (N, L, K, U).
    """
    n_batch, m, u = x.shape
    n_idx, l, k = idx.shape
    if n_batch != n_idx:
        raise ValueError("x and idx must have same batch dimension.")
    lengths = torch.full((n_batch,), m, dtype=torch.int64, device=x.device) if lengths is None else lengths
    out = x[:, :, None].expand(-1, -1, k, -1).gather(1, idx[:, :, :, None].expand(-1, -1, -1, u))
    if int(lengths.min()) < k:
        mask = lengths[:, None].to(x.device) <= torch.arange(k, device=x.device)[None]  # (N, K)
        out = out.clone()
        out[mask[:, None, :, None].expand(-1, l, -1, u)] = 0.0
    return out


def ball_query(p1, p2, lengths1=None, lengths2=None, K=500, radius=0.2, return_nn=True):
    """pytorch3d ``ball_query``: the FIRST K points of ``p2``, in index order, within ``radius`` of each query.

    These are not the K nearest. The test is ``dist2 < radius2``, strict. ``dist2`` is summed over d in
    order. ``radius2`` is computed as pytorch3d's C++ does: ``radius`` becomes a C ``float`` and is
    squared in float32 (0.9 -> 0.80999994 for KITTI). The GPU kernel may contract ``dist2 += diff*diff``
    into FMAs, and this version does not. Padding is ``idx = -1``, ``dists = 0`` and ``nn = 0``, and
    ``dists`` are squared distances.

    Shape:
        p1: (N, P1, D), p2: (N, P2, D) -> dists (N, P1, K), idx (N, P1, K) int64, nn (N, P1, K, D) or None.
    """
    if p1.shape[0] != p2.shape[0]:
        raise ValueError("pts1 and pts2 must have the same batch dimension.")
    if p1.shape[2] != p2.shape[2]:
        raise ValueError("pts1 and pts2 must have the same point dimension.")
    n_batch, n1, dim = p1.shape
    n2 = p2.shape[1]
    len1 = _lengths_or_full(lengths1, n_batch, n1, p1.device)
    len2 = _lengths_or_full(lengths2, n_batch, n2, p1.device)
    r32 = np.float32(radius)
    radius2 = float(r32 * r32)
    idx = torch.full((n_batch, n1, K), -1, dtype=torch.int64, device=p1.device)
    dists = p1.new_zeros((n_batch, n1, K))
    for b in range(n_batch):
        l1, l2 = len1[b], len2[b]
        if l1 == 0 or l2 == 0 or K == 0:
            continue
        s = p2[b, :l2]
        step = _chunk(l1, l2, dim)
        for start in range(0, l1, step):
            d2 = _sq_dists(p1[b, start:start + step], s)
            within = d2 < radius2
            rank = torch.cumsum(within.to(torch.int64), dim=1) - 1
            keep = within & (rank < K)
            rows, cols = keep.nonzero(as_tuple=True)
            slots = rank[rows, cols]
            idx[b, start + rows, slots] = cols
            dists[b, start + rows, slots] = d2[rows, cols]
    nn = None
    if return_nn:
        safe = idx.clamp_min(0)
        nn = p2[:, :, None].expand(-1, -1, K, -1).gather(1, safe[:, :, :, None].expand(-1, -1, -1, dim))
        nn = nn.masked_fill(idx.eq(-1)[..., None], 0.0)
    return KNN(dists=dists, idx=idx, knn=nn)


def packed_to_padded(inputs, first_idxs, max_size):
    """pytorch3d ``packed_to_padded``: split a packed (F, D) or (F,) tensor into (N, max_size, D), zero padded.

    Element ``i`` of batch ``b`` is ``inputs[first_idxs[b] + i]``, for ``i`` below the start of the next
    batch (or F).
    """
    if inputs.dim() not in (1, 2):
        raise ValueError("input can only be 1-dimensional or 2-dimensional.")
    flat = inputs.dim() == 1
    x = inputs[:, None] if flat else inputs
    starts = [int(v) for v in torch.as_tensor(first_idxs).reshape(-1).tolist()]
    out = x.new_zeros((len(starts), int(max_size), x.shape[1]))
    for b, start in enumerate(starts):
        end = starts[b + 1] if b + 1 < len(starts) else x.shape[0]
        count = max(0, min(end - start, int(max_size)))
        out[b, :count] = x[start:start + count]
    return out[..., 0] if flat else out


def padded_to_packed(inputs, first_idxs, num_inputs):
    """pytorch3d ``padded_to_packed``, the inverse of :func:`packed_to_padded` (not used by upstream's model)."""
    flat = inputs.dim() == 2
    x = inputs[..., None] if flat else inputs
    starts = [int(v) for v in torch.as_tensor(first_idxs).reshape(-1).tolist()]
    out = x.new_zeros((int(num_inputs), x.shape[-1]))
    for b, start in enumerate(starts):
        end = starts[b + 1] if b + 1 < len(starts) else int(num_inputs)
        out[start:end] = x[b, : end - start]
    return out[:, 0] if flat else out


# ----------------------------------------------------------------------------------------------------------
# MinkowskiEngine stand-ins
# ----------------------------------------------------------------------------------------------------------


class SparseTensorQuantizationMode(enum.Enum):
    """MinkowskiEngine's quantization modes (upstream uses UNWEIGHTED_AVERAGE)."""

    RANDOM_SUBSAMPLE = 0
    UNWEIGHTED_AVERAGE = 1
    UNWEIGHTED_SUM = 2
    NO_QUANTIZATION = 3
    MAX_POOL = 4


def batched_coordinates(coords, dtype=torch.int32, device=None, requires_grad=False):
    """ME ``utils.batched_coordinates``: stack per-cloud (n_b, D) coordinates into (sum n_b, 1 + D).

    The batch index goes first. With ``dtype=torch.int32``, float coordinates are floored first, as ME
    does, so ``points / voxel_size`` becomes voxel cells.
    """
    if not isinstance(coords, (list, tuple)):
        raise TypeError("The coordinates must be a sequence.")
    if dtype not in (torch.int32, torch.float32):
        raise ValueError("Only torch.int32, torch.float32 supported for coordinates.")
    dims = {int(c.shape[1]) for c in coords}
    if len(dims) != 1:
        raise ValueError(f"Dimension of the array mismatch. All dimensions: {sorted(dims)}")
    parts = []
    for b, cs in enumerate(coords):
        cs = torch.from_numpy(np.asarray(cs)) if isinstance(cs, np.ndarray) else cs
        if dtype == torch.int32:
            if cs.is_floating_point():
                cs = torch.floor(cs)
            cs = cs.to(torch.int32)
        else:
            cs = cs.to(dtype)
        batch = torch.full((cs.shape[0], 1), b, dtype=dtype, device=cs.device)
        parts.append(torch.cat([batch, cs], dim=1))
    out = torch.cat(parts, dim=0)
    return out.to(device) if device is not None else out


def _unique_first(coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unique rows in order of first occurrence (ME's CPU coordinate map): (unique_index, inverse_map)."""
    n = coords.shape[0]
    if n == 0:
        empty = torch.zeros(0, dtype=torch.int64, device=coords.device)
        return empty, empty
    _, inverse = torch.unique(coords, dim=0, return_inverse=True)
    m = int(inverse.max()) + 1
    first = torch.full((m,), n, dtype=torch.int64, device=coords.device)
    first = first.scatter_reduce(0, inverse, torch.arange(n, device=coords.device), reduce="amin")
    order = torch.argsort(first)
    rank = torch.empty_like(order)
    rank[order] = torch.arange(m, device=coords.device)
    return first[order], rank[inverse]


def sparse_quantize(coordinates, features=None, labels=None, ignore_label=-100, return_index=False,
                    return_inverse=False, return_maps_only=False, quantization_size=None, device="cpu"):
    """ME ``utils.sparse_quantize`` without labels: floor(coordinates / quantization_size), unique rows.

    Only upstream's data loaders call it (``data/kitti_data.py``), with ``return_index=True``. Unique rows
    come in order of first occurrence. The return conventions are ME 0.5's.
    """
    if labels is not None:
        raise NotImplementedError("sparse_quantize stand-in: labels are not supported")
    is_np = isinstance(coordinates, np.ndarray)
    coords = torch.from_numpy(coordinates) if is_np else coordinates
    if quantization_size is not None:
        coords = coords / torch.as_tensor(quantization_size, dtype=torch.float64 if coords.dtype == torch.float64
                                          else torch.float32)
    coords = torch.floor(coords).to(torch.int32) if coords.is_floating_point() else coords.to(torch.int32)
    unique_index, inverse = _unique_first(coords)
    if return_maps_only:
        return (unique_index, inverse) if return_inverse else unique_index
    discrete = coords[unique_index]
    if is_np:
        discrete, unique_index, inverse = discrete.numpy(), unique_index.numpy(), inverse.numpy()
    if return_index:
        return (discrete, unique_index, inverse) if return_inverse else (discrete, unique_index)
    if features is not None:
        return discrete, features[unique_index]
    return discrete


class SparseTensor:
    """ME ``SparseTensor``, reduced to what upstream's ``grid_subsample_gpu`` uses: voxel pooling of features.

    Coordinates (batch index first) are made unique in order of first occurrence. That is the order of
    ME's CPU coordinate map. ME's GPU hash map gives an arbitrary order, which is why upstream's
    ``grid_subsample_gpu`` says it is not deterministic. With UNWEIGHTED_AVERAGE a voxel's feature is
    ``sum_i x_i * (1/n)``, as ME's ``spmm_average`` computes it (values 1/n), accumulated in input order.
    """

    def __init__(self, features, coordinates=None, tensor_stride=1, coordinate_map_key=None,
                 coordinate_manager=None, quantization_mode=SparseTensorQuantizationMode.RANDOM_SUBSAMPLE,
                 device=None, requires_grad=None, **kwargs):
        if coordinates is None:
            raise NotImplementedError("SparseTensor stand-in: coordinates are required")
        if coordinates.shape[0] != features.shape[0]:
            raise ValueError("coordinates and features must have the same number of rows")
        self.quantization_mode = quantization_mode
        if quantization_mode == SparseTensorQuantizationMode.NO_QUANTIZATION:
            self.unique_index = torch.arange(coordinates.shape[0], device=coordinates.device)
            self.inverse_mapping = self.unique_index
            self._C, self._F = coordinates, features
            return
        unique_index, inverse = _unique_first(coordinates)
        m = unique_index.shape[0]
        self.unique_index, self.inverse_mapping = unique_index, inverse
        self._C = coordinates[unique_index]
        if quantization_mode == SparseTensorQuantizationMode.UNWEIGHTED_AVERAGE:
            counts = torch.bincount(inverse, minlength=m).to(features.dtype)
            weights = (1.0 / counts)[inverse]
            self._F = features.new_zeros((m,) + tuple(features.shape[1:])).index_add_(
                0, inverse, features * weights.reshape((-1,) + (1,) * (features.dim() - 1)))
        elif quantization_mode == SparseTensorQuantizationMode.UNWEIGHTED_SUM:
            self._F = features.new_zeros((m,) + tuple(features.shape[1:])).index_add_(0, inverse, features)
        elif quantization_mode == SparseTensorQuantizationMode.MAX_POOL:
            index = inverse.reshape((-1,) + (1,) * (features.dim() - 1)).expand_as(features)
            self._F = features.new_full((m,) + tuple(features.shape[1:]), -math.inf).scatter_reduce(
                0, index, features, reduce="amax")
        else:  # RANDOM_SUBSAMPLE: ME keeps one feature per voxel; the first one here
            self._F = features[unique_index]

    @property
    def F(self):
        return self._F

    features = F

    @property
    def C(self):
        return self._C

    coordinates = C

    def _batch_slices(self) -> list[torch.Tensor]:
        batch = self._C[:, 0].long()
        if batch.numel() == 0:
            return []
        return [torch.nonzero(batch == b, as_tuple=True)[0] for b in range(int(batch.max()) + 1)]

    @property
    def decomposed_features(self):
        return [self._F[rows] for rows in self._batch_slices()]

    @property
    def decomposed_coordinates(self):
        return [self._C[rows, 1:] for rows in self._batch_slices()]


# ----------------------------------------------------------------------------------------------------------
# mamba_ssm / causal_conv1d stand-ins
# ----------------------------------------------------------------------------------------------------------


def _promote(*tensors) -> torch.dtype:
    dtype = None
    for t in tensors:
        if t is None:
            continue
        dtype = t.dtype if dtype is None else torch.promote_types(dtype, t.dtype)
    return dtype


def _expand_bc(m: torch.Tensor, batch: int, d: int, length: int) -> tuple[torch.Tensor, bool]:
    """B or C as (batch, d, L, n) views, and whether it varies with time."""
    if m.dim() == 2:  # (d, n): fixed
        return m[None, :, None, :].expand(batch, d, length, m.shape[1]), False
    if m.dim() == 3:  # (b, n, L)
        return m.transpose(1, 2)[:, None].expand(batch, d, length, m.shape[1]), True
    if m.dim() == 4:  # (b, g, n, L): channel c uses group c // (d / g)
        groups = m.shape[1]
        if d % groups:
            raise ValueError(f"{groups} groups do not divide {d} channels")
        per = m.permute(0, 1, 3, 2)  # (b, g, L, n)
        return per.repeat_interleave(d // groups, dim=1), True
    raise ValueError(f"B/C must have 2, 3 or 4 dimensions, got {tuple(m.shape)}")


def selective_scan_fn(u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False,
                      return_last_state=False):
    """mamba-ssm ``selective_scan_fn`` as a plain sequential reference scan, in the inputs' promoted dtype.

    ``delta += delta_bias[:, None]``, then ``softplus`` (threshold 20) if ``delta_softplus``. Then
    ``h_t = exp(delta_t * A) * h_{t-1} + B_t * (delta_t * u_t)`` with ``h_0 = 0``,
    ``y_t = sum_n C_t h_t`` and ``out = y + D * u``, times ``silu(z)`` if ``z`` is given. B and C can be
    (D, N) fixed, (B, N, L) or (B, G, N, L). Real A only. mamba-ssm's reference runs in fp32 and its CUDA
    kernel does a parallel scan in fp32. This one runs in float64 when the inputs are float64.

    Shape:
        u, delta, z: (B, D, L); A: (D, N); D, delta_bias: (D,) -> out (B, D, L) [, last_state (B, D, N)].
    """
    if A.is_complex():
        raise NotImplementedError("selective_scan_fn stand-in: complex A is not supported")
    dtype = _promote(u, delta, A, B, C, D, z, delta_bias)
    u, delta, A, B, C = (t.to(dtype) for t in (u, delta, A, B, C))
    batch, d, length = u.shape
    n = A.shape[1]
    if delta_bias is not None:
        delta = delta + delta_bias.to(dtype)[:, None]
    if delta_softplus:
        delta = F.softplus(delta)
    b_full, _ = _expand_bc(B, batch, d, length)
    c_full, _ = _expand_bc(C, batch, d, length)
    delta_a = torch.exp(delta[..., None] * A[None, :, None, :])  # (b, d, L, n)
    delta_b_u = b_full * (delta * u)[..., None]  # (b, d, L, n)
    h = u.new_zeros((batch, d, n))
    ys = []
    for t in range(length):
        h = delta_a[:, :, t] * h + delta_b_u[:, :, t]
        ys.append((h * c_full[:, :, t]).sum(-1))
    y = torch.stack(ys, dim=-1) if ys else u.new_zeros((batch, d, 0))
    out = y if D is None else y + u * D.to(dtype)[:, None]
    if z is not None:
        out = out * F.silu(z.to(dtype))
    return (out, h) if return_last_state else out


selective_scan_ref = selective_scan_fn


def causal_conv1d_fn(x, weight, bias=None, seq_idx=None, initial_states=None, return_final_states=False,
                     final_states_out=None, activation=None):
    """causal-conv1d ``causal_conv1d_fn``: depthwise causal convolution, then optional SiLU.

    ``out[..., t] = sum_k weight[:, k] * x[..., t - (W-1) + k] + bias``. This is ``F.conv1d`` with
    ``padding=W-1`` truncated to the first L steps, the same op as the slow path of the Mamba block.

    Shape:
        x: (B, D, L), weight: (D, W), bias: (D,) -> (B, D, L).
    """
    if seq_idx is not None or initial_states is not None or return_final_states:
        raise NotImplementedError("causal_conv1d_fn stand-in: seq_idx/initial_states/final states unsupported")
    if activation not in (None, "silu", "swish"):
        raise NotImplementedError("activation must be None, silu, or swish")
    width = weight.shape[-1]
    out = F.conv1d(x, weight.unsqueeze(1), bias, padding=width - 1, groups=x.shape[1])[..., : x.shape[-1]]
    return F.silu(out) if activation in ("silu", "swish") else out


def causal_conv1d_update(x, conv_state, weight, bias=None, activation=None, cache_seqlens=None,
                         conv_state_indices=None):
    """causal-conv1d ``causal_conv1d_update``: one decoding step or a few. Rolls ``conv_state`` (B, D, W) in place.

    Shape:
        x: (B, D) or (B, D, L) -> same shape.
    """
    if cache_seqlens is not None or conv_state_indices is not None:
        raise NotImplementedError("causal_conv1d_update stand-in: cache_seqlens/conv_state_indices unsupported")
    if activation not in (None, "silu", "swish"):
        raise NotImplementedError("activation must be None, silu, or swish")
    single = x.dim() == 2
    steps = x[..., None] if single else x
    outs = []
    for t in range(steps.shape[-1]):
        conv_state.copy_(torch.roll(conv_state, shifts=-1, dims=-1))
        conv_state[:, :, -1] = steps[..., t]
        y = torch.sum(conv_state * weight, dim=-1)
        if bias is not None:
            y = y + bias
        outs.append(F.silu(y) if activation in ("silu", "swish") else y)
    out = torch.stack(outs, dim=-1)
    return out[..., 0] if single else out


def _rms(x, weight, eps):
    return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps) * weight


def _norm_with_residual(x, weight, bias, residual, eps, prenorm, residual_in_fp32, is_rms_norm):
    if residual is not None:
        x = x + residual
    residual_out = x.float() if residual_in_fp32 and x.dtype in (torch.float16, torch.bfloat16) else x
    if is_rms_norm:
        y = _rms(x, weight, eps)
        y = y if bias is None else y + bias
    else:
        y = F.layer_norm(x, x.shape[-1:], weight, bias, eps)
    return (y, residual_out) if prenorm else y


def layer_norm_fn(x, weight, bias, residual=None, x1=None, weight1=None, bias1=None, eps=1e-6, dropout_p=0.0,
                  rowscale=None, prenorm=False, residual_in_fp32=False, is_rms_norm=False,
                  return_dropout_mask=False):
    """mamba-ssm ``ops.triton.layer_norm.layer_norm_fn``: optional residual add, then LayerNorm or RMSNorm."""
    if x1 is not None or weight1 is not None or rowscale is not None or dropout_p or return_dropout_mask:
        raise NotImplementedError("layer_norm_fn stand-in: x1/weight1/rowscale/dropout unsupported")
    return _norm_with_residual(x, weight, bias, residual, eps, prenorm, residual_in_fp32, is_rms_norm)


def rms_norm_fn(x, weight, bias, residual=None, x1=None, weight1=None, bias1=None, eps=1e-6, dropout_p=0.0,
                rowscale=None, prenorm=False, residual_in_fp32=False, return_dropout_mask=False):
    """mamba-ssm ``ops.triton.layer_norm.rms_norm_fn``."""
    return layer_norm_fn(x, weight, bias, residual, x1, weight1, bias1, eps, dropout_p, rowscale, prenorm,
                         residual_in_fp32, True, return_dropout_mask)


class RMSNorm(torch.nn.Module):
    """mamba-ssm ``ops.triton.layer_norm.RMSNorm`` (weight only, eps 1e-5). Upstream imports it but never uses it."""

    def __init__(self, hidden_size, eps=1e-5, dropout_p=0.0, device=None, dtype=None):
        super().__init__()
        self.eps = eps
        self.weight = torch.nn.Parameter(torch.ones(hidden_size, device=device, dtype=dtype))
        self.register_parameter("bias", None)

    def forward(self, x, residual=None, prenorm=False, residual_in_fp32=False):
        return rms_norm_fn(x, self.weight, self.bias, residual=residual, eps=self.eps, prenorm=prenorm,
                           residual_in_fp32=residual_in_fp32)


class RMSNormGated(torch.nn.Module):
    """mamba-ssm ``ops.triton.layernorm_gated.RMSNorm`` (Mamba-2 only, which upstream never builds)."""

    def __init__(self, hidden_size, eps=1e-5, group_size=None, norm_before_gate=True, device=None, dtype=None):
        super().__init__()
        self.eps, self.group_size, self.norm_before_gate = eps, group_size, norm_before_gate
        self.weight = torch.nn.Parameter(torch.ones(hidden_size, device=device, dtype=dtype))
        self.register_parameter("bias", None)

    def forward(self, x, z=None):
        if z is not None and not self.norm_before_gate:
            x = x * F.silu(z)
        g = self.group_size or x.shape[-1]
        xg = x.reshape(*x.shape[:-1], -1, g)
        y = (xg * torch.rsqrt(xg.pow(2).mean(-1, keepdim=True) + self.eps)).reshape(x.shape) * self.weight
        if z is not None and self.norm_before_gate:
            y = y * F.silu(z)
        return y


class LayerNormGated(RMSNormGated):
    """mamba-ssm ``ops.triton.layernorm_gated.LayerNorm`` (Mamba-2 only)."""

    def __init__(self, hidden_size, eps=1e-5, group_size=None, norm_before_gate=True, device=None, dtype=None):
        super().__init__(hidden_size, eps, group_size, norm_before_gate, device, dtype)
        self.bias = torch.nn.Parameter(torch.zeros(hidden_size, device=device, dtype=dtype))

    def forward(self, x, z=None):
        if z is not None and not self.norm_before_gate:
            x = x * F.silu(z)
        g = self.group_size or x.shape[-1]
        xg = x.reshape(*x.shape[:-1], -1, g)
        y = F.layer_norm(xg, (g,), eps=self.eps).reshape(x.shape) * self.weight + self.bias
        if z is not None and self.norm_before_gate:
            y = y * F.silu(z)
        return y


def selective_state_update(state, x, dt, A, B, C, D=None, z=None, dt_bias=None, dt_softplus=False,
                           state_batch_indices=None):
    """mamba-ssm ``selective_state_update``: one recurrent step, updating ``state`` (B, D, N) in place.

    Upstream imports it for ``Mamba.step``, which runs only with ``inference_params``. It never does that.
    """
    if state.dim() != 3 or state_batch_indices is not None:
        raise NotImplementedError("selective_state_update stand-in: only (B, D, N) states")
    if dt_bias is not None:
        dt = dt + dt_bias
    if dt_softplus:
        dt = F.softplus(dt)
    d_a = torch.exp(dt[..., None] * A)
    d_b = dt[..., None] * B[:, None, :]
    state.copy_(state * d_a + d_b * x[..., None])
    out = (state * C[:, None, :]).sum(-1)
    if D is not None:
        out = out + x * D
    return out * F.silu(z) if z is not None else out


def mamba_inner_fn(xz, conv1d_weight, conv1d_bias, x_proj_weight, delta_proj_weight, out_proj_weight,
                   out_proj_bias, A, B=None, C=None, D=None, delta_bias=None, B_proj_bias=None, C_proj_bias=None,
                   delta_softplus=True, checkpoint_lvl=1, b_rms_weight=None, c_rms_weight=None,
                   dt_rms_weight=None, b_c_dt_rms_eps=1e-6):
    """mamba-ssm ``mamba_inner_fn`` (the fused Mamba-1 path) composed from the stand-ins above.

    Split ``xz`` into x and z. x goes through the causal conv and SiLU, then
    ``x_dbl = x_proj(x) = [dt_low, B, C]``, ``delta = delta_proj_weight @ dt_low``, the selective scan
    (with ``delta_bias`` and softplus) gated by ``silu(z)``, and finally ``out_proj``. Upstream's block
    takes this path when ``causal_conv1d_fn`` is importable. That is the README install, and
    :func:`run_upstream` defaults to it.

    Shape:
        xz: (B, 2*D_inner, L) -> (B, L, D_model).
    """
    length = xz.shape[-1]
    delta_rank = delta_proj_weight.shape[1]
    d_state = A.shape[-1]
    x, z = xz.chunk(2, dim=1)
    x = causal_conv1d_fn(x, conv1d_weight.reshape(conv1d_weight.shape[0], -1), conv1d_bias, activation="silu")
    x_dbl = F.linear(x.transpose(1, 2).reshape(-1, x.shape[1]), x_proj_weight)  # ((b l), r + 2n)
    delta = delta_proj_weight @ x_dbl[:, :delta_rank].t()  # (d, (b l))
    delta = delta.reshape(delta.shape[0], -1, length).transpose(0, 1)  # (b, d, l)

    def _rms_opt(v, w):
        return v if w is None else _rms(v, w, b_c_dt_rms_eps)

    if dt_rms_weight is not None:
        delta = _rms_opt(delta.transpose(1, 2), dt_rms_weight).transpose(1, 2)
    if B is None:
        B = x_dbl[:, delta_rank:delta_rank + d_state]
        if B_proj_bias is not None:
            B = B + B_proj_bias
        B = _rms_opt(B, b_rms_weight).reshape(-1, length, d_state).transpose(1, 2).contiguous()
    if C is None:
        C = x_dbl[:, -d_state:]
        if C_proj_bias is not None:
            C = C + C_proj_bias
        C = _rms_opt(C, c_rms_weight).reshape(-1, length, d_state).transpose(1, 2).contiguous()
    y = selective_scan_fn(x, delta, A, B, C, D, z=z, delta_bias=delta_bias, delta_softplus=delta_softplus)
    return F.linear(y.transpose(1, 2), out_proj_weight, out_proj_bias)


mamba_inner_ref = mamba_inner_fn


def _mamba2_only(*args, **kwargs):
    raise NotImplementedError("mamba_ssm.ops.triton.ssd_combined stand-in: Mamba-2 is not used by MT-PCR")


# ----------------------------------------------------------------------------------------------------------
# Stand-in module tree, upstream import, config
# ----------------------------------------------------------------------------------------------------------


def _module(name: str, package: bool = False, **attrs) -> types.ModuleType:
    mod = types.ModuleType(name)
    mod.__file__ = f"<pcreg upstream_runner stand-in {name}>"
    mod.__pcreg_standin__ = True
    if package:
        mod.__path__ = []
    for key, value in attrs.items():
        setattr(mod, key, value)
    return mod


def standin_modules() -> dict[str, types.ModuleType]:
    """The stand-in module tree, keyed by the names upstream imports. A fresh set on every call."""
    mods: dict[str, types.ModuleType] = {}
    ops = _module("pytorch3d.ops", knn_points=knn_points, knn_gather=knn_gather, ball_query=ball_query,
                  packed_to_padded=packed_to_padded, padded_to_packed=padded_to_packed)
    mods["pytorch3d"] = _module("pytorch3d", package=True, ops=ops)
    mods["pytorch3d.ops"] = ops

    me_utils = _module("MinkowskiEngine.utils", batched_coordinates=batched_coordinates,
                       sparse_quantize=sparse_quantize)
    mods["MinkowskiEngine"] = _module("MinkowskiEngine", package=True, utils=me_utils, SparseTensor=SparseTensor,
                                      SparseTensorQuantizationMode=SparseTensorQuantizationMode)
    mods["MinkowskiEngine.utils"] = me_utils

    ssi = _module("mamba_ssm.ops.selective_scan_interface", selective_scan_fn=selective_scan_fn,
                  selective_scan_ref=selective_scan_ref, mamba_inner_fn=mamba_inner_fn,
                  mamba_inner_ref=mamba_inner_ref)
    ssu = _module("mamba_ssm.ops.triton.selective_state_update", selective_state_update=selective_state_update)
    lnm = _module("mamba_ssm.ops.triton.layer_norm", RMSNorm=RMSNorm, layer_norm_fn=layer_norm_fn,
                  rms_norm_fn=rms_norm_fn)
    lng = _module("mamba_ssm.ops.triton.layernorm_gated", RMSNorm=RMSNormGated, LayerNorm=LayerNormGated)
    ssd = _module("mamba_ssm.ops.triton.ssd_combined", mamba_chunk_scan_combined=_mamba2_only,
                  mamba_split_conv1d_scan_combined=_mamba2_only)
    triton_pkg = _module("mamba_ssm.ops.triton", package=True, selective_state_update=ssu, layer_norm=lnm,
                         layernorm_gated=lng, ssd_combined=ssd)
    ops_pkg = _module("mamba_ssm.ops", package=True, selective_scan_interface=ssi, triton=triton_pkg)
    mods["mamba_ssm"] = _module("mamba_ssm", package=True, ops=ops_pkg)
    mods.update({"mamba_ssm.ops": ops_pkg, "mamba_ssm.ops.selective_scan_interface": ssi,
                 "mamba_ssm.ops.triton": triton_pkg, "mamba_ssm.ops.triton.selective_state_update": ssu,
                 "mamba_ssm.ops.triton.layer_norm": lnm, "mamba_ssm.ops.triton.layernorm_gated": lng,
                 "mamba_ssm.ops.triton.ssd_combined": ssd})
    mods["causal_conv1d"] = _module("causal_conv1d", causal_conv1d_fn=causal_conv1d_fn,
                                    causal_conv1d_update=causal_conv1d_update)
    if importlib.util.find_spec("IPython") is None:  # rpe_mamba.py: `from IPython import embed` (unused)
        mods["IPython"] = _module("IPython", embed=lambda *a, **k: None)
    if importlib.util.find_spec("matplotlib") is None:  # kernel_points.py imports pyplot (unused for loading)
        plt = _module("matplotlib.pyplot")
        mods["matplotlib"] = _module("matplotlib", package=True, pyplot=plt)
        mods["matplotlib.pyplot"] = plt
    return mods


@dataclasses.dataclass
class _Upstream:
    kind: str
    root: Path
    model_class: type
    modules: dict[str, types.ModuleType]

    @property
    def model_module(self) -> types.ModuleType:
        return self.modules[KINDS[self.kind][0]]


_LOADED: dict[tuple[str, str], _Upstream] = {}


def _owned(name: str, roots) -> bool:
    return any(name == r or name.startswith(r + ".") for r in roots)


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"kind: expected one of {sorted(KINDS)}, got {kind!r}")


def _check_root(upstream_dir, kind: str) -> Path:
    root = Path(upstream_dir).expanduser().resolve()
    model_file = root / (KINDS[kind][0].replace(".", "/") + ".py")
    if not model_file.is_file():
        other = [k for k in KINDS if (root / (KINDS[k][0].replace(".", "/") + ".py")).is_file()]
        hint = f"; that folder holds kind={other[0]!r}" if other else (
            "; clone github.com/an1iu/MT-PCR (kind='mtpcr') or github.com/RenlangHuang/CAST (kind='cast')")
        raise FileNotFoundError(f"upstream_dir: {model_file} not found{hint}")
    return root


def _top_package(root: Path) -> types.ModuleType:
    """Upstream's top-level ``models`` package, bound to ``root/models`` whatever else ``sys.path`` holds.

    Upstream's ``models`` has no ``__init__.py``, so it is a namespace package. A regular package named
    ``models`` anywhere on ``sys.path`` would win over it, for instance pcreg's ``tests/models`` under
    pytest. So it is created here from its folder.
    """
    folder = root / _UPSTREAM_PREFIX
    init = folder / "__init__.py"
    if init.is_file():
        spec = importlib.util.spec_from_file_location(_UPSTREAM_PREFIX, init, submodule_search_locations=[str(folder)])
        module = importlib.util.module_from_spec(spec)
        sys.modules[_UPSTREAM_PREFIX] = module
        spec.loader.exec_module(module)
        return module
    spec = importlib.machinery.ModuleSpec(_UPSTREAM_PREFIX, None, is_package=True)
    spec.submodule_search_locations = [str(folder)]
    return importlib.util.module_from_spec(spec)


def load_upstream(upstream_dir, kind: str) -> type:
    """Import the authors' network class from ``upstream_dir``: MT-PCR's ``MTPCR`` or CAST's ``CAST``.

    The stand-ins (:func:`standin_modules`) are put into ``sys.modules``, any ``models`` package already
    imported is set aside, the folder goes first on ``sys.path``, and ``models.models.<kind>`` is
    imported. Bytecode is not written into the folder. Afterwards ``sys.path`` and ``sys.modules`` are
    put back as they were. The upstream modules keep their own references, so both repositories (each has
    a top-level ``models`` package) can be loaded in one process. Results are cached per (folder, kind).
    """
    _check_kind(kind)
    root = _check_root(upstream_dir, kind)
    key = (str(root), kind)
    if key in _LOADED:
        return _LOADED[key].model_class
    standins = standin_modules()
    roots = (_UPSTREAM_PREFIX,) + tuple(standins)
    saved = {n: m for n, m in sys.modules.items() if _owned(n, roots)}
    for n in saved:
        del sys.modules[n]
    sys.modules.update(standins)
    sys.path.insert(0, str(root))
    old_dont_write = sys.dont_write_bytecode
    sys.dont_write_bytecode = True
    importlib.invalidate_caches()
    loaded: dict[str, types.ModuleType] = {}
    try:
        sys.modules[_UPSTREAM_PREFIX] = _top_package(root)
        module_name, class_name = KINDS[kind]
        module = importlib.import_module(module_name)
        if kind == "mtpcr":
            importlib.import_module("models.mamba.vanilla_mamba")
        loaded = {n: m for n, m in sys.modules.items() if _owned(n, (_UPSTREAM_PREFIX,))}
        for name, mod in loaded.items():
            file = getattr(mod, "__file__", None)
            if file and not Path(file).resolve().is_relative_to(root):
                raise ImportError(f"upstream module {name} came from {file}, outside {root}")
        model_class = getattr(module, class_name)
    finally:
        for n in [n for n in sys.modules if _owned(n, roots)]:
            del sys.modules[n]
        sys.modules.update(saved)
        sys.dont_write_bytecode = old_dont_write
        if str(root) in sys.path:
            sys.path.remove(str(root))
    _LOADED[key] = _Upstream(kind, root, model_class, loaded)
    return model_class


class _AttrDict(dict):
    """Recursive attribute dict, used when munch is not installed."""

    def __getattr__(self, name):
        try:
            return self[name]
        except KeyError as exc:
            raise AttributeError(name) from exc

    def __setattr__(self, name, value):
        self[name] = value


def _munchify(tree):
    try:
        from munch import munchify
    except ImportError:
        def munchify(x):
            if isinstance(x, dict):
                return _AttrDict({k: munchify(v) for k, v in x.items()})
            if isinstance(x, list):
                return [munchify(v) for v in x]
            return x
    return munchify(tree)


def load_upstream_config(upstream_dir, preset: str):
    """Upstream's ``config/<preset>.json``, munchified as its scripts do (``json.load`` + ``munchify``)."""
    if preset not in PRESETS:
        raise ValueError(f"preset: expected one of {list(PRESETS)}, got {preset!r}")
    path = Path(upstream_dir).expanduser().resolve() / "config" / f"{preset}.json"
    if not path.is_file():
        raise FileNotFoundError(f"upstream_dir: {path} not found; is this an MT-PCR or CAST checkout?")
    with open(path) as fh:
        return _munchify(json.load(fh))


def _entry_for(model) -> _Upstream:
    for entry in _LOADED.values():
        if isinstance(model, entry.model_class):
            return entry
    raise TypeError(f"model: expected a network built by build_upstream_model, got {type(model).__name__}")


def build_upstream_model(upstream_dir, kind: str, preset: str, *, width: str = "reduced", seed: int = 0,
                         dtype: torch.dtype = torch.float64, ransac: bool = False,
                         overrides: dict | None = None, group_norm: int | None = None):
    """Build the authors' network from their own ``config/<preset>.json``, cast to ``dtype``, in eval mode.

    ``width="reduced"`` applies :data:`REDUCED_OVERRIDES`, and ``"full"`` keeps the config as is. ``ransac``
    sets ``cfg.model.ransac``. It defaults to False because the 3DMatch config has ``"ransac": true``
    (Open3D RANSAC on the coarse node pairs, random). ``overrides`` are applied last to ``cfg.model``.
    ``random``, ``numpy`` and ``torch`` are seeded with ``seed`` (the kernel points use ``np.random``).
    ``group_norm`` (a harness-only patch, None by default): every upstream GroupNorm built with its hard-coded
    32 groups (``models/kpconv/modules.py``: the ``group_norm=32`` defaults of ``UnaryBlock``, ``ConvBlock``,
    ``ResidualBlock`` and ``NearestUpsampleBlock``, used by the backbone, the coarse fusion blocks, the overlap
    head, the keypoint and filter blocks) gets ``group_norm`` groups instead, only while the network is
    constructed. Together with ``overrides={"init_dim": ..., "input_dim_f": ..., "input_dim_c": ...}`` it makes
    a genuinely small upstream network (the authors' code cannot express one by its config alone).
    The network is built in float32, as upstream builds it, then cast. So the float32-rounded constants
    stay float32-rounded: ``kernel_points``, ``A_log = log(1..16)``, ``div_term`` and
    ``sigma_spat = float32(sigma_d)``. All of these are in the state dict.

    Returns:
        (model, cfg). ``cfg`` is the whole munchified config, with the network section in ``cfg.model`` and
        ``cfg.pcreg_runner`` recording width, overrides, seed and dtype.
    """
    if width not in ("reduced", "full"):
        raise ValueError(f"width: expected 'reduced' or 'full', got {width!r}")
    if dtype not in (torch.float32, torch.float64):
        raise ValueError(f"dtype: expected torch.float32 or torch.float64, got {dtype}")
    model_class = load_upstream(upstream_dir, kind)
    cfg = load_upstream_config(upstream_dir, preset)
    applied = dict(REDUCED_OVERRIDES) if width == "reduced" else {}
    applied["ransac"] = bool(ransac)
    if ransac and "ransac_filter" not in cfg.model:
        raise ValueError(f"ransac=True needs cfg.model.ransac_filter, which config/{preset}.json lacks; "
                         "pass overrides={'ransac_filter': 0.1}")
    applied.update(overrides or {})
    for name, value in applied.items():
        cfg.model[name] = value
    cfg.pcreg_runner = _munchify({"kind": kind, "preset": preset, "width": width, "overrides": applied,
                                  "seed": seed, "dtype": str(dtype).replace("torch.", "")})
    if group_norm is not None:
        if isinstance(group_norm, bool) or not isinstance(group_norm, int) or group_norm < 1:
            raise ValueError(f"group_norm: expected None or a positive int, got {group_norm!r}")
        cfg.pcreg_runner.group_norm = group_norm
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float32)
    try:
        with _group_norm_patch(upstream_dir, kind, group_norm):
            model = model_class(cfg.model)
    finally:
        torch.set_default_dtype(previous)
    return model.to(dtype).eval(), cfg


@contextlib.contextmanager
def _group_norm_patch(upstream_dir, kind: str, groups: int | None) -> Iterator[None]:
    """While active, upstream's ``GroupNorm(32, C)`` wrapper builds ``nn.GroupNorm(groups, C)`` (harness only)."""
    if groups is None:
        yield
        return
    entry = _LOADED[(str(_check_root(upstream_dir, kind)), kind)]
    wrapper = entry.modules["models.kpconv.modules"].GroupNorm
    original = wrapper.__init__

    def patched(self, num_groups, num_channels):
        original(self, groups if num_groups == 32 else num_groups, num_channels)

    wrapper.__init__ = patched
    try:
        yield
    finally:
        wrapper.__init__ = original


def load_upstream_file(upstream_dir, kind: str, relative_path: str, module_name: str | None = None):
    """Import one more upstream file (e.g. ``data/indoor_data.py``, a data loader) with the stand-ins.

    The file is executed as a private module (``_upstream_<kind>_<stem>``, not registered in ``sys.modules``
    afterwards) while the stand-ins and upstream's own ``models`` package (the one :func:`load_upstream`
    imported) are in ``sys.modules``; everything is put back afterwards. Bytecode is not written.
    """
    load_upstream(upstream_dir, kind)
    root = _check_root(upstream_dir, kind)
    entry = _LOADED[(str(root), kind)]
    path = (root / relative_path).resolve()
    if not path.is_file() or not path.is_relative_to(root):
        raise FileNotFoundError(f"relative_path: {path} is not a file inside {root}")
    name = module_name or f"_upstream_{kind}_{path.stem}"
    standins = standin_modules()
    roots = (_UPSTREAM_PREFIX,) + tuple(standins)
    saved = {n: m for n, m in sys.modules.items() if _owned(n, roots)}
    for n in saved:
        del sys.modules[n]
    sys.modules.update(standins)
    sys.modules.update(entry.modules)
    old_dont_write = sys.dont_write_bytecode
    sys.dont_write_bytecode = True
    try:
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        for n in [n for n in sys.modules if _owned(n, roots)]:
            del sys.modules[n]
        sys.modules.update(saved)
        sys.dont_write_bytecode = old_dont_write
    return module


def save_upstream_checkpoint(model, path, *, epoch: int = 0, iteration: int = 0, cfg=None,
                             dtype: torch.dtype | None = None) -> Path:
    """Write a checkpoint in upstream's format (``engine/trainer.py`` ``save_snapshot``).

    The dict has ``epoch``, ``iteration``, ``model`` (the state dict), ``optimizer`` (a fresh AdamW, as in
    ``trainval.py``) and ``scheduler`` (StepLR). Every value is a plain tensor, number, string, list, tuple or
    dict, so the file loads with ``torch.load(path, weights_only=True)``. Upstream loads it with
    ``load_state_dict(..., strict=False)``. ``cfg`` (from :func:`build_upstream_model`) supplies
    ``optim.lr``, ``weight_decay``, ``step_size`` and ``gamma``. Without it the 3DMatch values are used.
    ``dtype`` casts the floating-point weights (the authors' checkpoints are float32). By default they keep
    the model's dtype.
    """
    optim_cfg = cfg.optim if cfg is not None else {"lr": 1e-4, "weight_decay": 1e-4, "step_size": 5, "gamma": 0.9}
    get = (lambda k: optim_cfg[k])
    optimizer = torch.optim.AdamW(model.parameters(), lr=get("lr"), weight_decay=get("weight_decay"))
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=get("step_size"), gamma=get("gamma"))

    def plain(x):
        if isinstance(x, torch.Tensor):
            return x.detach().cpu().clone().contiguous()
        if isinstance(x, dict):
            return {k: plain(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return type(x)(plain(v) for v in x)
        if x is None or isinstance(x, (bool, int, float, str)):
            return x
        raise TypeError(f"checkpoint: {type(x).__name__} is not weights_only-safe")

    weights = plain(dict(model.state_dict()))
    if dtype is not None:
        weights = {k: v.to(dtype) if v.is_floating_point() else v for k, v in weights.items()}
    state = {"epoch": int(epoch), "iteration": int(iteration), "model": weights,
             "optimizer": plain(optimizer.state_dict()), "scheduler": plain(scheduler.state_dict())}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, path)
    return path


def state_dict_layout(model) -> list[tuple[str, tuple[int, ...], int]]:
    """The state dict as (key, shape, numel) rows, in order."""
    return [(k, tuple(v.shape), int(v.numel())) for k, v in model.state_dict().items()]


def write_state_dict_notes(out_dir, upstream_dirs: dict[str, str], widths=("full", "reduced")) -> list[Path]:
    """Write ``upstream_state_dict_<kind>_<preset>_<width>.txt`` for every kind in ``upstream_dirs`` and preset."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for kind, folder in upstream_dirs.items():
        for preset in PRESETS:
            for width in widths:
                model, cfg = build_upstream_model(folder, kind, preset, width=width, dtype=torch.float32)
                rows = state_dict_layout(model)
                params = dict(model.named_parameters())
                n_param = sum(p.numel() for p in params.values())
                n_train = sum(p.numel() for p in params.values() if p.requires_grad)
                buffers = [(k, n) for k, _, n in rows if k not in params]
                path = out_dir / f"upstream_state_dict_{kind}_{preset}_{width}.txt"
                lines = [f"# {kind} {preset} width={width}: {len(rows)} tensors, "
                         f"{sum(r[2] for r in rows):,} values",
                         f"# = {len(params)} parameters ({n_param:,} values, {n_train:,} trainable) + "
                         f"{len(buffers)} buffers ({sum(n for _, n in buffers):,} values: "
                         f"{', '.join(k for k, _ in buffers)})",
                         f"# upstream: {Path(folder).resolve()}  overrides: {dict(cfg.pcreg_runner.overrides)}",
                         "# key\tshape\tnumel"]
                lines += [f"{k}\t{list(s)}\t{n}" for k, s, n in rows]
                path.write_text("\n".join(lines) + "\n")
                written.append(path)
    return written


# ----------------------------------------------------------------------------------------------------------
# Runtime patches and running
# ----------------------------------------------------------------------------------------------------------

_MISSING = object()


def _tensor_cuda_noop(self, *args, **kwargs):
    return self


def _module_cuda_noop(self, *args, **kwargs):
    return self


@contextlib.contextmanager
def _set_attr(obj, name, value) -> Iterator[None]:
    """Set ``obj.name`` (class, instance or module attribute); on exit restore it, or delete it if it was
    only inherited (a class method, a base-class attribute)."""
    old = vars(obj).get(name, _MISSING)
    setattr(obj, name, value)
    try:
        yield
    finally:
        if old is _MISSING:
            delattr(obj, name)
        else:
            setattr(obj, name, old)


@contextlib.contextmanager
def upstream_runtime(dtype: torch.dtype = torch.float64, *, keep_float64: bool = True) -> Iterator[None]:
    """Patches in force while upstream runs, all undone on exit.

    ``Tensor.cuda`` and ``Module.cuda`` become no-ops, and the default dtype becomes ``dtype``. With
    ``keep_float64``, ``Tensor.float()`` leaves float64 tensors as they are (see the module docstring).
    """
    original_float = torch.Tensor.float

    def _float_keep64(self, *args, **kwargs):
        if self.dtype == torch.float64 and not args and not kwargs:
            return self
        return original_float(self, *args, **kwargs)

    previous = torch.get_default_dtype()
    with contextlib.ExitStack() as stack:
        stack.enter_context(_set_attr(torch.Tensor, "cuda", _tensor_cuda_noop))
        stack.enter_context(_set_attr(torch.nn.Module, "cuda", _module_cuda_noop))
        if keep_float64:
            stack.enter_context(_set_attr(torch.Tensor, "float", _float_keep64))
        torch.set_default_dtype(dtype)
        stack.callback(torch.set_default_dtype, previous)
        yield


def _clone(x):
    if isinstance(x, torch.Tensor):
        return x.detach().clone()
    if isinstance(x, dict):
        return {k: _clone(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_clone(v) for v in x]
    if isinstance(x, tuple):
        return tuple(_clone(v) for v in x)
    return x


class UpstreamRun(NamedTuple):
    """What :func:`run_upstream` returns.

    Attributes:
        output: upstream's output dict (detached).
        pyramid: ``{"ref": ..., "src": ...}``, each with ``points``, ``lengths``, ``neighbors``,
            ``subsampling`` and ``upsampling`` (upstream's lists, ``upsampling[0]`` is None), plus
            ``voxel_sizes``, ``radii`` and ``neighbor_limits``.
        stages: intermediates by stage (see :func:`run_upstream`), with ``module_calls`` holding the raw
            hook records ``{module_name: [{"args", "kwargs", "output"}, ...]}``.
    """

    output: dict
    pyramid: dict
    stages: dict


def _as_points(x, dtype, name) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x).to(dtype)
    if t.dim() != 2 or t.shape[1] != 3:
        hint = " (looks transposed)" if t.dim() == 2 and t.shape[0] == 3 else ""
        raise ValueError(f"{name}: expected shape (N, 3), got {tuple(t.shape)}{hint}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name}: {int((~torch.isfinite(t)).any(1).sum())} points are not finite")
    return t.contiguous()


def _pyramid_meta(model) -> dict:
    layers = model.kpconv_layers
    voxel, radius = model.voxel_size, model.init_radius
    return {
        "voxel_sizes": [None] + [voxel * 2.0 ** i for i in range(1, layers)],
        "radii": [radius * 2.0 ** i for i in range(layers)],
        "subsampling_radii": [radius * 2.0 ** i for i in range(layers - 1)],
        "neighbor_limits": list(model.neighbor_limits),
    }


def _pack_pyramid(result, meta) -> dict:
    points, neighbors, subsampling, upsampling = result
    return {"points": points, "lengths": [int(p.shape[0]) for p in points], "neighbors": neighbors,
            "subsampling": subsampling, "upsampling": upsampling, **meta}


def _feed_pyramid(pyr: dict, dtype) -> tuple:
    def idx(lst):
        return [None if v is None else torch.as_tensor(v).long() for v in lst]

    return ([torch.as_tensor(p).to(dtype) for p in pyr["points"]], idx(pyr["neighbors"]), idx(pyr["subsampling"]),
            idx(pyr["upsampling"]))


def run_upstream(model, ref_points, src_points, gt_transform=None, *, pyramid=None, mamba_path: str = "fast",
                 keep_float64: bool = True, ransac_seed: int = 0, record_all: bool = False) -> UpstreamRun:
    """Run upstream's forward on the CPU (eval mode, no grad) and capture every stage.

    Args:
        model: from :func:`build_upstream_model`.
        ref_points, src_points: (N, 3) and (M, 3), numpy or torch. They are cast to the model's dtype.
            Upstream's ``gt_transform`` maps src to ref (``ref ~ src @ R.T + t``).
        gt_transform: (4, 4), identity when None. The forward needs it even at inference, because it
            computes the ground-truth patch overlaps (``gt_patch_corr_*``). Nothing else depends on it in
            eval mode.
        pyramid: ``UpstreamRun.pyramid`` of an earlier run (or pcreg's, in the same layout). It replaces
            upstream's ``preprocess`` for both clouds.
        mamba_path: ``"fast"`` makes the Mamba block call ``mamba_inner_fn``, as it does when
            causal-conv1d is installed (the README install). ``"slow"`` makes it call ``nn.Conv1d``, SiLU
            and ``selective_scan_fn``. Ignored for CAST.
        keep_float64: see :func:`upstream_runtime`.
        ransac_seed: seeds Open3D when the model was built with ``ransac=True``. Open3D's RANSAC is also
            multithreaded, so it is not reproducible anyway.
        record_all: hook every named submodule into ``stages["module_calls"]``, not only the stage modules.

    Returns:
        :class:`UpstreamRun`. ``stages`` has these keys: ``backbone`` (``ref``/``src``: ``feats`` per level,
        ``keypoints``, ``sigma``, ``desc``), ``coarse`` (``in_proj``, ``embedding``, ``linear_cross``,
        ``blocks`` (one dict per block: ``serialization``, ``mamba_mixer``, ``self_serialized`` (MT-PCR
        only), ``self``, ``cross``, ``up``, ``down``, ``matching_scores``, ``compatibility``, ``seeds``,
        ``spots``, ``consistency``, ``spot_guided``), ``output``), ``overlap``, ``coarse_feats``,
        ``coarse_matching``, ``keypoint_matching``, ``corres_embedding``, ``consistency_filter``, ``svd``
        (both weighted SVD calls), ``ransac`` (when on), ``fine``, ``transform``, ``refined_transform``,
        ``module_calls``, ``info``.
    """
    if mamba_path not in ("fast", "slow"):
        raise ValueError(f"mamba_path: expected 'fast' or 'slow', got {mamba_path!r}")
    entry = _entry_for(model)
    dtype = next(model.parameters()).dtype
    ref = _as_points(ref_points, dtype, "ref_points")
    src = _as_points(src_points, dtype, "src_points")
    if gt_transform is None:
        gt = torch.eye(4, dtype=dtype)
    elif isinstance(gt_transform, torch.Tensor):
        gt = gt_transform.to(dtype)
    else:
        gt = torch.as_tensor(np.asarray(gt_transform)).to(dtype)
    if gt.shape != (4, 4):
        raise ValueError(f"gt_transform: expected shape (4, 4), got {tuple(gt.shape)}")
    model.eval()
    coarse_name = "mamba" if entry.kind == "mtpcr" else "transformer"
    coarse = getattr(model, coarse_name)
    blocks = coarse.blocks

    stage_modules = ["backbone", coarse_name, f"{coarse_name}.in_proj1", f"{coarse_name}.in_proj2",
                     f"{coarse_name}.linear_cross_attention", "out_proj", "keypoint_matching", "corres_embedding",
                     "consistency_filter", "descriptor", "fine_matching"]
    if getattr(coarse, "geometric_structure_embedding", False):
        stage_modules.append(f"{coarse_name}.embed")
    if model.use_overlap_head:
        stage_modules.append("overlap_head")
    for i in range(blocks):
        for part in ("self_attentions", "cross_attentions", "upsampling", "downsampling",
                     "consistency_aware_attentions", "spot_guided_attentions"):
            stage_modules.append(f"{coarse_name}.{part}.{i}")
        if entry.kind == "mtpcr":
            stage_modules.append(f"{coarse_name}.self_attentions.{i}.mamba.mamba")
    named = dict(model.named_modules())
    hook_names = list(named) if record_all else stage_modules
    calls: dict[str, list] = {name: [] for name in hook_names}

    def make_hook(name):
        def hook(module, args, kwargs, output):
            calls[name].append({"args": _clone(args), "kwargs": _clone(kwargs), "output": _clone(output)})
        return hook

    wrapped: dict[str, list] = {"preprocess": [], "serialization": [], "seeding": [], "weighted_svd": [],
                                "ransac": []}
    for i in range(blocks):
        wrapped[f"select_spots.{i}"] = []
    feed = [_feed_pyramid(pyramid["ref"], dtype), _feed_pyramid(pyramid["src"], dtype)] if pyramid else None

    def record_fn(key, fn):
        def wrapper(*args, **kwargs):
            out = fn(*args, **kwargs)
            wrapped[key].append({"args": _clone(args), "kwargs": _clone(kwargs), "output": _clone(out)})
            return out
        return wrapper

    original_preprocess = model.preprocess

    def preprocess(points):
        out = feed[len(wrapped["preprocess"])] if feed else original_preprocess(points)
        wrapped["preprocess"].append({"args": (points.detach().clone(),), "kwargs": {}, "output": _clone(out)})
        return out

    mod = entry.model_module
    original_ransac = getattr(mod, "registration_ransac_based_on_correspondence", None)

    def ransac_fn(*args, **kwargs):
        import open3d as o3d

        o3d.utility.random.seed(int(ransac_seed))
        out = original_ransac(*args, **kwargs).to(dtype)
        wrapped["ransac"].append({"args": _clone(args), "kwargs": _clone(kwargs), "output": out.clone()})
        return out

    handles = []
    t0 = time.perf_counter()
    try:
        with contextlib.ExitStack() as stack:
            for name in hook_names:
                handles.append(named[name].register_forward_hook(make_hook(name), with_kwargs=True))
            stack.enter_context(_set_attr(model, "preprocess", preprocess))
            stack.enter_context(_set_attr(mod, "weighted_svd", record_fn("weighted_svd", mod.weighted_svd)))
            if original_ransac is not None:
                stack.enter_context(_set_attr(mod, "registration_ransac_based_on_correspondence", ransac_fn))
            stack.enter_context(_set_attr(coarse, "seeding", record_fn("seeding", coarse.seeding)))
            for i in range(blocks):
                layer = coarse.spot_guided_attentions[i]
                stack.enter_context(_set_attr(layer, "select_spots",
                                              record_fn(f"select_spots.{i}", layer.select_spots)))
            if entry.kind == "mtpcr":
                stack.enter_context(_set_attr(coarse, "serialization_func",
                                              record_fn("serialization", coarse.serialization_func)))
                vm = entry.modules["models.mamba.vanilla_mamba"]
                fast = vm.causal_conv1d_fn if mamba_path == "fast" else None
                stack.enter_context(_set_attr(vm, "causal_conv1d_fn", fast))
            stack.enter_context(upstream_runtime(dtype, keep_float64=keep_float64))
            stack.enter_context(torch.no_grad())
            output = model(ref[None], src[None], gt[None])
    finally:
        for h in handles:
            h.remove()
    elapsed = time.perf_counter() - t0
    meta = _pyramid_meta(model)
    pyramids = {side: _pack_pyramid(wrapped["preprocess"][j]["output"], meta) for j, side in enumerate(("ref",
                                                                                                       "src"))}
    stages = _assemble_stages(entry.kind, coarse_name, blocks, calls, wrapped, model)
    stages["coarse_matching"] = {"scores": output["coarse_matching_scores"].detach().clone(),
                                 "ref_indices": output["ref_patch_corr_indices"].clone(),
                                 "src_indices": output["src_patch_corr_indices"].clone()}
    stages["module_calls"] = calls
    stages["info"] = {"kind": entry.kind, "dtype": str(dtype), "mamba_path": mamba_path if entry.kind == "mtpcr"
                      else None, "keep_float64": keep_float64, "ransac": bool(model.ransac),
                      "pyramid_fed": pyramid is not None, "seconds": elapsed}
    return UpstreamRun(output=_clone(output), pyramid=pyramids, stages=stages)


def _two(records, pick=lambda out: out):
    if len(records) != 2:
        raise RuntimeError(f"expected two calls (ref, src), got {len(records)}")
    return {"ref": pick(records[0]["output"]), "src": pick(records[1]["output"])}


def _assemble_stages(kind, coarse_name, blocks, calls, wrapped, model) -> dict:
    c = coarse_name
    stages: dict[str, Any] = {}
    stages["backbone"] = _two(calls["backbone"])
    st_coarse: dict[str, Any] = {
        "in_proj": {"ref_nodes": calls[f"{c}.in_proj1"][0]["output"], "src_nodes": calls[f"{c}.in_proj1"][1]["output"],
                    "ref_semidense": calls[f"{c}.in_proj2"][0]["output"],
                    "src_semidense": calls[f"{c}.in_proj2"][1]["output"]},
        "linear_cross": _two(calls[f"{c}.linear_cross_attention"]),
    }
    if f"{c}.embed" in calls:
        st_coarse["embedding"] = _two(calls[f"{c}.embed"])
    block_list = []
    # the coarse module's own output: (ref_feats, src_feats, correlation, ref_compat, src_compat)
    new_ref, new_src, correlation, ref_compat, src_compat = calls[c][0]["output"]
    for i in range(blocks):
        blk: dict[str, Any] = {}
        selfs = calls[f"{c}.self_attentions.{i}"]
        if kind == "mtpcr":
            ser = wrapped["serialization"][2 * i: 2 * i + 2]
            blk["serialization"] = {}
            for side, rec in zip(("ref", "src"), ser):
                out = rec["output"]  # (pos, feat, [x_res,] inverse, bs, n)
                inverse = out[-3]
                blk["serialization"][side] = {"points": out[0], "feats": out[1], "inverse": inverse,
                                              "order": torch.argsort(inverse.reshape(-1))}
            blk["mamba_mixer"] = _two(calls[f"{c}.self_attentions.{i}.mamba.mamba"])
            blk["self_serialized"] = _two(selfs, lambda o: o[0])
            blk["self"] = {}
            for side in ("ref", "src"):
                out = blk["self_serialized"][side]
                inv = blk["serialization"][side]["inverse"]
                blk["self"][side] = out.flatten(0, 1)[inv].reshape(out.shape[0], out.shape[1], -1)
        else:
            blk["self"] = _two(selfs, lambda o: o[0])
        blk["cross"] = _two(calls[f"{c}.cross_attentions.{i}"], lambda o: o[0])
        blk["up"] = _two(calls[f"{c}.upsampling.{i}"])
        blk["down"] = _two(calls[f"{c}.downsampling.{i}"])
        blk["matching_scores"] = correlation[i]
        blk["compatibility"] = {"ref": ref_compat[..., i], "src": src_compat[..., i]}
        seeds = wrapped["seeding"][2 * i: 2 * i + 2]
        blk["seeds"] = {"ref": seeds[0]["output"], "src": seeds[1]["output"]}
        spots = wrapped[f"select_spots.{i}"]
        blk["spots"] = {side: {"mask": rec["output"][0], "indices": rec["output"][1]}
                        for side, rec in zip(("ref", "src"), spots)}
        blk["consistency"] = _two(calls[f"{c}.consistency_aware_attentions.{i}"])
        blk["spot_guided"] = _two(calls[f"{c}.spot_guided_attentions.{i}"])
        block_list.append(blk)
    st_coarse["blocks"] = block_list
    st_coarse["output"] = {"ref": new_ref, "src": new_src}
    stages["coarse"] = st_coarse
    if "overlap_head" in calls:
        stages["overlap"] = _two(calls["overlap_head"])
    stages["coarse_feats"] = _two(calls["out_proj"])
    km = calls["keypoint_matching"][0]
    stages["keypoint_matching"] = {
        "inputs": dict(zip(("ref_desc", "src_knn_kpts", "src_knn_desc", "ref_sigma", "src_knn_sigma"), km["args"])),
        "src_corres_xyz": km["output"][0], "corr_feat": km["output"][1], "match_logits": km["output"][2]}
    stages["corres_embedding"] = calls["corres_embedding"][0]["output"]
    cf = calls["consistency_filter"][0]
    stages["consistency_filter"] = {"ref_corres_xyz": cf["args"][0], "src_corres_xyz": cf["args"][1],
                                    "corr_feat_in": cf["args"][2], "corr_feat": cf["output"][0],
                                    "corr_weight": cf["output"][1]}
    stages["svd"] = [{"src": r["args"][0], "ref": r["args"][1], "weights": r["args"][2],
                      "orthogonalization": r["args"][3] if len(r["args"]) > 3 else True, "transform": r["output"]}
                     for r in wrapped["weighted_svd"]]
    if wrapped["ransac"]:
        stages["ransac"] = [{"args": r["args"], "transform": r["output"]} for r in wrapped["ransac"]]
    fm = calls["fine_matching"][0]
    stages["fine"] = {"ref_desc": calls["descriptor"][0]["output"], "src_desc": calls["descriptor"][1]["output"],
                      "ref_points": fm["args"][0], "src_points": fm["args"][1], "ref_corres": fm["output"][0],
                      "weight": fm["output"][1]}
    stages["transform"] = stages["svd"][0]["transform"]
    stages["refined_transform"] = stages["svd"][1]["transform"] @ stages["svd"][0]["transform"]
    return stages


def flatten_stages(tree, prefix: str = "") -> dict[str, torch.Tensor]:
    """Dotted keys -> tensors, for every tensor in a stages/output/pyramid tree (``module_calls`` skipped)."""
    flat: dict[str, torch.Tensor] = {}
    if isinstance(tree, torch.Tensor):
        flat[prefix] = tree
    elif isinstance(tree, dict):
        for k, v in tree.items():
            if k == "module_calls":
                continue
            flat.update(flatten_stages(v, f"{prefix}.{k}" if prefix else str(k)))
    elif isinstance(tree, (list, tuple)):
        for i, v in enumerate(tree):
            flat.update(flatten_stages(v, f"{prefix}.{i}" if prefix else str(i)))
    return flat


# ----------------------------------------------------------------------------------------------------------
# Synthetic pair and command line
# ----------------------------------------------------------------------------------------------------------


def _box_faces(lo, hi, bottom=False):
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    faces = [((x0, y0, z1), (x1 - x0, 0, 0), (0, y1 - y0, 0)),  # top
             ((x0, y0, z0), (x1 - x0, 0, 0), (0, 0, z1 - z0)), ((x0, y1, z0), (x1 - x0, 0, 0), (0, 0, z1 - z0)),
             ((x0, y0, z0), (0, y1 - y0, 0), (0, 0, z1 - z0)), ((x1, y0, z0), (0, y1 - y0, 0), (0, 0, z1 - z0))]
    if bottom:
        faces.append(((x0, y0, z0), (x1 - x0, 0, 0), (0, y1 - y0, 0)))
    return faces


def _scene_faces(preset):
    if preset == "3dmatch":  # a 1.6 m room corner with two boxes
        faces = [((0, 0, 0), (1.6, 0, 0), (0, 1.6, 0)), ((0, 0, 0), (0, 1.6, 0), (0, 0, 1.2)),
                 ((0, 0, 0), (1.6, 0, 0), (0, 0, 1.2))]
        faces += _box_faces((0.9, 0.8, 0.0), (1.3, 1.2, 0.4)) + _box_faces((0.3, 1.0, 0.0), (0.6, 1.4, 0.6))
        return faces, 0.002
    # kitti: a 20 m street patch, two facades, three cars, two poles
    faces = [((-10, -10, 0), (20, 0, 0), (0, 20, 0)), ((-10, 7, 0), (20, 0, 0), (0, 0, 6)),
             ((-10, -10, 0), (0, 17, 0), (0, 0, 4))]
    for lo, hi in [((-4, -2, 0), (0.5, -0.2, 1.5)), ((2, 1, 0), (6.5, 2.8, 1.6)), ((-7, 3, 0), (-2.5, 4.8, 1.5)),
                   ((4, -6, 0), (4.3, -5.7, 5)), ((-1, 5, 0), (-0.7, 5.3, 5))]:
        faces += _box_faces(lo, hi)
    return faces, 0.02


def _sample(faces, n, rng, noise):
    origin = np.array([f[0] for f in faces], float)
    u = np.array([f[1] for f in faces], float)
    v = np.array([f[2] for f in faces], float)
    area = np.linalg.norm(np.cross(u, v), axis=1)
    face = rng.choice(len(faces), size=n, p=area / area.sum())
    a, b = rng.random((2, n, 1))
    pts = origin[face] + a * u[face] + b * v[face]
    return pts + rng.normal(scale=noise, size=pts.shape)


def synthetic_pair(preset: str = "3dmatch", n_points: int = 2000, seed: int = 0):
    """A box-like scene at the preset's scale, sampled twice, with the source moved by a known rigid motion.

    Returns ``(ref, src, T)`` as float64 numpy arrays, with ``ref ~ src @ R.T + t`` (upstream's
    ``gt_transform`` convention). 3DMatch: a 1.6 m room corner, 30 deg yaw, 5 deg tilt, 0.2 m shift.
    KITTI: a 20 m street patch, 20 deg yaw, 2 m shift.
    """
    if preset not in PRESETS:
        raise ValueError(f"preset: expected one of {list(PRESETS)}, got {preset!r}")
    rng = np.random.default_rng(seed)
    faces, noise = _scene_faces(preset)
    ref = _sample(faces, n_points, rng, noise)
    world = _sample(faces, n_points, rng, noise)
    yaw, tilt, shift = (math.radians(30), math.radians(5), 0.2) if preset == "3dmatch" else (
        math.radians(20), 0.0, 2.0)
    rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, math.cos(tilt), -math.sin(tilt)], [0, math.sin(tilt), math.cos(tilt)]])
    T = np.eye(4)
    T[:3, :3] = rz @ rx
    T[:3, 3] = np.array([shift, -0.5 * shift, 0.1 * shift])
    src = (world - T[:3, 3]) @ T[:3, :3]  # so that src @ R.T + t = world (ref frame)
    return ref, src, T


def _shape(x) -> str:
    return "x".join(str(s) for s in x.shape) if x.dim() else "scalar"


def _main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--upstream", required=True, help="checkout of an1iu/MT-PCR or RenlangHuang/CAST")
    parser.add_argument("--kind", choices=sorted(KINDS), default="mtpcr")
    parser.add_argument("--preset", choices=PRESETS, default="3dmatch")
    parser.add_argument("--width", choices=("reduced", "full"), default="reduced")
    parser.add_argument("--points", type=int, default=2000, help="points per synthetic cloud (default 2000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--mamba-path", choices=("fast", "slow"), default="fast")
    parser.add_argument("--ransac", action="store_true", help="keep upstream's Open3D RANSAC (3dmatch only)")
    parser.add_argument("--float32", action="store_true", help="run in float32 instead of float64")
    parser.add_argument("--save-checkpoint", metavar="PATH", help="also write the weights in upstream's format")
    parser.add_argument("--write-layouts", metavar="DIR",
                        help="write the state-dict layout notes for --upstream and --cast-upstream, then exit")
    parser.add_argument("--cast-upstream", metavar="DIR", help="CAST checkout for --write-layouts")
    parser.add_argument("--all-stages", action="store_true", help="print every captured tensor, not a summary")
    args = parser.parse_args(argv)
    if args.points < 100:
        parser.error("--points must be >= 100")
    if args.write_layouts:
        dirs = {args.kind: args.upstream}
        if args.cast_upstream:
            dirs["cast"] = args.cast_upstream
        for path in write_state_dict_notes(args.write_layouts, dirs):
            print(path, "|", path.read_text().splitlines()[0])
        return 0

    dtype = torch.float32 if args.float32 else torch.float64
    t0 = time.perf_counter()
    model, cfg = build_upstream_model(args.upstream, args.kind, args.preset, width=args.width, seed=args.seed,
                                      dtype=dtype, ransac=args.ransac)
    t_build = time.perf_counter() - t0
    rows = state_dict_layout(model)
    print(f"upstream {args.kind} preset={args.preset} width={args.width} dtype={dtype}: {len(rows)} tensors, "
          f"{sum(r[2] for r in rows):,} values; built in {t_build:.1f} s")
    print(f"overrides: {dict(cfg.pcreg_runner.overrides)}")
    ref, src, T = synthetic_pair(args.preset, args.points, args.seed)
    run = run_upstream(model, ref, src, T, mamba_path=args.mamba_path)
    print(f"forward: {run.stages['info']['seconds']:.1f} s (mamba path: {run.stages['info']['mamba_path']})")
    for side in ("ref", "src"):
        p = run.pyramid[side]
        print(f"pyramid {side}: points per level {p['lengths']}, neighbours "
              f"{[_shape(n) for n in p['neighbors']]}, subsampling {[_shape(s) for s in p['subsampling']]}, "
              f"upsampling {[None if u is None else _shape(u) for u in p['upsampling']]}")
    flat = flatten_stages({k: v for k, v in run.stages.items() if k != "info"})
    if args.all_stages:
        for key, value in flat.items():
            print(f"  {key}: {_shape(value)} {str(value.dtype).replace('torch.', '')}")
    else:
        show = ["backbone.ref.feats.0", "backbone.ref.feats.1", "backbone.ref.feats.2", "backbone.ref.keypoints",
                "backbone.ref.sigma", "backbone.ref.desc", "coarse.in_proj.ref_nodes", "coarse.in_proj.ref_semidense",
                "coarse.blocks.0.mamba_mixer.ref", "coarse.blocks.0.self.ref", "coarse.blocks.0.cross.ref",
                "coarse.blocks.0.up.ref", "coarse.blocks.0.down.ref", "coarse.blocks.0.matching_scores",
                "coarse.blocks.0.seeds.ref", "coarse.blocks.0.spots.ref.indices", "coarse.output.ref",
                "overlap.ref", "coarse_feats.ref", "keypoint_matching.src_corres_xyz", "keypoint_matching.match_logits",
                "consistency_filter.corr_weight", "fine.ref_desc", "fine.ref_corres", "fine.weight"]
        for key in show:
            if key in flat:
                print(f"  {key}: {_shape(flat[key])}")
        print(f"  ({len(flat)} captured tensors; --all-stages lists them)")
    out = run.output
    print(f"coarse matches: {int(out['ref_patch_corr_indices'].numel())}, keypoint correspondences: "
          f"{int(out['corres'].shape[0])}, gt patch pairs: {int(out['gt_patch_corr_indices'].shape[0])}")
    np.set_printoptions(precision=5, suppress=True)
    print("transform:\n", out["transform"].numpy())
    print("refined_transform:\n", out["refined_transform"].numpy())
    print("gt_transform:\n", T)
    finite = all(torch.isfinite(v).all() for v in flat.values() if v.is_floating_point())
    print(f"all captured floats finite: {finite}")
    if args.save_checkpoint:
        path = save_upstream_checkpoint(model, args.save_checkpoint, cfg=cfg)
        torch.load(path, weights_only=True)
        print(f"checkpoint: {path} (loads with weights_only=True)")
    return 0 if finite else 1


if __name__ == "__main__":
    sys.exit(_main())
