"""Classical global registration, pcreg against Open3D: FPFH + RANSAC + ICP on pairs cut from real scans.

Both sides run :class:`pcreg.registration.classical.FPFHRansacRegistrator` on the same pairs, with the same
voxel size, normals, FPFH features (Open3D's) and thresholds; only the back end of the pipeline differs:

- **pcreg** (``engine="pcreg"``): mutual matching (scipy cKDTree), pcreg's numba RANSAC, pcreg's
  point-to-plane ICP;
- **Open3D** (``engine="open3d"``): ``registration_ransac_based_on_feature_matching`` (its own mutual
  matching inside) and ``registration_icp`` (point-to-plane).

Settings (the registrator's defaults): RANSAC 100k iterations at most, confidence 0.999, edge-length
checker 0.9, distance checker and inlier threshold 1.5 voxels; normals within 2 voxels (30 neighbours),
FPFH within 5 voxels (100 neighbours); ICP pairs within 1 voxel, 30 iterations. Both use every core
(numba's threads for pcreg, OpenMP for Open3D).

Data: the real scans of ``/work/shared/data`` (objects: bunny, armadillo, dragon, kitten, hippo; outdoor:
building facade, Autzen airborne LiDAR, photogrammetric lion). Each scan is centred and scaled to a
bounding-box diagonal of 1 (Autzen comes in feet; scale does not matter after this). Pairs come from
:class:`pcreg.data.scan_pairs.ScanPairs` (seed 0): two partial views of one scan, each resampled
independently at twice the scan's median point spacing, Gaussian noise of 0.2 resampling voxels, overlap
drawn uniformly in 30-90 %, the source moved by a uniformly random rotation (up to 180 degrees) and a
translation up to its own size. The registration voxel is 1/80 of the scan's diagonal (views span about
half of it, so 20-60 voxels across), but at least 1.5 resampling voxels, so that sparse scans (kitten,
dragon) are not registered on a grid finer than their points. Tried while fixing the rule (32 pairs each,
recall pcreg / Open3D): diagonal/80 without the floor 72 / 66 %, /50 69 / 72 %, /60 75 / 69 %, /80 78 / 72 %,
/100 81 / 75 % (all with the floor); /80 is the middle of the usual 1/50-1/100 range.

A pair is registered when RRE < 15 degrees and RTE < 12 registration voxels. Times are those of
``register`` alone (pair generation excluded), the minimum over ``--repeats`` runs after one warm-up
registration of each engine; the two engines take turns, so load on the machine hits both alike. Accuracy
is that of the first run (Open3D's may vary from run to run), stage times those of the fastest run,
medians over pairs.

Run: ``.venv/bin/python benchmarks/bench_classical.py`` (``--quick``: 6 pairs, a smoke run).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import markdown_table, write_report  # noqa: E402

DATA = Path(os.environ.get("PCREG_DATA", "/work/shared/data"))
SCANS = {
    "bunny": "objects/StanfordBunny.ply",
    "armadillo": "objects/armadillo.off",
    "dragon": "objects/ChineseDragon-10kv.off",
    "kitten": "objects/kitten.xyz",
    "hippo": "objects/hippo1.ply",
    "building": "outdoor/building.ply",
    "autzen": "outdoor/autzen_trim_xyz.npy",
    "lion": "outdoor/lion_takanawa_xyz.npy",
}
#: Scans this benchmark does not use but ``load_scan`` can read: hippo2 is a second scan of hippo1's object,
#: in no training or test pairs (``scripts/validate_shipped_model.py`` validates on it).
OTHER_SCANS = {"hippo2": "objects/hippo2.ply"}
QUICK_SCANS = ("bunny", "kitten", "hippo")
VOXEL_DIVISOR = 80.0  # registration voxel = scan diagonal / 80 ...
MIN_RATIO = 1.5  # ... but at least 1.5 resampling voxels of the pair (sparse scans: kitten, dragon)
RRE_MAX, RTE_MAX_VOXELS = 15.0, 12.0
STAGES = ("downsample", "normals", "features", "matching", "ransac", "icp")
ENGINES = ("pcreg", "open3d")
LABEL = {"pcreg": "pcreg", "open3d": "Open3D"}


def load_scan(name: str) -> np.ndarray:
    """The scan centred and scaled to a bounding-box diagonal of 1."""
    from pcreg.io import read_points

    pts = np.asarray(read_points(DATA / {**SCANS, **OTHER_SCANS}[name]), dtype=np.float64)
    pts = pts - (pts.min(axis=0) + pts.max(axis=0)) / 2
    return np.ascontiguousarray(pts / np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))


def make_pairs(scans: tuple[str, ...], per_scan: int, seed: int = 0):
    from pcreg.data.scan_pairs import ScanPairs

    pairs = []
    for k, name in enumerate(scans):
        sp = ScanPairs(load_scan(name), num_pairs=per_scan, overlap_range=(0.3, 0.9), random_state=seed + k,
                       names=[name])
        pairs.extend(sp[i] for i in range(per_scan))
    return pairs


def registration_voxel(pair, divisor: float = VOXEL_DIVISOR, min_ratio: float = MIN_RATIO) -> float:
    """Scan diagonal (1) / ``divisor``, but at least ``min_ratio`` resampling voxels (sparse scans)."""
    return max(1.0 / divisor, min_ratio * pair.extras["voxel_size"])


def _quiet_open3d() -> None:
    import open3d as o3d

    # Open3D prints a warning on stdout each time its mutual filter falls back to one-way matches
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)


def run(scans: tuple[str, ...], per_scan: int, repeats: int, divisor: float = VOXEL_DIVISOR,
        min_ratio: float = MIN_RATIO, **params):
    from pcreg.metrics import rotation_error, translation_error
    from pcreg.registration.classical import FPFHRansacRegistrator

    _quiet_open3d()
    pairs = make_pairs(scans, per_scan)
    regs = {e: FPFHRansacRegistrator(engine=e, random_state=0, **params) for e in ENGINES}
    for reg in regs.values():  # warm-up: numba compilation, Open3D's first call
        reg.set_params(voxel_size=registration_voxel(pairs[0], divisor, min_ratio))
        reg.register(pairs[0].source, pairs[0].target)
    rows = []
    for i, pair in enumerate(pairs):
        voxel = registration_voxel(pair, divisor, min_ratio)
        for reg in regs.values():
            reg.set_params(voxel_size=voxel)
        order = ENGINES if i % 2 == 0 else ENGINES[::-1]
        best = {e: (np.inf, None) for e in ENGINES}
        first = {}
        for _ in range(repeats):  # engines interleaved, so a burst of load on the machine hits both
            for engine in order:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    t0 = time.perf_counter()
                    res = regs[engine].register(pair.source, pair.target)
                    dt = time.perf_counter() - t0
                first.setdefault(engine, res)  # accuracy of the first run (Open3D's may vary run to run)
                if dt < best[engine][0]:
                    best[engine] = (dt, res)
        for engine in ENGINES:
            dt, fastest = best[engine]
            result = first[engine]
            rre = float(rotation_error(result.transformation, pair.T_target_source))
            rte = float(translation_error(result.transformation, pair.T_target_source)) / voxel
            rows.append({
                "pair": pair.name, "scan": pair.name.split(":")[0], "engine": engine, "overlap": pair.overlap,
                "points": (len(pair.source), len(pair.target)), "rre": rre, "rte": rte, "time": dt,
                "ok": bool(result.converged and rre < RRE_MAX and rte < RTE_MAX_VOXELS),
                "stages": {s: fastest.info["timings"][s] for s in STAGES},
                "down": (result.info["num_source_points"], result.info["num_target_points"]), "voxel": voxel,
            })
    return pairs, rows


def summarise(rows, engine, scan=None):
    sel = [r for r in rows if r["engine"] == engine and (scan is None or r["scan"] == scan)]
    return {
        "n": len(sel),
        "recall": float(np.mean([r["ok"] for r in sel])),
        "rre": float(np.median([r["rre"] for r in sel])),
        "rte": float(np.median([r["rte"] for r in sel])),
        "time": float(np.median([r["time"] for r in sel])),
        "stages": {s: float(np.median([r["stages"][s] for r in sel])) for s in STAGES},
    }


MANY_PAIRS = 100


def many_pairs(num_pairs: int = MANY_PAIRS) -> str:
    """Pairs per minute of ``predict_many`` on ``num_pairs`` pairs: a plain loop on one thread against
    ``n_jobs=2`` (two worker processes of one thread each), for pcreg's FPFH + RANSAC + ICP and MT-PCR + ICP,
    with the largest difference between the two sets of transforms (Markdown)."""
    import numba
    import torch

    from pcreg.data import ScanPairs, load_lidar_pair
    from pcreg.registration import FPFHRansacRegistrator, ICPRegistrator, MTPCRRegistrator, RegistrationPipeline

    pairs = list(ScanPairs(load_lidar_pair().target, num_pairs=num_pairs, random_state=0))
    methods = {"pcreg FPFH + RANSAC + ICP": FPFHRansacRegistrator(voxel_size=0.3, random_state=0),
               "MT-PCR + ICP": RegistrationPipeline([
                   ("mtpcr", MTPCRRegistrator.from_pretrained(verbose=0, voxel_size=0.3)),
                   ("icp", ICPRegistrator(voxel_size=0.3))])}
    threads = torch.get_num_threads(), numba.get_num_threads()
    torch.set_num_threads(1)
    numba.set_num_threads(1)
    rows = []
    server = None
    try:
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for name, reg in methods.items():
                reg.predict_many(pairs[:1])  # warm-up
                t0 = time.perf_counter()
                reg.predict_many(pairs[:2], n_jobs=2)  # the process's first such call starts the forkserver
                if server is None:
                    server = time.perf_counter() - t0
                t0 = time.perf_counter()
                loop = reg.predict_many(pairs)
                t1 = time.perf_counter()
                parallel = reg.predict_many(pairs, n_jobs=2)
                t2 = time.perf_counter()
                rows.append([name, num_pairs, f"{60 * num_pairs / (t1 - t0):.0f}", f"{60 * num_pairs / (t2 - t1):.0f}",
                             f"{(t1 - t0) / (t2 - t1):.2f}x", f"{float(np.abs(loop - parallel).max()):.1g}"])
    finally:
        torch.set_num_threads(threads[0])
        numba.set_num_threads(threads[1])
    return (f"`predict_many` on {num_pairs} `ScanPairs` views of the bundled LiDAR scan (voxel 0.3 m): a loop on "
            "one thread against `n_jobs=2`, two worker processes of one thread each, their start included "
            "(`pcreg register --pairs --jobs 2` runs the same code). The first `n_jobs` call of a process also "
            "starts, once, the forkserver that the workers come from: that call took "
            f"{server:.1f} s here on 2 pairs (this process has imported torch, which the server then preloads).\n\n"
            + markdown_table(["method", "pairs", "loop, 1 thread (pairs / min)", "n_jobs=2 (pairs / min)",
                              "speed-up", "max difference of the transforms"], rows) + "\n")


def report(pairs, rows, scans, command: str, write: bool = True) -> str:
    s = {e: summarise(rows, e) for e in ENGINES}
    ratio = s["pcreg"]["time"] / s["open3d"]["time"]
    main = markdown_table(
        ["method", "pairs", "recall", "median RRE (deg)", "median RTE (voxels)", "median time / pair (ms)"],
        [[LABEL[e], s[e]["n"], f"{s[e]['recall']:.1%}", f"{s[e]['rre']:.2f}", f"{s[e]['rte']:.2f}",
          f"{1e3 * s[e]['time']:.1f}"] for e in ENGINES],
    )
    per_scan = []
    for scan in scans:
        a, b = summarise(rows, "pcreg", scan), summarise(rows, "open3d", scan)
        sel = [r for r in rows if r["scan"] == scan and r["engine"] == "pcreg"]
        pts = int(np.median([np.mean(r["points"]) for r in sel]))
        down = int(np.median([np.mean(r["down"]) for r in sel]))
        per_scan.append([scan, a["n"], pts, down, f"{a['recall']:.0%} / {b['recall']:.0%}",
                         f"{a['rre']:.2f} / {b['rre']:.2f}", f"{a['rte']:.2f} / {b['rte']:.2f}",
                         f"{1e3 * a['time']:.1f} / {1e3 * b['time']:.1f}"])
    scan_table = markdown_table(
        ["scan", "pairs", "points / view", "after voxel", "recall pcreg / O3D", "med. RRE (deg)",
         "med. RTE (voxels)", "med. time (ms)"], per_scan)
    stage_table = markdown_table(
        ["stage"] + [f"{LABEL[e]} (ms)" for e in ENGINES],
        [[st] + [f"{1e3 * s[e]['stages'][st]:.1f}" for e in ENGINES] for st in STAGES]
        + [["total (median of totals)"] + [f"{1e3 * s[e]['time']:.1f}" for e in ENGINES]],
    )
    overlaps = [p.overlap for p in pairs]
    back = {e: 1e3 * float(np.median([sum(r["stages"][k] for k in ("matching", "ransac", "icp"))
                                       for r in rows if r["engine"] == e])) for e in ENGINES}
    front = {e: 1e3 * float(np.median([sum(r["stages"][k] for k in ("downsample", "normals", "features"))
                                        for r in rows if r["engine"] == e])) for e in ENGINES}
    body = (
        f"{len(pairs)} pairs from {len(scans)} real scans (overlap {min(overlaps):.0%}-{max(overlaps):.0%}), "
        f"registration voxel = max(scan diagonal / {VOXEL_DIVISOR:g}, {MIN_RATIO:g} resampling voxels); "
        f"success: RRE < {RRE_MAX:g} deg and "
        f"RTE < {RTE_MAX_VOXELS:g} voxels. Same features, voxel and thresholds on both sides "
        "(see the script's docstring).\n\n"
        f"{main}\n\n"
        f"pcreg's median time per pair is {ratio:.2f}x Open3D's.\n\n"
        f"Per scan (pcreg / Open3D):\n\n{scan_table}\n\n"
        "Median stage times (Open3D matches features inside its RANSAC call, so its matching row is 0; "
        "downsampling, normals and features are shared code):\n\n"
        f"{stage_table}\n\n"
        f"Shared front end (downsample + normals + FPFH), median per pair: {front['pcreg']:.1f} ms (pcreg run) / "
        f"{front['open3d']:.1f} ms (Open3D run); the part that differs (matching + RANSAC + ICP): "
        f"{back['pcreg']:.1f} ms for pcreg against {back['open3d']:.1f} ms for Open3D.\n"
    )
    if write:
        body += "\n### Many pairs\n\n" + many_pairs()
    if write:
        write_report("classical", "Classical registration: pcreg vs Open3D", command, body)
    else:
        print(body)
    return body


def main(argv=None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="6 pairs from 3 small scans, no report written")
    parser.add_argument("--per-scan", type=int, default=4, help="pairs per scan (default 4: 32 pairs)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per pair and engine (minimum kept)")
    args = parser.parse_args(argv)
    if args.quick:
        scans, per_scan, repeats = QUICK_SCANS, 2, 1
    else:
        scans, per_scan, repeats = tuple(SCANS), args.per_scan, args.repeats
    pairs, rows = run(scans, per_scan, repeats)
    command = ".venv/bin/python benchmarks/bench_classical.py" + (" --quick" if args.quick else "")
    return report(pairs, rows, scans, command, write=not args.quick)


if __name__ == "__main__":
    main()
