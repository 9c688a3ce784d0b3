"""Joint augmentations of registration pairs that keep the ground truth exact.

Every augmentation is a callable ``aug(pair, rng) -> RegistrationPair`` (``rng`` a
``numpy.random.Generator``) that returns a new pair; the input is never modified. Moving the source by a
rigid (or scaling) map ``A`` turns ``T_target_source`` into ``T @ A^-1``; moving the target by ``B`` turns
it into ``B @ T``; so ``target ≈ source @ R.T + t`` still holds on the overlap after any of them (a pair
without a pose keeps ``T_target_source=None``).
Per-point ``extras`` (arrays keyed ``"source_*"`` / ``"target_*"`` with one row per point) follow the
points through crops and subsampling.

- :class:`RandomRotation` (Euler ranges, CAST style), :class:`RandomTransform` (uniform rotations, shifts),
  :class:`GaussianNoise`, :class:`UniformNoise`, :class:`RandomScale`, :class:`RandomCrop`,
  :class:`RandomSubsample`, :class:`Compose`;
- :data:`AUGMENTATION_PRESETS`: the training augmentations of CAST (3DMatch, KITTI) and GeoTransformer
  (3DMatch);
- :class:`AugmentedPairs`: a dataset wrapper, deterministic per ``(seed, epoch, index)``.

Examples:
    >>> import numpy as np
    >>> from pcreg.data import RegistrationPair
    >>> from pcreg.data.augment import AUGMENTATION_PRESETS, RandomRotation
    >>> pts = np.random.default_rng(0).random((50, 3))
    >>> pair = RegistrationPair(pts, pts, np.eye(4))
    >>> out = RandomRotation(roll=45, pitch=60, p=1.0)(pair, np.random.default_rng(0))
    >>> moved = out.source @ out.T_target_source[:3, :3].T + out.T_target_source[:3, 3]
    >>> bool(np.allclose(moved, out.target))
    True
    >>> sorted(AUGMENTATION_PRESETS)
    ['3dmatch', 'geotransformer_3dmatch', 'kitti']
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Sequence
from typing import Any, Callable

import numpy as np

from ..geometry import apply_transform, invert_transform, make_transform, random_transform
from ..validation import check_bool, check_option, check_random_state, check_scalar
from ._sequence import PairSequence, _seed_of
from .pair import RegistrationPair
from .scan_pairs import overlap_ratio

__all__ = [
    "RandomRotation",
    "RandomTransform",
    "GaussianNoise",
    "UniformNoise",
    "RandomScale",
    "RandomCrop",
    "RandomSubsample",
    "Compose",
    "AUGMENTATION_PRESETS",
    "AugmentedPairs",
    "euler_to_rotation",
]

_SIDES = ("source", "target", "either", "both")


# --------------------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------------------


def euler_to_rotation(roll: float, pitch: float, yaw: float, degrees: bool = True) -> np.ndarray:
    """Rotation ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``: roll about x first, then pitch about y, then yaw about z.

    Args:
        roll: angle about the x axis.
        pitch: angle about the y axis.
        yaw: angle about the z axis.
        degrees: unit of the angles (radians when False).

    Returns:
        (3, 3) float64 rotation matrix.

    Examples:
        >>> import numpy as np
        >>> from pcreg.data.augment import euler_to_rotation
        >>> euler_to_rotation(0, 0, 90).round(6) @ np.array([1.0, 0, 0])
        array([0., 1., 0.])
    """
    a = np.asarray([roll, pitch, yaw], dtype=float)
    if check_bool(degrees, "degrees"):
        a = np.deg2rad(a)
    cr, sr = math.cos(a[0]), math.sin(a[0])
    cp, sp = math.cos(a[1]), math.sin(a[1])
    cy, sy = math.cos(a[2]), math.sin(a[2])
    Rx = np.array([[1.0, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1.0, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
    return Rz @ Ry @ Rx


def _rng(rng: Any) -> np.random.Generator:
    try:
        return check_random_state(rng)
    except (TypeError, ValueError) as exc:
        raise type(exc)(str(exc).replace("random_state", "rng", 1)) from None


def _check_probability(p: Any) -> float:
    return check_scalar(p, "p", min=0.0, max=1.0)


def _check_angle_range(value: Any, name: str) -> tuple[float, float]:
    """A number ``a`` -> ``(-a, a)``; a pair ``(lo, hi)`` with ``-180 <= lo <= hi <= 180`` degrees."""
    if isinstance(value, numbers.Real) and not isinstance(value, bool):
        a = check_scalar(value, name, min=0.0, max=180.0)
        return -a + 0.0, a  # + 0.0: no negative zero
    try:
        lo, hi = value
    except (TypeError, ValueError):
        raise TypeError(
            f"{name} must be a number a (for the range (-a, a)) or a pair (low, high) in degrees, got {value!r}"
        ) from None
    lo = check_scalar(lo, f"{name}[0]", min=-180.0, max=180.0)
    hi = check_scalar(hi, f"{name}[1]", min=-180.0, max=180.0)
    if lo > hi:
        raise ValueError(f"{name} must have low <= high, got ({lo}, {hi}); e.g. {name}=({hi}, {lo})")
    return lo, hi


def _check_fraction_range(value: Any, name: str, *, low_open: bool = True) -> tuple[float, float]:
    try:
        lo, hi = value
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a pair (low, high), got {value!r}") from None
    lo = check_scalar(lo, f"{name}[0]", min=0.0, max=1.0, include_min=not low_open)
    hi = check_scalar(hi, f"{name}[1]", min=0.0, max=1.0, include_min=not low_open)
    if lo > hi:
        raise ValueError(f"{name} must have low <= high, got ({lo}, {hi})")
    return lo, hi


def _check_pair(pair: Any) -> RegistrationPair:
    if not isinstance(pair, RegistrationPair):
        raise TypeError(f"pair must be a RegistrationPair, got {type(pair).__name__}")
    return pair


def _sides(apply_to: str, rng: np.random.Generator) -> tuple[str, ...]:
    if apply_to == "both":
        return ("source", "target")
    if apply_to == "either":
        return ("source",) if rng.random() < 0.5 else ("target",)
    return (apply_to,)


def _move(pair: RegistrationPair, side: str, A: np.ndarray) -> RegistrationPair:
    """Pair with ``side``'s points mapped by the affine ``A`` (4x4) and the pose updated to match."""
    T = pair.T_target_source
    if side == "source":
        points = apply_transform(pair.source, A)
        T_new = None if T is None else T @ invert_transform(A)
        return dataclasses.replace(pair, source=points, T_target_source=_clean(T_new))
    points = apply_transform(pair.target, A)
    T_new = None if T is None else A @ T
    return dataclasses.replace(pair, target=points, T_target_source=_clean(T_new))


