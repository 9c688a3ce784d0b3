"""Benchmark of pcreg.ops against scipy's cKDTree, a numpy groupby and Open3D, on real scans.

Data:
- 30k points: the photogrammetric stone lion (``/work/shared/data/outdoor/lion_takanawa_xyz.npy``, metres),
  voxelized at 3 cm (KPConv level 0 on 3DMatch is 2.5 cm), the 30k points nearest its centre, shuffled (loaders
  hand points over in random order). At r = 8 cm that gives KPConv-like neighbourhoods (~28 points).
- 20k dense points: the UWA tabletop laser scan ``uwa_rs1`` (``indoor/uwa_rs1_scene_mm.npy``, mm) at its native
  density (~0.6 mm spacing), the 20k points nearest its centre, shuffled; r = 5.25 mm holds ~170 points, many
  more than K = 32 (where the radius search reads the cells ring by ring instead of all 27).
- 1M points: three shifted copies of the full lion (1.03M points, file order) plus 1 mm noise, and 1M uniform
  random points in a 10 m cube (the cache-unfriendly worst case); voxel 2.5 cm.

Every timing includes building the search structure (our grid or kd-tree, scipy's cKDTree) and runs on one
thread (numba ``num_threads(1)``, cKDTree ``workers=1``); the "all threads" rows show the parallel kernels.
Timings are the minimum over repeats after a warm-up (first call compiles numba kernels or loads the cache).

Run: ``.venv/bin/python benchmarks/bench_ops.py``
"""

from __future__ import annotations

import sys
from pathlib import Path

import numba
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import best_time, markdown_table, write_report  # noqa: E402
from _scans import read_scan  # noqa: E402

from pcreg._numba import num_threads  # noqa: E402
from pcreg.ops import estimate_normals, grid_subsample, knn, radius_neighbors  # noqa: E402

LION = Path("/work/shared/data/outdoor/lion_takanawa_xyz.npy")
DENSE_SCAN = "uwa_rs1"
DENSE_RADIUS = 5.25  # mm: ~170 points in the radius at the scan's native density


def _data():
    lion = np.load(LION)
    level0 = grid_subsample(lion, 0.03).points
    centre = level0.mean(axis=0)
    near = np.argsort(((level0 - centre) ** 2).sum(axis=1), kind="stable")[:30000]
    rng = np.random.default_rng(0)
    pts30k = np.ascontiguousarray(level0[near][rng.permutation(len(near))])
    tiles = np.concatenate([lion, lion + [5.0, 0.0, 0.0], lion + [0.0, 7.0, 0.0]])
    tiles = tiles + rng.normal(0.0, 1e-3, tiles.shape)
    uniform = rng.uniform(0.0, 10.0, (1_000_000, 3))
    return pts30k, tiles, uniform


def _dense_data():
    """The 20k points of the UWA scan ``uwa_rs1`` nearest its centre (native density, mm), shuffled."""
    scan = read_scan(DENSE_SCAN)
    near = np.argsort(((scan - scan.mean(axis=0)) ** 2).sum(axis=1), kind="stable")[:20000]
    return np.ascontiguousarray(scan[near][np.random.default_rng(0).permutation(len(near))])


def _numpy_grid_subsample(points, voxel):
    keys = np.floor((points - points.min(axis=0)) / voxel).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((len(counts), 3))
    for d in range(3):
        sums[:, d] = np.bincount(inverse, weights=points[:, d], minlength=len(counts))
    return sums / counts[:, None]


