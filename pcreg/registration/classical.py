"""Classical Registrators on pcreg's own solvers.

- :class:`ICPRegistrator`: local refinement (point-to-point or point-to-plane) from ``init``.
- :class:`FPFHRansacRegistrator`: global registration from FPFH matches and RANSAC, with an optional ICP
  refinement; pcreg's own solvers or Open3D's (``engine``), for comparison in one run.

Every radius derives from one ``voxel_size`` (the scale of the data after voxel downsampling), with
documented multipliers; ``voxel_size="auto"`` estimates it for each pair (:func:`pcreg.ops.estimate_voxel_size`).
"""

from __future__ import annotations

import functools
import logging
import math
import os
import time
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..exceptions import ConvergenceWarning
from ..validation import check_bool, check_option, check_random_state, check_scalar
from .base import AUTO, BaseRegistrator, RegistrationResult, as_points, check_voxel_size, resolve_voxel_size

__all__ = ["FPFHDescription", "FPFHRansacRegistrator", "ICPRegistrator", "downsample"]

logger = logging.getLogger(__name__)


def __getattr__(name: str):
    # ``downsample`` moved to pcreg.ops; this documented path stays valid (loaded lazily: pcreg.ops imports numba).
    if name == "downsample":
        from ..ops import downsample

        return downsample
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class ICPRegistrator(BaseRegistrator):
    """Iterative closest point with pcreg's solver (:func:`pcreg.solvers.icp`).

    ICP is local: it refines ``init`` (identity when None) and needs a start within a fraction of
    ``max_correspondence_distance`` of the answer; use it after a global method (e.g. in a
    :class:`~pcreg.registration.RegistrationPipeline`).

    Args:
        voxel_size: downsample both clouds to this voxel size first; ``"auto"``: estimated for each pair
            (:func:`pcreg.ops.estimate_voxel_size`, reported in ``info["voxel_size"]``); None: use them as given.
        method: ``"point_to_plane"`` (default; faster convergence on surfaces) or ``"point_to_point"``.
        max_correspondence_distance: pairs farther apart are ignored; default ``2 * voxel_size``
            (required when ``voxel_size`` is None).
        max_iterations: iteration cap.
        tolerance: stop when the relative change of the RMSE and of the pose falls below it.
        normals_k: neighbours for the target normals (point-to-plane).
        verbose: progress bar in ``predict_many`` when > 0.

    Shape:
        source: (N, 3), target: (M, 3) -> transformation (4, 4), correspondences (K, 2) into the inputs.

    Examples:
        >>> import numpy as np
        >>> from pcreg.data import load_lidar_pair
        >>> from pcreg.registration import ICPRegistrator
        >>> pair = load_lidar_pair()
        >>> result = ICPRegistrator(voxel_size=0.25, max_correspondence_distance=1.0).register(
        ...     pair.source, pair.target)
        >>> bool(result.converged), result.transformation.shape
        (True, (4, 4))
    """

    def __init__(
        self,
        *,
        voxel_size: float | str | None = None,
        method: str = "point_to_plane",
        max_correspondence_distance: float | None = None,
        max_iterations: int = 50,
        tolerance: float = 1e-6,
        normals_k: int = 16,
        verbose: int = 0,
    ):
        self.voxel_size = voxel_size
        self.method = method
        self.max_correspondence_distance = max_correspondence_distance
        self.max_iterations = max_iterations
        self.tolerance = tolerance
        self.normals_k = normals_k
        self.verbose = verbose

    def _validate_params(self) -> None:
        check_voxel_size(self.voxel_size)
        check_option(self.method, "method", ("point_to_plane", "point_to_point"))
        check_scalar(self.max_correspondence_distance, "max_correspondence_distance", min=0, include_min=False,
                     allow_none=True)
        if self.voxel_size is None and self.max_correspondence_distance is None:
            raise ValueError("ICPRegistrator needs voxel_size or max_correspondence_distance; pass at least one")
        check_scalar(self.max_iterations, "max_iterations", kind=int, min=1)
        check_scalar(self.tolerance, "tolerance", min=0)
        check_scalar(self.normals_k, "normals_k", kind=int, min=3)
        check_scalar(self.verbose, "verbose", kind=int, min=0)

    def _distance(self, voxel: float | None) -> float:
        if self.max_correspondence_distance is not None:
            return float(self.max_correspondence_distance)
        return 2.0 * float(voxel)

    def _register(self, source: np.ndarray, target: np.ndarray, init: np.ndarray | None) -> RegistrationResult:
        from ..ops import downsample
        from ..solvers import icp

        t0 = time.perf_counter()
        voxel = resolve_voxel_size(self.voxel_size, source, target)
        src, src_ids = downsample(source, voxel)
        tgt, tgt_ids = downsample(target, voxel)
        t1 = time.perf_counter()
        res = icp(src, tgt, init, method=self.method, max_correspondence_distance=self._distance(voxel),
                  max_iterations=self.max_iterations, tolerance=self.tolerance, normals_k=self.normals_k)
        t2 = time.perf_counter()
        corr = np.asarray(res.correspondences, dtype=np.int64).reshape(-1, 2)
        corr = np.stack([src_ids[corr[:, 0]], tgt_ids[corr[:, 1]]], axis=1) if len(corr) else corr
        info = {"timings": {"downsample": t1 - t0, "icp": t2 - t1}, "num_iterations": res.num_iterations,
                "voxel_size": voxel, "num_source_points": len(src), "num_target_points": len(tgt)}
        return RegistrationResult(res.transformation, res.fitness, res.inlier_rmse, corr, res.converged, info)


