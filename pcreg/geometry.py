"""SE(3) helpers: apply, invert, compose, build and split rigid transforms; random rotations; conversions.

Conventions (see the design guide):

- A transform is a (4, 4) matrix ``T = [R t; 0 1]`` acting on row points: ``target ≈ source @ R.T + t``.
  Its name reads right to left, ``T_target_source``.
- ``compose(A, B) == A @ B``: ``B`` is applied first, so ``compose(T_c_b, T_b_a) == T_c_a``.
- Quaternions are ``(w, x, y, z)``, scalar first, unit norm, with the canonical sign ``w >= 0`` (when ``w == 0``
  the first non-zero of ``x, y, z`` is made positive), so each rotation has exactly one quaternion.
- Axis-angle vectors (rotation vectors) are ``axis * angle`` with the angle in radians, in ``[0, pi]``.
- Angles passed to or returned by :func:`random_rotation` and :func:`rotation_angle` are in degrees unless
  ``degrees=False``.

Every function accepts numpy arrays and torch tensors and returns the kind it got, on the same device.
Numpy transforms and rotations come back as float64; tensors keep their floating dtype, and the torch paths are
differentiable (except through the canonical-sign and branch choices, which are piecewise constant). Functions
are batched over a leading axis where that is natural: points (B, N, 3), transforms (B, 4, 4),
rotations (B, 3, 3), quaternions (B, 4). Functions that rely on rigidity (:func:`invert_transform`,
:func:`make_transform`, :func:`rotation_to_quaternion`, :func:`rotation_to_axis_angle`) check it and point to
:func:`project_to_rotation` when it fails; the others only check shapes and finiteness.

Example:
    >>> import numpy as np
    >>> from pcreg import geometry as G
    >>> T = G.random_transform(rng=0, max_angle=30.0, max_translation=0.5)
    >>> src = np.random.default_rng(1).normal(size=(10, 3))
    >>> tgt = G.apply_transform(src, T)
    >>> bool(np.allclose(G.apply_transform(tgt, G.invert_transform(T)), src))
    True
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from ._array import is_tensor
from .validation import (check_array, check_bool, check_points, check_random_state, check_same_device, check_scalar,
                         check_transform)

if TYPE_CHECKING:
    import torch

__all__ = [
    "apply_transform",
    "invert_transform",
    "compose",
    "make_transform",
    "split_transform",
    "random_rotation",
    "random_transform",
    "rotation_to_quaternion",
    "quaternion_to_rotation",
    "rotation_angle",
    "project_to_rotation",
    "axis_angle_to_rotation",
    "rotation_to_axis_angle",
]

_ROTATION_ATOL = 1e-5


# --------------------------------------------------------------------------------------------------------------
# internal helpers
# --------------------------------------------------------------------------------------------------------------


def _xp(x: Any):
    if is_tensor(x):
        import torch

        return torch
    return np


def _float_tensor(x, like=None):
    """Tensor ``x`` as a floating tensor (its own float dtype, else ``like``'s, else torch's default)."""
    import torch

    if x.is_floating_point():
        return x
    if like is not None and like.is_floating_point():
        return x.to(like.dtype)
    return x.to(torch.get_default_dtype())


def _to_kind(x, like):
    """Convert ``x`` (numpy or tensor) to the kind of ``like`` (and, for tensors, its device and dtype)."""
    if is_tensor(like):
        import torch

        if is_tensor(x):
            return x.to(dtype=like.dtype)
        return torch.as_tensor(np.asarray(x), dtype=like.dtype, device=like.device)
    if is_tensor(x):
        return x.detach().cpu().double().numpy()
    return np.asarray(x, dtype=np.float64)


def _check_matrix(M: Any, name: str, size: int, *, extra: str = ""):
    """Validate a (size, size) or (B, size, size) finite real matrix; numpy comes back float64."""
    M = check_array(M, name, kind="float")
    if M.ndim not in (2, 3) or tuple(M.shape[-2:]) != (size, size):
        hint = extra if tuple(M.shape[-2:]) == (size - 1, size) and size == 4 else ""
        raise ValueError(f"{name} must have shape ({size}, {size}) or (B, {size}, {size}), got {tuple(M.shape)}{hint}")
    if is_tensor(M):
        M = _float_tensor(M)
    return M


def _check_vectors(v: Any, name: str, size: int):
    """Validate a (size,) or (B, size) finite real vector array."""
    v = check_array(v, name, kind="float")
    if v.ndim not in (1, 2) or v.shape[-1] != size:
        hint = f"; it looks transposed: pass {name}.T" if v.ndim == 2 and v.shape[0] == size else ""
        raise ValueError(f"{name} must have shape ({size},) or (B, {size}), got {tuple(v.shape)}{hint}")
    if is_tensor(v):
        v = _float_tensor(v)
    return v


def _rotation_errors(R) -> tuple[np.ndarray, np.ndarray]:
    Rn = R.detach().cpu().double().numpy() if is_tensor(R) else np.asarray(R, dtype=np.float64)
    Rn = Rn.reshape(-1, 3, 3)
    ortho = np.abs(np.einsum("bji,bjk->bik", Rn, Rn) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(Rn)
    return ortho, det


def _check_rotation(R: Any, name: str, *, atol: float = _ROTATION_ATOL):
    """Validate a rotation matrix (3, 3) or (B, 3, 3): orthonormal with det +1 (within ``atol``)."""
    R = _check_matrix(R, name, 3)
    ortho, det = _rotation_errors(R)
    bad = (ortho > atol) | (np.abs(det - 1.0) > atol)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        where = "" if R.ndim == 2 else f"[{i}]"
        if abs(det[i] + 1.0) < 10 * atol and ortho[i] <= atol:
            why = "it is a reflection (det = -1)"
        else:
            why = f"it is not orthonormal (max |R^T R - I| = {ortho[i]:.2e}, det = {det[i]:.6f})"
        raise ValueError(
            f"{name}{where} must be a rotation matrix (orthonormal, det = +1), but {why}; "
            "project it onto the rotations with pcreg.geometry.project_to_rotation"
        )
    return R


def _assemble(R, t):
    """[R t; 0 1] from R (..., 3, 3) and t (..., 3), same kind; differentiable for tensors."""
    if is_tensor(R):
        import torch

        top = torch.cat([R, t.unsqueeze(-1)], dim=-1)
        bottom = torch.zeros(top.shape[:-2] + (1, 4), dtype=R.dtype, device=R.device)
        bottom[..., 0, 3] = 1.0
        return torch.cat([top, bottom], dim=-2)
    T = np.zeros(R.shape[:-2] + (4, 4), dtype=np.result_type(R.dtype, t.dtype, np.float64))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def _unify_kinds(names_values: dict[str, Any]):
    """If any value is a tensor, convert all to tensors on its device (floating dtype of the first tensor)."""
    tensors = {k: v for k, v in names_values.items() if is_tensor(v)}
    if not tensors:
        return names_values
    check_same_device(**tensors)
    like = next(iter(tensors.values()))
    return {k: _to_kind(v, like) for k, v in names_values.items()}


def _rng(rng: Any) -> np.random.Generator:
    try:
        return check_random_state(rng)
    except (TypeError, ValueError) as exc:
        raise type(exc)(str(exc).replace("random_state", "rng", 1)) from None


# --------------------------------------------------------------------------------------------------------------
# transforms
# --------------------------------------------------------------------------------------------------------------


def apply_transform(points: Any, T: Any) -> np.ndarray | torch.Tensor:
    """Apply a (batch of) transform(s) to points: ``points @ R.T + t``.

    ``T`` is applied as the affine map in its top three rows (its rigidity is not checked, so a scaled
    transform scales). A single transform applies to every cloud of a batch; a batch of transforms applied to
    one (N, 3) cloud gives one transformed copy per transform.

    Args:
        points: point coordinates, numpy or torch.
        T: transform(s) ``T_target_source``; converted to the kind, device and dtype of ``points``.

    Returns:
        The transformed points, same kind as ``points``; numpy keeps a floating dtype (ints become
            float64), tensors keep theirs.

    Shape:
        - points: (N, 3) or (B, N, 3)
        - T: (4, 4) or (B, 4, 4)
        - output: (N, 3) when both are unbatched, else (B, N, 3)

    Raises:
        ValueError: wrong shapes, mismatched batch sizes, NaN/inf, tensors on different devices.

    Example:
        >>> import numpy as np
        >>> T = make_transform(np.eye(3), [1.0, 0.0, 0.0])
        >>> apply_transform(np.zeros((2, 3)), T)
        array([[1., 0., 0.],
               [1., 0., 0.]])
    """
    points = check_points(points, "points", batched=None, dtype=None)
    T = _check_matrix(T, "T", 4, extra="; pad a 3x4 [R|t] with the row [0, 0, 0, 1]")
    if points.ndim == 3 and T.ndim == 3 and points.shape[0] != T.shape[0]:
        raise ValueError(
            f"batch sizes must match: points has {points.shape[0]} clouds and T has {T.shape[0]} transforms"
        )
    if is_tensor(points):
        points = _float_tensor(points, T if is_tensor(T) else None)
        if is_tensor(T):
            check_same_device(points=points, T=T)
        T = _to_kind(T, points)
    elif is_tensor(T):
        T = _to_kind(T, points).astype(points.dtype, copy=False)
    else:
        T = T.astype(points.dtype, copy=False)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    return points @ R.swapaxes(-1, -2) + t[..., None, :]


def invert_transform(T: Any) -> np.ndarray | torch.Tensor:
    """Invert rigid transform(s) in closed form: ``[R t; 0 1]^-1 = [R^T, -R^T t; 0 1]``.

    Args:
        T: rigid transform(s); checked for rigidity (use :func:`project_to_rotation` to repair a drifted R).

    Returns:
        ``T^-1``, same kind and shape (numpy: float64; tensors keep dtype and device).

    Shape:
        - T: (4, 4) or (B, 4, 4)
        - output: same as T

    Raises:
        ValueError: wrong shape, NaN/inf, or not rigid.

    Example:
        >>> import numpy as np
        >>> T = random_transform(rng=0)
        >>> bool(np.allclose(compose(T, invert_transform(T)), np.eye(4)))
        True
    """
    T = check_transform(T, "T", batched=None)
    if is_tensor(T):
        T = _float_tensor(T)
    return _invert_impl(T)


def _invert_impl(T):
    """Closed-form inverse ``[R^T, -R^T t]`` of rigid (..., 4, 4) transforms, without validation."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = R.swapaxes(-1, -2)
    return _assemble(Rt, -(Rt @ t[..., None])[..., 0])