def main() -> None:
    from scipy.spatial import cKDTree

    pts, tiles, uniform = _data()
    dense = _dense_data()
    n = len(pts)
    r, k = 0.08, 32
    rows = []

    def ms(t):
        return f"{t * 1e3:.1f}"

    with num_threads(1):
        t_ours = best_time(lambda: radius_neighbors(pts, pts, r, k), repeats=7)
        t_dist = best_time(lambda: radius_neighbors(pts, pts, r, k, return_distances=True), repeats=7)
        t_scipy = best_time(lambda: cKDTree(pts).query(pts, k=k, distance_upper_bound=r, workers=1), repeats=5)
        t_ball = best_time(lambda: cKDTree(pts).query_ball_point(pts, r, workers=1, return_sorted=True), repeats=3)
        full = radius_neighbors(pts, pts, r, None)
        counts = (full < n).sum(axis=1)
        capped = np.minimum(counts, k)
        rows.append(("radius_neighbors, r=8 cm, K=32", f"{n // 1000}k lion", ms(t_ours),
                     "cKDTree.query(k=32, distance_upper_bound=r)", ms(t_scipy), f"{t_scipy / t_ours:.1f}x"))
        rows.append(("radius_neighbors + distances", f"{n // 1000}k lion", ms(t_dist), "same", ms(t_scipy),
                     f"{t_scipy / t_dist:.1f}x"))
        rows.append(("radius_neighbors, r=8 cm, K=32", f"{n // 1000}k lion", ms(t_ours),
                     "cKDTree.query_ball_point(r, return_sorted=True)", ms(t_ball), f"{t_ball / t_ours:.1f}x"))
        rd = DENSE_RADIUS
        t_dense = best_time(lambda: radius_neighbors(dense, dense, rd, k), repeats=7)
        t_dense_scipy = best_time(lambda: cKDTree(dense).query(dense, k=k, distance_upper_bound=rd, workers=1),
                                  repeats=5)
        dense_counts = (radius_neighbors(dense, dense, rd, None) < len(dense)).sum(axis=1)
        rows.append((f"radius_neighbors, dense {DENSE_SCAN}, r={rd:g} mm, K=32", f"{len(dense) // 1000}k UWA scan",
                     ms(t_dense), "cKDTree.query(k=32, distance_upper_bound=r)", ms(t_dense_scipy),
                     f"{t_dense_scipy / t_dense:.1f}x"))
        for kk in (1, 16):
            t_k = best_time(lambda: knn(pts, pts, kk), repeats=5)
            t_ks = best_time(lambda: cKDTree(pts).query(pts, k=kk, workers=1), repeats=5)
            rows.append((f"knn, k={kk}", f"{n // 1000}k lion", ms(t_k), f"cKDTree.query(k={kk})", ms(t_ks),
                         f"{t_ks / t_k:.1f}x"))
        t_n = best_time(lambda: estimate_normals(pts, 16), repeats=5)
        rows.append(("estimate_normals, k=16", f"{n // 1000}k lion", ms(t_n), "", "", ""))
        grid_rows = []
        for name, cloud in (("1.03M lion x3", tiles), ("1M uniform", uniform)):
            t_g = best_time(lambda: grid_subsample(cloud, 0.025), repeats=5)
            t_np = best_time(lambda: _numpy_grid_subsample(cloud, 0.025), repeats=2)
            m = len(grid_subsample(cloud, 0.025).points)
            rows.append((f"grid_subsample, voxel 2.5 cm -> {m // 1000}k", name, ms(t_g), "np.unique groupby",
                         ms(t_np), f"{t_np / t_g:.1f}x"))
            grid_rows.append((name, cloud, t_g))
    try:
        import open3d as o3d

        for name, cloud, t_g in grid_rows:
            def o3d_down(cloud=cloud):
                pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud))
                return np.asarray(pc.voxel_down_sample(0.025).points)

            t_o = best_time(o3d_down, repeats=3)
            rows.append(("grid_subsample, voxel 2.5 cm", name, ms(t_g), "Open3D voxel_down_sample (incl. conversion)",
                         ms(t_o), f"{t_o / t_g:.1f}x"))
    except ImportError:  # pragma: no cover
        pass
    threads = numba.get_num_threads()
    t_par = best_time(lambda: radius_neighbors(pts, pts, r, k), repeats=7)
    t_kpar = best_time(lambda: knn(pts, pts, 16), repeats=5)
    rows.append((f"radius_neighbors, all {threads} threads", f"{n // 1000}k lion", ms(t_par), "", "", ""))
    rows.append((f"knn k=16, all {threads} threads", f"{n // 1000}k lion", ms(t_kpar), "", "", ""))

    header = ["operation", "data", "pcreg (ms)", "baseline", "baseline (ms)", "speed-up"]
    table = markdown_table(header, rows)
    body = (
        table
        + "\n\n"
        + f"Neighbour counts at r = 8 cm on the 30k cloud: mean {counts.mean():.1f}, median {np.median(counts):.0f}, "
        + f"max {counts.max()}; with K = 32, {np.mean(counts > k) * 100:.1f}% of rows are truncated "
        + f"(mean kept {capped.mean():.1f}). Dense case ({DENSE_SCAN}, r = {DENSE_RADIUS:g} mm): mean "
        + f"{dense_counts.mean():.1f}, median {np.median(dense_counts):.0f}, max {dense_counts.max()} points in "
        + "the radius.\n\n"
        + "All single-thread rows include building the search structure (pcreg: hash grid or kd-tree; scipy: "
        + "cKDTree) and run on one thread (numba `num_threads(1)`, cKDTree `workers=1`). Data: the stone lion "
        + "scan voxelized at 3 cm, 30k points nearest its centre, shuffled; the 1M-point clouds are three copies "
        + "of the full lion (file order, 1 mm noise) and uniform random points in a 10 m cube; the dense case is the "
        + f"UWA tabletop scan {DENSE_SCAN} at native density, 20k points nearest its centre, shuffled. Open3D converts "
        + "the numpy array to its own type inside its timing.\n"
    )
    title = "pcreg.ops: neighbour search and grid subsampling"
    write_report("ops", title, ".venv/bin/python benchmarks/bench_ops.py", body)


if __name__ == "__main__":
    main()
