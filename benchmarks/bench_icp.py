"""Benchmark of pcreg's ICP against Open3D's ``registration_icp`` on the bundled LiDAR pair.

Data: the bundled LiDAR frame pair (``pcreg.data.load_lidar_pair``, metres), both frames voxelized with
``pcreg.ops.grid_subsample`` at 0.1 m and 0.25 m. Ground truth: the pair's ``T_target_source`` projected onto
a rotation. Two starts: the identity (the frames are ~0.5 m / 0.7 degrees apart) and the ground truth
perturbed by (0.02, -0.02, 0.01) rad and (0.2, -0.1, 0.1) m.

Both libraries get the same arrays, ``max_correspondence_distance`` (5 voxels) and target normals
(``pcreg.ops.estimate_normals``, k = 16, computed once, outside the timings, and given to both: Open3D needs
them on the target cloud). Two budgets:

- "tol 1e-6": tolerance 1e-6 on both sides (pcreg ``tolerance``; Open3D ``relative_fitness`` and
  ``relative_rmse``), at most 50 iterations. The stopping rules differ (pcreg: an update below the tolerance,
  or the RMSE unchanged to the tolerance with the same inlier count; Open3D: fitness and RMSE both changed by
  less than the tolerance), so each side makes its own number of iterations, both reported.
- "same iterations": pcreg with tolerance 1e-12 and at most 30 iterations makes n updates (fewer than 30 when
  it reaches an exact fixed point); Open3D then runs with ``max_iteration=n`` and tolerances 0, so exactly n:
  the same work, compared like for like.

Open3D's iteration count is read from its debug log ("ICP Iteration #" lines).

Timings: best of 5 after a warm-up, wall time of one call (pcreg ``icp`` on numpy arrays, including its
validation and kd-tree build; Open3D ``registration_icp`` on prebuilt ``PointCloud`` objects, including its
kd-tree build). RRE (degrees) and RTE (metres) against the ground truth with ``pcreg.metrics``.

Threads: "all threads" runs numba with its default thread count and Open3D with its default OpenMP threads;
"1 thread" re-runs this script in a subprocess with ``OMP_NUM_THREADS=1`` (Open3D's OpenMP, read at start-up)
and numba pinned to one thread (``pcreg._numba.num_threads(1)``).

Run: ``.venv/bin/python benchmarks/bench_icp.py``
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import numba
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import best_time, markdown_table, write_report  # noqa: E402

from pcreg._numba import num_threads  # noqa: E402
from pcreg.data import load_lidar_pair  # noqa: E402
from pcreg.exceptions import ConvergenceWarning  # noqa: E402
from pcreg.geometry import axis_angle_to_rotation, compose, make_transform, project_to_rotation  # noqa: E402
from pcreg.metrics import rotation_error, translation_error  # noqa: E402
from pcreg.ops import estimate_normals, grid_subsample  # noqa: E402
from pcreg.solvers import icp  # noqa: E402

VOXELS = (0.1, 0.25)
METHODS = ("point_to_point", "point_to_plane")
BUDGETS = ("tol 1e-6", "same iterations")
REPEATS = 7


def _cases():
    pair = load_lidar_pair()
    T = pair.T_target_source  # stored with 6 digits
    T_gt = make_transform(project_to_rotation(T[:3, :3]), T[:3, 3])
    perturbed = compose(make_transform(axis_angle_to_rotation([0.02, -0.02, 0.01]), [0.2, -0.1, 0.1]), T_gt)
    inits = {"identity": np.eye(4), "perturbed": perturbed}
    for voxel in VOXELS:
        src = grid_subsample(pair.source, voxel).points
        tgt = grid_subsample(pair.target, voxel).points
        normals = np.asarray(estimate_normals(tgt, k=16))
        yield voxel, src, tgt, normals, inits, T_gt


def _open3d_iterations(run) -> int:
    """Number of ICP updates Open3D makes in ``run()``, counted in its debug log (written to the C stdout)."""
    import open3d as o3d

    sys.stdout.flush()
    with tempfile.TemporaryFile(mode="w+") as tmp:
        saved = os.dup(1)
        os.dup2(tmp.fileno(), 1)
        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Debug)
        try:
            run()
        finally:
            o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
            sys.stdout.flush()
            os.dup2(saved, 1)
            os.close(saved)
        tmp.seek(0)
        return tmp.read().count("ICP Iteration #")


def measure() -> list[dict]:
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    rows = []
    for voxel, src, tgt, normals, inits, T_gt in _cases():
        max_d = 5 * voxel
        S = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
        G = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
        G.normals = o3d.utility.Vector3dVector(normals)
        for method in METHODS:
            estimation = (reg.TransformationEstimationPointToPoint() if method == "point_to_point"
                          else reg.TransformationEstimationPointToPlane())
            kw = {"target_normals": normals} if method == "point_to_plane" else {}
            for init_name, init in inits.items():
                for budget in BUDGETS:
                    tol, iters = (1e-6, 50) if budget == "tol 1e-6" else (1e-12, 30)

                    def ours(tol=tol, iters=iters, init=init, kw=kw, method=method, max_d=max_d):
                        with warnings.catch_warnings():
                            warnings.simplefilter("ignore", ConvergenceWarning)
                            return icp(src, tgt, init, max_correspondence_distance=max_d, method=method,
                                       max_iterations=iters, tolerance=tol, **kw)

                    a = ours()
                    o3d_tol, o3d_iters = (tol, iters) if budget == "tol 1e-6" else (0.0, a.num_iterations)

                    def theirs(m=o3d_iters, tol=o3d_tol, init=init, estimation=estimation, max_d=max_d):
                        return reg.registration_icp(S, G, max_d, init, estimation,
                                                    reg.ICPConvergenceCriteria(tol, tol, m))

                    # interleaved, so that machine noise hits both alike
                    t_ours = t_theirs = float("inf")
                    theirs()
                    for _ in range(REPEATS):
                        t_ours = min(t_ours, best_time(ours, repeats=1, warmup=0))
                        t_theirs = min(t_theirs, best_time(theirs, repeats=1, warmup=0))
                    b = theirs()
                    Tb = np.asarray(b.transformation)
                    rows.append(dict(
                        voxel=voxel, n_src=len(src), n_tgt=len(tgt), method=method, init=init_name, budget=budget,
                        max_d=max_d, t_ours=t_ours, t_theirs=t_theirs,
                        it_ours=a.num_iterations, it_theirs=_open3d_iterations(theirs),
                        rre_ours=float(rotation_error(a.transformation, T_gt)),
                        rte_ours=float(translation_error(a.transformation, T_gt)),
                        rre_theirs=float(rotation_error(Tb, T_gt)), rte_theirs=float(translation_error(Tb, T_gt)),
                        fit_ours=a.fitness, fit_theirs=b.fitness,
                    ))
    return rows


def _table(rows: list[dict]) -> str:
    header = ["voxel (N src / N tgt)", "method", "init", "budget", "iterations pcreg / O3D",
              "RRE deg pcreg / O3D", "RTE cm pcreg / O3D", "fitness pcreg / O3D",
              "pcreg ms", "Open3D ms", "Open3D / pcreg", "ms/iter pcreg / O3D"]
    out = []
    for r in rows:
        out.append([
            f"{r['voxel']} m ({r['n_src']} / {r['n_tgt']})", r["method"].replace("_", "-"), r["init"], r["budget"],
            f"{r['it_ours']} / {r['it_theirs']}",
            f"{r['rre_ours']:.3f} / {r['rre_theirs']:.3f}", f"{100 * r['rte_ours']:.2f} / {100 * r['rte_theirs']:.2f}",
            f"{r['fit_ours']:.4f} / {r['fit_theirs']:.4f}",
            f"{1e3 * r['t_ours']:.1f}", f"{1e3 * r['t_theirs']:.1f}", f"{r['t_theirs'] / r['t_ours']:.2f}x",
            f"{1e3 * r['t_ours'] / max(r['it_ours'], 1):.2f} / {1e3 * r['t_theirs'] / max(r['it_theirs'], 1):.2f}",
        ])
    return markdown_table(header, out)


def main() -> None:
    if "--single-thread-json" in sys.argv:
        with num_threads(1):
            print(json.dumps(measure()))
        return
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, __file__, "--single-thread-json"], env=env, capture_output=True, text=True,
                          check=True)
    single = json.loads(proc.stdout.strip().splitlines()[-1])
    multi = measure()
    body = (
        f"Bundled LiDAR pair, both frames voxelized; `max_correspondence_distance` = 5 voxels; the same target "
        f"normals for both. Times: best of {REPEATS}, one full call (pcreg builds its kd-tree and Open3D its "
        "KDTreeFlann inside the call); ms/iter divides the whole call by the updates made. \"same iterations\": "
        "Open3D runs exactly as many updates as pcreg made with tolerance 1e-12 (at most 30).\n\n"
        f"**1 thread** (numba 1 thread, Open3D `OMP_NUM_THREADS=1`):\n\n{_table(single)}\n\n"
        f"**All threads** (numba {numba.get_num_threads()} threads, Open3D's default OpenMP threads, "
        f"{os.cpu_count()} cores):\n\n{_table(multi)}\n\n"
        "Notes. Both sides reach the same poses (RRE/RTE) at the same iteration count. With tolerance 1e-6, "
        "pcreg's stopping rule is stricter than Open3D's (relative RMSE change with an unchanged inlier count, "
        "against absolute changes of fitness and RMSE), so it can make more iterations: compare ms/iter there. "
        "pcreg's matching skips the tree search for points that moved less than the gap to their second "
        "nearest target (exact, see `pcreg.ops.KDTree`), so iterations that move little cost a fraction of the "
        "first; the first iterations from a distant start, which move most points far, cost a full search "
        "each, which is where the margin is smallest. Timings on a shared machine vary by 10-20 % between "
        "runs; the two libraries are timed interleaved.\n"
    )
    write_report("icp", "ICP: pcreg vs Open3D", "python benchmarks/bench_icp.py", body)


if __name__ == "__main__":
    main()
