"""Input preparation shared by the ops: validation, numpy/torch conversion, packed-batch bookkeeping."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .._array import ArrayKind, is_tensor, to_numpy
from ..validation import check_lengths, check_points, check_scalar


@dataclass(frozen=True)
class Prepared:
    """A validated point array: float64 copy for the kernels, plus where it came from."""

    points: np.ndarray  # (N, 3) float64, C-contiguous
    dtype: np.dtype  # float dtype of the outputs (input's float dtype, float64 for integer input)
    kind: ArrayKind
    torch_dtype: Any = None  # a tensor dtype numpy lacks (bfloat16), restored on the way out

    def wrap_float(self, array: np.ndarray, dtype: Any = None):
        """A float result in the input's kind and float dtype (or ``dtype``)."""
        out = self.kind.wrap(array.astype(self.dtype if dtype is None else dtype, copy=False))
        return out.to(self.torch_dtype) if self.torch_dtype is not None else out


def prepare_points(x: Any, name: str) -> Prepared:
    """Validate an (N, 3) point array (numpy, array-like or tensor) with at least one finite point."""
    torch_dtype = None
    if is_tensor(x) and x.is_floating_point() and str(x.dtype) == "torch.bfloat16":
        torch_dtype, x = x.dtype, x.float()  # bfloat16 has no numpy counterpart
    arr, kind = to_numpy(x)
    arr = check_points(arr, name, dtype=None)
    dtype = arr.dtype if arr.dtype.kind == "f" else np.dtype(np.float64)
    return Prepared(np.ascontiguousarray(arr, dtype=np.float64), np.dtype(dtype), kind, torch_dtype)


def prepare_lengths(lengths: Any, total: int, name: str) -> np.ndarray:
    """(B,) int64 cloud sizes summing to ``total``; None means one cloud. Empty clouds are allowed."""
    if lengths is None:
        return np.array([total], dtype=np.int64)
    if isinstance(lengths, (list, tuple)) and len(lengths) and all(isinstance(v, (int, np.integer)) for v in lengths):
        lengths = np.asarray(lengths, dtype=np.int64)
    return np.ascontiguousarray(check_lengths(lengths, total, name, allow_zero=True), dtype=np.int64)


def prepare_pair_lengths(query_lengths: Any, support_lengths: Any, nq: int, ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Validate the packed-batch lengths of queries and supports together."""
    if (query_lengths is None) != (support_lengths is None):
        given, missing = ("query_lengths", "support_lengths")
        if query_lengths is None:
            given, missing = missing, given
        raise ValueError(
            f"{given} was given but {missing} was not; packed batches need both (pass {missing}=..., "
            "one entry per cloud, or neither for a single cloud)"
        )
    ql = prepare_lengths(query_lengths, nq, "query_lengths")
    sl = prepare_lengths(support_lengths, ns, "support_lengths")
    if ql.shape[0] != sl.shape[0]:
        raise ValueError(
            f"query_lengths and support_lengths must describe the same number of clouds, got {ql.shape[0]} "
            f"and {sl.shape[0]}; pass one entry per cloud in both (0 for a cloud without points)"
        )
    return ql, sl


def offsets_of(lengths: np.ndarray) -> np.ndarray:
    """(B + 1,) int64 start offsets of packed clouds."""
    out = np.zeros(lengths.shape[0] + 1, dtype=np.int64)
    np.cumsum(lengths, out=out[1:])
    return out


def cloud_ids(lengths: np.ndarray) -> np.ndarray:
    """(N,) int64 cloud index of every packed point."""
    return np.repeat(np.arange(lengths.shape[0], dtype=np.int64), lengths)


def positive(value: Any, name: str, *, kind: type = float) -> Any:
    """A strictly positive scalar (real or integer)."""
    return check_scalar(value, name, kind=kind, min=0 if kind is float else 1, include_min=kind is not float)


def check_grid_scale(extent: float, cell: float, name: str, what: str, limit: float) -> None:
    """Refuse cells so small that the integer grid coordinates would lose precision."""
    if extent / cell > limit:
        raise ValueError(
            f"{name}={cell:g} is too small for {what} spanning {extent:g} (more than {limit:.0e} cells per axis); "
            f"use a larger {name} or centre and rescale the points"
        )
