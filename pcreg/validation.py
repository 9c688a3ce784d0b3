"""Input validators: one per input kind, shared by every public function of pcreg.

Each validator fails fast with a message naming the argument, what was expected, what was got, and a fix.
Validators accept numpy arrays, array-likes and torch tensors. Numpy/array-like inputs come back as
contiguous numpy arrays of the requested dtype; tensors come back as tensors (same device), validated, so
differentiable code can keep them. Use :func:`pcreg._array.to_numpy` first where numpy is needed.

Example:
    >>> import numpy as np
    >>> from pcreg.validation import check_points
    >>> check_points(np.zeros((4, 3))).shape
    (4, 3)
    >>> check_points(np.zeros((3, 4)))
    Traceback (most recent call last):
    ...
    ValueError: points must have shape (N, 3), got (3, 4); it looks transposed: pass points.T
"""

from __future__ import annotations

import numbers
from typing import Any, Iterable

import numpy as np

from ._array import is_tensor

__all__ = [
    "check_array",
    "check_points",
    "check_features",
    "check_grid",
    "check_lengths",
    "check_weights",
    "check_correspondences",
    "check_transform",
    "check_scalar",
    "check_bool",
    "check_option",
    "check_random_state",
    "check_same_device",
]


def _type_name(x: Any) -> str:
    t = type(x)
    return t.__name__ if t.__module__ == "builtins" else f"{t.__module__}.{t.__qualname__}"


def _dtype_kind(x: Any) -> str:
    """numpy dtype kind character ('f', 'i', 'u', 'b', 'c', 'O', ...) for an array or tensor."""
    if is_tensor(x):
        if x.is_complex():
            return "c"
        if x.is_floating_point():
            return "f"
        import torch

        if x.dtype == torch.bool:
            return "b"
        return "u" if x.dtype == torch.uint8 else "i"
    return x.dtype.kind


def _nonfinite_report(x: Any, name: str) -> str | None:
    """Message for NaN/inf values in ``x`` (count, first row), or None if all finite."""
    if is_tensor(x):
        import torch

        bad = ~torch.isfinite(x.detach())
        if not bool(bad.any()):
            return None
        count = int(bad.sum())
        flat = bad.reshape(bad.shape[0], -1).any(dim=1) if bad.ndim > 1 else bad
        first = int(torch.nonzero(flat)[0, 0])
    else:
        bad = ~np.isfinite(x)
        if not bad.any():
            return None
        count = int(bad.sum())
        flat = bad.reshape(bad.shape[0], -1).any(axis=1) if bad.ndim > 1 else bad
        first = int(np.flatnonzero(flat)[0])
    return (
        f"{name} contains {count} NaN or infinite value(s) (first in row {first}); "
        f"drop them first, e.g. {name}[np.isfinite({name}).all(axis=-1)]"
    )


def check_array(
    x: Any,
    name: str,
    *,
    ndim: int | Iterable[int] | None = None,
    kind: str = "float",
    finite: bool = True,
    dtype: Any = None,
) -> Any:
    """Validate a generic array and return it (numpy, or the tensor unchanged).

    Args:
        x: numpy array, array-like or torch tensor.
        name: argument name used in messages.
        ndim: accepted number(s) of dimensions, or None for any.
        kind: ``"float"`` (real numbers, ints accepted), ``"int"`` (integers only) or ``"bool"``.
        finite: reject NaN and inf.
        dtype: numpy dtype to convert non-tensor inputs to (default: float64 for "float", int64 for "int").

    Raises:
        TypeError: not array-like, or wrong dtype kind.
        ValueError: wrong number of dimensions, NaN/inf.
    """
    if not is_tensor(x):
        if x is None or isinstance(x, (str, bytes, dict, set)):
            raise TypeError(f"{name} must be a numpy array or a torch tensor, got {_type_name(x)}")
        try:
            arr = np.asarray(x)
        except Exception as exc:  # ragged lists and the like
            raise TypeError(f"{name} must be array-like, got {_type_name(x)} ({exc})") from None
        if arr.dtype.kind in "OUSV":
            raise TypeError(
                f"{name} must hold numbers, got an array of dtype {arr.dtype}; convert it with np.asarray(..., dtype=float)"
            )
        x = arr
    k = _dtype_kind(x)
    if kind == "float" and k not in "fiu":
        raise TypeError(f"{name} must be real-valued (float or int), got dtype {x.dtype}")
    if kind == "int" and k not in "iu":
        raise TypeError(
            f"{name} must be an integer array, got dtype {x.dtype}; round and cast it, e.g. np.floor(x).astype(np.int64)"
        )
    if kind == "bool" and k != "b":
        raise TypeError(f"{name} must be a boolean array, got dtype {x.dtype}")
    if ndim is not None:
        allowed = (ndim,) if isinstance(ndim, int) else tuple(ndim)
        if x.ndim not in allowed:
            raise ValueError(f"{name} must have {' or '.join(map(str, allowed))} dimension(s), got shape {tuple(x.shape)}")
    if finite and kind == "float":
        msg = _nonfinite_report(x, name)
        if msg:
            raise ValueError(msg)
    if not is_tensor(x):
        target = dtype if dtype is not None else {"float": np.float64, "int": np.int64, "bool": bool}[kind]
        x = np.ascontiguousarray(x, dtype=target)
    return x


