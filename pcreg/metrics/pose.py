"""Pose errors: relative rotation error, relative translation error, point RMSE and the 3DMatch RMSE.

All functions take numpy arrays or torch tensors (any device, any float dtype), compute in float64 on the
host, and return a Python ``float`` for one pair or a float64 numpy array of shape (B,) for a batch.
Transforms follow pcreg's convention ``target ≈ source @ R.T + t`` and must be rigid.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ._checks import _finite_or_raise, _host_float, as_rotations, as_transforms, broadcast_batch, finish
from ..geometry import _rotation_to_quaternion_impl
from ..validation import check_points

__all__ = ["rotation_error", "translation_error", "rmse", "rmse_3dmatch"]


def rotation_error(R_est: Any, R_gt: Any) -> float | np.ndarray:
    r"""Relative rotation error (RRE) in degrees.

    $\mathrm{RRE} = \frac{180}{\pi}\arccos\Big(\mathrm{clip}\big(\tfrac{1}{2}(\operatorname{tr}(R_{est}^\top R_{gt}) - 1), -1, 1\big)\Big)$,
    the angle of the rotation that takes the estimate to the ground truth, exactly as CAST and GeoTransformer
    compute it. The arccos form resolves angles down to about 1e-6 degree (two equal float64 rotations
    may give ~1e-6 rather than 0).

    Args:
        R_est: estimated rotation(s) (3, 3) or transform(s) (4, 4), optionally batched; numpy or torch.
        R_gt: ground-truth rotation(s) or transform(s), same conventions. A single one broadcasts against a
            batch.

    Returns:
        float for one pair; float64 numpy array (B,) when either input is batched.

    Shape:
        R_est, R_gt: (3, 3), (4, 4), (B, 3, 3) or (B, 4, 4).

    Raises:
        ValueError: wrong shape, NaN/inf, non-rotation (scaled, sheared, reflected), batch sizes that differ.

    Examples:
        >>> import numpy as np
        >>> c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
        >>> Rz30 = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        >>> round(rotation_error(Rz30, np.eye(3)), 6)
        30.0
    """
    Re, be = as_rotations(R_est, "R_est")
    Rg, bg = as_rotations(R_gt, "R_gt")
    (Re, Rg), batched = broadcast_batch((Re, be, "R_est"), (Rg, bg, "R_gt"))
    trace = np.einsum("bij,bij->b", Re, Rg)  # trace(R_est^T R_gt)
    cos = np.clip(0.5 * (trace - 1.0), -1.0, 1.0)
    return finish(np.degrees(np.arccos(cos)), batched)


def translation_error(T_est: Any, T_gt: Any) -> float | np.ndarray:
    r"""Relative translation error (RTE): $\mathrm{RTE} = \lVert t_{gt} - t_{est} \rVert_2$, in the input's units.

    Args:
        T_est: estimated rigid transform(s) (4, 4) or (B, 4, 4); numpy or torch.
        T_gt: ground-truth transform(s); a single one broadcasts against a batch.

    Returns:
        float for one pair; float64 numpy array (B,) when either input is batched.

    Shape:
        T_est, T_gt: (4, 4) or (B, 4, 4).

    Raises:
        ValueError: wrong shape (a 3x4 gets a padding hint, a transposed matrix a transpose hint), NaN/inf,
            non-rigid transform, batch sizes that differ.

    Examples:
        >>> import numpy as np
        >>> T = np.eye(4); T[:3, 3] = [3.0, 4.0, 0.0]
        >>> translation_error(T, np.eye(4))
        5.0
    """
    Te, be = as_transforms(T_est, "T_est")
    Tg, bg = as_transforms(T_gt, "T_gt")
    (Te, Tg), batched = broadcast_batch((Te, be, "T_est"), (Tg, bg, "T_gt"))
    return finish(np.linalg.norm(Tg[:, :3, 3] - Te[:, :3, 3], axis=1), batched)


def rmse(source: Any, T_est: Any, T_gt: Any) -> float | np.ndarray:
    r"""Root-mean-square distance between the source points moved by the estimate and by the ground truth.

    $\mathrm{RMSE} = \sqrt{\frac{1}{N}\sum_{i=1}^{N} \lVert T_{est}\,p_i - T_{gt}\,p_i \rVert^2}$ over the source
    points $p_i$ (ModelNet-style "RMSE under the ground truth"). For the 3DMatch benchmark's covariance form
    use `rmse_3dmatch`.

    Args:
        source: source points (N, 3), or (B, N, 3) with one cloud per pair.
        T_est: estimated rigid transform(s) (4, 4) or (B, 4, 4).
        T_gt: ground-truth transform(s) (4, 4) or (B, 4, 4).

    Returns:
        float for one pair; float64 numpy array (B,) when any input is batched (unbatched inputs broadcast).

    Shape:
        source: (N, 3) or (B, N, 3). T_est, T_gt: (4, 4) or (B, 4, 4).

    Raises:
        ValueError: wrong shapes (with a transpose hint), no points, NaN/inf, non-rigid transforms, batch sizes
            that differ.

    Examples:
        >>> import numpy as np
        >>> T = np.eye(4); T[:3, 3] = [0.0, 0.0, 0.5]
        >>> rmse(np.random.default_rng(0).normal(size=(10, 3)), T, np.eye(4))
        0.5
    """
    pts = _host_float(source, "source")
    pts = check_points(pts, "source", batched=None, min_points=1)
    bp = pts.ndim == 3
    pts = pts.reshape((-1,) + pts.shape[-2:])
    Te, be = as_transforms(T_est, "T_est")
    Tg, bg = as_transforms(T_gt, "T_gt")
    (pts, Te, Tg), batched = broadcast_batch((pts, bp, "source"), (Te, be, "T_est"), (Tg, bg, "T_gt"))
    dR = Te[:, :3, :3] - Tg[:, :3, :3]
    dt = Te[:, :3, 3] - Tg[:, :3, 3]
    diff = np.einsum("bnj,bij->bni", pts, dR) + dt[:, None, :]
    return finish(np.sqrt(np.mean(np.sum(diff * diff, axis=-1), axis=-1)), batched)


def _as_infos(info: Any, name: str = "info") -> tuple[np.ndarray, bool]:
    arr = _host_float(info, name)
    shape = tuple(arr.shape)
    if arr.ndim not in (2, 3) or shape[-2:] != (6, 6):
        raise ValueError(
            f"{name} must be the 6x6 information matrix of gt.info, shape (6, 6) or (B, 6, 6), got {shape}; "
            "read it with pcreg.metrics.read_gt_info"
        )
    if arr.ndim == 3 and shape[0] == 0:
        raise ValueError(f"{name} holds no matrices (shape {shape}); pass one per pair")
    _finite_or_raise(arr, name, "information matrix")
    flat = arr.reshape(-1, 6, 6)
    bad = flat[:, 0, 0] <= 0
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        where = "" if arr.ndim == 2 else f"[{i}]"
        raise ValueError(
            f"{name}{where}[0, 0] (the number of points behind the information matrix) must be > 0, "
            f"got {flat[i, 0, 0]}"
        )
    scale = np.abs(flat).max(axis=(1, 2))
    asym = np.abs(flat - flat.transpose(0, 2, 1)).max(axis=(1, 2))
    bad = asym > 1e-6 * scale
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        where = "" if arr.ndim == 2 else f"[{i}]"
        raise ValueError(
            f"{name}{where} must be symmetric (an information matrix), got max |S - S^T| = {asym[i]:.3g}; "
            "check that the 6 rows were read in order"
        )
    return flat, arr.ndim == 3


def rmse_3dmatch(T_est: Any, T_gt: Any, info: Any) -> float | np.ndarray:
    r"""The 3DMatch benchmark's RMSE, from the 6x6 information matrix of ``gt.info``.

    With $\Delta T = T_{gt}^{-1} T_{est}$, $\Delta t$ its translation and $q = (w, x, y, z)$ the unit
    quaternion of its rotation,

    $e = [\Delta t;\ q_{xyz}] \in \mathbb{R}^6,\qquad \mathrm{RMSE} = \sqrt{e^\top \Sigma\, e \,/\, \Sigma_{00}}$,

    where $\Sigma$ is the information matrix and $\Sigma_{00}$ its [0, 0] entry (the number of points it
    was accumulated over). This is the linearised RMSE of the fragment's points under the residual motion.
    The benchmark counts a pair as registered when RMSE < 0.2 m.

    **Quaternion sign.** $e^\top\Sigma e$ is *not* invariant to $q \to -q$: the $q_{xyz}^\top q_{xyz}$ block
    is, but the cross terms $2\,\Delta t^\top \Sigma_{tq}\, q_{xyz}$ change sign. pcreg canonicalises
    $w \ge 0$ (for $w = 0$, the first non-zero of $x, y, z$ positive), as nibabel's ``mat2quat`` does in
    Predator's and GeoTransformer's evaluation. CAST uses scipy's ``as_quat()`` without ``canonical=True``;
    scipy's conversion returns $w > 0$ whenever the residual rotation is under 90° (then $w$ is the largest
    component), so the two agree on every pair whose residual rotation is below 90°, which includes every
    pair that can pass the 0.2 m threshold in practice.

    Args:
        T_est: estimated rigid transform(s) (4, 4) or (B, 4, 4), mapping fragment j into fragment i.
        T_gt: ground-truth transform(s) from ``gt.log``.
        info: information matrix (6, 6) or (B, 6, 6) from ``gt.info`` (see `read_gt_info`).

    Returns:
        float for one pair; float64 numpy array (B,) when any input is batched (unbatched inputs broadcast).

    Shape:
        T_est, T_gt: (4, 4) or (B, 4, 4). info: (6, 6) or (B, 6, 6).

    Raises:
        ValueError: wrong shapes, NaN/inf, non-rigid transforms, a non-symmetric info or one with
            info[0, 0] <= 0, batch sizes that differ.

    Examples:
        >>> import numpy as np
        >>> info = np.diag([100.0, 100.0, 100.0, 4.0, 4.0, 4.0])
        >>> T = np.eye(4); T[:3, 3] = [0.3, 0.0, 0.4]
        >>> round(rmse_3dmatch(T, np.eye(4), info), 6)
        0.5
    """
    Te, be = as_transforms(T_est, "T_est")
    Tg, bg = as_transforms(T_gt, "T_gt")
    S, bs = _as_infos(info, "info")
    (Te, Tg, S), batched = broadcast_batch((Te, be, "T_est"), (Tg, bg, "T_gt"), (S, bs, "info"))
    Rg_t = Tg[:, :3, :3].transpose(0, 2, 1)
    dR = Rg_t @ Te[:, :3, :3]
    dt = np.einsum("bij,bj->bi", Rg_t, Te[:, :3, 3] - Tg[:, :3, 3])
    q = _rotation_to_quaternion_impl(dR)  # unchecked: T_est, T_gt passed RIGID_ATOL above
    e = np.concatenate([dt, q[:, 1:]], axis=1)
    quad = np.einsum("bi,bij,bj->b", e, S, e) / S[:, 0, 0]
    return finish(np.sqrt(np.maximum(quad, 0.0)), batched)