# ---------------------------------------------------------------------------------------------------------
# FPFH + RANSAC
# ---------------------------------------------------------------------------------------------------------

_ENGINES = ("pcreg", "open3d")
_REFINERS = ("icp", None)
_STAGES = ("downsample", "normals", "features", "matching", "ransac", "icp")
_MIN_MUTUAL = 9  # fewest mutual matches before falling back to one-way ones (three 3-point samples)

#: Multipliers of ``voxel_size`` giving the defaults of :class:`FPFHRansacRegistrator`.
FPFH_RANSAC_DEFAULTS = {
    "normal_radius": 2.0,
    "feature_radius": 5.0,
    "distance_threshold": 1.5,
    "icp_distance": 1.0,
}


class _Recorder(warnings.catch_warnings):
    """Catch the ConvergenceWarnings of a solver (their text is kept); let every other warning through."""

    def __init__(self) -> None:
        super().__init__(record=True)
        self.messages: list[str] = []

    def __enter__(self):
        self._log = super().__enter__()
        warnings.simplefilter("always")
        return self

    def __exit__(self, *exc: Any) -> None:
        super().__exit__(*exc)
        for w in self._log:
            if issubclass(w.category, ConvergenceWarning):
                self.messages.append(str(w.message))
            else:
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)


@dataclass(frozen=True)
class FPFHDescription:
    """One cloud as :class:`FPFHRansacRegistrator` matches it (:meth:`FPFHRansacRegistrator.describe`).

    Attributes:
        points: (M, 3) float64 the voxel barycentres of the cloud at ``voxel_size``.
        indices: (M,) int64 the row of the input cloud that represents each voxel (its first point, as
            :func:`pcreg.ops.downsample` gives it; the correspondences of :meth:`FPFHRansacRegistrator.register`
            index the input clouds through it).
        normals: (M, 3) float64 unit radius normals.
        features: (M, 33) float64 FPFH descriptors.
        voxel_size: the voxel used (the estimate, for ``"auto"``).
    """

    points: np.ndarray
    indices: np.ndarray
    normals: np.ndarray
    features: np.ndarray
    voxel_size: float