def _clean(T: np.ndarray | None) -> np.ndarray | None:
    if T is None:
        return None
    T = np.array(T, dtype=np.float64)
    T[3] = (0.0, 0.0, 0.0, 1.0)
    return T


def _rigid_about(R: np.ndarray, centre: np.ndarray) -> np.ndarray:
    return make_transform(R, centre - R @ centre)


def _take(pair: RegistrationPair, side: str, index: np.ndarray) -> RegistrationPair:
    """Keep the points ``index`` of ``side``, with their per-point extras."""
    points = getattr(pair, side)
    n = points.shape[0]
    extras = dict(pair.extras)
    for key, value in pair.extras.items():
        if key.startswith(f"{side}_") and isinstance(value, np.ndarray) and value.ndim >= 1 and value.shape[0] == n:
            extras[key] = value[index]
    return dataclasses.replace(pair, **{side: points[index]}, extras=extras)


def _update_overlap(pair: RegistrationPair, radius: float | None) -> RegistrationPair:
    """Recompute the overlap at ``radius`` (or the pair's ``extras["overlap_radius"]``), else set it to None."""
    r = radius if radius is not None else pair.extras.get("overlap_radius")
    if r is None or pair.T_target_source is None:
        return dataclasses.replace(pair, overlap=None)
    return dataclasses.replace(pair, overlap=overlap_ratio(pair.source, pair.target, pair.T_target_source, float(r)))


class _Augmentation:
    """Base: argument checks shared by the augmentations, a readable repr."""

    def __repr__(self) -> str:
        fields = ", ".join(f"{k}={v!r}" for k, v in vars(self).items())
        return f"{type(self).__name__}({fields})"

    def __call__(self, pair: RegistrationPair, rng: Any) -> RegistrationPair:  # pragma: no cover - abstract
        raise NotImplementedError


