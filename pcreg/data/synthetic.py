"""Synthetic indoor RGB-D-like registration pairs: :class:`SyntheticScenes`.

Each pair is two depth images of a random room, rendered by ray casting against analytic primitives (the
room's planes, furniture boxes and vertical cylinders) from two virtual pinhole cameras, with a Kinect-like
depth noise, a maximum range and pixel dropout, then voxelized like 3DMatch fragments (2.5 cm). The
ground-truth pose is exact (it comes from the two camera poses and the recorded source motion) and the
overlap is measured with :func:`pcreg.data.scan_pairs.overlap_ratio`. No download and no Open3D are needed:
the scenes are unlimited training or test data with a known answer.

Examples:
    >>> from pcreg.data.synthetic import SyntheticScenes
    >>> scenes = SyntheticScenes(4, random_state=0)
    >>> pair = scenes[1]
    >>> pair.name, bool(0.3 <= pair.overlap <= 0.9), pair.source.shape[1]
    ('synthetic:1', True, 3)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..geometry import apply_transform, compose, invert_transform, make_transform
from ..ops import grid_subsample
from ..validation import check_option, check_scalar
from ._sequence import PairSequence, _seed_of
from .pair import RegistrationPair
from .scan_pairs import _check_overlap_range, _move_source, overlap_ratio

__all__ = ["SyntheticScenes", "KINECT_NOISE", "render_depth"]

KINECT_NOISE = (0.0012, 0.0019, 0.4)
"""Axial depth noise of a Kinect v1, ``sigma(z) = a + b (z - z0)^2`` metres, as ``(a, b, z0)``.