def compose(*transforms: Any) -> np.ndarray | torch.Tensor:
    """Compose transforms by matrix product: ``compose(A, B, C) == A @ B @ C``.

    The rightmost transform is applied first, so frames chain like their names:
    ``compose(T_c_b, T_b_a) == T_c_a``. Batched transforms broadcast against single ones.

    Args:
        *transforms: one or more (4, 4) or (B, 4, 4) transforms. If any is a tensor, the result is a tensor on
            its device (all tensors must share it).

    Returns:
        The product, numpy float64 or a tensor.

    Shape:
        - each transform: (4, 4) or (B, 4, 4)
        - output: (4, 4), or (B, 4, 4) if any input is batched

    Raises:
        TypeError: no transforms given.
        ValueError: wrong shapes, mismatched batch sizes, NaN/inf, tensors on different devices.

    Example:
        >>> import numpy as np
        >>> A = make_transform(np.eye(3), [1.0, 0.0, 0.0])
        >>> B = make_transform(np.eye(3), [0.0, 2.0, 0.0])
        >>> compose(A, B)[:3, 3]
        array([1., 2., 0.])
    """
    if not transforms:
        raise TypeError("compose needs at least one transform, got none")
    named = {}
    for i, T in enumerate(transforms):
        named[f"transforms[{i}]"] = _check_matrix(
            T, f"transforms[{i}]", 4, extra="; pad a 3x4 [R|t] with the row [0, 0, 0, 1]"
        )
    batch = {k: v.shape[0] for k, v in named.items() if v.ndim == 3}
    if len(set(batch.values())) > 1:
        listing = ", ".join(f"{k} has {v}" for k, v in batch.items())
        raise ValueError(f"batch sizes must match, got: {listing}")
    named = _unify_kinds(named)
    values = list(named.values())
    out = values[0]
    for T in values[1:]:
        out = out @ T
    if not is_tensor(out) and out is values[0]:
        out = out.copy()
    return out