class FPFHRansacRegistrator(BaseRegistrator):
    """Global registration: FPFH descriptors, mutual matching, RANSAC, and an optional ICP refinement.

    The classical coarse registration of Open3D's tutorials, on pcreg's solvers:

    1. **downsample** both clouds on a voxel grid of edge ``voxel_size`` (barycentres);
    2. **normals** from at most ``normal_max_nn`` neighbours within ``normal_radius`` (as Open3D's), oriented
       away from each cloud's centroid so they rotate with the cloud;
    3. **features**: FPFH (:func:`pcreg.features.compute_fpfh`, equal to Open3D's) within ``feature_radius``;
    4. **matching**: nearest neighbours in feature space, mutual ones only with ``mutual``
       (:func:`pcreg.features.mutual_matches`; fewer than 9 mutual matches fall back to one-way ones);
       with ``match_filter``, instead, the nearest neighbours in both directions, the 1000 best by ratio test
       (:func:`pcreg.models.match_filter.match_candidates`), scored by a learned inlier filter
       (:class:`pcreg.models.match_filter.MatchFilter`, CAST's compatibility-graph filter on rigid-invariant
       inputs; ``"fpfh-filter"`` is the shipped one), of which those with probability >= 0.5 (at least the
       best 20) go to RANSAC;
    5. **ransac**: pcreg's numba RANSAC (:func:`pcreg.solvers.ransac`) on the matches, with the
       edge-length and distance checkers, inliers within ``distance_threshold``, adaptive early stop at
       ``confidence``, and a Kabsch refit on the inliers;
    6. **icp** (``refine="icp"``): point-to-plane ICP (:func:`pcreg.solvers.icp`) on the downsampled
       clouds, pairs within ``icp_distance``, the target normals of step 2.

    Every radius derives from ``voxel_size`` (``"auto"``, the default: estimated for each pair from its
    points' spacing and extent by :func:`pcreg.ops.estimate_voxel_size`; the value used is in
    ``info["voxel_size"]``):

    | parameter | default | why |
    |---|---|---|
    | ``normal_radius`` | ``2 * voxel_size`` | a plane fit over a few dozen neighbours |
    | ``feature_radius`` | ``5 * voxel_size`` | FPFH needs a wide support to be distinctive |
    | ``distance_threshold`` | ``1.5 * voxel_size`` | independent samplings put true matches up to a voxel apart |
    | ``icp_distance`` | ``1.0 * voxel_size`` | RANSAC leaves less than a voxel of error (0.7-1.0 measured best) |

    ``engine="open3d"`` runs steps 4-6 with Open3D's own ``registration_ransac_based_on_feature_matching``
    (its matching, with the same mutual filter, is inside that call: ``info["timings"]["matching"]`` is then
    0) and ``registration_icp`` (point-to-plane), on the same downsampled clouds, normals, features and
    thresholds, so the two can be compared in one run. Open3D has only a global random seed: with an int
    (or Generator) ``random_state`` it is set by ``open3d.utility.random.seed`` before each RANSAC call;
    Open3D's RANSAC is parallel, so its result may still vary with the number of threads.

    RegistrationResult: ``transformation`` is ``T_target_source``; ``fitness`` and ``inlier_rmse`` are
    measured on the downsampled clouds at ``icp_distance`` after ICP, else at ``distance_threshold``;
    ``correspondences`` index the *input* clouds (each voxel is represented by its first input point): the
    ICP pairs after refinement, else the RANSAC inlier matches (Open3D: its final nearest-neighbour pairs).
    ``info`` holds ``timings`` (seconds per stage: downsample, normals, features, matching, ransac, icp;
    0 for a stage not run), ``voxel_size``, ``engine``, ``num_source_points`` / ``num_target_points``
    (after downsampling), ``num_matches`` and ``mutual_applied`` (pcreg; with ``match_filter`` also
    ``num_candidates``), ``ransac_iterations``, ``ransac_inliers``, ``ransac_transformation`` (before ICP), ``icp_iterations``, ``icp_converged`` and
    ``icp_message`` (an ICP that stops on its iteration cap is not a failure of the registration).

    When RANSAC finds no hypothesis with 3 inliers (or there are fewer than 3 matches), the result has
    ``converged=False``, the transform is ``init`` (identity when None) and means nothing, and a
    :class:`~pcreg.exceptions.ConvergenceWarning` says what to change. ``init``, when given, is applied to
    the source first and composed into the answer; a global method does not need it.

    With ``engine="pcreg"`` the result is deterministic for a given int ``random_state``, whatever the
    number of threads (``None`` draws fresh entropy on each call).

    Args:
        voxel_size: voxel edge of the downsampling, in the clouds' units (> 0), or ``"auto"`` (see above).
        engine: ``"pcreg"`` (pcreg's RANSAC and ICP) or ``"open3d"`` (Open3D's).
        normal_radius: normal neighbourhood radius; None for ``2 * voxel_size``.
        normal_max_nn: most neighbours of a normal (>= 3).
        feature_radius: FPFH neighbourhood radius; None for ``5 * voxel_size``.
        feature_max_nn: most neighbours of a descriptor (>= 1).
        mutual: keep mutual nearest neighbours in feature space only.
        distance_threshold: RANSAC inlier distance; None for ``1.5 * voxel_size``.
        max_iterations: RANSAC iteration cap (>= 1).
        confidence: RANSAC early-stop confidence in (0, 1] (1: run all ``max_iterations``).
        edge_length_ratio: edge-length checker similarity in (0, 1], or None to drop the checker.
        refine: ``"icp"`` for the point-to-plane ICP refinement, or None for RANSAC alone.
        icp_distance: ICP correspondence distance; None for ``1.0 * voxel_size``.
        icp_max_iterations: ICP iteration cap (>= 1).
        random_state: None, an int seed or a ``numpy.random.Generator``.
        verbose: progress bar in ``predict_many`` when > 0.

    Shape:
        source: (N, 3), target: (M, 3) -> transformation (4, 4), correspondences (K, 2) into the inputs.

    Examples:
        >>> import numpy as np
        >>> from pcreg.data import load_lidar_pair
        >>> from pcreg.geometry import apply_transform, random_transform
        >>> from pcreg.metrics import rotation_error
        >>> from pcreg.registration.classical import FPFHRansacRegistrator
        >>> pair = load_lidar_pair()
        >>> T_moved = random_transform(rng=0)  # any rotation: FPFH + RANSAC is global
        >>> reg = FPFHRansacRegistrator(voxel_size=1.0, random_state=0)
        >>> result = reg.register(apply_transform(pair.source, T_moved), pair.target)
        >>> gt = pair.T_target_source @ np.linalg.inv(T_moved)
        >>> bool(result.converged), bool(rotation_error(result.transformation, gt) < 2.0)
        (True, True)
        >>> sorted(result.info["timings"])
        ['downsample', 'features', 'icp', 'matching', 'normals', 'ransac', 'total']
    """

    def __init__(
        self,
        voxel_size: float | str = AUTO,
        *,
        engine: str = "pcreg",
        normal_radius: float | None = None,
        normal_max_nn: int = 30,
        feature_radius: float | None = None,
        feature_max_nn: int = 100,
        mutual: bool = True,
        match_filter: str | None = None,
        distance_threshold: float | None = None,
        max_iterations: int = 100_000,
        confidence: float = 0.999,
        edge_length_ratio: float | None = 0.9,
        refine: str | None = "icp",
        icp_distance: float | None = None,
        icp_max_iterations: int = 30,
        random_state: Any = None,
        verbose: int = 0,
    ):
        self.voxel_size = voxel_size
        self.engine = engine
        self.normal_radius = normal_radius
        self.normal_max_nn = normal_max_nn
        self.feature_radius = feature_radius
        self.feature_max_nn = feature_max_nn
        self.mutual = mutual
        self.match_filter = match_filter
        self.distance_threshold = distance_threshold
        self.max_iterations = max_iterations
        self.confidence = confidence
        self.edge_length_ratio = edge_length_ratio
        self.refine = refine
        self.icp_distance = icp_distance
        self.icp_max_iterations = icp_max_iterations
        self.random_state = random_state
        self.verbose = verbose

    # -- parameters --------------------------------------------------------------------------------------

    def _validate_params(self) -> None:
        positive = {"min": 0.0, "include_min": False, "allow_none": True}
        check_voxel_size(self.voxel_size, allow_none=False)
        check_option(self.engine, "engine", _ENGINES)
        for name in ("normal_radius", "feature_radius", "distance_threshold", "icp_distance"):
            check_scalar(getattr(self, name), name, **positive)
        check_scalar(self.normal_max_nn, "normal_max_nn", kind=int, min=3)
        check_scalar(self.feature_max_nn, "feature_max_nn", kind=int, min=1)
        check_bool(self.mutual, "mutual")
        if self.match_filter is not None:
            if not isinstance(self.match_filter, (str, os.PathLike)):
                raise TypeError(f"match_filter must be None, a shipped filter name or a folder, got "
                                f"{type(self.match_filter).__name__}")
            if self.engine != "pcreg":
                raise ValueError("match_filter runs with pcreg's RANSAC: pass engine='pcreg' or match_filter=None")
        check_scalar(self.max_iterations, "max_iterations", kind=int, min=1)
        check_scalar(self.confidence, "confidence", min=0.0, max=1.0, include_min=False)
        check_scalar(self.edge_length_ratio, "edge_length_ratio", min=0.0, max=1.0, include_min=False,
                     allow_none=True)
        check_option(self.refine, "refine", _REFINERS)
        check_scalar(self.icp_max_iterations, "icp_max_iterations", kind=int, min=1)
        check_random_state(self.random_state)
        check_scalar(self.verbose, "verbose", kind=int, min=0)

    def _scale(self, name: str, voxel: float) -> float:
        value = getattr(self, name)
        return float(value) if value is not None else FPFH_RANSAC_DEFAULTS[name] * voxel

    # -- registration ------------------------------------------------------------------------------------

    def describe(self, cloud: Any, voxel_size: float | None = None) -> FPFHDescription:
        """The front end of :meth:`register` on one cloud: downsampled points, radius normals and FPFH.

        Exactly what :meth:`register` matches (this registrator's radii and neighbour limits), for the
        studies of a descriptor or a matcher on the same inputs.

        Args:
            cloud: (N, 3) points (any input :func:`pcreg.registration.as_points` accepts).
            voxel_size: the voxel (> 0, or ``"auto"``: estimated from ``cloud``); None: this registrator's
                ``voxel_size``.

        Returns:
            :class:`FPFHDescription`.

        Raises:
            ValueError: a bad cloud or voxel, or fewer than 3 points left after downsampling.

        Examples:
            >>> import numpy as np
            >>> from pcreg.registration import FPFHRansacRegistrator
            >>> cloud = np.random.default_rng(0).uniform(0, 1, (2000, 3)) * [4, 4, 0.2]
            >>> d = FPFHRansacRegistrator().describe(cloud, voxel_size=0.2)
            >>> d.points.shape[1], d.normals.shape[1], d.features.shape[1], len(d.indices) == len(d.points)
            (3, 3, 33, True)
        """
        self._validate_params()
        points = as_points(cloud, "cloud")
        voxel = self.voxel_size if voxel_size is None else check_voxel_size(voxel_size)
        voxel = resolve_voxel_size(voxel, points, points)
        pts, ids, normals, features = self._describe(points, voxel, "cloud", dict.fromkeys(_STAGES, 0.0))
        return FPFHDescription(points=pts, indices=ids, normals=normals, features=features, voxel_size=voxel)

    def _describe(self, cloud: np.ndarray, voxel: float, name: str, timings: dict[str, float]):
        """``cloud`` (N, 3) downsampled at ``voxel``: its points (M, 3), their ids in ``cloud`` (M,), radius
        normals (M, 3) and FPFH (M, 33), with this registrator's radii and neighbour limits; the seconds of
        each stage are added to ``timings["downsample" | "normals" | "features"]``."""
        from ..features.fpfh import _fpfh, _radius_normals
        from ..ops import downsample

        t0 = time.perf_counter()
        points, ids = downsample(cloud, voxel)
        t1 = time.perf_counter()
        timings["downsample"] += t1 - t0
        if len(points) < 3:
            raise ValueError(
                f"{name} has only {len(points)} point(s) after voxel downsampling at voxel_size={voxel:g}; "
                "FPFH + RANSAC needs at least 3: lower voxel_size"
            )
        normals = _radius_normals(points, self._scale("normal_radius", voxel), self.normal_max_nn)
        t2 = time.perf_counter()
        timings["normals"] += t2 - t1
        features = _fpfh(points, normals, self._scale("feature_radius", voxel), self.feature_max_nn)
        timings["features"] += time.perf_counter() - t2
        return points, ids, normals, features

    def _register(self, source: np.ndarray, target: np.ndarray, init: np.ndarray | None) -> RegistrationResult:
        timings = dict.fromkeys(_STAGES, 0.0)
        voxel = resolve_voxel_size(self.voxel_size, source, target)  # of the given clouds, before init
        if init is not None:
            source = source @ init[:3, :3].T + init[:3, 3]
        src, src_ids, ns, fs = self._describe(source, voxel, "source", timings)
        tgt, tgt_ids, nt, ft = self._describe(target, voxel, "target", timings)

        info: dict[str, Any] = {"voxel_size": voxel, "engine": self.engine, "num_source_points": len(src),
                                "num_target_points": len(tgt)}
        run = self._run_pcreg if self.engine == "pcreg" else self._run_open3d
        T, fitness, rmse, pairs, ok = run(src, tgt, ns, nt, fs, ft, voxel, timings, info)
        info["timings"] = timings
        logger.debug("%s: %s", type(self).__name__, {k: round(v, 4) for k, v in timings.items()})
        if init is not None:
            T = T @ init
        if not ok:
            return RegistrationResult(T, 0.0, math.inf, np.zeros((0, 2), dtype=np.int64), False, info)
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        corr = np.stack([src_ids[pairs[:, 0]], tgt_ids[pairs[:, 1]]], axis=1)
        return RegistrationResult(T, fitness, rmse, corr, True, info)

    def _fail(self, why: str, voxel: float) -> None:
        warnings.warn(
            f"{type(self).__name__} failed: {why}. The returned transform is init (identity when None) and "
            f"means nothing (converged=False). At voxel_size={voxel:g}, try a larger voxel_size or "
            "feature_radius (more distinctive features), mutual=False, a larger distance_threshold, or more "
            "max_iterations; check that the clouds overlap.",
            ConvergenceWarning,
            stacklevel=5,
        )

    def _run_pcreg(self, src, tgt, ns, nt, fs, ft, voxel, timings, info):
        from ..features.matching import _match
        from ..metrics import evaluate_registration
        from ..solvers import icp, ransac

        threshold = self._scale("distance_threshold", voxel)
        t0 = time.perf_counter()
        if self.match_filter is None:
            matches, mutual_applied = _match(fs, ft, bool(self.mutual), _MIN_MUTUAL)
        else:
            matches, num_candidates = _filtered_matches(self.match_filter, src, tgt, fs, ft, voxel)
            mutual_applied = False
            info["num_candidates"] = num_candidates
        timings["matching"] = time.perf_counter() - t0
        info.update(num_matches=len(matches), mutual_applied=mutual_applied)
        if len(matches) < 3:
            self._fail(f"only {len(matches)} feature matches (3 needed)", voxel)
            return np.eye(4), 0.0, math.inf, None, False
        t1 = time.perf_counter()
        with _Recorder():
            res = ransac(src, tgt, matches, distance_threshold=threshold, max_iterations=self.max_iterations,
                         confidence=self.confidence, edge_length_ratio=self.edge_length_ratio,
                         random_state=check_random_state(self.random_state))
        timings["ransac"] = time.perf_counter() - t1
        info.update(ransac_iterations=res.num_iterations, ransac_inliers=res.num_inliers)
        if not res.converged:
            self._fail(f"RANSAC found no hypothesis with 3 inliers among {len(matches)} matches "
                       f"in {res.num_iterations} iterations", voxel)
            return np.eye(4), 0.0, math.inf, None, False
        T = np.asarray(res.transformation)
        info["ransac_transformation"] = T.copy()
        if self.refine is None:
            fitness, rmse, pairs = evaluate_registration(src, tgt, T, threshold)
            return T, fitness, rmse, pairs, True
        t2 = time.perf_counter()
        with _Recorder() as rec:
            out = icp(src, tgt, T, max_correspondence_distance=self._scale("icp_distance", voxel),
                      method="point_to_plane", max_iterations=self.icp_max_iterations, target_normals=nt)
        timings["icp"] = time.perf_counter() - t2
        info.update(icp_iterations=out.num_iterations, icp_converged=out.converged,
                    icp_message=" ".join(rec.messages))
        return np.asarray(out.transformation), out.fitness, out.inlier_rmse, out.correspondences, True

    def _open3d_seed(self) -> int | None:
        if self.random_state is None:
            return None
        if isinstance(self.random_state, (int, np.integer)):
            return int(self.random_state) % (2**31 - 1)
        return int(check_random_state(self.random_state).integers(2**31 - 1))

    def _run_open3d(self, src, tgt, ns, nt, fs, ft, voxel, timings, info):
        import open3d as o3d

        from ..features.fpfh import _o3d_cloud

        reg = o3d.pipelines.registration
        threshold = self._scale("distance_threshold", voxel)
        seed = self._open3d_seed()
        if seed is not None:
            o3d.utility.random.seed(seed)
        cs, ct = _o3d_cloud(src, ns), _o3d_cloud(tgt, nt)
        features = []
        for f in (fs, ft):
            feat = reg.Feature()
            feat.data = np.ascontiguousarray(f.T)
            features.append(feat)
        checkers = [reg.CorrespondenceCheckerBasedOnDistance(threshold)]
        if self.edge_length_ratio is not None:
            checkers.insert(0, reg.CorrespondenceCheckerBasedOnEdgeLength(float(self.edge_length_ratio)))
        t0 = time.perf_counter()
        res = reg.registration_ransac_based_on_feature_matching(
            cs, ct, features[0], features[1], bool(self.mutual), threshold,
            reg.TransformationEstimationPointToPoint(False), 3, checkers,
            reg.RANSACConvergenceCriteria(int(self.max_iterations), float(self.confidence)),
        )
        timings["ransac"] = time.perf_counter() - t0
        pairs = np.asarray(res.correspondence_set, dtype=np.int64).reshape(-1, 2)
        info["ransac_inliers"] = len(pairs)
        if len(pairs) < 3:
            self._fail("Open3D's RANSAC found no hypothesis with 3 inliers", voxel)
            return np.eye(4), 0.0, math.inf, None, False
        T = np.array(res.transformation, dtype=np.float64)
        info["ransac_transformation"] = T.copy()
        if self.refine is None:
            return T, float(res.fitness), _o3d_rmse(res), pairs, True
        t1 = time.perf_counter()
        out = reg.registration_icp(
            cs, ct, self._scale("icp_distance", voxel), T, reg.TransformationEstimationPointToPlane(),
            reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6,
                                       max_iteration=int(self.icp_max_iterations)),
        )
        timings["icp"] = time.perf_counter() - t1
        pairs = np.asarray(out.correspondence_set, dtype=np.int64).reshape(-1, 2)
        return np.array(out.transformation, dtype=np.float64), float(out.fitness), _o3d_rmse(out), pairs, True


