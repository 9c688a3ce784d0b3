"""Pictures of Z-order and Hilbert paths through a real LiDAR scan, and of the pair before/after alignment.

1. Load the bundled LiDAR pair (``pcreg.data.load_lidar_pair``), crop the source to a 24 m x 24 m square
   around the sensor and voxelize it (``pcreg.ops.grid_subsample``), so the curve stays readable.
2. Serialize it along the Z-order ("z") and Hilbert curves (``pcreg.serialization.serialize``) and print
   each curve's locality: the mean distance between consecutive points in curve order (lower is better),
   against a random order.
3. Draw both paths (``pcreg.viz.render_serialization``) and the pair before and after applying the
   ground-truth pose (``pcreg.viz.render_registration``); round-trip the cropped cloud and the pose through
   ``pcreg.io`` on the way.

Outputs go to the folder in ``PCREG_EXAMPLES_OUT`` if set, else ``examples/out/``.
Run: ``python examples/serialize_and_plot.py``
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pcreg.data import load_lidar_pair
from pcreg.io import read_points, read_transform, write_points, write_transform
from pcreg.ops import grid_subsample
from pcreg.serialization import serialize
from pcreg.viz import render_registration, render_serialization

HALF_SIDE = 12.0  # m, half the side of the crop around the sensor
VOXEL = 0.8  # m


def mean_step(points: np.ndarray, order: np.ndarray) -> float:
    """Mean distance between consecutive points along ``order``."""
    return float(np.linalg.norm(np.diff(points[order], axis=0), axis=1).mean())


def main() -> None:
    out = Path(os.environ.get("PCREG_EXAMPLES_OUT") or Path(__file__).resolve().parent / "out")
    out.mkdir(parents=True, exist_ok=True)
    pair = load_lidar_pair()

    inside = (np.abs(pair.source[:, :2]) < HALF_SIDE).all(axis=1)
    crop = grid_subsample(pair.source[inside], VOXEL).points
    print(f"cropped the source to {inside.sum()} points within {HALF_SIDE} m of the sensor, "
          f"voxelized at {VOXEL} m: {len(crop)} points")

    # Save and reload the crop and the pose: PLY and text round-trip exactly.
    crop = read_points(write_points(out / "source_crop.ply", crop))
    T_gt = read_transform(write_transform(out / "T_target_source.txt", pair.T_target_source))

    s = serialize(crop, order=["z", "hilbert"], grid_size=VOXEL)
    rng = np.random.default_rng(0)
    print(f"locality (mean step between consecutive points, grid {VOXEL} m, depth {s.depth}):")
    for name, perm in zip(s.orders, s.order):
        print(f"  {name:8s} mean step {mean_step(crop, perm):.3f} m")
    print(f"  {'random':8s} mean step {mean_step(crop, rng.permutation(len(crop))):.3f} m")

    curves = render_serialization(crop, out / "serialization_paths.png", orders=("z", "hilbert"),
                                  grid_size=VOXEL, title="Z-order and Hilbert paths through a LiDAR scan (top view)")
    print(f"wrote {curves}")
    pair_png = render_registration(pair.source, pair.target, T_gt, out / "lidar_pair_alignment.png",
                                   max_points=15000, title="bundled LiDAR pair: identity vs ground truth")
    print(f"wrote {pair_png}")


if __name__ == "__main__":
    main()