def make_transform(R: Any, t: Any = None) -> np.ndarray | torch.Tensor:
    """Build ``[R t; 0 1]`` from a rotation and a translation.

    Args:
        R: rotation matrix(ces), checked to be orthonormal with det +1 (within 1e-5).
        t: translation(s); None means zero. A single ``t`` broadcasts over a batch of ``R`` and vice versa.

    Returns:
        The transform(s), numpy float64 or a tensor (kind of ``R``, or of ``t`` if only it is a tensor).

    Shape:
        - R: (3, 3) or (B, 3, 3)
        - t: (3,) or (B, 3)
        - output: (4, 4) or (B, 4, 4)

    Raises:
        ValueError: wrong shapes, NaN/inf, mismatched batch sizes, R not a rotation.

    Example:
        >>> import numpy as np
        >>> make_transform(np.eye(3), [1, 2, 3])[:3, 3]
        array([1., 2., 3.])
    """
    R = _check_rotation(R, "R")
    if t is None:
        t = np.zeros(3)
    t = _check_vectors(t, "t", 3)
    if R.ndim == 3 and t.ndim == 2 and R.shape[0] != t.shape[0]:
        raise ValueError(f"batch sizes must match: R has {R.shape[0]} rotations and t has {t.shape[0]} translations")
    kinds = _unify_kinds({"R": R, "t": t})
    R, t = kinds["R"], kinds["t"]
    xp = _xp(R)
    if R.ndim == 3 and t.ndim == 1:
        t = xp.broadcast_to(t, (R.shape[0], 3))
    elif R.ndim == 2 and t.ndim == 2:
        R = xp.broadcast_to(R, (t.shape[0], 3, 3))
    return _assemble(R, t)