From Nguyen, Izadi and Lovell, *Modeling Kinect Sensor Noise for Improved 3D Reconstruction and Tracking*
(3DIMPVT 2012): about 1.5 mm at 1 m, 8 mm at 2.5 m and 2.3 cm at 4 m.
"""

MIN_VIEW_POINTS = 200
"""Fewest points (after voxelization) a rendered view may have."""

_FOCAL_640 = 525.0  # Kinect v1 focal length in pixels at 640 x 480 (about 62 degrees of horizontal field)
_MIN_RANGE = 0.3  # m, nearest measurable depth
_OVERLAP_FACTOR = 1.5  # overlap radius = 1.5 x voxel_size (3DMatch: 3.75 cm at 2.5 cm)
_CAMERA_CLEARANCE = 0.3  # m, least distance from a camera to a wall or an object
_CAMERA_HEIGHT = (1.0, 1.8)  # m, hand-held scanning heights
_PITCH = (5.0, 40.0)  # degrees below the horizon
_ROLL = 5.0  # degrees, largest roll of a camera
_SEARCH_STEPS = 6  # bisection steps on the second camera's motion, per attempt
_MIN_STRUCTURE = 0.2  # least fraction of a view's points off the floor (a bare floor cannot be registered)
_EPS = 1e-9


# --------------------------------------------------------------------------------------------------------
# scenes
# --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Scene:
    """Analytic primitives of one room, in metres, z up, floor at z = 0, room in [0, Lx] x [0, Ly]."""

    size: np.ndarray  # (3,) Lx, Ly, height
    walls: tuple[bool, bool, bool, bool]  # x = 0, x = Lx, y = 0, y = Ly present
    ceiling: bool
    box_centre: np.ndarray  # (K, 3)
    box_half: np.ndarray  # (K, 3) half sizes in the box frame
    box_yaw: np.ndarray  # (K,) radians about z
    cyl: np.ndarray  # (C, 4): x, y, radius, height (from the floor)
    kinds: tuple[str, ...]  # one label per object ("table", "cabinet", "pillar", "bin", ...)


def _make_scene(rng: np.random.Generator, room_size, num_objects, open_walls: float, ceiling: float) -> _Scene:
    lo, hi = room_size
    size = np.array([rng.uniform(lo[0], hi[0]), rng.uniform(lo[1], hi[1]), rng.uniform(lo[2], hi[2])])
    walls = tuple(bool(w) for w in rng.random(4) >= open_walls)
    if sum(walls) < 2:  # keep at least two walls: a room, not a floor
        keep = rng.choice(4, 2, replace=False)
        walls = tuple(j in keep or walls[j] for j in range(4))
    has_ceiling = bool(rng.random() < ceiling)
    centres, halves, yaws, cyls, kinds = [], [], [], [], []
    n = int(rng.integers(num_objects[0], num_objects[1] + 1))
    Lx, Ly, H = size
    for _ in range(n):
        kind = ("table", "cabinet", "box", "pillar", "bin")[int(rng.choice(5, p=[0.3, 0.25, 0.15, 0.1, 0.2]))]
        yaw = 0.0 if rng.random() < 0.5 else float(rng.uniform(0.0, np.pi))  # axis-aligned or rotated
        if kind in ("table", "cabinet", "box"):
            if kind == "table":
                half = np.array([rng.uniform(0.4, 0.9), rng.uniform(0.3, 0.6), 0.0])
                top = rng.uniform(0.68, 0.78)
            elif kind == "cabinet":
                half = np.array([rng.uniform(0.3, 0.6), rng.uniform(0.2, 0.35), 0.0])
                top = rng.uniform(0.8, min(2.0, H - 0.2))
            else:
                half = np.array([rng.uniform(0.15, 0.4), rng.uniform(0.15, 0.4), 0.0])
                top = rng.uniform(0.2, 0.6)
            reach = float(np.hypot(half[0], half[1]))
            xy = np.array([rng.uniform(reach, Lx - reach), rng.uniform(reach, Ly - reach)]) if min(Lx, Ly) > 2 * reach \
                else size[:2] / 2
            if kind == "table":  # a top slab on four legs
                thick, leg = 0.04, 0.03
                centres.append([xy[0], xy[1], top - thick / 2])
                halves.append([half[0], half[1], thick / 2])
                yaws.append(yaw)
                c, s = math.cos(yaw), math.sin(yaw)
                for sx in (-1, 1):
                    for sy in (-1, 1):
                        lx, ly = sx * (half[0] - 2 * leg), sy * (half[1] - 2 * leg)
                        centres.append([xy[0] + c * lx - s * ly, xy[1] + s * lx + c * ly, (top - thick) / 2])
                        halves.append([leg, leg, (top - thick) / 2])
                        yaws.append(yaw)
            else:
                centres.append([xy[0], xy[1], top / 2])
                halves.append([half[0], half[1], top / 2])
                yaws.append(yaw)
        else:
            r = rng.uniform(0.12, 0.3) if kind == "pillar" else rng.uniform(0.12, 0.25)
            h = H if kind == "pillar" else rng.uniform(0.3, 0.7)
            cyls.append([rng.uniform(r, Lx - r), rng.uniform(r, Ly - r), r, h])
        kinds.append(kind)
    return _Scene(
        size=size,
        walls=walls,  # type: ignore[arg-type]
        ceiling=has_ceiling,
        box_centre=np.array(centres, dtype=float).reshape(-1, 3),
        box_half=np.array(halves, dtype=float).reshape(-1, 3),
        box_yaw=np.array(yaws, dtype=float),
        cyl=np.array(cyls, dtype=float).reshape(-1, 4),
        kinds=tuple(kinds),
    )


def _inside_objects(scene: _Scene, p: np.ndarray, margin: float) -> bool:
    """Whether point ``p`` is within ``margin`` of a box or a cylinder of the scene (or of a wall)."""
    if np.any(p[:2] < margin) or np.any(p[:2] > scene.size[:2] - margin) or not margin < p[2] < scene.size[2] - margin:
        return True
    if scene.box_centre.size:
        d = p - scene.box_centre
        c, s = np.cos(scene.box_yaw), np.sin(scene.box_yaw)
        local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
        if np.any(np.all(np.abs(local) < scene.box_half + margin, axis=1)):
            return True
    if scene.cyl.size:
        r = np.hypot(p[0] - scene.cyl[:, 0], p[1] - scene.cyl[:, 1])
        if np.any((r < scene.cyl[:, 2] + margin) & (p[2] < scene.cyl[:, 3] + margin)):
            return True
    return False


# --------------------------------------------------------------------------------------------------------
# ray casting
# --------------------------------------------------------------------------------------------------------


def _ray_cast(scene: _Scene, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Ray parameter of the first hit of each ray ``origin + t dirs`` (inf for none)."""
    best = np.full(dirs.shape[0], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        # room planes: finite rectangles, seen from inside
        Lx, Ly, H = scene.size
        planes = [(2, 0.0, True)]
        if scene.ceiling:
            planes.append((2, H, True))
        for j, (axis, value) in enumerate(((0, 0.0), (0, Lx), (1, 0.0), (1, Ly))):
            if scene.walls[j]:
                planes.append((axis, value, True))
        lims = (Lx, Ly, H)
        for axis, value, _ in planes:
            t = (value - origin[axis]) * inv[:, axis]
            ok = t > _EPS
            for other in range(3):
                if other != axis:
                    x = origin[other] + t * dirs[:, other]
                    ok &= (x >= -1e-6) & (x <= lims[other] + 1e-6)
            best = np.where(ok & (t < best), t, best)
        # boxes: slab test in each box's frame (rays from outside only), on the rays that reach its sphere
        if scene.box_centre.size:
            pi, ki = _candidates(origin, dirs, scene.box_centre, np.linalg.norm(scene.box_half, axis=1))
            c, s = np.cos(scene.box_yaw[ki]), np.sin(scene.box_yaw[ki])  # (L,)
            o = origin - scene.box_centre[ki]  # (L, 3)
            d = dirs[pi]
            ol = (c * o[:, 0] + s * o[:, 1], -s * o[:, 0] + c * o[:, 1], o[:, 2])
            dl = (c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2])
            half = scene.box_half[ki]
            near = np.full(pi.shape, -np.inf)
            far = np.full(pi.shape, np.inf)
            for k in range(3):
                invd = 1.0 / dl[k]
                t1 = (-half[:, k] - ol[k]) * invd
                t2 = (half[:, k] - ol[k]) * invd
                near = np.fmax(near, np.fmin(t1, t2))
                far = np.fmin(far, np.fmax(t1, t2))
            hit = (near <= far) & (near > _EPS)
            np.minimum.at(best, pi[hit], near[hit])
        # vertical cylinders: side and top cap, on the rays that reach their bounding spheres
        if scene.cyl.size:
            centres = np.column_stack([scene.cyl[:, :2], scene.cyl[:, 3] / 2])
            pi, ki = _candidates(origin, dirs, centres, np.hypot(scene.cyl[:, 2], scene.cyl[:, 3] / 2))
            cx, cy, r, h = scene.cyl[ki].T
            ox, oy = origin[0] - cx, origin[1] - cy  # (L,)
            dx, dy, dz = dirs[pi].T
            a = dx * dx + dy * dy
            b = 2.0 * (ox * dx + oy * dy)
            cc = ox * ox + oy * oy - r * r
            disc = b * b - 4.0 * a * cc
            root = np.sqrt(np.maximum(disc, 0.0))
            t_side = (-b - root) / (2.0 * a)
            z = origin[2] + t_side * dz
            side = (disc >= 0) & (t_side > _EPS) & (z >= 0.0) & (z <= h)
            t_cap = (h - origin[2]) / dz
            px, py = ox + t_cap * dx, oy + t_cap * dy
            cap = (t_cap > _EPS) & (px * px + py * py <= r * r)
            t = np.minimum(np.where(side, t_side, np.inf), np.where(cap, t_cap, np.inf))
            hit = np.isfinite(t)
            np.minimum.at(best, pi[hit], t[hit])
    return best