def check_points(
    points: Any,
    name: str = "points",
    *,
    dims: int = 3,
    min_points: int = 1,
    batched: bool | None = False,
    dtype: Any = np.float64,
) -> Any:
    """Validate a point array of shape (N, dims), or (B, N, dims) when ``batched``.

    Args:
        points: numpy array, array-like or torch tensor.
        name: argument name used in messages.
        dims: size of the last axis (3 for xyz).
        min_points: least number of points N accepted.
        batched: False for (N, dims), True for (B, N, dims), None for either.
        dtype: dtype for non-tensor inputs (None keeps a float input's own dtype).

    Returns:
        The validated points (contiguous numpy array, or the tensor unchanged).

    Shape:
        points: (N, dims) or (B, N, dims).

    Raises:
        TypeError: not an array, or not real-valued.
        ValueError: wrong shape (with a hint when it looks transposed), too few points, NaN/inf.
    """
    expected = {False: (2,), True: (3,), None: (2, 3)}[batched]
    shape_txt = {False: f"(N, {dims})", True: f"(B, N, {dims})", None: f"(N, {dims}) or (B, N, {dims})"}[batched]
    if not is_tensor(points) and dtype is None:
        arr = np.asarray(points) if not isinstance(points, (str, bytes, dict, set)) and points is not None else points
        keep = arr.dtype if isinstance(arr, np.ndarray) and arr.dtype.kind == "f" else np.float64
        points = check_array(points, name, kind="float", finite=False, dtype=keep)
    else:
        points = check_array(points, name, kind="float", finite=False, dtype=dtype)
    shape = tuple(points.shape)
    if points.ndim not in expected or shape[-1] != dims:
        hint = ""
        if points.ndim in expected and points.ndim >= 2 and shape[-2] == dims:
            hint = f"; it looks transposed: pass {name}.T" if points.ndim == 2 else f"; it looks transposed: pass {name}.transpose(0, 2, 1)"
        elif points.ndim == 1 and shape[0] == dims:
            hint = f"; for a single point pass {name}[None, :]"
        raise ValueError(f"{name} must have shape {shape_txt}, got {shape}{hint}")
    if shape[-2] < min_points:
        what = "no points" if shape[-2] == 0 else f"only {shape[-2]} point(s)"
        raise ValueError(f"{name} has {what}; at least {min_points} needed")
    msg = _nonfinite_report(points.reshape(-1, dims), name)
    if msg:
        raise ValueError(msg)
    return points


def check_features(features: Any, n: int, name: str = "features") -> Any:
    """Validate per-point features of shape (N, C) matching ``n`` points.

    Shape:
        features: (N, C)
    """
    features = check_array(features, name, ndim=2, kind="float")
    if features.shape[0] != n:
        raise ValueError(f"{name} must have one row per point ({n}), got shape {tuple(features.shape)}")
    return features


def _int_rows(x: Any, name: str, width: int, shape_txt: str) -> np.ndarray:
    """Host int64 copy of an integer table of shape (rows, ``width``); the message names ``shape_txt``."""
    from ._array import to_numpy

    x, _ = to_numpy(x)
    x = check_array(x, name, kind="int")
    if x.ndim != 2 or x.shape[1] != width:
        hint = f"; it looks transposed: pass {name}.T" if x.ndim == 2 and x.shape[0] == width else ""
        raise ValueError(f"{name} must have shape {shape_txt}, got {tuple(x.shape)}{hint}")
    return x