def split_transform(T: Any) -> tuple[np.ndarray | torch.Tensor, np.ndarray | torch.Tensor]:
    """Split transform(s) into rotation block and translation: ``T -> (R, t)``.

    Args:
        T: transform(s) (rigidity is not checked).

    Returns:
        ``(R, t)``, copies of the blocks, same kind as ``T`` (numpy float64).

    Shape:
        - T: (4, 4) or (B, 4, 4)
        - R: (3, 3) or (B, 3, 3)
        - t: (3,) or (B, 3)

    Example:
        >>> import numpy as np
        >>> R, t = split_transform(np.eye(4))
        >>> R.shape, t.shape
        ((3, 3), (3,))
    """
    T = _check_matrix(T, "T", 4, extra="; pad a 3x4 [R|t] with the row [0, 0, 0, 1]")
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    if is_tensor(T):
        return R.clone(), t.clone()
    return R.copy(), t.copy()


# --------------------------------------------------------------------------------------------------------------
# random rotations and transforms
# --------------------------------------------------------------------------------------------------------------


def _check_size(size: Any) -> int | None:
    return check_scalar(size, "size", kind=int, min=1, allow_none=True)


def random_rotation(
    rng: Any = None, max_angle: float | None = None, degrees: bool = True, *, size: int | None = None
) -> np.ndarray:
    """Draw random rotation matrices.

    - ``max_angle=None``: uniform (Haar) distribution on SO(3), from a uniform unit quaternion (a normalised
      4-D standard Gaussian).
    - ``max_angle=a``: the axis is uniform on the sphere and the angle uniform in ``[0, a]``. This is the
      usual augmentation distribution; it is *not* the Haar measure restricted to angles ``<= a`` (which has
      density proportional to ``sin^2(angle / 2)`` and rarely gives small angles), so even ``a = 180``
      differs from ``max_angle=None``.

    Args:
        rng: None, an int seed or a ``numpy.random.Generator`` (a local generator is made; no global state).
        max_angle: bound on the rotation angle, in degrees (radians with ``degrees=False``), in ``[0, 180]``.
        degrees: unit of ``max_angle``.
        size: number of rotations; None for a single one.

    Returns:
        float64 numpy rotation(s).

    Shape:
        output: (3, 3), or (size, 3, 3) when ``size`` is given.

    Example:
        >>> R = random_rotation(rng=0, max_angle=10.0)
        >>> bool(rotation_angle(R) <= 10.0)
        True
    """
    gen = _rng(rng)
    n = _check_size(size)
    degrees = check_bool(degrees, "degrees")
    m = 1 if n is None else n
    if max_angle is None:
        q = gen.standard_normal((m, 4))
        norm = np.linalg.norm(q, axis=1, keepdims=True)
        q = q / np.maximum(norm, 1e-300)
        R = _quaternion_to_rotation_np(q)
    else:
        limit = 180.0 if degrees else np.pi
        max_angle = check_scalar(max_angle, "max_angle", min=0.0, max=limit)
        if degrees:
            max_angle = np.deg2rad(max_angle)
        axis = gen.standard_normal((m, 3))
        axis /= np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-300)
        angle = gen.uniform(0.0, 1.0, size=m) * max_angle
        R = _axis_angle_to_rotation_np(axis * angle[:, None])
    return R[0] if n is None else R