def _candidates(origin: np.ndarray, dirs: np.ndarray, centres: np.ndarray, radii: np.ndarray):
    """(ray, object) index pairs whose ray meets the object's bounding sphere (a cone test)."""
    v = centres - origin
    dist = np.linalg.norm(v, axis=1)
    inside = dist <= radii
    u = v / np.maximum(dist, 1e-300)[:, None]
    cos_ray = (dirs @ u.T) / np.linalg.norm(dirs, axis=1)[:, None]  # (P, K)
    limit = np.sqrt(np.maximum(0.0, 1.0 - (radii / np.maximum(dist, 1e-300)) ** 2)) - 1e-9
    return np.nonzero((cos_ray >= limit) | inside)


def _camera_rays(width: int, height: int) -> tuple[np.ndarray, float]:
    """Camera-frame ray directions with unit depth (OpenCV axes: x right, y down, z forward), and the focal."""
    f = _FOCAL_640 * width / 640.0
    u, v = np.meshgrid(np.arange(width) - (width - 1) / 2, np.arange(height) - (height - 1) / 2)
    dirs = np.stack([u.ravel() / f, v.ravel() / f, np.ones(u.size)], axis=1)
    return dirs, f


def render_depth(
    scene: Any,
    T_world_camera: np.ndarray,
    image_size: tuple[int, int] = (160, 120),
    *,
    max_range: float = 6.0,
    noise: float = 1.0,
    jitter: float = 0.001,
    dropout: float = 0.05,
    rng: Any = None,
) -> np.ndarray:
    """Render a depth camera's point cloud of a :class:`SyntheticScenes` room, in the camera frame.

    The camera is a pinhole with the Kinect v1 focal length scaled to ``image_size`` (about 62 degrees of
    horizontal field), OpenCV axes (x right, y down, z forward). Each pixel's ray is cast against the
    scene's primitives; the depth ``z`` of the first hit gets Gaussian noise along the ray of standard
    deviation ``noise * sigma(z)`` (:data:`KINECT_NOISE`), every point gets isotropic Gaussian ``jitter``,
    pixels beyond ``max_range`` or nearer than 0.3 m are empty, and a random ``dropout`` fraction of pixels is
    lost.

    Args:
        scene: the ``extras["scene"]`` of a :class:`SyntheticScenes` pair (the room's primitives).
        T_world_camera: camera pose, (4, 4), mapping camera coordinates to room coordinates.
        image_size: ``(width, height)`` in pixels.
        max_range: largest measured depth, metres.
        noise: multiplier of the Kinect depth-noise model (0: exact depths).
        jitter: standard deviation of the isotropic per-point noise, metres.
        dropout: fraction of pixels dropped at random, in [0, 1).
        rng: None, an int seed or a ``numpy.random.Generator``.

    Returns:
        (P, 3) float64 points in the camera frame, one per valid pixel (row-major pixel order).

    Raises:
        TypeError: ``scene`` is not a synthetic scene; wrong argument types.
        ValueError: a non-rigid pose, out-of-range parameters.

    Examples:
        >>> import numpy as np
        >>> from pcreg.data.synthetic import SyntheticScenes, render_depth
        >>> pair = SyntheticScenes(1, random_state=0)[0]
        >>> pts = render_depth(pair.extras["scene"], pair.extras["T_world_target_camera"], (40, 30), rng=0)
        >>> pts.shape[1], bool((pts[:, 2] > 0).all())
        (3, True)
    """
    from ..validation import check_random_state, check_transform

    if not isinstance(scene, _Scene):
        raise TypeError(f"scene must be the extras['scene'] of a SyntheticScenes pair, got {type(scene).__name__}")
    gen = check_random_state(rng)
    T = check_transform(T_world_camera, "T_world_camera")
    width, height = _check_image_size(image_size)
    max_range = check_scalar(max_range, "max_range", min=_MIN_RANGE, include_min=False)
    noise = check_scalar(noise, "noise", min=0.0)
    jitter = check_scalar(jitter, "jitter", min=0.0)
    dropout = check_scalar(dropout, "dropout", min=0.0, max=1.0, include_max=False)
    dirs, _ = _camera_rays(width, height)
    return _render(scene, T, dirs, max_range, noise, jitter, dropout, gen)