_FILTER_MIN_KEEP = 20  # RANSAC gets at least the filter's best 20 matches


@functools.lru_cache(maxsize=4)
def _load_match_filter(weights_file: str, stamp: int):
    """The filter saved at ``weights_file``, loaded once per file version (``stamp``: its modification time)."""
    from ..models.match_filter import MatchFilter

    return MatchFilter.load(os.path.dirname(weights_file))


def _filtered_matches(match_filter, src, tgt, fs, ft, voxel) -> tuple[np.ndarray, int]:
    """(K, 2) matches the learned filter keeps (probability >= 0.5, at least the best 20), and the candidates."""
    from ..models.match_filter import MatchFilter, match_candidates

    path = MatchFilter.weights_file(match_filter if isinstance(match_filter, str) else os.fspath(match_filter))
    model = _load_match_filter(str(path), path.stat().st_mtime_ns)
    cand = match_candidates(src, tgt, fs, ft, voxel, sigma=model.sigma)
    prob = model.probabilities(cand, src, tgt, voxel)
    count = max(_FILTER_MIN_KEEP, int((prob >= 0.5).sum()))
    keep = np.sort(np.argsort(-prob, kind="stable")[:count])
    return cand.pairs[keep], len(cand.pairs)


def _o3d_rmse(result: Any) -> float:
    """Open3D reports 0 RMSE when nothing matched; pcreg reports inf."""
    return float(result.inlier_rmse) if len(result.correspondence_set) else math.inf