def random_transform(
    rng: Any = None,
    max_angle: float | None = None,
    max_translation: float = 1.0,
    *,
    degrees: bool = True,
    size: int | None = None,
) -> np.ndarray:
    """Draw random rigid transforms: a :func:`random_rotation` and a translation uniform in a ball.

    Args:
        rng: None, an int seed or a ``numpy.random.Generator``.
        max_angle: bound on the rotation angle (see :func:`random_rotation`); None for uniform rotations.
        max_translation: radius of the ball the translation is drawn uniformly from (``||t|| <= max_translation``).
        degrees: unit of ``max_angle``.
        size: number of transforms; None for a single one.

    Returns:
        float64 numpy transform(s).

    Shape:
        output: (4, 4), or (size, 4, 4) when ``size`` is given.

    Example:
        >>> import numpy as np
        >>> T = random_transform(rng=0, max_angle=20.0, max_translation=0.1)
        >>> bool(np.linalg.norm(T[:3, 3]) <= 0.1)
        True
    """
    gen = _rng(rng)
    n = _check_size(size)
    max_translation = check_scalar(max_translation, "max_translation", min=0.0)
    R = random_rotation(gen, max_angle, degrees, size=1 if n is None else n)
    m = R.shape[0]
    direction = gen.standard_normal((m, 3))
    direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-300)
    radius = max_translation * gen.uniform(0.0, 1.0, size=m) ** (1.0 / 3.0)
    T = _assemble(R, direction * radius[:, None])
    return T[0] if n is None else T


# --------------------------------------------------------------------------------------------------------------
# conversions
# --------------------------------------------------------------------------------------------------------------


def _canonical_sign(q):
    """Flip (w, x, y, z) quaternions so that w > 0, or w == 0 and the first non-zero of x, y, z is positive."""
    xp = _xp(q)
    s = xp.sign(q[..., 3])
    for j in (2, 1, 0):
        s = xp.where(q[..., j] != 0, xp.sign(q[..., j]), s)
    s = xp.where(s == 0, xp.ones_like(s), s)
    return q * s[..., None]