# --------------------------------------------------------------------------------------------------------
# augmentations
# --------------------------------------------------------------------------------------------------------


class RandomRotation(_Augmentation):
    """Rotate a cloud by random Euler angles, with probability ``p``; the pose follows.

    The rotation is ``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (:func:`euler_to_rotation`), each angle uniform in
    its range, about the origin of the cloud's frame (``center="origin"``, as CAST and GeoTransformer do) or
    about its centroid.

    Args:
        roll: range about x, degrees: a number ``a`` for ``(-a, a)`` or a pair ``(low, high)``.
        pitch: range about y, degrees.
        yaw: range about z, degrees.
        p: probability of rotating at all, in [0, 1].
        apply_to: ``"source"``, ``"target"``, ``"either"`` (one of them, at random) or ``"both"``
            (independent rotations).
        center: ``"origin"`` or ``"centroid"``.

    Raises:
        ValueError: ranges outside [-180, 180] or low > high, ``p`` outside [0, 1], unknown options.
        TypeError: wrong types.

    Examples:
        >>> from pcreg.data.augment import RandomRotation
        >>> cast_3dmatch = RandomRotation(roll=45, pitch=60, yaw=0, p=0.5)   # CAST's 3DMatch training
        >>> cast_kitti = RandomRotation(roll=1, pitch=1, yaw=180, p=0.5)     # CAST's KITTI training
        >>> cast_3dmatch.pitch
        (-60.0, 60.0)
    """

    def __init__(self, roll: Any = 0.0, pitch: Any = 0.0, yaw: Any = 0.0, *, p: float = 1.0,
                 apply_to: str = "source", center: str = "origin") -> None:
        self.roll = _check_angle_range(roll, "roll")
        self.pitch = _check_angle_range(pitch, "pitch")
        self.yaw = _check_angle_range(yaw, "yaw")
        self.p = _check_probability(p)
        self.apply_to = check_option(apply_to, "apply_to", _SIDES)
        self.center = check_option(center, "center", ("origin", "centroid"))

    def __call__(self, pair: RegistrationPair, rng: Any) -> RegistrationPair:
        pair = _check_pair(pair)
        rng = _rng(rng)
        if rng.random() >= self.p:
            return pair
        for side in _sides(self.apply_to, rng):
            R = euler_to_rotation(rng.uniform(*self.roll), rng.uniform(*self.pitch), rng.uniform(*self.yaw))
            centre = np.zeros(3) if self.center == "origin" else getattr(pair, side).mean(axis=0)
            pair = _move(pair, side, _rigid_about(R, centre))
        return pair


class RandomTransform(_Augmentation):
    """Move a cloud by a random rigid motion (:func:`pcreg.geometry.random_transform`); the pose follows.

    The rotation is uniform on SO(3) (``max_rotation=None``) or has a uniform axis and an angle uniform in
    ``[0, max_rotation]`` degrees, about the origin or the centroid; the translation is uniform in a ball of
    radius ``max_translation``.

    Args:
        max_rotation: None (uniform rotations) or the largest angle, degrees, in [0, 180].
        max_translation: radius of the translation ball, >= 0, in the points' unit.
        p: probability of moving at all, in [0, 1].
        apply_to: ``"source"``, ``"target"``, ``"either"`` or ``"both"`` (independent motions).
        center: ``"origin"`` or ``"centroid"``.

    Raises:
        ValueError: out-of-range arguments.

    Examples:
        >>> from pcreg.data.augment import RandomTransform
        >>> RandomTransform(apply_to="either").max_rotation is None     # GeoTransformer's full rotations
        True
    """

    def __init__(self, max_rotation: float | None = None, max_translation: float = 0.0, *, p: float = 1.0,
                 apply_to: str = "source", center: str = "origin") -> None:
        self.max_rotation = check_scalar(max_rotation, "max_rotation", min=0.0, max=180.0, allow_none=True)
        self.max_translation = check_scalar(max_translation, "max_translation", min=0.0)
        self.p = _check_probability(p)
        self.apply_to = check_option(apply_to, "apply_to", _SIDES)
        self.center = check_option(center, "center", ("origin", "centroid"))

    def __call__(self, pair: RegistrationPair, rng: Any) -> RegistrationPair:
        pair = _check_pair(pair)
        rng = _rng(rng)
        if rng.random() >= self.p:
            return pair
        for side in _sides(self.apply_to, rng):
            M = random_transform(rng, self.max_rotation, self.max_translation)
            if self.center == "centroid":
                c = getattr(pair, side).mean(axis=0)
                M[:3, 3] += c - M[:3, :3] @ c
            pair = _move(pair, side, M)
        return pair