def _render(scene, T, dirs, max_range, noise, jitter, dropout, rng) -> np.ndarray:
    R, c = T[:3, :3], T[:3, 3]
    depth = _ray_cast(scene, c, dirs @ R.T)  # unit-depth rays: the ray parameter is the depth
    keep = (depth >= _MIN_RANGE) & (depth <= max_range)
    if dropout > 0:
        keep &= rng.random(depth.shape[0]) >= dropout
    z = depth[keep]
    if noise > 0:
        a, b, z0 = KINECT_NOISE
        z = z + rng.standard_normal(z.shape[0]) * noise * (a + b * (z - z0) ** 2)
    pts = dirs[keep] * z[:, None]
    if jitter > 0:
        pts += rng.normal(0.0, jitter, pts.shape)
    return pts


def _flat(world_points: np.ndarray) -> bool:
    """Whether a view is (almost) only floor: fewer than ``_MIN_STRUCTURE`` of its points above it."""
    return float(np.mean(world_points[:, 2] > 0.05)) < _MIN_STRUCTURE


def _look(yaw: float, pitch: float, roll: float, centre: np.ndarray) -> np.ndarray:
    """Camera pose T_world_camera (OpenCV camera axes) from yaw, pitch (down) and roll, in radians."""
    f = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), -math.sin(pitch)])
    r = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    d = np.cross(f, r)
    cr, sr = math.cos(roll), math.sin(roll)
    r, d = cr * r + sr * d, -sr * r + cr * d
    return make_transform(np.stack([r, d, f], axis=1), centre)