def _rotation_to_quaternion_impl(R):
    xp = _xp(R)
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    r01, r02, r10, r12, r20, r21 = R[..., 0, 1], R[..., 0, 2], R[..., 1, 0], R[..., 1, 2], R[..., 2, 0], R[..., 2, 1]
    tr = r00 + r11 + r22
    # Shepperd: four candidate formulas, each exact where its pivot (4 * component^2) is the largest.
    pivots = xp.stack([1.0 + tr, 1.0 + r00 - r11 - r22, 1.0 - r00 + r11 - r22, 1.0 - r00 - r11 + r22], -1)
    safe = xp.clip(pivots, 1e-6, None)  # unselected branches stay finite (and their gradients too)
    h = xp.sqrt(safe)  # = 2 * |pivot component|
    c0 = xp.stack([h[..., 0] ** 2, r21 - r12, r02 - r20, r10 - r01], -1) / (2.0 * h[..., 0:1])
    c1 = xp.stack([r21 - r12, h[..., 1] ** 2, r01 + r10, r02 + r20], -1) / (2.0 * h[..., 1:2])
    c2 = xp.stack([r02 - r20, r01 + r10, h[..., 2] ** 2, r12 + r21], -1) / (2.0 * h[..., 2:3])
    c3 = xp.stack([r10 - r01, r02 + r20, r12 + r21, h[..., 3] ** 2], -1) / (2.0 * h[..., 3:4])
    cand = xp.stack([c0, c1, c2, c3], -2)  # (..., 4 cases, 4 components)
    best = xp.argmax(pivots, -1)
    if xp is np:
        q = np.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    else:
        idx = best[..., None, None].expand(best.shape + (1, 4))
        q = xp.take_along_dim(cand, idx, dim=-2)[..., 0, :]
    q = q / xp.sqrt(xp.sum(q * q, -1))[..., None]
    return _canonical_sign(q)


def rotation_to_quaternion(R: Any) -> np.ndarray | torch.Tensor:
    """Convert rotation matrices to unit quaternions ``(w, x, y, z)`` with the canonical sign ``w >= 0``.

    Uses Shepperd's method (the formula pivoting on the largest of ``w, x, y, z``), accurate for every angle
    including 180 degrees. When ``w == 0`` the first non-zero of ``x, y, z`` is made positive.

    Args:
        R: rotation matrix(ces), checked to be orthonormal with det +1 (within 1e-5); a (4, 4) transform is
            not accepted (pass ``T[..., :3, :3]``).

    Returns:
        Quaternion(s), numpy float64 or a tensor of R's dtype.

    Shape:
        - R: (3, 3) or (B, 3, 3)
        - output: (4,) or (B, 4)

    Example:
        >>> import numpy as np
        >>> rotation_to_quaternion(np.eye(3))
        array([1., 0., 0., 0.])
    """
    R = _check_rotation(R, "R")
    return _rotation_to_quaternion_impl(R)


def _quaternion_to_rotation_impl(q):
    xp = _xp(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        xp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        xp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ]
    return xp.stack(rows, -2)


def _quaternion_to_rotation_np(q: np.ndarray) -> np.ndarray:
    return _quaternion_to_rotation_impl(q)


def quaternion_to_rotation(q: Any) -> np.ndarray | torch.Tensor:
    """Convert quaternions ``(w, x, y, z)`` (scalar first) to rotation matrices.

    ``q`` and ``-q`` give the same rotation. Non-unit quaternions are normalised first.

    Args:
        q: quaternion(s) with non-zero norm.

    Returns:
        Rotation matrix(ces), numpy float64 or a tensor of q's dtype.

    Shape:
        - q: (4,) or (B, 4)
        - output: (3, 3) or (B, 3, 3)

    Raises:
        ValueError: wrong shape, NaN/inf, or a zero quaternion.

    Example:
        >>> import numpy as np
        >>> R = quaternion_to_rotation([0.0, 0.0, 0.0, 1.0])  # 180 degrees about z
        >>> np.round(R, 6) + 0.0
        array([[-1.,  0.,  0.],
               [ 0., -1.,  0.],
               [ 0.,  0.,  1.]])
    """
    q = _check_vectors(q, "q", 4)
    xp = _xp(q)
    norm = xp.sqrt(xp.sum(q * q, -1))
    small = (norm.detach().cpu().numpy() if is_tensor(norm) else np.asarray(norm)) < 1e-12
    if small.any():
        i = int(np.flatnonzero(np.atleast_1d(small))[0])
        where = "" if q.ndim == 1 else f"[{i}]"
        raise ValueError(
            f"q{where} has (near) zero norm and describes no rotation; pass a unit quaternion (w, x, y, z)"
        )
    return _quaternion_to_rotation_impl(q / norm[..., None])