class GaussianNoise(_Augmentation):
    """Add independent Gaussian noise to every coordinate (pose unchanged).

    Args:
        sigma: standard deviation, >= 0, in the points' unit.
        clip: None or the largest absolute noise per coordinate (> 0).
        apply_to: ``"source"``, ``"target"``, ``"either"`` or ``"both"``.

    Examples:
        >>> import numpy as np
        >>> from pcreg.data import RegistrationPair
        >>> from pcreg.data.augment import GaussianNoise
        >>> pair = RegistrationPair(np.zeros((5, 3)), np.zeros((5, 3)), np.eye(4))
        >>> out = GaussianNoise(0.01, clip=0.02)(pair, np.random.default_rng(0))
        >>> bool(np.abs(out.source).max() <= 0.02)
        True
    """

    def __init__(self, sigma: float, *, clip: float | None = None, apply_to: str = "both") -> None:
        self.sigma = check_scalar(sigma, "sigma", min=0.0)
        self.clip = check_scalar(clip, "clip", min=0.0, include_min=False, allow_none=True)
        self.apply_to = check_option(apply_to, "apply_to", _SIDES)

    def __call__(self, pair: RegistrationPair, rng: Any) -> RegistrationPair:
        pair = _check_pair(pair)
        rng = _rng(rng)
        for side in _sides(self.apply_to, rng):
            pts = getattr(pair, side)
            noise = rng.normal(0.0, self.sigma, pts.shape)
            if self.clip is not None:
                noise = np.clip(noise, -self.clip, self.clip)
            pair = dataclasses.replace(pair, **{side: pts + noise})
        return pair


class UniformNoise(_Augmentation):
    """Add independent noise uniform in ``[-amplitude, amplitude]`` to every coordinate (pose unchanged).

    GeoTransformer's 3DMatch training uses ``amplitude=0.0025`` (±2.5 mm), its KITTI training 0.005.

    Args:
        amplitude: half-width of the noise, >= 0, in the points' unit.
        apply_to: ``"source"``, ``"target"``, ``"either"`` or ``"both"``.

    Examples:
        >>> import numpy as np
        >>> from pcreg.data import RegistrationPair
        >>> from pcreg.data.augment import UniformNoise
        >>> pair = RegistrationPair(np.zeros((5, 3)), np.zeros((5, 3)), np.eye(4))
        >>> bool(np.abs(UniformNoise(0.0025)(pair, np.random.default_rng(0)).target).max() <= 0.0025)
        True
    """

    def __init__(self, amplitude: float, *, apply_to: str = "both") -> None:
        self.amplitude = check_scalar(amplitude, "amplitude", min=0.0)
        self.apply_to = check_option(apply_to, "apply_to", _SIDES)

    def __call__(self, pair: RegistrationPair, rng: Any) -> RegistrationPair:
        pair = _check_pair(pair)
        rng = _rng(rng)
        for side in _sides(self.apply_to, rng):
            pts = getattr(pair, side)
            pair = dataclasses.replace(pair, **{side: pts + rng.uniform(-self.amplitude, self.amplitude, pts.shape)})
        return pair


