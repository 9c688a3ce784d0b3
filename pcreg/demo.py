"""The demo behind ``make demo`` / ``pcreg demo``: a real global registration, with a picture.

1. Load the bundled real LiDAR pair and move its source by a large seeded random motion (up to 180
   degrees and 5 m), so that no local method could start from the identity.
2. Register it with pcreg's classical pipeline: voxel downsampling, FPFH features, pcreg's numba RANSAC,
   point-to-plane ICP (:class:`pcreg.registration.FPFHRansacRegistrator`).
3. Print the rotation and translation errors against the ground truth after each stage, and the timings.
4. Write a before/after PNG (:func:`pcreg.viz.render_registration`).

Run it with ``python -m pcreg.demo [--png PATH]`` or ``pcreg demo``.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings

import numpy as np

VOXEL = 0.3
SEED = 2026


def _warm_up(source: np.ndarray, target: np.ndarray, registrator) -> None:
    """Run the pipeline once on a few points, so the timings exclude numba's first compilation."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a 2000-point toy run is not meant to succeed
        registrator.register(source[::40], target[::40])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="pcreg demo", description=__doc__.splitlines()[0])
    parser.add_argument("--png", default="pcreg-demo.png", help="where to write the picture")
    args = parser.parse_args(argv)

    from .data import load_lidar_pair
    from .geometry import apply_transform, compose, invert_transform, random_transform
    from .metrics import rotation_error, translation_error
    from .registration.classical import FPFHRansacRegistrator
    from .viz import render_registration

    pair = load_lidar_pair()
    motion = random_transform(np.random.default_rng(SEED), max_angle=180.0, max_translation=5.0)
    source = apply_transform(pair.source, motion)
    T_gt = compose(pair.T_target_source, invert_transform(motion))
    print(f"pcreg demo: bundled real LiDAR pair, {len(source)} source and {len(pair.target)} target points;")
    print(f"  the source is moved by a random motion of {rotation_error(motion, np.eye(4)):.1f} deg and "
          f"{np.linalg.norm(motion[:3, 3]):.2f} m (seed {SEED})")

    registrator = FPFHRansacRegistrator(voxel_size=VOXEL, random_state=0)
    t0 = time.perf_counter()
    _warm_up(source, pair.target, registrator)
    print(f"  numba kernels ready in {time.perf_counter() - t0:.1f} s (compiled once, then cached on disk)")

    result = registrator.register(source, pair.target)
    coarse = result.info.get("ransac_transformation", result.transformation)
    print(f"\n{registrator!r}")
    print(f"  {'stage':22s} {'RRE (deg)':>10s} {'RTE (m)':>9s}")
    for label, T in (("initial (identity)", np.eye(4)), ("FPFH + RANSAC", coarse), ("+ ICP refinement", result.transformation)):
        print(f"  {label:22s} {rotation_error(T, T_gt):10.3f} {translation_error(T, T_gt):9.3f}")
    timings = ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in result.info["timings"].items())
    print(f"  timings: {timings}")
    print(f"  fitness {result.fitness:.3f}, inlier RMSE {result.inlier_rmse:.3f} m, converged={result.converged}")

    path = render_registration(source, pair.target, result.transformation, args.png,
                               title="pcreg demo: FPFH + RANSAC + ICP on a real LiDAR pair")
    print(f"\nwrote {path}")
    ok = rotation_error(result.transformation, T_gt) < 1.0 and translation_error(result.transformation, T_gt) < 0.2
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
