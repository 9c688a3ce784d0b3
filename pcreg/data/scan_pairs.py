"""Registration pairs cut from real scans: :class:`ScanPairs` and :func:`overlap_ratio`.

One real scan yields as many registration pairs as wanted: two partial, overlapping views of it, each
resampled on its own (no point is shared), with Gaussian noise and a random rigid motion of the source,
the ground-truth pose recorded exactly and the overlap measured. The generator is seeded and indexable:
pair ``i`` depends only on ``(random_state, i)``.

Examples:
    >>> import numpy as np
    >>> from pcreg.data.scan_pairs import ScanPairs
    >>> grid = np.stack(np.meshgrid(np.arange(60.0), np.arange(60.0), [0.0]), -1).reshape(-1, 3)
    >>> scan = grid + np.random.default_rng(0).normal(0, 0.05, grid.shape)
    >>> pairs = ScanPairs(scan, num_pairs=3, random_state=0)
    >>> len(pairs), 0.3 <= pairs[0].overlap <= 0.9
    (3, True)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._array import to_numpy
from ..geometry import apply_transform, invert_transform, random_rotation, random_transform
from ..ops import grid_subsample, knn, radius_neighbors
from ..validation import check_option, check_points, check_scalar, check_transform
from ._sequence import PairSequence, _seed_of
from .pair import RegistrationPair

__all__ = ["ScanPairs", "overlap_ratio"]

MIN_CLOUD_POINTS = 100
"""Fewest distinct points a scan must have."""
MIN_VIEW_POINTS = 10
"""Fewest points a view may have."""

_SPACING_FACTOR = 2.0  # default voxel_size = 2 x median nearest-neighbour spacing of the scan
_NOISE_FACTOR = 0.2  # default noise sigma = 0.2 x voxel_size (3DMatch: 0.005 m noise at 0.025 m voxels)
_OVERLAP_FACTOR = 1.5  # default overlap radius = 1.5 x voxel_size (3DMatch: 0.0375 m at 0.025 m voxels)
_VIEW_FRACTION = (0.25, 0.5)  # default view size, as a fraction of the resampled half of the scan
_SPACING_QUERIES = 20000  # points used to estimate the spacing of a large scan
_BISECTION_STEPS = 30
_NEIGHBORS = 16  # neighbours kept per point to evaluate overlaps during the search
_CROP_TOLERANCE = 0.01  # how close to its target overlap a pair is cut
_VISIBILITY_ROUNDS = 2
_VISIBILITY_TOLERANCE = 0.05  # overlaps after hidden point removal are coarser to steer
_HPR_EXPONENT = 2.0  # hidden point removal: flipping sphere radius = 10**2 x the farthest point


def overlap_ratio(source: Any, target: Any, T_target_source: Any, radius: float) -> float:
    """Fraction of the source points that have a target point within ``radius`` under the ground truth.

    This is the 3DMatch-style overlap of a pair: the source is moved into the target frame by
    ``T_target_source`` and a source point counts as overlapping when its nearest target point is at
    distance ``<= radius``. It is asymmetric (swap the clouds and invert the pose for the other direction).
    Computed exactly with :func:`pcreg.ops.knn`, in float64.

    Args:
        source: source points.
        target: target points.
        T_target_source: ground-truth pose, ``target ≈ source @ R.T + t``; None for the identity.
        radius: distance threshold, > 0, in the points' unit (3DMatch: 0.0375 m, 1.5 x its 0.025 m voxels).

    Returns:
        The overlap ratio, a float in [0, 1].

    Shape:
        - source: (N, 3), target: (M, 3) (numpy or torch)
        - T_target_source: (4, 4)

    Raises:
        ValueError: empty, misshaped or non-finite points, a non-rigid transform, a non-positive radius.

    Examples:
        >>> import numpy as np
        >>> from pcreg.data.scan_pairs import overlap_ratio
        >>> source = np.array([[0.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0], [9.0, 0, 0]])
        >>> T = np.eye(4); T[0, 3] = 1.0                  # the target is the source shifted by +1 in x
        >>> overlap_ratio(source, source[:2] + [1.0, 0, 0], T, radius=0.1)
        0.5
    """
    source = check_points(to_numpy(source)[0], "source")
    target = check_points(to_numpy(target)[0], "target")
    radius = check_scalar(radius, "radius", min=0.0, include_min=False)
    if T_target_source is not None:
        T = check_transform(to_numpy(T_target_source)[0], "T_target_source")
        source = apply_transform(source, T)
    _, dist = knn(source, target, 1)
    return float(np.count_nonzero(dist[:, 0] <= radius) / source.shape[0])


@dataclass(frozen=True)
class _Scan:
    """A validated scan with its derived scales."""

    name: str
    points: np.ndarray  # (N, 3) distinct points, first occurrences in input order
    voxel_size: float
    noise: float
    overlap_radius: float
    axes: np.ndarray  # (3, 3) principal axes scaled by the standard deviations (columns)
    centroid: np.ndarray
    diameter: float
    num_voxels: int  # voxels of the whole scan at voxel_size: an upper bound on a view's size


@dataclass
class _Candidate:
    """Two views (indices into the two resampled halves) and their overlap."""

    error: float
    overlap: float
    source: np.ndarray
    target: np.ndarray
    attempt: int
    separation: float = 0.0


class ScanPairs(PairSequence):
    """A seeded dataset of registration pairs cut from real scans.

    Each pair is made from one scan in six steps:

    1. **Split** the scan's points at random into two disjoint halves, one for each view, so no measured
       point can appear in both.
    2. **Resample** each half on its own voxel grid (edge ``voxel_size``, randomly rotated, barycentres)
       and add Gaussian **noise** of standard deviation ``noise``.
    3. **Cut two partial views.** ``view="crop"``: the source view is the ``n_s`` points of its half
       nearest to a centre ``c - s d / 2``, the target view the ``n_t`` points of the other half nearest
       to ``c + s d / 2``, with ``c`` a random scan point and ``d`` a random direction drawn along the scan's
       spread (flat scans are cut sideways, not through their thin axis). ``view="visibility"``: the same
       crops, then hidden point removal (Katz, Tal and Basri, 2007) from a virtual camera above each crop,
       both cameras on the same side of the surface (outside the scan where that is clear, tilted by about
       20 degrees); it models self-occlusion, leaves views smaller than their crops, and is slower (two
       convex hulls per try).
    4. **Hit an overlap.** A target overlap is drawn uniformly in ``overlap_range`` and the separation
       ``s`` is found by bisection so the overlap lands within 0.01 of it (0.05 with visibility, whose crop
       goal is corrected once by what the hidden points changed): overlaps spread over the whole range,
       not only where rejection sampling would put them. A geometry that cannot reach it (views too
       different in size, a scan too small to separate them) is redrawn, up to ``max_attempts`` times;
       the in-range geometry closest to the target is kept, and if none was in range a ``ValueError``
       says what to change.
    5. **Move the source** by a random rigid motion: a rotation of up to ``max_rotation`` degrees about
       the source view's centroid (uniform axis, uniform angle) and a translation of that centroid, uniform
       in a ball of radius ``max_translation``. The target keeps the scan's frame. ``T_target_source`` is
       the exact inverse of that motion, so ``target ≈ source @ R.T + t`` on the overlap.
    6. **Record** the overlap, :func:`overlap_ratio` of the final clouds at ``overlap_radius``: the fraction
       of source points with a target point within ``overlap_radius`` under the ground truth (3DMatch
       style). The points of each view are shuffled.

    Pair ``i`` is drawn from its own generator ``numpy.random.default_rng([seed, i])``, so it is the same
    whether or not other pairs were generated, in any order, and whatever the number of numba threads.
    Nothing is cached: a pair is computed on each access (about 50 ms for a 70k-point scan with crops).

    Args:
        clouds: one scan (an (N, 3) array), a list of scans, or a dict ``name -> scan``. Duplicate points
            are dropped; each scan needs at least 100 distinct points. With several scans, each pair picks
            one at random.
        num_pairs: number of pairs, >= 1.
        overlap_range: ``(low, high)`` with ``0 < low < high <= 1``: accepted overlap ratios.
        voxel_size: edge of the resampling voxels, in the scans' unit; None: twice the median
            nearest-neighbour spacing of each scan (so each half is genuinely resampled).
        noise: standard deviation of the Gaussian noise added to every coordinate, >= 0, in the scans'
            unit; None: 0.2 x voxel_size (3DMatch's ratio of noise to voxel size).
        max_rotation: largest rotation angle of the source's motion, in degrees, in [0, 180].
        max_translation: largest translation of the source's motion, >= 0; None: the source view's RMS
            radius (distance of its points from its centroid), so it moves by up to about its own size.
        view: ``"crop"`` or ``"visibility"`` (see step 3).
        points_per_view: ``(min, max)`` number of points of each view (each drawn uniformly, min >= 10);
            None: each view takes between 25% and 50% of its resampled half of the scan. With
            ``view="visibility"`` these are the sizes of the crops, before hidden points are removed.
        overlap_radius: radius of the overlap ratio; None: 1.5 x voxel_size (3DMatch: 3.75 cm at 2.5 cm).
        max_attempts: geometries tried per pair before giving up, >= 1.
        random_state: None (fresh entropy, fixed at construction), an int seed, or a
            ``numpy.random.Generator`` (a seed is drawn from it once, at construction).
        names: names of the scans when ``clouds`` is a list (default ``"scan0"``, ``"scan1"``, ... or
            ``"scan"`` for a single array); pairs are named ``"<scan name>:<index>"``.

    Attributes:
        cloud_names: tuple of the scans' names.
        voxel_sizes: tuple of each scan's voxel size.
        noise_sigmas: tuple of each scan's noise standard deviation.
        overlap_radii: tuple of each scan's overlap radius.
        seed: the integer seed the pairs derive from.

    Shape:
        Each item is a :class:`RegistrationPair` with source (N, 3) and target (M, 3) float64 points, a
        (4, 4) ``T_target_source``, its ``overlap`` and ``extras`` (``"cloud"``, ``"voxel_size"``,
        ``"noise"``, ``"overlap_radius"``, ``"target_overlap"``, ``"attempts"``, ``"view"``).

    Raises:
        ValueError: bad parameter values or scans (too few points, NaN/inf, misshaped); on access, a scan
            that cannot produce the asked overlap or view size, with the parameter to change.
        TypeError: wrong argument types.

    Examples:
        >>> import numpy as np
        >>> from pcreg.data import load_lidar_pair
        >>> from pcreg.data.scan_pairs import ScanPairs
        >>> scan = load_lidar_pair().target
        >>> pairs = ScanPairs(scan, num_pairs=4, overlap_range=(0.4, 0.8), random_state=0)
        >>> pair = pairs[2]
        >>> bool(0.4 <= pair.overlap <= 0.8), pair.name
        (True, 'scan:2')
        >>> again = ScanPairs(scan, num_pairs=4, overlap_range=(0.4, 0.8), random_state=0)
        >>> np.array_equal(again[2].source, pair.source)  # pair i depends only on (random_state, i)
        True
    """

    def __init__(
        self,
        clouds: Any,
        *,
        num_pairs: int,
        overlap_range: tuple[float, float] = (0.3, 0.9),
        voxel_size: float | None = None,
        noise: float | None = None,
        max_rotation: float = 180.0,
        max_translation: float | None = None,
        view: str = "crop",
        points_per_view: tuple[int, int] | None = None,
        overlap_radius: float | None = None,
        max_attempts: int = 20,
        random_state: Any = None,
        names: Sequence[str] | None = None,
    ) -> None:
        self.num_pairs = check_scalar(num_pairs, "num_pairs", kind=int, min=1)
        self.overlap_range = _check_overlap_range(overlap_range)
        self.voxel_size = check_scalar(voxel_size, "voxel_size", min=0.0, include_min=False, allow_none=True)
        self.noise = check_scalar(noise, "noise", min=0.0, allow_none=True)
        self.max_rotation = check_scalar(max_rotation, "max_rotation", min=0.0, max=180.0)
        self.max_translation = check_scalar(max_translation, "max_translation", min=0.0, allow_none=True)
        self.view = check_option(view, "view", ("crop", "visibility"))
        self.points_per_view = _check_points_per_view(points_per_view)
        self.overlap_radius = check_scalar(
            overlap_radius, "overlap_radius", min=0.0, include_min=False, allow_none=True
        )
        self.max_attempts = check_scalar(max_attempts, "max_attempts", kind=int, min=1)
        self.random_state = random_state
        self.seed = _seed_of(random_state)
        self._scans = tuple(self._prepare(name, cloud) for name, cloud in _named_clouds(clouds, names))
        self.cloud_names = tuple(s.name for s in self._scans)
        self.voxel_sizes = tuple(s.voxel_size for s in self._scans)
        self.noise_sigmas = tuple(s.noise for s in self._scans)
        self.overlap_radii = tuple(s.overlap_radius for s in self._scans)

    # ----------------------------------------------------------------------------------------------------
    # Sequence protocol
    # ----------------------------------------------------------------------------------------------------

    def __len__(self) -> int:
        return self.num_pairs


    def __repr__(self) -> str:
        return (
            f"ScanPairs({len(self._scans)} scan(s) {list(self.cloud_names)}, num_pairs={self.num_pairs}, "
            f"overlap_range={self.overlap_range}, view={self.view!r}, seed={self.seed})"
        )

    # ----------------------------------------------------------------------------------------------------
    # construction
    # ----------------------------------------------------------------------------------------------------

    def _prepare(self, name: str, cloud: Any) -> _Scan:
        label = f"clouds[{name!r}]"
        pts = check_points(to_numpy(cloud)[0], label)
        _, first = np.unique(pts, axis=0, return_index=True)
        pts = np.ascontiguousarray(pts[np.sort(first)])
        if pts.shape[0] < MIN_CLOUD_POINTS:
            raise ValueError(
                f"{label} has {pts.shape[0]} distinct point(s); at least {MIN_CLOUD_POINTS} are needed to cut "
                "two views from it: pass a denser scan"
            )
        centroid = pts.mean(axis=0)
        eigval, eigvec = np.linalg.eigh(np.cov((pts - centroid).T))
        axes = eigvec * np.sqrt(np.maximum(eigval, 0.0))
        diameter = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
        if self.voxel_size is None:
            step = max(1, -(-pts.shape[0] // _SPACING_QUERIES))
            _, dist = knn(pts[::step], pts, 2)
            voxel = _SPACING_FACTOR * float(np.median(dist[:, 1]))
        else:
            voxel = self.voxel_size
        if voxel * 4 > diameter:
            raise ValueError(
                f"voxel_size {voxel:.6g} is too large for {label}, whose diameter is {diameter:.6g}: "
                "pass a voxel_size of at most a tenth of the scan's size"
            )
        num_voxels = int(grid_subsample(pts, voxel).points.shape[0])
        if self.points_per_view is not None and self.points_per_view[0] > num_voxels:
            raise ValueError(
                f"points_per_view={self.points_per_view} asks for at least {self.points_per_view[0]} points per "
                f"view, but {label} resampled at voxel_size={voxel:.6g} has only {num_voxels} points "
                "(each view comes from half of them): lower points_per_view or voxel_size"
            )
        noise = _NOISE_FACTOR * voxel if self.noise is None else self.noise
        radius = _OVERLAP_FACTOR * voxel if self.overlap_radius is None else self.overlap_radius
        return _Scan(name, pts, voxel, noise, radius, axes, centroid, diameter, num_voxels)

    # ----------------------------------------------------------------------------------------------------
    # one pair
    # ----------------------------------------------------------------------------------------------------

    def _make_pair(self, i: int) -> RegistrationPair:
        rng = np.random.default_rng([self.seed, i])
        k = int(rng.integers(len(self._scans))) if len(self._scans) > 1 else 0
        scan = self._scans[k]
        lo, hi = self.overlap_range
        goal = float(rng.uniform(lo, hi))
        tol = min(_CROP_TOLERANCE if self.view == "crop" else _VISIBILITY_TOLERANCE, 0.1 * (hi - lo))

        # 1-2: disjoint halves, each resampled on its own randomly rotated grid, then noise
        half = rng.random(scan.points.shape[0]) < 0.5
        src_pool = _resample(scan.points[half], scan.voxel_size, scan.noise, rng)
        tgt_pool = _resample(scan.points[~half], scan.voxel_size, scan.noise, rng)
        sizes = self._size_range(scan, min(src_pool.shape[0], tgt_pool.shape[0]))
        # the nearest target-half points within the overlap radius of every source-half point: the overlap of
        # any two views is then a table lookup (the recorded overlap is recomputed exactly at the end)
        nbrs = radius_neighbors(src_pool, tgt_pool, scan.overlap_radius, _NEIGHBORS)

        # 3-4: views, redrawn until the overlap is within tol of the goal (or the attempts run out); the best
        # candidate is finished, and kept if its exact overlap is in range
        best: _Candidate | None = None
        for attempt in range(1, self.max_attempts + 1):
            for cand in self._attempt(scan, src_pool, tgt_pool, nbrs, sizes, goal, tol, rng, attempt):
                if lo <= cand.overlap <= hi and (best is None or cand.error < best.error):
                    best = cand
            if best is not None and (best.error <= tol or attempt == self.max_attempts):
                pair = self._finish(i, scan, src_pool[best.source], tgt_pool[best.target], goal, best.attempt, rng)
                if lo <= pair.overlap <= hi:
                    return pair
                best = None
        raise ValueError(
            f"ScanPairs could not cut pair {i} from scan {scan.name!r} with an overlap in "
            f"overlap_range={self.overlap_range} in {self.max_attempts} attempts (target {goal:.3f}): "
            "widen overlap_range, raise max_attempts, give larger views (points_per_view), or lower "
            "noise or voxel_size (high overlaps need overlap_radius well above the noise)"
        )

    def _finish(self, i, scan, source, target, goal, attempt, rng) -> RegistrationPair:
        """Steps 5-6: shuffle the views, move the source, record the exact pose and the overlap."""
        source = source[rng.permutation(source.shape[0])]
        target = target[rng.permutation(target.shape[0])]
        source, motion = _move_source(source, rng, self.max_rotation, self.max_translation)
        T = invert_transform(motion)
        extras = {
            "cloud": scan.name,
            "voxel_size": scan.voxel_size,
            "noise": scan.noise,
            "overlap_radius": scan.overlap_radius,
            "target_overlap": goal,
            "attempts": attempt,
            "view": self.view,
        }
        overlap = overlap_ratio(source, target, T, scan.overlap_radius)
        return RegistrationPair(source, target, T, name=f"{scan.name}:{i}", overlap=overlap, extras=extras)

    def _size_range(self, scan: _Scan, pool: int) -> tuple[int, int] | None:
        """Bounds of the view sizes for halves of ``pool`` points (None: the default fractions)."""
        if self.points_per_view is None:
            if pool * _VIEW_FRACTION[0] < MIN_VIEW_POINTS:
                raise ValueError(
                    f"scan {scan.name!r} resampled at voxel_size={scan.voxel_size:.6g} leaves only {pool} points "
                    f"per half, too few for views of {MIN_VIEW_POINTS}+ points: lower voxel_size"
                )
            return None
        low, high = self.points_per_view
        if low > pool:
            raise ValueError(
                f"points_per_view={self.points_per_view} asks for at least {low} points per view, but half of scan "
                f"{scan.name!r} resampled at voxel_size={scan.voxel_size:.6g} has only {pool} points: lower "
                "points_per_view or voxel_size"
            )
        return low, min(high, pool)

    def _draw_size(self, sizes: tuple[int, int] | None, pool: int, rng: np.random.Generator) -> int:
        if sizes is None:
            return max(MIN_VIEW_POINTS, int(round(rng.uniform(*_VIEW_FRACTION) * pool)))
        return int(rng.integers(sizes[0], sizes[1] + 1))

    def _attempt(self, scan, src_pool, tgt_pool, nbrs, sizes, goal, tol, rng, attempt):
        """Draw one view geometry and search its separation; yields the candidates evaluated."""
        c = src_pool[rng.integers(src_pool.shape[0])]
        d = scan.axes @ rng.standard_normal(3)
        d /= max(np.linalg.norm(d), 1e-300)
        n_s = self._draw_size(sizes, src_pool.shape[0], rng)
        n_t = self._draw_size(sizes, tgt_pool.shape[0], rng)
        if n_t < n_s and goal > n_t / n_s:  # a larger source than target caps the overlap near n_t / n_s
            n_s, n_t = n_t, n_s
        mask = np.zeros(tgt_pool.shape[0] + 1, dtype=bool)  # last entry: radius_neighbors' padding

        def overlap_of(src: np.ndarray, tgt: np.ndarray) -> float:
            mask[:] = False
            mask[tgt] = True
            return float(np.count_nonzero(mask[nbrs[src]].any(axis=1)) / src.size)

        def crops(s):
            return _nearest(src_pool, c - 0.5 * s * d, n_s), _nearest(tgt_pool, c + 0.5 * s * d, n_t)

        if self.view == "crop":
            yield from _bisect(crops, overlap_of, goal, tol, 2.0 * scan.diameter, attempt)
            return

        # visibility: the crops, then hidden point removal from a camera above each crop (same side)
        crop = _nearest(src_pool, c, n_s)
        local = src_pool[crop] - src_pool[crop].mean(axis=0)
        up = np.linalg.eigh(local.T @ local)[1][:, 0]  # the crop's normal
        away = c - scan.centroid
        lean = float(up @ away) / max(float(np.linalg.norm(away)), 1e-300)
        if abs(lean) > 0.3:  # look from outside the scan when that side is clear
            up = up * np.sign(lean)
        elif rng.random() < 0.5:
            up = -up
        side = rng.standard_normal(3)
        side -= (side @ up) * up
        up = up + 0.4 * side / max(float(np.linalg.norm(side)), 1e-300)  # tilt the view by about 20 degrees
        up /= np.linalg.norm(up)
        height = 1.5 * float(np.sqrt((local**2).sum(axis=1).max()))

        # bisect the cheap crop overlap, then correct its goal by what hidden point removal changed
        crop_goal = goal
        for _ in range(_VISIBILITY_ROUNDS):
            search = _bisect(crops, overlap_of, crop_goal, _CROP_TOLERANCE, 2.0 * scan.diameter, attempt)
            s = min(search, key=_error).separation
            src, tgt = crops(s)
            src = src[_hidden_point_removal(src_pool[src], c - 0.5 * s * d + height * up)]
            tgt = tgt[_hidden_point_removal(tgt_pool[tgt], c + 0.5 * s * d + height * up)]
            if min(src.size, tgt.size) < MIN_VIEW_POINTS:
                return
            ov = overlap_of(src, tgt)
            yield _Candidate(abs(ov - goal), ov, src, tgt, attempt, s)
            if abs(ov - goal) <= tol:
                return
            crop_goal = float(np.clip(crop_goal + (goal - ov), 0.0, 1.0))


def _error(cand: _Candidate) -> float:
    return cand.error


def _bisect(views, overlap_of, goal, tol, s_max, attempt):
    """Bisection on the separation ``s`` in [0, s_max] (overlap falls as ``s`` grows); yields candidates."""

    def evaluate(s):
        src, tgt = views(s)
        ov = overlap_of(src, tgt)
        return _Candidate(abs(ov - goal), ov, src, tgt, attempt, s)

    near = evaluate(0.0)
    yield near
    if near.overlap < goal - tol or near.error <= tol:  # unreachable from this geometry, or already there
        return
    far = evaluate(s_max)
    yield far
    if far.overlap > goal + tol:
        return
    a, b = 0.0, s_max
    for _ in range(_BISECTION_STEPS):
        mid = 0.5 * (a + b)
        cand = evaluate(mid)
        yield cand
        if cand.error <= tol:
            return
        if cand.overlap > goal:
            a = mid
        else:
            b = mid


def _nearest(points: np.ndarray, centre: np.ndarray, n: int) -> np.ndarray:
    """Indices of the ``n`` points nearest ``centre`` (sorted by index)."""
    if n >= points.shape[0]:
        return np.arange(points.shape[0])
    diff = points - centre
    d2 = np.einsum("ij,ij->i", diff, diff)
    return np.sort(np.argpartition(d2, n - 1)[:n])


def _resample(points: np.ndarray, voxel: float, noise: float, rng: np.random.Generator) -> np.ndarray:
    """Voxel barycentres of ``points`` on a randomly rotated grid, plus Gaussian noise."""
    Q = random_rotation(rng)
    out = grid_subsample(points @ Q.T, voxel).points @ Q
    if noise > 0:
        out += rng.normal(0.0, noise, out.shape)
    return np.ascontiguousarray(out)


def _hidden_point_removal(points: np.ndarray, camera: np.ndarray) -> np.ndarray:
    """Indices of the points visible from ``camera`` (Katz, Tal and Basri, 2007), sorted."""
    from scipy.spatial import ConvexHull, QhullError

    q = points - camera
    r = np.maximum(np.linalg.norm(q, axis=1), 1e-300)
    big = r.max() * 10.0**_HPR_EXPONENT
    flipped = q * (1.0 + 2.0 * (big - r) / r)[:, None]
    try:
        hull = ConvexHull(np.vstack([flipped, np.zeros((1, 3))]))
    except QhullError:
        return np.arange(0)
    vertices = hull.vertices
    return np.sort(vertices[vertices < points.shape[0]])


# --------------------------------------------------------------------------------------------------------
# argument checks
# --------------------------------------------------------------------------------------------------------


def _check_overlap_range(value: Any) -> tuple[float, float]:
    try:
        lo, hi = value
    except (TypeError, ValueError):
        raise TypeError(f"overlap_range must be a pair (low, high) with 0 < low < high <= 1, got {value!r}") from None
    lo = check_scalar(lo, "overlap_range[0]")
    hi = check_scalar(hi, "overlap_range[1]")
    if not 0.0 < lo < hi <= 1.0:
        raise ValueError(
            f"overlap_range must satisfy 0 < low < high <= 1, got ({lo}, {hi}); e.g. overlap_range=(0.3, 0.9)"
        )
    return lo, hi


def _check_points_per_view(value: Any) -> tuple[int, int] | None:
    if value is None:
        return None
    try:
        low, high = value
    except (TypeError, ValueError):
        raise TypeError(f"points_per_view must be None or a pair (min, max) of integers, got {value!r}") from None
    low = check_scalar(low, "points_per_view[0]", kind=int, min=MIN_VIEW_POINTS)
    high = check_scalar(high, "points_per_view[1]", kind=int, min=MIN_VIEW_POINTS)
    if low > high:
        raise ValueError(f"points_per_view must have min <= max, got ({low}, {high})")
    return low, high


def _is_array(x: Any) -> bool:
    return isinstance(x, np.ndarray) or type(x).__module__.startswith("torch")


def _named_clouds(clouds: Any, names: Any) -> list[tuple[str, Any]]:
    if isinstance(clouds, dict):
        if names is not None:
            raise ValueError("names must be None when clouds is a dict: the dict's keys name the scans")
        if not clouds:
            raise ValueError("clouds is an empty dict; pass at least one scan")
        items = [(str(k), v) for k, v in clouds.items()]
    elif isinstance(clouds, (list, tuple)) and clouds and all(_is_array(c) for c in clouds):
        default = [f"scan{j}" for j in range(len(clouds))]
        items = list(zip(_check_names(names, len(clouds), default), clouds))
    elif isinstance(clouds, (list, tuple)) and not clouds:
        raise ValueError("clouds is empty; pass a scan (an (N, 3) array), a list of scans or a dict of them")
    else:
        items = list(zip(_check_names(names, 1, ["scan"]), [clouds]))
    return items


def _check_names(names: Any, count: int, default: list[str]) -> list[str]:
    if names is None:
        return default
    if isinstance(names, str):
        names = [names]
    names = list(names)
    if len(names) != count or not all(isinstance(n, str) for n in names):
        raise ValueError(f"names must be {count} string(s), one per scan, got {names!r}")
    if len(set(names)) != count:
        raise ValueError(f"names must be unique, got {names!r}")
    return names


def _move_source(source: np.ndarray, rng: np.random.Generator, max_rotation: float,
                 max_translation: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Move a view by a random rigid motion about its centroid; returns (moved view, motion).

    ``max_translation=None`` uses the view's RMS radius.
    """
    centre = source.mean(axis=0)
    reach = float(np.sqrt(((source - centre) ** 2).sum(axis=1).mean())) if max_translation is None else max_translation
    motion = random_transform(rng, max_rotation, reach)
    motion[:3, 3] += centre - motion[:3, :3] @ centre  # rotate about the view's centroid
    return apply_transform(source, motion), motion