class RandomScale(_Augmentation):
    """Scale both clouds by factors uniform in ``[low, high]``; the ground truth stays exact.

    Isotropic (default): both clouds are scaled about the origin by one factor ``s``, so
    ``target ≈ source @ R.T + t`` becomes ``s target ≈ (s source) @ R.T + s t``: the rotation is kept and the
    translation scaled.

    ``per_axis=True``: one factor per axis, ``A = diag(s_x, s_y, s_z)``, applied to the target in its frame
    and to the source through the pose (``T^-1 A T``), as if the scanned object itself had been stretched
    before the two views were cut: ``T_target_source`` is unchanged and holds on every point, and the pair
    gets shapes no scan had (a shape augmentation; it needs the pair's pose). The overlap ratio is
    recomputed when the pair has one.

    ``extras["voxel_size"]`` and ``extras["overlap_radius"]``, when present, are scaled too (by the
    geometric mean of the factors when ``per_axis``).

    Args:
        low: smallest factor, > 0.
        high: largest factor, >= low.
        per_axis: draw one factor per axis (shape change) instead of one for all.
        p: probability of scaling at all, in [0, 1].

    Examples:
        >>> import numpy as np
        >>> from pcreg.data import RegistrationPair
        >>> from pcreg.data.augment import RandomScale
        >>> T = np.eye(4); T[:3, 3] = 1.0
        >>> pair = RegistrationPair(np.zeros((3, 3)), np.ones((3, 3)), T)
        >>> out = RandomScale(2.0, 2.0)(pair, np.random.default_rng(0))
        >>> out.T_target_source[:3, 3], out.target[0]
        (array([2., 2., 2.]), array([2., 2., 2.]))
        >>> out = RandomScale(0.5, 2.0, per_axis=True)(pair, np.random.default_rng(0))
        >>> bool(np.allclose(out.source @ T[:3, :3].T + T[:3, 3], out.target))
        True
    """

    def __init__(self, low: float = 0.8, high: float = 1.2, *, per_axis: bool = False, p: float = 1.0) -> None:
        self.low = check_scalar(low, "low", min=0.0, include_min=False)
        self.high = check_scalar(high, "high", min=0.0, include_min=False)
        if self.low > self.high:
            raise ValueError(f"low must be <= high, got low={self.low}, high={self.high}")
        self.per_axis = check_bool(per_axis, "per_axis")
        self.p = _check_probability(p)

    def __call__(self, pair: RegistrationPair, rng: Any) -> RegistrationPair:
        pair = _check_pair(pair)
        rng = _rng(rng)
        if self.per_axis and pair.T_target_source is None:
            raise ValueError("RandomScale(per_axis=True) needs the pair's T_target_source (it stretches the "
                             "target in its frame and the source through the pose); use per_axis=False")
        if rng.random() >= self.p:
            return pair
        if self.per_axis:
            return self._stretch(pair, rng.uniform(self.low, self.high, size=3))
        s = float(rng.uniform(self.low, self.high))
        T = None
        if pair.T_target_source is not None:
            T = pair.T_target_source.copy()
            T[:3, 3] *= s
        return dataclasses.replace(pair, source=pair.source * s, target=pair.target * s, T_target_source=T,
                                   extras=_scaled_lengths(pair.extras, s))

    @staticmethod
    def _stretch(pair: RegistrationPair, factors: np.ndarray) -> RegistrationPair:
        T = pair.T_target_source
        A = np.diag([*factors, 1.0])
        out = dataclasses.replace(pair, target=apply_transform(pair.target, A),
                                  source=apply_transform(pair.source, invert_transform(T) @ A @ T),
                                  extras=_scaled_lengths(pair.extras, float(np.prod(factors)) ** (1.0 / 3.0)))
        return out if pair.overlap is None else _update_overlap(out, None)


def _scaled_lengths(extras: dict, s: float) -> dict:
    """``extras`` with its lengths (``voxel_size``, ``overlap_radius``) multiplied by ``s``."""
    extras = dict(extras)
    for key in ("voxel_size", "overlap_radius"):
        if isinstance(extras.get(key), numbers.Real):
            extras[key] = extras[key] * s
    return extras


