"""Weighted Kabsch (orthogonal Procrustes by SVD): the rigid transform that best aligns paired points."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from .._array import is_tensor
from ..exceptions import DegenerateInputError
from ..validation import check_bool, check_points, check_same_device, check_scalar, check_weights

if TYPE_CHECKING:
    import torch

__all__ = ["kabsch"]

# Relative rank tolerance, in units of the input dtype's machine epsilon: the second singular value of the
# weighted centred points below ``_RANK_EPS * eps * first`` means collinear, the first below
# ``_RANK_EPS * eps * sqrt(sum w) * max |x|`` means coincident.
_RANK_EPS = 1000.0


def _degeneracy(sv: np.ndarray, scale: np.ndarray, eps: float) -> np.ndarray:
    """Per batch item: 0 fine, 1 coincident, 2 collinear, from singular values (B, 3) and scales (B,)."""
    tol = min(_RANK_EPS * eps, 1e-4)  # float16/bfloat16 inputs would otherwise flag almost everything
    out = np.zeros(sv.shape[0], dtype=np.int64)
    coincident = sv[:, 0] <= tol * scale
    collinear = ~coincident & (sv[:, 1] <= tol * sv[:, 0])
    out[coincident] = 1
    out[collinear] = 2
    return out


def _raise_degenerate(kind: np.ndarray, name: str, batched: bool, sv: np.ndarray) -> None:
    bad = np.flatnonzero(kind)
    if bad.size == 0:
        return
    i = int(bad[0])
    where = f"{name}[{i}]" if batched else name
    more = f" ({bad.size} of {kind.size} batch items are degenerate, first shown)" if batched and bad.size > 1 else ""
    what = "coincident (all weighted points at one place)" if kind[i] == 1 else "collinear"
    raise DegenerateInputError(
        f"{where} points are {what}: singular values of the weighted centred points are "
        f"{np.array2string(sv[i], precision=3)}, so the rotation is undetermined{more}; "
        "pass at least 3 non-collinear points with non-zero weight"
    )


def _kabsch_numpy(src: np.ndarray, tgt: np.ndarray, w: np.ndarray | None):
    """Unvalidated float64 core: (B, N, 3), (B, N, 3), (B, N) or None -> (B, 4, 4), degeneracy (B,) of source.

    Degeneracy codes: 0 fine, 1 coincident, 2 collinear (the result is then not meaningful).
    """
    if w is None:
        w = np.ones(src.shape[:2])
    wsum = w.sum(axis=1)
    cs = np.einsum("bn,bni->bi", w, src) / wsum[:, None]
    ct = np.einsum("bn,bni->bi", w, tgt) / wsum[:, None]
    xs = src - cs[:, None, :]
    xt = tgt - ct[:, None, :]
    H = np.einsum("bni,bn,bnj->bij", xs, w, xt)
    return _transform_from_moments(cs, ct, H)


def _transform_from_moments(cs: np.ndarray, ct: np.ndarray, H: np.ndarray) -> np.ndarray:
    """The Kabsch solution from weighted centroids (B, 3), (B, 3) and cross-covariance H (B, 3, 3) -> (B, 4, 4).

    ``R = V diag(1, 1, det(V U^T)) U^T`` from ``H = U S V^T`` (a proper rotation), ``t = ct - R cs``.
    """
    U, _, Vh = np.linalg.svd(H)
    V = Vh.swapaxes(-1, -2)
    Ut = U.swapaxes(-1, -2)
    d = np.where(np.linalg.det(V @ Ut) < 0, -1.0, 1.0)
    V = V * np.stack([np.ones_like(d), np.ones_like(d), d], -1)[:, None, :]
    R = V @ Ut
    t = ct - np.einsum("bij,bj->bi", R, cs)
    T = np.zeros((H.shape[0], 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    T[:, 3, 3] = 1.0
    return T


def _singular_values(x, w, xp):
    """Singular values (B, 3) of sqrt(w) * (x - weighted centroid), and scales (B,), as float64 numpy."""
    wsum = w.sum(-1)
    c = (w[..., None] * x).sum(-2) / wsum[..., None]
    xc = (x - c[..., None, :]) * xp.sqrt(w)[..., None]
    absx = (xp.abs(x) * (w > 0)[..., None]).reshape(x.shape[0], -1)
    if xp is np:
        return np.linalg.svd(xc, compute_uv=False), np.sqrt(wsum) * absx.max(-1)
    sv = xp.linalg.svdvals(xc)
    scale = xp.sqrt(wsum) * absx.amax(-1)
    return sv.cpu().numpy().astype(np.float64), scale.cpu().numpy().astype(np.float64)


def kabsch(source: Any, target: Any, weights: Any = None, *, weight_eps: float = 0.0,
           orthogonalize: bool = False) -> np.ndarray | torch.Tensor:
    """Weighted least-squares rigid transform ``T_target_source`` between paired points (Kabsch / Umeyama).

    Minimises ``sum_i w_i ||R source_i + t - target_i||^2`` over rotations ``R`` (det +1) and translations
    ``t``: weighted centroids, weighted cross-covariance ``H = sum_i w_i (s_i - s̄)(t_i - t̄)^T``, its SVD
    ``H = U S V^T`` and the reflection-safe ``R = V diag(1, 1, det(V U^T)) U^T``, ``t = t̄ - R s̄``.
    Points with zero weight are ignored exactly (as if removed).

    numpy inputs are computed and returned in float64. Tensor inputs are computed in float64 on their device
    and returned in their floating dtype (the promoted dtype of the tensor arguments among source and
    target; float64 when those are integer tensors); the torch path is differentiable with respect to
    source, target and weights. The SVD gradient divides by differences of singular values of ``H``, so it
    is unstable (large or NaN) for symmetric configurations with repeated singular values (e.g. points on a
    regular polygon or a sphere's symmetry);
    generic inputs are fine.

    Args:
        source: source points (rows paired with ``target``'s rows).
        target: target points.
        weights: non-negative weights, one per pair (None: all ones). Need not be normalised. A single (N,)
            vector applies to every batch item.
        weight_eps: 0 (exact weighted centroids), or the weights are divided by ``sum + weight_eps`` and used
            as they are (centroids ``sum_i w_i x_i``, slightly shrunk towards the origin): the form of CAST's and
            MT-PCR's ``weighted_svd`` (``weight_eps=1e-5``).
        orthogonalize: re-orthonormalise the columns of R by Gram-Schmidt, as the authors' code does at
            inference (a no-op up to rounding).

    Returns:
        ``T_target_source`` with ``target ≈ source @ R.T + t``.

    Shape:
        - source: (N, 3) or (B, N, 3)
        - target: same as source
        - weights: (N,) or (B, N)
        - output: (4, 4) or (B, 4, 4)

    Raises:
        ValueError: fewer than 3 points, mismatched shapes, NaN/inf, negative weights, fewer than 3 non-zero
            weights, tensors on different devices.
        DegenerateInputError: (a ValueError) the weighted source or target points are coincident or
            collinear, so the rotation is undetermined; for batches the message names the first bad item.

    Example:
        >>> import numpy as np
        >>> from pcreg.geometry import apply_transform, random_transform
        >>> src = np.random.default_rng(0).normal(size=(20, 3))
        >>> T = random_transform(rng=1)
        >>> bool(np.allclose(kabsch(src, apply_transform(src, T)), T))
        True
    """
    torch_mode = any(is_tensor(x) for x in (source, target, weights))
    if torch_mode:
        check_same_device(source=source, target=target, weights=weights)
    source = check_points(source, "source", batched=None, min_points=3)
    target = check_points(target, "target", batched=None, min_points=3)
    if tuple(source.shape) != tuple(target.shape):
        raise ValueError(
            f"source and target must have the same shape (row i of source pairs with row i of target), got "
            f"source {tuple(source.shape)} and target {tuple(target.shape)}; index them with the correspondences first"
        )
    batched = source.ndim == 3
    n = source.shape[-2]
    if weights is not None:
        weights = check_weights(weights, n, "weights")
        if weights.ndim == 2 and (not batched or weights.shape[0] != source.shape[0]):
            expected = f"({n},) or ({source.shape[0]}, {n})" if batched else f"({n},)"
            raise ValueError(f"weights must have shape {expected} to match source, got {tuple(weights.shape)}")

    weight_eps = check_scalar(weight_eps, "weight_eps", min=0.0)
    orthogonalize = check_bool(orthogonalize, "orthogonalize")
    if torch_mode:
        return _kabsch_torch(source, target, weights, batched, weight_eps, orthogonalize)

    src = source.reshape(-1, n, 3)
    tgt = target.reshape(-1, n, 3)
    B = src.shape[0]
    w = np.ones((B, n)) if weights is None else np.broadcast_to(weights, (B, n)).astype(np.float64)
    _check_weight_support(w > 0, batched)
    eps = float(np.finfo(np.float64).eps)
    for x, name in ((src, "source"), (tgt, "target")):
        sv, scale = _singular_values(x, w, np)
        _raise_degenerate(_degeneracy(sv, scale, eps), name, batched, sv)
    if weight_eps == 0 and not orthogonalize:
        T = _kabsch_numpy(src, tgt, w)
        return T if batched else T[0]
    if weight_eps > 0:  # the authors' form: weights / (sum + eps), used as they are
        w = w / (w.sum(axis=1, keepdims=True) + weight_eps)
        cs, ct = np.einsum("bn,bni->bi", w, src), np.einsum("bn,bni->bi", w, tgt)
    else:
        cs = np.einsum("bn,bni->bi", w, src) / w.sum(axis=1)[:, None]
        ct = np.einsum("bn,bni->bi", w, tgt) / w.sum(axis=1)[:, None]
    H = np.einsum("bni,bn,bnj->bij", src - cs[:, None, :], w, tgt - ct[:, None, :])
    T = _transform_from_moments(cs, ct, H)
    if orthogonalize:
        T[:, :3, :3] = _gram_schmidt(T[:, :3, :3], np)
        T[:, :3, 3] = ct - np.einsum("bij,bj->bi", T[:, :3, :3], cs)
    return T if batched else T[0]


def _gram_schmidt(R, xp):
    """Columns of R (B, 3, 3) re-orthonormalised in order (the authors' inference step)."""
    norm = (lambda v: xp.linalg.norm(v, axis=-1, keepdims=True)) if xp is np else \
        (lambda v: xp.linalg.norm(v, dim=-1, keepdim=True))
    c0, c1, c2 = R[..., 0], R[..., 1], R[..., 2]
    r0 = c0 / norm(c0)
    r1 = c1 - (c1 * r0).sum(-1, keepdims=True) * r0 if xp is np else c1 - (c1 * r0).sum(-1, keepdim=True) * r0
    r1 = r1 / norm(r1)
    if xp is np:
        r2 = c2 - (c2 * r0).sum(-1, keepdims=True) * r0 - (c2 * r1).sum(-1, keepdims=True) * r1
    else:
        r2 = c2 - (c2 * r0).sum(-1, keepdim=True) * r0 - (c2 * r1).sum(-1, keepdim=True) * r1
    r2 = r2 / norm(r2)
    return xp.stack([r0, r1, r2], -1)


def _check_weight_support(positive: np.ndarray, batched: bool) -> None:
    count = positive.sum(axis=-1)
    bad = np.flatnonzero(count < 3)
    if bad.size:
        i = int(bad[0])
        where = f"weights[{i}]" if batched and positive.shape[0] > 1 else "weights"
        raise ValueError(
            f"{where} has {int(count[i])} non-zero entr{'y' if count[i] == 1 else 'ies'}; at least 3 points with "
            "positive weight are needed to determine a rigid transform"
        )


def _kabsch_torch(source, target, weights, batched: bool, weight_eps: float = 0.0, orthogonalize: bool = False):
    import torch

    def out_dtype(*xs):
        dt = None
        for x in xs:
            if is_tensor(x) and x.is_floating_point():
                dt = x.dtype if dt is None else torch.promote_types(dt, x.dtype)
        return torch.float64 if dt is None else dt

    dtype = out_dtype(source, target)
    device = next(x.device for x in (source, target, weights) if is_tensor(x))
    in_eps = float(torch.finfo(dtype).eps)

    def f64(x):
        return torch.as_tensor(x, device=device).to(torch.float64)

    n = source.shape[-2]
    src = f64(source).reshape(-1, n, 3)
    tgt = f64(target).reshape(-1, n, 3)
    B = src.shape[0]
    w = torch.ones((B, n), dtype=torch.float64, device=device) if weights is None else f64(weights).expand(B, n)

    _check_weight_support((w.detach() > 0).cpu().numpy(), batched)
    with torch.no_grad():
        for x, name in ((src, "source"), (tgt, "target")):
            sv, scale = _singular_values(x.detach(), w.detach(), torch)
            _raise_degenerate(_degeneracy(sv, scale, in_eps), name, batched, sv)

    if weight_eps > 0:  # the authors' form: weights / (sum + eps), used as they are
        w = w / (w.sum(-1, keepdim=True) + weight_eps)
        cs = (w[..., None] * src).sum(-2)
        ct = (w[..., None] * tgt).sum(-2)
    else:
        wsum = w.sum(-1)
        cs = (w[..., None] * src).sum(-2) / wsum[:, None]
        ct = (w[..., None] * tgt).sum(-2) / wsum[:, None]
    xs = src - cs[:, None, :]
    xt = tgt - ct[:, None, :]
    H = torch.einsum("bni,bn,bnj->bij", xs, w, xt)
    U, _, Vh = torch.linalg.svd(H)
    V = Vh.transpose(-1, -2)
    Ut = U.transpose(-1, -2)
    with torch.no_grad():
        d = torch.where(torch.linalg.det(V @ Ut) < 0, -1.0, 1.0).to(torch.float64)
    D = torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1)
    R = (V * D[:, None, :]) @ Ut
    if orthogonalize:
        R = _gram_schmidt(R, torch)
    t = ct - (R @ cs[..., None])[..., 0]
    top = torch.cat([R, t[..., None]], -1)
    bottom = torch.zeros((B, 1, 4), dtype=torch.float64, device=device)
    bottom[..., 0, 3] = 1.0
    T = torch.cat([top, bottom], -2).to(dtype)
    return T if batched else T[0]