# --------------------------------------------------------------------------------------------------------
# the dataset
# --------------------------------------------------------------------------------------------------------


class SyntheticScenes(PairSequence):
    """A seeded dataset of synthetic indoor registration pairs, rendered from random rooms.

    Each pair is made in five steps:

    1. **A room.** Floor and walls of a random size (``room_size``), each wall missing with probability
       ``open_walls`` (at least two stay), a ceiling with probability ``ceiling``; ``num_objects`` pieces of
       furniture on the floor, axis-aligned or turned about the vertical: tables (a top on four legs),
       cabinets and boxes (boxes), pillars (floor-to-ceiling cylinders) and bins (short cylinders).
    2. **The target camera** stands at 1.0-1.8 m, at least 0.3 m from every wall and object, looking
       5-40 degrees below the horizon in a random direction, rolled by up to 5 degrees.
    3. **The source camera** is the target camera moved by ``a`` times a random motion (a horizontal shift of
       up to 2.5 m, a turn of 20-90 degrees, a pitch and height change); a target overlap is drawn uniformly in
       ``overlap_range`` and ``a`` in [0, 1] is bisected (6 steps) until the overlap is within 0.03 of it.
       Another motion is drawn when it cannot get there, up to ``max_attempts`` times; the in-range
       candidate closest to the goal is kept, and a ``ValueError`` says what to change when none is in range.
    4. **Render** both depth images by ray casting (:func:`render_depth`: Kinect-like depth noise along the
       ray, per-point jitter, ``max_range``, pixel ``dropout``) and voxelize each view in its camera frame at
       ``voxel_size`` (:func:`pcreg.ops.grid_subsample`, barycentres).
    5. **Frames and pose.** ``frame="world"``: both views in room coordinates (z up, floor at z = 0);
       ``frame="camera"``: each in its own camera frame (x right, y down, z forward). The source is then
       moved by a random rigid motion (up to ``max_rotation`` degrees about its centroid, a translation in a
       ball of radius ``max_translation``; pass 0 and 0 to keep the frame) and ``T_target_source`` is exact.
       The overlap is :func:`~pcreg.data.scan_pairs.overlap_ratio` at 1.5 x ``voxel_size``; the points of
       each view are shuffled.

    Pair ``i`` is drawn from ``numpy.random.default_rng([seed, i])`` alone, so it is the same whatever the
    order of access. Nothing is cached: a pair is rendered on each access (about 0.1 s at 160 x 120).

    Args:
        num_pairs: number of pairs, >= 1.
        overlap_range: ``(low, high)`` with ``0 < low < high <= 1``; e.g. ``(0.1, 0.3)`` for 3DLoMatch-like
            low-overlap pairs.
        voxel_size: voxel edge, metres (3DMatch: 0.025).
        noise: multiplier of the Kinect depth-noise model :data:`KINECT_NOISE`, >= 0 (0: exact depths).
        jitter: standard deviation of the isotropic per-point noise, metres, >= 0.
        dropout: fraction of pixels lost at random, in [0, 1).
        max_range: largest measured depth, metres (> 0.3).
        max_rotation: largest rotation of the source's extra motion, degrees, in [0, 180].
        max_translation: largest translation of that motion, metres; None: the source view's RMS radius.
        image_size: ``(width, height)`` of the depth images, pixels (>= 8 each); the point count grows with it.
        room_size: ``((min_x, min_y, min_height), (max_x, max_y, max_height))`` of the room, metres.
        num_objects: ``(min, max)`` number of pieces of furniture.
        open_walls: probability that a wall is missing, in [0, 1].
        ceiling: probability that the room has a ceiling, in [0, 1].
        frame: ``"world"`` or ``"camera"`` (see step 5).
        max_attempts: source-camera motions tried per pair, >= 1.
        random_state: None (fresh entropy, fixed at construction), an int seed or a ``numpy.random.Generator``.
        name: prefix of the pairs' names, ``"<name>:<index>"``.

    Attributes:
        seed: the integer seed the pairs derive from.
        overlap_radius: 1.5 x ``voxel_size``, the radius of the recorded overlaps.

    Shape:
        Each item is a :class:`RegistrationPair` with source (N, 3) and target (M, 3) float64 points (metres),
        a (4, 4) ``T_target_source``, its ``overlap`` and ``extras``: ``"T_world_target_camera"`` and
        ``"T_world_source_camera"`` (camera poses in the room), ``"T_world_target"`` and ``"T_world_source"``
        (the maps from each returned cloud to room coordinates), ``"room_size"`` (3,), ``"scene"`` (the
        primitives, for :func:`render_depth`), ``"objects"`` (their kinds), ``"intrinsics"``
        (fx, fy, cx, cy, width, height), ``"voxel_size"``, ``"overlap_radius"``, ``"target_overlap"``,
        ``"attempts"``, ``"frame"``.

    Raises:
        ValueError: bad parameter values; on access, a pair whose overlap range cannot be reached, with the
            parameter to change.
        TypeError: wrong argument types.

    Examples:
        >>> import numpy as np
        >>> from pcreg.data.synthetic import SyntheticScenes
        >>> scenes = SyntheticScenes(8, overlap_range=(0.1, 0.3), random_state=3)
        >>> pair = scenes[5]
        >>> bool(0.1 <= pair.overlap <= 0.3)
        True
        >>> np.array_equal(SyntheticScenes(8, overlap_range=(0.1, 0.3), random_state=3)[5].source, pair.source)
        True
    """

    def __init__(
        self,
        num_pairs: int,
        *,
        overlap_range: tuple[float, float] = (0.3, 0.9),
        voxel_size: float = 0.025,
        noise: float = 1.0,
        jitter: float = 0.001,
        dropout: float = 0.05,
        max_range: float = 6.0,
        max_rotation: float = 180.0,
        max_translation: float | None = None,
        image_size: tuple[int, int] = (160, 120),
        room_size: tuple[tuple[float, float, float], tuple[float, float, float]] = ((3.0, 3.0, 2.4), (8.0, 7.0, 3.2)),
        num_objects: tuple[int, int] = (3, 10),
        open_walls: float = 0.2,
        ceiling: float = 0.5,
        frame: str = "world",
        max_attempts: int = 10,
        random_state: Any = None,
        name: str = "synthetic",
    ) -> None:
        self.num_pairs = check_scalar(num_pairs, "num_pairs", kind=int, min=1)
        self.overlap_range = _check_overlap_range(overlap_range)
        self.voxel_size = check_scalar(voxel_size, "voxel_size", min=0.0, include_min=False)
        self.noise = check_scalar(noise, "noise", min=0.0)
        self.jitter = check_scalar(jitter, "jitter", min=0.0)
        self.dropout = check_scalar(dropout, "dropout", min=0.0, max=1.0, include_max=False)
        self.max_range = check_scalar(max_range, "max_range", min=_MIN_RANGE, include_min=False)
        self.max_rotation = check_scalar(max_rotation, "max_rotation", min=0.0, max=180.0)
        self.max_translation = check_scalar(max_translation, "max_translation", min=0.0, allow_none=True)
        self.image_size = _check_image_size(image_size)
        self.room_size = _check_room_size(room_size)
        self.num_objects = _check_int_range(num_objects, "num_objects", 0)
        self.open_walls = check_scalar(open_walls, "open_walls", min=0.0, max=1.0)
        self.ceiling = check_scalar(ceiling, "ceiling", min=0.0, max=1.0)
        self.frame = check_option(frame, "frame", ("world", "camera"))
        self.max_attempts = check_scalar(max_attempts, "max_attempts", kind=int, min=1)
        if not isinstance(name, str):
            raise TypeError(f"name must be a string, got {type(name).__name__}")
        self.name = name
        self.random_state = random_state
        self.seed = _seed_of(random_state)
        self.overlap_radius = _OVERLAP_FACTOR * self.voxel_size
        self._dirs, self._focal = _camera_rays(*self.image_size)

    def __len__(self) -> int:
        return self.num_pairs


    def __repr__(self) -> str:
        return (
            f"SyntheticScenes(num_pairs={self.num_pairs}, overlap_range={self.overlap_range}, "
            f"voxel_size={self.voxel_size}, image_size={self.image_size}, frame={self.frame!r}, seed={self.seed})"
        )

    # ----------------------------------------------------------------------------------------------------

    def _view(self, scene, T_world_camera, rng) -> np.ndarray:
        """Rendered, voxelized view in its camera frame."""
        pts = _render(scene, T_world_camera, self._dirs, self.max_range, self.noise, self.jitter, self.dropout, rng)
        if pts.shape[0] == 0:
            return pts
        return grid_subsample(pts, self.voxel_size).points

    def _target_camera(self, scene: _Scene, rng: np.random.Generator) -> np.ndarray | None:
        for _ in range(50):
            centre = np.array([
                rng.uniform(0.0, scene.size[0]),
                rng.uniform(0.0, scene.size[1]),
                rng.uniform(*_CAMERA_HEIGHT),
            ])
            if not _inside_objects(scene, centre, _CAMERA_CLEARANCE):
                yaw = rng.uniform(-np.pi, np.pi)
                pitch = np.deg2rad(rng.uniform(*_PITCH))
                roll = np.deg2rad(rng.uniform(-_ROLL, _ROLL))
                return _look(yaw, pitch, roll, centre)
        return None

    def _make_pair(self, i: int) -> RegistrationPair:
        rng = np.random.default_rng([self.seed, i])
        lo, hi = self.overlap_range
        goal = float(rng.uniform(lo, hi))
        tol = min(0.03, 0.25 * (hi - lo))
        radius = self.overlap_radius
        best = None  # (error, overlap, attempt, scene, T_world_target_camera, target, T_world_source_camera, source)
        for attempt in range(1, self.max_attempts + 1):
            scene = _make_scene(rng, self.room_size, self.num_objects, self.open_walls, self.ceiling)
            T_wt = self._target_camera(scene, rng)
            if T_wt is None:
                continue
            target = self._view(scene, T_wt, rng)
            if target.shape[0] < MIN_VIEW_POINTS:
                continue
            target_world = apply_transform(target, T_wt)
            if _flat(target_world):
                continue
            # the source camera: the target camera moved by a * (shift, turn, tilt, rise)
            yaw0 = math.atan2(T_wt[1, 2], T_wt[0, 2])
            pitch0 = -math.asin(float(np.clip(T_wt[2, 2], -1.0, 1.0)))
            heading = rng.uniform(-np.pi, np.pi)
            shift = rng.uniform(0.5, 2.5) * np.array([math.cos(heading), math.sin(heading), 0.0])
            shift[2] = rng.uniform(-0.3, 0.3)
            turn = np.deg2rad(rng.uniform(20.0, 90.0)) * rng.choice([-1.0, 1.0])
            pitch1 = np.deg2rad(rng.uniform(*_PITCH))
            roll1 = np.deg2rad(rng.uniform(-_ROLL, _ROLL))
            centre0 = T_wt[:3, 3]

            def evaluate(a: float):
                centre = centre0 + a * shift
                if _inside_objects(scene, centre, 0.5 * _CAMERA_CLEARANCE):
                    return None
                T_ws = _look(yaw0 + a * turn, pitch0 + a * (pitch1 - pitch0), a * roll1, centre)
                source = self._view(scene, T_ws, rng)
                if source.shape[0] < MIN_VIEW_POINTS:
                    return None
                source_world = apply_transform(source, T_ws)
                if _flat(source_world):
                    return None
                ov = overlap_ratio(source_world, target_world, None, radius)
                return abs(ov - goal), ov, attempt, scene, T_wt, target, T_ws, source

            def consider(cand):
                nonlocal best
                if cand is not None and lo <= cand[1] <= hi and (best is None or cand[0] < best[0]):
                    best = cand

            a_lo, a_hi = 0.0, 1.0
            far = evaluate(1.0)
            consider(far)
            if far is None or far[1] < goal:  # bisect between the target camera (a = 0) and a = 1
                for _ in range(_SEARCH_STEPS):
                    if best is not None and best[0] <= tol:
                        break
                    mid = 0.5 * (a_lo + a_hi)
                    cand = evaluate(mid)
                    consider(cand)
                    if cand is None or cand[1] < goal:
                        a_hi = mid
                    else:
                        a_lo = mid
            if best is not None and best[0] <= tol:
                pair = self._finish(i, best, goal, rng)
                if lo <= pair.overlap <= hi:  # re-checked on the final clouds (rounding at the radius)
                    return pair
                best = None
        if best is not None:
            pair = self._finish(i, best, goal, rng)
            if lo <= pair.overlap <= hi:
                return pair
        raise ValueError(
            f"SyntheticScenes could not render pair {i} with an overlap in overlap_range={self.overlap_range} "
            f"in {self.max_attempts} attempts (target {goal:.3f}): widen overlap_range, raise max_attempts, "
            "or lower noise (high overlaps need overlap radius 1.5 x voxel_size well above the depth noise)"
        )

    def _finish(self, i, best, goal, rng) -> RegistrationPair:
        """Step 5: frames, the source's extra motion, the exact pose and the overlap."""
        _, _, attempt, scene, T_wt, target, T_ws, source = best
        if self.frame == "world":
            target, source = apply_transform(target, T_wt), apply_transform(source, T_ws)
            T_world_target, T_world_source = np.eye(4), np.eye(4)
        else:
            T_world_target, T_world_source = T_wt, T_ws
        target = target[rng.permutation(target.shape[0])]
        source = source[rng.permutation(source.shape[0])]
        source, motion = _move_source(source, rng, self.max_rotation, self.max_translation)
        T_world_source = compose(T_world_source, invert_transform(motion))
        T = compose(invert_transform(T_world_target), T_world_source)
        width, height = self.image_size
        extras = {
            "T_world_target_camera": T_wt,
            "T_world_source_camera": T_ws,
            "T_world_target": T_world_target,
            "T_world_source": T_world_source,
            "room_size": scene.size.copy(),
            "scene": scene,
            "objects": scene.kinds,
            "intrinsics": (self._focal, self._focal, (width - 1) / 2, (height - 1) / 2, width, height),
            "voxel_size": self.voxel_size,
            "overlap_radius": self.overlap_radius,
            "target_overlap": goal,
            "attempts": attempt,
            "frame": self.frame,
        }
        overlap = overlap_ratio(source, target, T, self.overlap_radius)
        return RegistrationPair(source, target, T, name=f"{self.name}:{i}", overlap=overlap, extras=extras)