class RandomCrop(_Augmentation):
    """Cut each cloud by a random plane, keeping a random fraction of its points (pose unchanged).

    For each cloud a direction ``n`` is drawn uniformly on the sphere and a fraction ``f`` uniformly in
    ``keep``; the points with the smallest ``f`` share of ``points @ n`` stay (a half-space). The overlap is
    then recomputed with :func:`~pcreg.data.scan_pairs.overlap_ratio` at ``overlap_radius`` (default: the
    pair's ``extras["overlap_radius"]``), or set to None when no radius is known.

    Args:
        keep: ``(low, high)`` fractions of points kept, ``0 < low <= high <= 1``.
        apply_to: ``"source"``, ``"target"``, ``"either"`` or ``"both"`` (independent planes).
        p: probability of cropping at all, in [0, 1].
        overlap_radius: radius for the updated overlap; None: ``extras["overlap_radius"]`` if present.
        min_points: fewest points a cropped cloud keeps, >= 1.

    Examples:
        >>> import numpy as np
        >>> from pcreg.data import RegistrationPair
        >>> from pcreg.data.augment import RandomCrop
        >>> pts = np.random.default_rng(0).random((1000, 3))
        >>> out = RandomCrop(keep=(0.5, 0.5), overlap_radius=0.05)(RegistrationPair(pts, pts, np.eye(4)),
        ...                                                        np.random.default_rng(1))
        >>> out.source.shape, out.target.shape, out.overlap is not None
        ((500, 3), (500, 3), True)
    """

    def __init__(self, keep: tuple[float, float] = (0.7, 1.0), *, apply_to: str = "both", p: float = 1.0,
                 overlap_radius: float | None = None, min_points: int = 10) -> None:
        self.keep = _check_fraction_range(keep, "keep")
        self.apply_to = check_option(apply_to, "apply_to", _SIDES)
        self.p = _check_probability(p)
        self.overlap_radius = check_scalar(overlap_radius, "overlap_radius", min=0.0, include_min=False,
                                           allow_none=True)
        self.min_points = check_scalar(min_points, "min_points", kind=int, min=1)

    def __call__(self, pair: RegistrationPair, rng: Any) -> RegistrationPair:
        pair = _check_pair(pair)
        rng = _rng(rng)
        if rng.random() >= self.p:
            return pair
        for side in _sides(self.apply_to, rng):
            pts = getattr(pair, side)
            n = rng.standard_normal(3)
            n /= max(float(np.linalg.norm(n)), 1e-300)
            count = min(pts.shape[0], max(self.min_points, int(round(rng.uniform(*self.keep) * pts.shape[0]))))
            index = np.sort(np.argsort(pts @ n, kind="stable")[:count])
            pair = _take(pair, side, index)
        return _update_overlap(pair, self.overlap_radius)


class RandomSubsample(_Augmentation):
    """Keep at most ``max_points`` points of each cloud, drawn uniformly without replacement (pose unchanged).

    Clouds with at most ``max_points`` points are left as they are. The overlap is updated as by
    :class:`RandomCrop` when a cloud changed.

    Args:
        max_points: most points kept per cloud, >= 1.
        apply_to: ``"source"``, ``"target"``, ``"either"`` or ``"both"``.
        overlap_radius: radius for the updated overlap; None: ``extras["overlap_radius"]`` if present.

    Examples:
        >>> import numpy as np
        >>> from pcreg.data import RegistrationPair
        >>> from pcreg.data.augment import RandomSubsample
        >>> pts = np.random.default_rng(0).random((100, 3))
        >>> RandomSubsample(30)(RegistrationPair(pts, pts, np.eye(4)), np.random.default_rng(0)).source.shape
        (30, 3)
    """

    def __init__(self, max_points: int, *, apply_to: str = "both", overlap_radius: float | None = None) -> None:
        self.max_points = check_scalar(max_points, "max_points", kind=int, min=1)
        self.apply_to = check_option(apply_to, "apply_to", _SIDES)
        self.overlap_radius = check_scalar(overlap_radius, "overlap_radius", min=0.0, include_min=False,
                                           allow_none=True)

    def __call__(self, pair: RegistrationPair, rng: Any) -> RegistrationPair:
        pair = _check_pair(pair)
        rng = _rng(rng)
        changed = False
        for side in _sides(self.apply_to, rng):
            n = getattr(pair, side).shape[0]
            if n > self.max_points:
                pair = _take(pair, side, np.sort(rng.choice(n, self.max_points, replace=False)))
                changed = True
        return _update_overlap(pair, self.overlap_radius) if changed else pair


class Compose(_Augmentation):
    """Apply augmentations one after the other, with one generator.

    Args:
        augmentations: callables ``aug(pair, rng) -> RegistrationPair``.

    Examples:
        >>> from pcreg.data.augment import Compose, RandomRotation, UniformNoise
        >>> aug = Compose([RandomRotation(yaw=180), UniformNoise(0.0025)])
        >>> len(aug.augmentations)
        2
    """

    def __init__(self, augmentations: Sequence[Callable[[RegistrationPair, np.random.Generator], RegistrationPair]]):
        if callable(augmentations):
            augmentations = [augmentations]
        try:
            augmentations = tuple(augmentations)
        except TypeError:
            raise TypeError(f"augmentations must be a list of callables, got {type(augmentations).__name__}") from None
        for j, a in enumerate(augmentations):
            if not callable(a):
                raise TypeError(f"augmentations[{j}] must be a callable aug(pair, rng), got {type(a).__name__}")
        self.augmentations = augmentations

    def __call__(self, pair: RegistrationPair, rng: Any) -> RegistrationPair:
        rng = _rng(rng)
        for a in self.augmentations:
            pair = a(pair, rng)
        return pair


