"""Private helpers shared by the metrics: input checks, batching, per-scene averaging.

Metrics are evaluation quantities: every input (numpy array, array-like or torch tensor on any device) is
copied to the host as float64 and the result is a Python ``float`` for one pair or a float64 numpy array
for a batch.
"""

from __future__ import annotations

from typing import Any, Hashable, Sequence

import numpy as np

from .._array import is_tensor, to_numpy
from ..validation import check_array, check_scalar, check_transform

#: Tolerance on rigidity (``R^T R = I``, ``det R = 1``, last row) for transforms given to metrics. Looser than
#: `pcreg.validation.check_transform`'s default so float32 network outputs pass.
RIGID_ATOL = 1e-4


def _host_float(x: Any, name: str) -> np.ndarray:
    """float64 numpy copy of an array-like or tensor (no finiteness check yet)."""
    x, _ = to_numpy(x)
    return check_array(x, name, kind="float", finite=False)


def _finite_or_raise(arr: np.ndarray, name: str, what: str) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        count = int(bad.sum())
        if arr.ndim == 3:
            first = int(np.flatnonzero(bad.reshape(arr.shape[0], -1).any(axis=1))[0])
            where = f" (first in {name}[{first}])"
        else:
            where = ""
        raise ValueError(
            f"{name} contains {count} NaN or infinite value(s){where}; every {what} must be finite "
            "(score a failed registration with the estimate it returned, e.g. the identity, not with NaN)"
        )


def as_transforms(x: Any, name: str) -> tuple[np.ndarray, bool]:
    """Validate rigid transform(s) and return ``(float64 array (B, 4, 4), batched)``.

    Accepts (4, 4) (then B = 1, batched False) or (B, 4, 4) with B >= 1.
    """
    arr = _host_float(x, name)
    shape = tuple(arr.shape)
    if arr.ndim not in (2, 3) or shape[-2:] != (4, 4):
        hint = ""
        if arr.ndim in (2, 3) and shape[-2:] == (3, 4):
            hint = "; pad a 3x4 [R|t] with the row [0, 0, 0, 1]"
        elif arr.ndim in (2, 3) and shape[-2:] == (3, 3):
            hint = "; a 3x3 rotation has no translation: build the (4, 4) [R t; 0 1]"
        raise ValueError(f"{name} must have shape (4, 4) or (B, 4, 4), got {shape}{hint}")
    if arr.ndim == 3 and shape[0] == 0:
        raise ValueError(f"{name} holds no transforms (shape {shape}); pass at least one")
    _finite_or_raise(arr, name, "transform")
    flat = arr.reshape(-1, 4, 4)
    unit = np.array([0.0, 0.0, 0.0, 1.0])
    last_bad = np.abs(flat[:, 3] - unit).max(axis=1) > RIGID_ATOL
    col_ok = np.abs(flat[:, :, 3] - unit).max(axis=1) <= RIGID_ATOL
    if (last_bad & col_ok).any():
        fix = f"{name}.T" if arr.ndim == 2 else f"{name}.transpose(0, 2, 1)"
        i = int(np.flatnonzero(last_bad & col_ok)[0])
        where = "" if arr.ndim == 2 else f"[{i}]"
        raise ValueError(
            f"{name}{where} has its translation in the last row, expected [R t; 0 1] with last row "
            f"[0, 0, 0, 1]; it looks transposed: pass {fix}"
        )
    check_transform(arr, name, batched=None, atol=RIGID_ATOL)
    return flat, arr.ndim == 3