# --------------------------------------------------------------------------------------------------------
# argument checks
# --------------------------------------------------------------------------------------------------------


def _check_image_size(value: Any) -> tuple[int, int]:
    try:
        w, h = value
    except (TypeError, ValueError):
        raise TypeError(f"image_size must be a pair (width, height) of integers, got {value!r}") from None
    return check_scalar(w, "image_size[0]", kind=int, min=8), check_scalar(h, "image_size[1]", kind=int, min=8)


def _check_int_range(value: Any, name: str, minimum: int) -> tuple[int, int]:
    try:
        lo, hi = value
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a pair (min, max) of integers, got {value!r}") from None
    lo = check_scalar(lo, f"{name}[0]", kind=int, min=minimum)
    hi = check_scalar(hi, f"{name}[1]", kind=int, min=minimum)
    if lo > hi:
        raise ValueError(f"{name} must have min <= max, got ({lo}, {hi}); e.g. {name}=({lo}, {lo})")
    return lo, hi


def _check_room_size(value: Any) -> tuple[np.ndarray, np.ndarray]:
    try:
        lo, hi = (np.asarray(v, dtype=float) for v in value)
        ok = lo.shape == (3,) and hi.shape == (3,)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise TypeError(
            "room_size must be ((min_x, min_y, min_height), (max_x, max_y, max_height)) in metres, "
            f"got {value!r}; e.g. room_size=((3, 3, 2.4), (8, 7, 3.2))"
        )
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()) or np.any(lo > hi) or np.any(lo < 1.5) or lo[2] < 2.2:
        raise ValueError(
            f"room_size must have finite min <= max, sides >= 1.5 m and heights >= 2.2 m, got {value!r}; "
            "e.g. room_size=((3, 3, 2.4), (8, 7, 3.2))"
        )
    return lo, hi