AUGMENTATION_PRESETS: dict[str, Compose] = {
    "3dmatch": Compose([RandomRotation(roll=45.0, pitch=60.0, yaw=0.0, p=0.5, apply_to="source")]),
    "kitti": Compose([RandomRotation(roll=1.0, pitch=1.0, yaw=180.0, p=0.5, apply_to="source")]),
    "geotransformer_3dmatch": Compose([RandomTransform(None, 0.0, apply_to="either"), UniformNoise(0.0025)]),
}
"""Training augmentations of published methods, by name.

- ``"3dmatch"``: CAST on 3DMatch: with probability 0.5 rotate the source by roll U(±45°), pitch U(±60°),
  yaw 0; no noise.
- ``"kitti"``: CAST on KITTI: with probability 0.5 rotate the source by yaw U(±180°), pitch and roll U(±1°);
  no noise.
- ``"geotransformer_3dmatch"``: GeoTransformer on 3DMatch: a uniform random rotation of the source or the
  target (probability 0.5 each), then uniform noise ±2.5 mm on both.
"""


class AugmentedPairs(PairSequence):
    """A dataset of pairs passed through an augmentation, deterministic per ``(seed, epoch, index)``.

    Item ``i`` is ``augmentation(dataset[i], numpy.random.default_rng([seed, epoch, i]))``: the same for a
    given epoch whatever the order of access or the number of workers, and different from one epoch to the
    next (call :meth:`set_epoch` at the start of each epoch, as with a distributed sampler). A
    ``DataLoader`` with ``persistent_workers=True`` keeps copies of the dataset in its workers, which do not
    see a later :meth:`set_epoch`: leave it False (the default) or rebuild the loader each epoch.

    Args:
        dataset: a sequence of :class:`RegistrationPair` (e.g. :class:`~pcreg.data.synthetic.SyntheticScenes`).
        augmentation: a callable ``aug(pair, rng)``, a list of them (composed) or a name of
            :data:`AUGMENTATION_PRESETS`.
        random_state: None (fresh entropy, fixed at construction), an int seed or a ``numpy.random.Generator``.

    Attributes:
        epoch: the current epoch (0 at construction).
        seed: the integer seed.

    Examples:
        >>> import numpy as np
        >>> from pcreg.data import RegistrationPair
        >>> from pcreg.data.augment import AugmentedPairs
        >>> pts = np.random.default_rng(0).random((20, 3))
        >>> data = AugmentedPairs([RegistrationPair(pts, pts, np.eye(4))], "3dmatch", random_state=0)
        >>> a = data[0].source; data.set_epoch(1)
        >>> len(data), data.epoch
        (1, 1)
    """

    def __init__(self, dataset: Any, augmentation: Any, random_state: Any = None) -> None:
        if not hasattr(dataset, "__getitem__") or not hasattr(dataset, "__len__"):
            raise TypeError(f"dataset must be a sequence of RegistrationPair, got {type(dataset).__name__}")
        if isinstance(augmentation, str):
            augmentation = AUGMENTATION_PRESETS[check_option(augmentation, "augmentation", AUGMENTATION_PRESETS)]
        elif not callable(augmentation):
            augmentation = Compose(augmentation)
        self.dataset = dataset
        self.augmentation = augmentation
        self.seed = _seed_of(random_state)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose augmentations the items get.

        Args:
            epoch: a non-negative integer.
        """
        self.epoch = check_scalar(epoch, "epoch", kind=int, min=0)

    def __len__(self) -> int:
        return len(self.dataset)

    def _make_pair(self, i: int) -> RegistrationPair:
        return self.augmentation(self.dataset[i], np.random.default_rng([self.seed, self.epoch, i]))

    def __repr__(self) -> str:
        return (
            f"AugmentedPairs({len(self)} pairs, augmentation={self.augmentation!r}, seed={self.seed}, "
            f"epoch={self.epoch})"
        )