def rotation_angle(R: Any, degrees: bool = True) -> float | np.ndarray | torch.Tensor:
    """Angle of rotation matrices (the geodesic distance to the identity).

    Computed as ``atan2(|w|, (trace(R) - 1) / 2)`` with ``w = (R32 - R23, R13 - R31, R21 - R12) / 2`` the
    sine-scaled axis: equal to ``arccos((trace(R) - 1) / 2)`` for rotations, but accurate to machine
    precision at every angle (the arccos form loses about 1e-6 degrees near 0), and finite for slightly
    non-orthonormal estimates. Accepts (4, 4) transforms too (their rotation block is used). The relative
    rotation error of an estimate is ``rotation_angle(R_gt.T @ R_est)``. For tensors the gradient is
    undefined at exactly 0 degrees.

    Args:
        R: rotation matrix(ces) or transform(s) (orthonormality is not checked).
        degrees: degrees (default) or radians.

    Returns:
        Angle(s) in [0, 180] degrees: a numpy float64 scalar or (B,) array, or a tensor.

    Shape:
        - R: (3, 3), (4, 4), (B, 3, 3) or (B, 4, 4)
        - output: () or (B,)

    Example:
        >>> import numpy as np
        >>> round(float(rotation_angle(axis_angle_to_rotation([0.0, 0.0, np.pi / 2]))), 6)
        90.0
    """
    R = check_array(R, "R", kind="float")
    if R.ndim not in (2, 3) or tuple(R.shape[-2:]) not in ((3, 3), (4, 4)):
        raise ValueError(f"R must have shape (3, 3), (4, 4), (B, 3, 3) or (B, 4, 4), got {tuple(R.shape)}")
    degrees = check_bool(degrees, "degrees")
    if is_tensor(R):
        R = _float_tensor(R)
    xp = _xp(R)
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    wx = R[..., 2, 1] - R[..., 1, 2]
    wy = R[..., 0, 2] - R[..., 2, 0]
    wz = R[..., 1, 0] - R[..., 0, 1]
    sine = 0.5 * xp.sqrt(wx * wx + wy * wy + wz * wz)
    angle = xp.arctan2(sine, (tr - 1.0) / 2.0)
    if degrees:
        angle = angle * (180.0 / np.pi)
    if xp is np and angle.ndim == 0:
        return np.float64(angle)
    return angle


def project_to_rotation(M: Any) -> np.ndarray | torch.Tensor:
    """Nearest rotation matrix (in Frobenius norm) to ``M``: ``U diag(1, 1, det(U V^T)) V^T`` from ``M = U S V^T``.

    Repairs drifted rotations (e.g. after many float32 products) and turns any 3x3 estimate into a proper
    rotation (det +1). Computed in float64; tensors come back in their dtype, and the torch path is
    differentiable (the SVD gradient is unstable when singular values repeat).

    Args:
        M: real 3x3 matrix(ces).

    Returns:
        Rotation matrix(ces), numpy float64 or a tensor of M's dtype and device.

    Shape:
        - M: (3, 3) or (B, 3, 3)
        - output: same as M

    Example:
        >>> import numpy as np
        >>> R = project_to_rotation(np.diag([2.0, 1.0, 0.5]))
        >>> R
        array([[1., 0., 0.],
               [0., 1., 0.],
               [0., 0., 1.]])
    """
    M = _check_matrix(M, "M", 3)
    if is_tensor(M):
        import torch

        dtype = M.dtype
        U, _, Vh = torch.linalg.svd(M.double())
        d = torch.where(torch.linalg.det(U @ Vh) < 0, -1.0, 1.0).to(U.dtype)
        D = torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1)
        return ((U * D[..., None, :]) @ Vh).to(dtype)
    U, _, Vh = np.linalg.svd(M)
    d = np.where(np.linalg.det(U @ Vh) < 0, -1.0, 1.0)
    D = np.stack([np.ones_like(d), np.ones_like(d), d], -1)
    return (U * D[..., None, :]) @ Vh


