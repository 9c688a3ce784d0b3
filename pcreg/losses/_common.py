"""Private input checks and small tensor helpers shared by the loss modules."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from ..validation import check_same_device, check_transform

__all__: list[str] = []

#: Tolerance of the rigidity check on ground-truth transforms (float32 products of rotations drift ~1e-6).
TRANSFORM_ATOL = 1e-4


def shape_of(x: Any) -> str:
    return str(tuple(x.shape)) if hasattr(x, "shape") else type(x).__name__


def check_tensor(x: Any, name: str, expected: str, ndim: int, *, last: int | None = None,
                 floating: bool = True) -> Tensor:
    """A tensor with ``ndim`` dims (and last dim ``last``), floating unless ``floating=False``."""
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape {expected}, got {type(x).__name__}; "
                        "convert it with torch.as_tensor")
    if x.ndim != ndim:
        raise ValueError(f"{name} must have shape {expected} ({ndim} dims), got shape {shape_of(x)}")
    if last is not None and x.shape[-1] != last:
        hint = "; it looks transposed" if ndim >= 2 and x.shape[-2] == last else ""
        raise ValueError(f"{name} must have shape {expected} with last dim {last}, got {shape_of(x)}{hint}")
    if floating and not x.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {x.dtype}; cast it with .float()")
    return x


def check_rows(x: Tensor, name: str, n: int, other: str) -> None:
    """``x.shape[0] == n`` (the number of rows of ``other``)."""
    if x.shape[0] != n:
        raise ValueError(f"{name} must have {n} rows (one per row of {other}), got shape {shape_of(x)}")


def check_bool(x: Any, name: str, shape: tuple[int, ...], expected: str) -> Tensor:
    if not isinstance(x, Tensor) or x.dtype != torch.bool:
        raise TypeError(f"{name} must be a bool tensor of shape {expected}, got "
                        f"{getattr(x, 'dtype', type(x).__name__)}; build it with a comparison or .bool()")
    if tuple(x.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {expected} = {tuple(shape)}, got {shape_of(x)}")
    return x


def gt_transform(T: Any, like: Tensor, name: str = "T_target_source") -> Tensor:
    """Validate a ground-truth rigid (4, 4) transform and return it detached, in ``like``'s dtype and device."""
    T = check_transform(T, name, atol=TRANSFORM_ATOL)
    if isinstance(T, Tensor):
        check_same_device(**{name: T, "points": like})
        return T.detach().to(dtype=like.dtype)
    return torch.as_tensor(T, dtype=like.dtype, device=like.device)


def estimated_transform(T: Any, name: str) -> Tensor:
    """A (4, 4) or (B, 4, 4) floating tensor (rigidity is not required: it may come from a network)."""
    if not isinstance(T, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape (4, 4) or (B, 4, 4), got {type(T).__name__}")
    if T.ndim not in (2, 3) or tuple(T.shape[-2:]) != (4, 4):
        hint = "; pad a 3x4 [R|t] with the row [0, 0, 0, 1]" if tuple(T.shape[-2:]) == (3, 4) else ""
        raise ValueError(f"{name} must have shape (4, 4) or (B, 4, 4), got {shape_of(T)}{hint}")
    if not T.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {T.dtype}")
    return T


def transform_points(points: Tensor, T: Tensor) -> Tensor:
    """``points @ R.T + t`` (differentiable in both)."""
    return points @ T[:3, :3].transpose(0, 1) + T[:3, 3]


def zero_like_graph(*tensors: Tensor) -> Tensor:
    """A scalar 0 that stays connected to the autograd graph of ``tensors`` (so ``backward`` works)."""
    out = None
    for t in tensors:
        if t is None:
            continue
        z = t.sum() * 0
        out = z if out is None else out + z
    return out
