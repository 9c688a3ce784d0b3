"""Classical Registrators on pcreg's own solvers.

- :class:`ICPRegistrator`: local refinement (point-to-point or point-to-plane) from ``init``.

Every radius derives from one ``voxel_size`` (the scale of the data after voxel downsampling), with
documented multipliers.
"""

from __future__ import annotations

import time
import numpy as np

from ..validation import check_option, check_scalar
from .base import BaseRegistrator, RegistrationResult

__all__ = ["ICPRegistrator"]


def downsample(points: np.ndarray, voxel_size: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Voxel barycentres of ``points`` and, for each voxel, the index of its first input point.

    With ``voxel_size=None`` the points are returned as they are, with the identity index map.

    Shape:
        points: (N, 3) -> (M, 3), representatives (M,) int64.
    """
    if voxel_size is None:
        return points, np.arange(len(points), dtype=np.int64)
    from ..ops import grid_subsample

    sub = grid_subsample(points, voxel_size)
    first = np.empty(len(sub.points), dtype=np.int64)
    first[sub.inverse[::-1]] = np.arange(len(points) - 1, -1, -1, dtype=np.int64)
    return sub.points, first


class ICPRegistrator(BaseRegistrator):
    """Iterative closest point with pcreg's solver (:func:`pcreg.solvers.icp`).

    ICP is local: it refines ``init`` (identity when None) and needs a start within a fraction of
    ``max_correspondence_distance`` of the answer; use it after a global method (e.g. in a
    :class:`~pcreg.registration.RegistrationPipeline`).

    Args:
        voxel_size: downsample both clouds to this voxel size first (None: use them as given).
        method: ``"point_to_plane"`` (default; faster convergence on surfaces) or ``"point_to_point"``.
        max_correspondence_distance: pairs farther apart are ignored; default ``2 * voxel_size``
            (required when ``voxel_size`` is None).
        max_iterations: iteration cap.
        tolerance: stop when the relative change of the RMSE and of the pose falls below it.
        normals_k: neighbours for the target normals (point-to-plane).
        verbose: progress bar in ``predict_many`` when > 0.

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
        voxel_size: float | None = None,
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
        check_scalar(self.voxel_size, "voxel_size", min=0, include_min=False, allow_none=True)
        check_option(self.method, "method", ("point_to_plane", "point_to_point"))
        check_scalar(self.max_correspondence_distance, "max_correspondence_distance", min=0, include_min=False,
                     allow_none=True)
        if self.voxel_size is None and self.max_correspondence_distance is None:
            raise ValueError("ICPRegistrator needs voxel_size or max_correspondence_distance; pass at least one")
        check_scalar(self.max_iterations, "max_iterations", kind=int, min=1)
        check_scalar(self.tolerance, "tolerance", min=0)
        check_scalar(self.normals_k, "normals_k", kind=int, min=3)
        check_scalar(self.verbose, "verbose", kind=int, min=0)

    @property
    def _distance(self) -> float:
        if self.max_correspondence_distance is not None:
            return float(self.max_correspondence_distance)
        return 2.0 * float(self.voxel_size)

    def _register(self, source: np.ndarray, target: np.ndarray, init: np.ndarray | None) -> RegistrationResult:
        from ..solvers import icp

        t0 = time.perf_counter()
        src, src_ids = downsample(source, self.voxel_size)
        tgt, tgt_ids = downsample(target, self.voxel_size)
        t1 = time.perf_counter()
        res = icp(src, tgt, init, method=self.method, max_correspondence_distance=self._distance,
                  max_iterations=self.max_iterations, tolerance=self.tolerance, normals_k=self.normals_k)
        t2 = time.perf_counter()
        corr = np.asarray(res.correspondences, dtype=np.int64).reshape(-1, 2)
        corr = np.stack([src_ids[corr[:, 0]], tgt_ids[corr[:, 1]]], axis=1) if len(corr) else corr
        info = {"timings": {"downsample": t1 - t0, "icp": t2 - t1}, "num_iterations": res.num_iterations,
                "num_source_points": len(src), "num_target_points": len(tgt)}
        return RegistrationResult(res.transformation, res.fitness, res.inlier_rmse, corr, res.converged, info)
