"""The demo behind ``make demo`` / ``pcreg demo``: a real global registration with MT-PCR, with a picture.

1. Load the bundled real LiDAR pair and move its source by a seeded random motion (up to 45 degrees and
   5 m), so that no local method could start from the identity.
2. Register it with the shipped MT-PCR weights (:meth:`pcreg.registration.MTPCRRegistrator.from_pretrained`)
   refined by point-to-plane ICP, and, for comparison, with pcreg's classical pipeline (FPFH, numba RANSAC,
   ICP: :class:`pcreg.registration.FPFHRansacRegistrator`).
3. Print the rotation and translation errors against the ground truth after each stage, and the timings.
4. Write a before/after PNG (:func:`pcreg.viz.render_registration`) of the MT-PCR result (of the classical
   one, said so, if MT-PCR failed on this pair).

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
MAX_ANGLE = 45.0  # within the rotations the shipped model was trained on (60 degrees)
RRE_OK, RTE_OK = 1.0, 0.2


def _warm_up(source: np.ndarray, target: np.ndarray, registrator) -> None:
    """Run a method once on a few points, so the timings exclude numba's first compilation."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a toy run is not meant to succeed
        registrator.register(source[::20], target[::20])


def _errors(T: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    from .metrics import rotation_error, translation_error

    return float(rotation_error(T, T_gt)), float(translation_error(T, T_gt))


def _run(label: str, registrator, source: np.ndarray, target: np.ndarray, T_gt: np.ndarray, stages,
         description: str | None = None):
    _warm_up(source, target, registrator)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = registrator.register(source, target)
    print(f"\n{label}: {description or repr(registrator)}")
    print(f"  {'stage':24s} {'RRE (deg)':>10s} {'RTE (m)':>9s}")
    for name, T in stages(result):
        rre, rte = _errors(T, T_gt)
        print(f"  {name:24s} {rre:10.3f} {rte:9.3f}")
    print(f"  time {result.info['timings']['total'] * 1e3:.0f} ms, fitness {result.fitness:.3f}")
    rre, rte = _errors(result.transformation, T_gt)
    return result, rre < RRE_OK and rte < RTE_OK


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="pcreg demo", description=__doc__.splitlines()[0])
    parser.add_argument("--png", default="pcreg-demo.png", help="where to write the picture")
    args = parser.parse_args(argv)

    from .data import load_lidar_pair
    from .geometry import apply_transform, compose, invert_transform, random_transform
    from .metrics import rotation_error
    from .registration import ICPRegistrator, MTPCRRegistrator, RegistrationPipeline
    from .registration.classical import FPFHRansacRegistrator
    from .registration.learned import RECOMMENDED
    from .viz import render_registration

    pair = load_lidar_pair()
    motion = random_transform(np.random.default_rng(SEED), max_angle=MAX_ANGLE, max_translation=5.0)
    source = apply_transform(pair.source, motion)
    T_gt = compose(pair.T_target_source, invert_transform(motion))
    print(f"pcreg demo: bundled real LiDAR pair, {len(source)} source and {len(pair.target)} target points;")
    print(f"  the source is moved by a random motion of {rotation_error(motion, np.eye(4)):.1f} deg and "
          f"{np.linalg.norm(motion[:3, 3]):.2f} m (seed {SEED})")

    t0 = time.perf_counter()
    mtpcr = RegistrationPipeline([("mtpcr", MTPCRRegistrator.from_pretrained(verbose=0)),
                                  ("icp", ICPRegistrator(voxel_size=VOXEL))])
    learned, learned_ok = _run(
        f"MT-PCR (shipped {RECOMMENDED} weights) + ICP", mtpcr, source, pair.target, T_gt,
        lambda r: (("initial (identity)", np.eye(4)), ("MT-PCR", r.info["steps"]["mtpcr"].transformation),
                   ("+ ICP refinement", r.transformation)),
        description=f"MTPCRRegistrator.from_pretrained() ({RECOMMENDED!r}), then ICPRegistrator(voxel_size={VOXEL})")
    classical, classical_ok = _run(
        "classical FPFH + RANSAC + ICP", FPFHRansacRegistrator(voxel_size=VOXEL, random_state=0), source,
        pair.target, T_gt,
        lambda r: (("FPFH + RANSAC", r.info.get("ransac_transformation", r.transformation)),
                   ("+ ICP refinement", r.transformation)))
    print(f"\n  (numba kernels compile once, then load from the disk cache; this run: "
          f"{time.perf_counter() - t0:.1f} s in all)")

    if learned_ok:
        shown, title = learned, "pcreg demo: MT-PCR + ICP on a real LiDAR pair"
    else:
        print("\nMT-PCR did not register this pair within 1 deg / 0.2 m; the picture shows the classical result")
        shown, title = classical, "pcreg demo: FPFH + RANSAC + ICP on a real LiDAR pair (MT-PCR failed)"
    path = render_registration(source, pair.target, shown.transformation, args.png, title=title)
    print(f"\nwrote {path}")
    return 0 if (learned_ok or classical_ok) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
