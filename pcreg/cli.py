"""The ``pcreg`` command line: ``register``, ``demo``, ``bench`` and ``--version``.

Bad input ends with a one-line error on stderr and exit code 2; a registration that the method reports
as failed (``converged=False``) exits with 1 after printing its result.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ._version import __version__

__all__ = ["main", "METHODS"]


def _fpfh_ransac(voxel_size: float, seed: int):
    from .registration.classical import FPFHRansacRegistrator

    return FPFHRansacRegistrator(voxel_size=voxel_size, random_state=seed)


def _fpfh_ransac_open3d(voxel_size: float, seed: int):
    from .registration.classical import FPFHRansacRegistrator

    return FPFHRansacRegistrator(voxel_size=voxel_size, engine="open3d", random_state=seed)


def _icp(voxel_size: float, seed: int):
    from .registration import ICPRegistrator

    return ICPRegistrator(voxel_size=voxel_size)


METHODS: dict[str, tuple[Callable[[float, int], object], str]] = {
    "fpfh-ransac": (_fpfh_ransac, "global: FPFH features, pcreg's RANSAC, point-to-plane ICP refinement"),
    "fpfh-ransac-open3d": (_fpfh_ransac_open3d, "the same pipeline with Open3D's RANSAC and ICP"),
    "icp": (_icp, "local: point-to-plane ICP from --init (identity by default)"),
}
"""Registration methods of ``pcreg register --method``: name -> (factory(voxel_size, seed), description)."""


class _Failure(Exception):
    """A user-facing error: printed as one line, exit code 2."""


def _format_matrix(T: np.ndarray) -> str:
    return "\n".join(" ".join(f"{v: .9f}" for v in row) for row in T)


def _register(args: argparse.Namespace) -> int:
    from .io import read_points, read_transform, write_transform

    factory, _ = METHODS[args.method]
    source = read_points(args.source)
    target = read_points(args.target)
    init = None
    if args.init:
        try:
            init = read_transform(args.init)
        except ValueError as exc:
            raise _Failure(f"--init {args.init}: {exc}") from None
    registrator = factory(args.voxel_size, args.seed)
    result = registrator.register(source, target, init=init)
    print(_format_matrix(result.transformation))
    print(f"fitness {result.fitness:.4f}  inlier_rmse {result.inlier_rmse:.4g}  converged {result.converged}")
    timings = ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in result.info.get("timings", {}).items())
    print(f"timings: {timings}")
    if args.output:
        write_transform(args.output, result.transformation)
        print(f"wrote {args.output}")
    if args.png:
        from .viz import render_registration

        render_registration(source, target, result.transformation, args.png, T_init=init,
                            title=f"pcreg register --method {args.method}")
        print(f"wrote {args.png}")
    return 0 if result.converged else 1


def _demo(args: argparse.Namespace) -> int:
    from .demo import main as demo_main

    return demo_main(["--png", args.png] if args.png else [])


def _benchmarks_dir() -> Path:
    here = Path(__file__).resolve().parent.parent / "benchmarks"
    if not here.is_dir():
        raise _Failure("the benchmark scripts live in pcreg's source checkout (benchmarks/); "
                       "clone the repository to run them")
    return here


def _bench(args: argparse.Namespace) -> int:
    folder = _benchmarks_dir()
    available = sorted(p.stem[len("bench_"):] for p in folder.glob("bench_*.py"))
    if args.name is None:
        print("benchmarks: " + ", ".join(available))
        return 0
    if args.name not in available:
        raise _Failure(f"unknown benchmark {args.name!r}; available: {', '.join(available)}")
    cmd = [sys.executable, str(folder / f"bench_{args.name}.py"), *args.extra]
    return subprocess.call(cmd, cwd=folder.parent)


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not np.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``pcreg`` command."""
    parser = argparse.ArgumentParser(prog="pcreg", description="Rigid point cloud registration.")
    parser.add_argument("--version", action="version", version=f"pcreg {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    reg = sub.add_parser("register", help="register SOURCE onto TARGET and print T_target_source",
                         description="Estimate T_target_source (target ≈ R source + t) for two point cloud files.",
                         formatter_class=argparse.RawDescriptionHelpFormatter,
                         epilog="methods:\n" + "\n".join(f"  {k:20s} {d}" for k, (_, d) in METHODS.items()))
    reg.add_argument("source", help="source cloud (.ply, .pcd, .xyz, .npy, .npz, .bin, .las/.laz)")
    reg.add_argument("target", help="target cloud")
    reg.add_argument("--method", choices=sorted(METHODS), default="fpfh-ransac", help="default: fpfh-ransac")
    reg.add_argument("--voxel-size", type=_positive_float, default=0.05,
                     help="voxel size in the clouds' units; every radius derives from it (default 0.05)")
    reg.add_argument("--init", metavar="T.txt", help="initial 4x4 T_target_source (for icp)")
    reg.add_argument("-o", "--output", metavar="T.txt", help="write the estimated 4x4 matrix here")
    reg.add_argument("--png", metavar="PATH", help="write a before/after picture")
    reg.add_argument("--seed", type=int, default=0, help="random_state of randomized methods (default 0)")
    reg.set_defaults(func=_register)

    demo = sub.add_parser("demo", help="register the bundled real LiDAR pair and draw it",
                          description="Register the bundled LiDAR pair, print the errors against its ground "
                                      "truth and write a before/after PNG.")
    demo.add_argument("--png", metavar="PATH", help="where to write the picture (default pcreg-demo.png)")
    demo.set_defaults(func=_demo)

    bench = sub.add_parser("bench", help="run a benchmark script from benchmarks/",
                           description="Run benchmarks/bench_NAME.py (from a source checkout); "
                                       "without NAME, list them.")
    bench.add_argument("name", nargs="?", help="benchmark name, e.g. serialization, ops, classical")
    bench.add_argument("extra", nargs=argparse.REMAINDER, help="arguments passed to the script")
    bench.set_defaults(func=_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``pcreg`` console script; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (_Failure, ValueError, TypeError, OSError, ImportError) as exc:
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"pcreg {args.command}: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # pragma: no cover
        return 130


if __name__ == "__main__":  # pragma: no cover
    os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")
    sys.exit(main())
