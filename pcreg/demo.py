"""The demo behind ``make demo``: real work on the bundled LiDAR pair with the foundation components.

1. Voxelize both frames (``pcreg.ops.grid_subsample``).
2. Serialize the source along several curves and print locality statistics: the mean distance between
   consecutive points in curve order, against a random order.
3. Register the pair with pcreg's own point-to-plane ICP from the identity, coarse then fine, and print
   the rotation and translation errors against the ground truth.

Run it with ``python -m pcreg.demo``.
"""

from __future__ import annotations

import sys
import time

import numpy as np


def _locality_table(points: np.ndarray, grid_size: float) -> list[str]:
    from .serialization import serialize

    orders = ["hilbert", "z", "z-trans", "xyz"]
    t0 = time.perf_counter()
    s = serialize(points, order=orders, grid_size=grid_size)
    elapsed = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    perms = list(zip(s.orders, s.order)) + [("random", rng.permutation(len(points)))]
    lines = [f"  serialized {len(points)} points along {len(orders)} curves in {elapsed * 1e3:.1f} ms "
             f"(grid {grid_size} m, depth {s.depth})",
             f"  {'order':10s} {'mean step (m)':>14s} {'median (m)':>11s} {'steps < 2 cells':>16s}"]
    for name, perm in perms:
        step = np.linalg.norm(np.diff(points[np.asarray(perm)], axis=0), axis=1)
        lines.append(f"  {name:10s} {step.mean():14.3f} {np.median(step):11.3f} {np.mean(step < 2 * grid_size):16.1%}")
    return lines


def _warm_up(source: np.ndarray, target: np.ndarray) -> None:
    """Run every kernel once on a few points, so the timings below exclude numba's first compilation."""
    from .ops import grid_subsample
    from .serialization import serialize
    from .solvers import icp

    import warnings

    serialize(grid_subsample(source, 0.5).points, order=["hilbert", "z", "z-trans", "xyz"], grid_size=0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # two iterations are not meant to converge
        icp(source, target, np.eye(4), method="point_to_plane", max_correspondence_distance=1.0, max_iterations=2)


def main(argv: list[str] | None = None) -> int:
    from .data import load_lidar_pair
    from .metrics import rotation_error, translation_error
    from .ops import grid_subsample
    from .solvers import icp

    voxel = 0.15
    pair = load_lidar_pair()
    print(f"pcreg demo: bundled LiDAR pair, {len(pair.source)} source and {len(pair.target)} target points")
    t0 = time.perf_counter()
    _warm_up(pair.source[:500], pair.target[:500])
    print(f"  numba kernels ready in {time.perf_counter() - t0:.1f} s (compiled once, then cached on disk)")
    t0 = time.perf_counter()
    source = grid_subsample(pair.source, voxel).points
    target = grid_subsample(pair.target, voxel).points
    print(f"  voxelized at {voxel} m: {len(source)} and {len(target)} points ({(time.perf_counter() - t0) * 1e3:.1f} ms)")

    print("\nLocality of the source along space-filling curves (lower mean step = better locality):")
    print("\n".join(_locality_table(source, grid_size=voxel)))

    print("\nPoint-to-plane ICP from the identity (1.0 m, then 3 voxels correspondence distance):")
    T_gt = pair.T_target_source
    estimates = [("initial (identity)", np.eye(4))]
    t0 = time.perf_counter()
    for stage, distance in (("coarse ICP", 1.0), ("fine ICP", 3 * voxel)):
        result = icp(source, target, estimates[-1][1], method="point_to_plane",
                     max_correspondence_distance=distance, max_iterations=60)
        estimates.append((stage, result.transformation))
        print(f"  {stage}: {result.num_iterations} iterations, fitness {result.fitness:.3f}, "
              f"inlier RMSE {result.inlier_rmse:.3f} m, converged={result.converged}")
    elapsed = time.perf_counter() - t0
    for label, T in estimates:
        print(f"  {label:20s} RRE {rotation_error(T, T_gt):7.3f} deg   RTE {translation_error(T, T_gt):7.3f} m")
    print(f"  registration time {elapsed * 1e3:.0f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