def _axis_angle_to_rotation_impl(v):
    xp = _xp(v)
    theta2 = xp.sum(v * v, -1)
    small = theta2 < 1e-8
    theta = xp.sqrt(xp.where(small, xp.ones_like(theta2), theta2))
    # quaternion (cos(theta/2), sin(theta/2) * v / theta); series of sin(theta/2)/theta near 0
    k = xp.where(small, 0.5 - theta2 / 48.0, xp.sin(theta / 2.0) / theta)
    w = xp.where(small, 1.0 - theta2 / 8.0, xp.cos(theta / 2.0))
    q = xp.stack([w, v[..., 0] * k, v[..., 1] * k, v[..., 2] * k], -1)
    q = q / xp.sqrt(xp.sum(q * q, -1))[..., None]
    return _quaternion_to_rotation_impl(q)


def _axis_angle_to_rotation_np(v: np.ndarray) -> np.ndarray:
    return _axis_angle_to_rotation_impl(v)


def axis_angle_to_rotation(rotvec: Any) -> np.ndarray | torch.Tensor:
    """Rotation matrices from rotation vectors ``axis * angle`` (angle in radians, Rodrigues' formula).

    Args:
        rotvec: rotation vector(s); the zero vector is the identity.

    Returns:
        Rotation matrix(ces), numpy float64 or a tensor of rotvec's dtype (differentiable, also at zero).

    Shape:
        - rotvec: (3,) or (B, 3)
        - output: (3, 3) or (B, 3, 3)

    Example:
        >>> import numpy as np
        >>> R = axis_angle_to_rotation([0.0, 0.0, np.pi / 2])
        >>> np.round(R @ [1.0, 0.0, 0.0], 6) + 0.0
        array([0., 1., 0.])
    """
    rotvec = _check_vectors(rotvec, "rotvec", 3)
    return _axis_angle_to_rotation_impl(rotvec)


def rotation_to_axis_angle(R: Any) -> np.ndarray | torch.Tensor:
    """Rotation vectors ``axis * angle`` (radians, angle in [0, pi]) of rotation matrices.

    Computed from the canonical quaternion, so it is accurate near 0 and 180 degrees. At exactly 180 degrees
    the axis sign follows the quaternion's canonical sign.

    Args:
        R: rotation matrix(ces), checked to be orthonormal with det +1 (within 1e-5).

    Returns:
        Rotation vector(s), numpy float64 or a tensor of R's dtype.

    Shape:
        - R: (3, 3) or (B, 3, 3)
        - output: (3,) or (B, 3)

    Example:
        >>> import numpy as np
        >>> v = rotation_to_axis_angle(axis_angle_to_rotation([0.1, -0.2, 0.3]))
        >>> bool(np.allclose(v, [0.1, -0.2, 0.3]))
        True
    """
    R = _check_rotation(R, "R")
    q = _rotation_to_quaternion_impl(R)
    xp = _xp(q)
    v = q[..., 1:]
    w = q[..., 0]
    s2 = xp.sum(v * v, -1)
    small = s2 < 1e-12
    s = xp.sqrt(xp.where(small, xp.ones_like(s2), s2))
    # angle = 2 atan2(s, w); factor = angle / s, with the series 2/w (1 - s^2/(3 w^2)) near s = 0 (w ~ 1)
    factor = xp.where(small, 2.0 / w * (1.0 - s2 / (3.0 * w * w)), 2.0 * xp.arctan2(s, w) / s)
    return v * factor[..., None]
