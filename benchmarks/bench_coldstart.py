"""Whole-process time of one ``pcreg register`` call, cold and warm, against the registration's own work.

Each run is a fresh process, ``pcreg register SOURCE TARGET --method M`` on a pair of 10 000-point clouds
(random subsets of the bundled LiDAR pair, written as .ply), with the default ``--voxel-size auto`` and with
``--voxel-size 0.3`` (the pair's tuned voxel). *Process* is the wall time of the whole command (interpreter
start, imports, loading the numba kernels from their disk cache and the weights, reading the files, the
registration, printing); *register* is the time of the ``register`` call inside it, as the command prints it
(``timings: ... total``), which includes what its first call loads; the difference is the start-up cost. The first run after a change of pcreg's
source compiles kernels; it is discarded (one warm-up process per method), so *cold* means a new process
with warm disk caches, what a user meets on every one-shot call. *Warm* is a second ``register`` call in the
same process (the Python API), for comparison. What loads at start-up is listed by
``python -X importtime -m pcreg.cli register ...``.

    python benchmarks/bench_coldstart.py            # writes docs/benchmarks/coldstart.md
    python benchmarks/bench_coldstart.py --repeats 1 --quick
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import markdown_table, write_report  # noqa: E402

METHODS = ("fpfh-ransac", "mtpcr-icp")
VOXELS = ("auto", "0.3")
NUM_POINTS = 10_000


def write_pair(folder: Path) -> tuple[Path, Path]:
    """Random 10 000-point subsets (seed 0) of the bundled LiDAR pair, as .ply files in ``folder``."""
    import numpy as np

    from pcreg.data import load_lidar_pair
    from pcreg.io import write_points

    pair = load_lidar_pair()
    rng = np.random.default_rng(0)
    paths = folder / "source.ply", folder / "target.ply"
    for path, cloud in zip(paths, (pair.source, pair.target)):
        write_points(path, cloud[rng.choice(len(cloud), NUM_POINTS, replace=False)])
    return paths


def run_command(method: str, voxel: str, source: Path, target: Path) -> tuple[float, float]:
    """(process seconds, register seconds) of one fresh ``pcreg register`` process."""
    cmd = [sys.executable, "-m", "pcreg.cli", "register", str(source), str(target), "--method", method,
           "--voxel-size", voxel]
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONWARNINGS": "ignore"})
    process = time.perf_counter() - t0
    if out.returncode not in (0, 1):  # 1: registered but not converged
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{out.stderr[-2000:]}")
    m = re.search(r"total (\d+) ms", out.stdout)
    if m is None:
        raise RuntimeError(f"no 'total' timing in the output of {' '.join(cmd)}:\n{out.stdout}")
    return process, int(m.group(1)) / 1e3


def warm_register(method: str, voxel: str, source: Path, target: Path) -> float:
    """Seconds of a second ``register`` call in one process (the command's Registrator)."""
    import warnings

    from pcreg.cli import build_registrator
    from pcreg.io import read_points

    reg = build_registrator(method, voxel if voxel == "auto" else float(voxel))
    src, tgt = read_points(source), read_points(target)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reg.register(src, tgt)
        t0 = time.perf_counter()
        reg.register(src, tgt)
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="cold processes per method and voxel (median)")
    ap.add_argument("--quick", action="store_true", help="print the table, do not write the report")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    import numpy as np

    with tempfile.TemporaryDirectory() as tmp:
        source, target = write_pair(Path(tmp))
        rows = []
        for method in METHODS:
            run_command(method, "auto", source, target)  # compiles what the source change left uncompiled
            for voxel in VOXELS:
                runs = [run_command(method, voxel, source, target) for _ in range(args.repeats)]
                process = float(np.median([p for p, _ in runs]))
                work = float(np.median([w for _, w in runs]))
                warm = warm_register(method, voxel, source, target)
                rows.append([method, voxel, f"{process:.2f}", f"{work:.2f}", f"{process - work:.2f}", f"{warm:.2f}"])
    table = markdown_table(["method", "--voxel-size", "cold process (s)", "first register call in it (s)",
                            "start-up before it (s)", "warm register call (s)"], rows)
    body = (f"`pcreg register` on two {NUM_POINTS:,}-point clouds (random subsets of the bundled LiDAR pair), "
            f"median of {args.repeats} fresh processes per row. The first `register` call of a process also loads "
            "what it uses (numba kernels from their disk cache, Open3D for `fpfh-ransac-open3d`); *start-up* is "
            "the rest of the process: interpreter, imports (torch alone takes most of it for `mtpcr-icp`), the "
            "weights, reading the clouds. A warm call is a second `register` in one process (the Python API). "
            "`auto` estimates the voxel from the subsets, which are sparser than the scans they come from, so "
            "it is finer than the scans' 0.3 m.\n\n" + table + "\n")
    print(table)
    if not args.quick:
        command = "python benchmarks/bench_coldstart.py" + (" " + " ".join(argv if argv is not None else sys.argv[1:])
                                                            if (argv if argv is not None else sys.argv[1:]) else "")
        write_report("coldstart", "Cold start of the command line", command, body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