def as_rotations(x: Any, name: str) -> tuple[np.ndarray, bool]:
    """Validate rotation(s) given as (3, 3) / (4, 4) / (B, 3, 3) / (B, 4, 4); return ``((B, 3, 3), batched)``."""
    arr = _host_float(x, name)
    shape = tuple(arr.shape)
    if arr.ndim in (2, 3) and shape[-2:] == (4, 4):
        flat, batched = as_transforms(arr, name)
        return flat[:, :3, :3], batched
    if arr.ndim not in (2, 3) or shape[-2:] != (3, 3):
        raise ValueError(
            f"{name} must be a rotation (3, 3) or a transform (4, 4), optionally batched (B, 3, 3) / (B, 4, 4); "
            f"got shape {shape}"
        )
    if arr.ndim == 3 and shape[0] == 0:
        raise ValueError(f"{name} holds no rotations (shape {shape}); pass at least one")
    _finite_or_raise(arr, name, "rotation")
    R = arr.reshape(-1, 3, 3)
    ortho = np.abs(np.einsum("bji,bjk->bik", R, R) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = (ortho > RIGID_ATOL) | (np.abs(det - 1.0) > RIGID_ATOL)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        where = "" if arr.ndim == 2 else f"[{i}]"
        why = (
            "it is a reflection (det = -1)"
            if abs(det[i] + 1.0) < 10 * RIGID_ATOL
            else f"it is not orthonormal (max |R^T R - I| = {ortho[i]:.2e}, det = {det[i]:.6f})"
        )
        raise ValueError(
            f"{name}{where} must be a rotation matrix (R^T R = I, det R = +1), but {why}; "
            "orthonormalise it (e.g. with pcreg.geometry.project_to_rotation)"
        )
    return R, arr.ndim == 3


def broadcast_batch(*items: tuple[np.ndarray, bool, str]) -> tuple[list[np.ndarray], bool]:
    """Broadcast (array (B_k, ...), batched_k, name_k) items to one batch size.

    Unbatched items (B = 1) broadcast against batched ones; batched items must agree.
    """
    sizes = {name: a.shape[0] for a, b, name in items if b}
    batched = bool(sizes)
    if len(set(sizes.values())) > 1:
        listing = ", ".join(f"{name} holds {n}" for name, n in sizes.items())
        raise ValueError(f"batched inputs must have the same length, got {listing}; pass one entry per pair")
    n = next(iter(sizes.values())) if sizes else 1
    out = [a if a.shape[0] == n else np.broadcast_to(a, (n,) + a.shape[1:]) for a, _, _ in items]
    return out, batched


def same_length(a: np.ndarray, name_a: str, b: np.ndarray, name_b: str) -> None:
    if a.shape[0] != b.shape[0]:
        raise ValueError(
            f"{name_a} and {name_b} must describe the same pairs, got {a.shape[0]} and {b.shape[0]} entries"
        )


def finish(values: np.ndarray, batched: bool):
    """A Python float for one pair, else the float64 array."""
    values = np.asarray(values, dtype=np.float64)
    return float(values[0]) if not batched else values


def check_threshold(value: Any, name: str, *, allow_none: bool = False, max: float | None = None):
    """A strictly positive finite threshold (or None when allowed)."""
    return check_scalar(value, name, kind=float, min=0.0, include_min=False, max=max, allow_none=allow_none)


def check_scenes(scenes: Any, n: int, name: str = "scenes") -> list[Hashable]:
    """Validate one hashable scene label per pair and return them as a list."""
    if is_tensor(scenes):
        scenes = scenes.detach().cpu().tolist()
    elif isinstance(scenes, np.ndarray):
        if scenes.ndim != 1:
            raise ValueError(f"{name} must be one label per pair (1-D), got shape {scenes.shape}")
        scenes = scenes.tolist()
    if isinstance(scenes, (str, bytes)) or not isinstance(scenes, Sequence):
        raise TypeError(
            f"{name} must be a sequence of scene labels, one per pair (e.g. a list of str), got {type(scenes).__name__}"
        )
    scenes = list(scenes)
    if len(scenes) != n:
        raise ValueError(f"{name} must have one label per pair ({n}), got {len(scenes)}")
    for i, s in enumerate(scenes):
        try:
            hash(s)
        except TypeError:
            raise TypeError(f"{name}[{i}] must be a hashable label (str or int), got {type(s).__name__}") from None
    return scenes


def scene_mean(values: np.ndarray, scenes: list[Hashable] | None) -> float:
    """Mean over pairs, or, with scenes, the mean over scenes of each scene's mean."""
    values = np.asarray(values, dtype=np.float64)
    if scenes is None:
        return float(values.mean())
    groups: dict[Hashable, list[int]] = {}
    for i, s in enumerate(scenes):
        groups.setdefault(s, []).append(i)
    return float(np.mean([values[idx].mean() for idx in groups.values()]))

