"""Robust registration of the real LiDAR pair from noisy putative correspondences.

The foundation components end to end, without any learned or hand-crafted descriptor:

1. voxelize both frames (``pcreg.ops.grid_subsample``);
2. move the source by a large random rigid motion (``pcreg.geometry``), so ICP alone cannot work;
3. build putative correspondences: true nearest neighbours under the ground truth for 30 % of the
   source points, random target points for the other 70 % (outliers), as a feature matcher would;
4. estimate the pose with pcreg's seeded RANSAC (``pcreg.solvers.ransac``), refine with point-to-plane ICP;
5. score with ``pcreg.metrics`` against the ground truth.

Run: ``python examples/register_from_correspondences.py``
"""

from __future__ import annotations

import time

import numpy as np

from pcreg.data import load_lidar_pair
from pcreg.geometry import apply_transform, compose, invert_transform, random_transform
from pcreg.metrics import inlier_ratio, rotation_error, translation_error
from pcreg.ops import grid_subsample, knn
from pcreg.solvers import icp, ransac

VOXEL = 0.3
INLIER_FRACTION = 0.3


def main() -> None:
    rng = np.random.default_rng(7)
    pair = load_lidar_pair()
    source = grid_subsample(pair.source, VOXEL).points
    target = grid_subsample(pair.target, VOXEL).points

    # A large unknown motion of the source: the ground truth becomes T_gt = T_orig @ inverse(motion).
    motion = random_transform(rng, max_angle=90.0, max_translation=5.0)
    source = apply_transform(source, motion)
    T_gt = compose(pair.T_target_source, invert_transform(motion))

    # Putative correspondences: true nearest neighbours for a fraction of the points, random otherwise.
    nearest, dist = knn(apply_transform(source, T_gt), target, 1)
    src_idx = rng.permutation(len(source))[:2000]
    is_true = rng.random(len(src_idx)) < INLIER_FRACTION
    tgt_idx = np.where(is_true, nearest[src_idx, 0], rng.integers(0, len(target), len(src_idx)))
    corr = np.stack([src_idx, tgt_idx], axis=1)
    ir = inlier_ratio(source[corr[:, 0]], target[corr[:, 1]], T_gt, threshold=2 * VOXEL)
    print(f"{len(source)} source / {len(target)} target points, {len(corr)} putative correspondences, "
          f"inlier ratio {ir:.1%}")

    t0 = time.perf_counter()
    coarse = ransac(source, target, corr, distance_threshold=2 * VOXEL, random_state=0)
    t1 = time.perf_counter()
    fine = icp(source, target, coarse.transformation, method="point_to_plane",
               max_correspondence_distance=2 * VOXEL, max_iterations=50)
    t2 = time.perf_counter()

    print(f"{'stage':8s} {'RRE (deg)':>10s} {'RTE (m)':>9s} {'time (ms)':>10s}")
    for name, T, dt in (("RANSAC", coarse.transformation, t1 - t0), ("ICP", fine.transformation, t2 - t1)):
        print(f"{name:8s} {rotation_error(T, T_gt):10.3f} {translation_error(T, T_gt):9.3f} {dt * 1e3:10.1f}")
    print(f"RANSAC: {coarse.num_inliers} inliers after {coarse.num_iterations} iterations; "
          f"ICP fitness {fine.fitness:.3f}")
    if not (rotation_error(fine.transformation, T_gt) < 2.0 and translation_error(fine.transformation, T_gt) < 0.3):
        raise SystemExit("registration failed")


if __name__ == "__main__":
    main()