def check_grid(grid: Any, depth: int, name: str = "grid") -> np.ndarray:
    """Validate integer grid coordinates for a serializer of the given depth.

    Coordinates must be integers in ``[0, 2**depth)``.

    Shape:
        grid: (N, 3), integer.

    Returns:
        contiguous int64 numpy array (tensors are converted: serializers compute on the host).
    """
    grid = _int_rows(grid, name, 3, "(N, 3)")
    if grid.size:
        lo, hi = int(grid.min()), int(grid.max())
        if lo < 0:
            row = int(np.flatnonzero((grid < 0).any(axis=1))[0])
            raise ValueError(
                f"{name} must be non-negative, got {lo} (row {row}); shift it, e.g. {name} - {name}.min(axis=0)"
            )
        if hi >= (1 << depth):
            row = int(np.flatnonzero((grid >= (1 << depth)).any(axis=1))[0])
            raise ValueError(
                f"{name} coordinates must be < 2**depth = {1 << depth} at depth={depth}, got {hi} (row {row}); "
                f"increase depth to at least {hi.bit_length()} or use a coarser grid_size"
            )
    return grid


def check_lengths(lengths: Any, total: int, name: str = "lengths", *, allow_zero: bool = False) -> np.ndarray:
    """Validate packed-batch lengths: positive integers summing to ``total``.

    Shape:
        lengths: (B,) integer, sum == total.
    """
    from ._array import to_numpy

    lengths, _ = to_numpy(lengths)
    lengths = check_array(lengths, name, ndim=1, kind="int")
    if lengths.size == 0:
        raise ValueError(f"{name} must list at least one cloud, got an empty array")
    if (lengths < (0 if allow_zero else 1)).any():
        raise ValueError(f"{name} must be {'non-negative' if allow_zero else 'positive'}, got {lengths.tolist()[:8]}")
    if int(lengths.sum()) != total:
        raise ValueError(
            f"{name} must sum to the number of packed points ({total}), got sum {int(lengths.sum())}"
        )
    return lengths


def check_weights(weights: Any, n: int, name: str = "weights") -> Any:
    """Validate non-negative finite weights, one per point.

    Shape:
        weights: (N,) or (B, N).
    """
    weights = check_array(weights, name, ndim=(1, 2), kind="float")
    if weights.shape[-1] != n:
        raise ValueError(f"{name} must have one entry per point ({n}), got shape {tuple(weights.shape)}")
    if bool((weights < 0).any()):
        raise ValueError(f"{name} must be non-negative, got a minimum of {float(weights.min())}")
    return weights


def check_correspondences(corr: Any, n_source: int, n_target: int, name: str = "correspondences") -> np.ndarray:
    """Validate index pairs (source index, target index) into clouds of the given sizes.

    Shape:
        corr: (K, 2) integer.
    """
    corr = _int_rows(corr, name, 2, "(K, 2) (source index, target index)")
    if corr.size:
        for col, n, side in ((0, n_source, "source"), (1, n_target, "target")):
            c = corr[:, col]
            if c.min() < 0 or c.max() >= n:
                raise ValueError(
                    f"{name}[:, {col}] indexes the {side} cloud of {n} points, got values in [{int(c.min())}, {int(c.max())}]"
                )
    return corr


def check_transform(T: Any, name: str = "T", *, batched: bool | None = False, atol: float = 1e-5) -> Any:
    """Validate a rigid transform: (4, 4) [R t; 0 1] with R orthonormal and det(R) = +1.

    Args:
        T: (4, 4) or, when ``batched``, (B, 4, 4); numpy or torch.
        atol: tolerance on ``R^T R = I``, ``det R = 1`` and the last row.

    Returns:
        float64 numpy array, or the tensor unchanged.

    Raises:
        ValueError: wrong shape, NaN/inf, or not rigid (a scaled, sheared or reflected matrix).
    """
    T = check_array(T, name, kind="float")
    expected = {False: (2,), True: (3,), None: (2, 3)}[batched]
    if T.ndim not in expected or tuple(T.shape[-2:]) != (4, 4):
        shape_txt = {False: "(4, 4)", True: "(B, 4, 4)", None: "(4, 4) or (B, 4, 4)"}[batched]
        hint = "; pad a 3x4 [R|t] with the row [0, 0, 0, 1]" if tuple(T.shape[-2:]) == (3, 4) else ""
        raise ValueError(f"{name} must have shape {shape_txt}, got {tuple(T.shape)}{hint}")
    Tn = T.detach().cpu().double().numpy() if is_tensor(T) else np.asarray(T, dtype=np.float64)
    Tn = Tn.reshape(-1, 4, 4)
    R = Tn[:, :3, :3]
    ortho = np.abs(np.einsum("bji,bjk->bik", R, R) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    last = np.abs(Tn[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    bad = (ortho > atol) | (np.abs(det - 1.0) > atol) | (last > atol)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        where = "" if T.ndim == 2 else f"[{i}]"
        if last[i] > atol:
            why = f"its last row is {Tn[i, 3].tolist()}, expected [0, 0, 0, 1]"
        elif abs(det[i] + 1.0) < 10 * atol:
            why = "its rotation block is a reflection (det = -1)"
        else:
            why = f"its rotation block is not orthonormal (max |R^T R - I| = {ortho[i]:.2e}, det = {det[i]:.6f})"
        raise ValueError(
            f"{name}{where} must be a rigid transform [R t; 0 1] with R a rotation, but {why}; "
            "orthonormalise R (e.g. with pcreg.geometry.project_to_rotation)"
        )
    return T if is_tensor(T) else np.ascontiguousarray(T, dtype=np.float64)


def check_scalar(
    value: Any,
    name: str,
    *,
    kind: type = float,
    min: float | None = None,
    max: float | None = None,
    include_min: bool = True,
    include_max: bool = True,
    allow_none: bool = False,
):
    """Validate a scalar parameter (type and range) and return it as ``kind``.

    Raises:
        TypeError: not a number of the right kind (bools are rejected).
        ValueError: outside the range.
    """
    if value is None and allow_none:
        return None
    ok_type = numbers.Integral if kind is int else numbers.Real
    if isinstance(value, bool) or not isinstance(value, ok_type):
        if is_tensor(value) and value.ndim == 0:
            value = value.item()
        elif isinstance(value, np.ndarray) and value.ndim == 0:
            value = value.item()
        if isinstance(value, bool) or not isinstance(value, ok_type):
            raise TypeError(f"{name} must be {'an integer' if kind is int else 'a real number'}, got {value!r}")
    value = kind(value)
    if kind is float and not np.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    if min is not None and (value < min or (value == min and not include_min)):
        raise ValueError(f"{name} must be {'>=' if include_min else '>'} {min}, got {value}")
    if max is not None and (value > max or (value == max and not include_max)):
        raise ValueError(f"{name} must be {'<=' if include_max else '<'} {max}, got {value}")
    return value


def check_bool(value: Any, name: str) -> bool:
    """Validate a flag (``bool`` or ``numpy.bool_``) and return it as ``bool``.

    Raises:
        TypeError: anything else, 0 and 1 included.
    """
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def check_option(value: Any, name: str, options: Iterable[Any]):
    """Validate that ``value`` is one of ``options``.

    Raises:
        ValueError: listing the accepted values.
    """
    options = tuple(options)
    if value not in options:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, options))}; got {value!r}")
    return value


def check_random_state(random_state: Any) -> np.random.Generator:
    """Turn ``random_state`` (None, int, or Generator) into a local ``numpy.random.Generator``.

    None gives a fresh, unseeded generator (never the global state).
    """
    if random_state is None or isinstance(random_state, (numbers.Integral, np.integer)) and not isinstance(random_state, bool):
        if random_state is not None and random_state < 0:
            raise ValueError(f"random_state must be a non-negative integer, got {random_state}")
        return np.random.default_rng(random_state)
    if isinstance(random_state, np.random.Generator):
        return random_state
    if isinstance(random_state, np.random.RandomState):
        return np.random.default_rng(random_state.randint(0, 2**31 - 1))
    raise TypeError(
        f"random_state must be None, a non-negative int or a numpy.random.Generator, got {_type_name(random_state)}"
    )


def check_same_device(**tensors: Any) -> None:
    """Raise if the given tensors do not all live on one device (numpy arrays count as CPU).

    Raises:
        ValueError: naming each argument's device and the fix.
    """
    devices = {}
    for key, t in tensors.items():
        if t is None:
            continue
        devices[key] = str(t.device) if is_tensor(t) else "cpu"
    if len(set(devices.values())) > 1:
        listing = ", ".join(f"{k} on {v}" for k, v in devices.items())
        raise ValueError(f"inputs must be on one device, got {listing}; move them with .to(device)")
