"""How MT-PCR's initial pose is chosen at inference: single SVD, pose hypotheses, RANSAC, each with and without ICP.

The weights (``--weights``, default the recommended ``MTPCRRegistrator.from_pretrained()`` ones), the same network and the same
pairs; only :class:`pcreg.models.config.InferenceConfig` changes (a training step never uses it):

- **SVD**: ``pose="svd"``, one weighted SVD over the keypoint correspondences (CAST, as trained);
- **hypotheses**: ``pose="hypotheses"`` (the shipped default), the candidate of ``local_hypotheses`` under
  which most dense points overlap;
- **RANSAC coarse, filter**: ``pose="ransac"``, ``ransac_correspondences="coarse"``, ``ransac_mode="filter"``
  (the authors' 3DMatch option): RANSAC over the best coarse node pairs, its pose zeroes the keypoint weights
  farther than ``ransac_filter``, then the weighted SVD;
- **RANSAC keypoints, filter**: the same over the keypoint correspondences (virtual point to anchor, the
  ``ransac_top_k`` of highest inlier weight);
- **RANSAC coarse / keypoints, pose**: ``ransac_mode="pose"``: RANSAC's pose, refitted on its inliers, is
  the initial pose itself.

Each is run alone and followed by pcreg's point-to-plane ICP, as ``bench_accuracy.py`` builds "MT-PCR + ICP"
(a ``RegistrationPipeline`` of the registrator and ``ICPRegistrator``, ICP at the classical voxel). The
pipeline runs once per pair and method: the "alone" row is its MT-PCR step (pose and time), the "+ ICP" row
its result and total time.

RANSAC settings: ``ransac_iterations`` 50000 and ``ransac_top_k`` 250 (the authors'); ``ransac_threshold``
and ``ransac_filter`` (in backbone voxels) set to ``--ransac-threshold`` and ``--ransac-filter`` model voxels
(2 and 4 by default: the authors' 3DMatch 0.05 m and 0.1 m are 2 and 4 of its 2.5 cm voxels; the shipped
network works at 0.3 m, so 0.6 m and 1.2 m). The ratios were checked on the validation pairs of
``scripts/validate_shipped_model.py`` (hippo2, synthetic seeds 11-12), not on these test pairs. At the
``InferenceConfig`` defaults (0.05 m / 0.1 m, 3DMatch metres: a sixth and a third of this network's voxel),
RANSAC found no pose on any of 16 validation pairs, coarse or keypoints, so every pose fell back to the SVD;
at 2 voxels it found one on 12 of the 16. Where RANSAC finds none, the weighted SVD is the initial pose.

Data: the held-out test pairs of ``bench_accuracy.py`` (built by its ``make_pairs``: real-scan pairs of the
test split of ``benchmarks/real_scans.json``, at each scan's own voxel, and synthetic scenes, per overlap
band, rotations up to ``--max-rotation`` degrees), ``--per-group`` pairs per (data set, band). Success:
RRE < 15 degrees and RTE < 12 voxels (the rule of ``bench_accuracy.py``). Times: median wall time of ``register`` on one thread (torch and numba), after
one warm-up call of every method; pair generation excluded; methods in alternating order from pair to pair.

Run: ``.venv/bin/python benchmarks/bench_inference.py`` (``--quick``: 2 pairs per group, 30-90 % only,
a smoke run, no report; ``--bands 30-90``: that band only).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import markdown_table, set_threads, write_report  # noqa: E402
from bench_accuracy import (BANDS, RRE_MAX, RTE_MAX_VOXELS, _configure, is_registered,  # noqa: E402
                            load_mtpcr, make_pairs, pose_errors, recommended_weights, training_data_text,
                            weights_folder)
from bench_classical import _quiet_open3d  # noqa: E402

PROFILE_POINTS = 20_000  # points per cloud of the profile: random subsets of the bundled LiDAR pair
PROFILE_WEIGHTS = "cpu-small"
"""Default ``--weights`` of ``--profile``: weights that the baseline revision ships too (the recommended ones
have the same network)."""
PROFILE_BASELINE = "1336000"
"""Default ``--baseline`` of ``--profile``: the code before the inference work (as ``bench_training``'s)."""
PROFILE_STAGES = ("preprocess", "backbone", "keypoint detection", "coarse blocks", "spot selection",
                  "keypoint matching", "pose hypotheses", "fine matching", "fitness")
ICP_VOXEL = 0.1  # replaced per pair by the classical voxel, as in bench_accuracy

# name -> (label, InferenceConfig changes)
POSES = {
    "svd": ("single SVD (CAST)", dict(pose="svd")),
    "hypotheses": ("pose hypotheses (shipped default)", dict(pose="hypotheses")),
    "ransac-coarse": ("RANSAC coarse, filter + SVD (authors')",
                      dict(pose="ransac", ransac_correspondences="coarse", ransac_mode="filter")),
    "ransac-keypoints": ("RANSAC keypoints, filter + SVD",
                         dict(pose="ransac", ransac_correspondences="keypoints", ransac_mode="filter")),
    "ransac-coarse-pose": ("RANSAC coarse, as initial pose",
                           dict(pose="ransac", ransac_correspondences="coarse", ransac_mode="pose")),
    "ransac-keypoints-pose": ("RANSAC keypoints, as initial pose",
                              dict(pose="ransac", ransac_correspondences="keypoints", ransac_mode="pose")),
}
BAND_KEYS = {"30-90": "30-90 %", "10-30": "10-30 %"}


def make_methods(weights: str, threshold_voxels: float, filter_voxels: float):
    """{pose name: RegistrationPipeline([("mtpcr", the weights with that inference), ("icp", ICP)])}."""
    from pcreg.registration import ICPRegistrator, RegistrationPipeline

    ransac = dict(ransac_threshold=threshold_voxels, ransac_filter=filter_voxels)  # in model voxels
    methods = {}
    for name, (_, changes) in POSES.items():
        inference = {**ransac, **changes}
        reg = load_mtpcr(weights, **inference)
        if any(getattr(reg._model_config().inference, k) != v for k, v in inference.items()):
            raise RuntimeError(f"{name}: the network did not take the inference options {inference}")
        methods[name] = RegistrationPipeline([("mtpcr", reg), ("icp", ICPRegistrator(voxel_size=ICP_VOXEL))])
    return methods, ransac


def run(groups, methods):
    """One row per (pair, pose, with/without ICP): RRE, RTE (classical voxels), time, success."""
    first = next(iter(groups.values()))[0]
    for pipe in methods.values():  # warm-up: numba compilation of every path
        _configure("mtpcr-icp", pipe, first[1], first[2])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            pipe.register(first[0].source, first[0].target)
    rows = []
    names = tuple(methods)
    for (dataset, band), items in groups.items():
        for i, (pair, voxel, data_voxel) in enumerate(items):
            for name in (names if i % 2 == 0 else names[::-1]):
                pipe = methods[name]
                _configure("mtpcr-icp", pipe, voxel, data_voxel)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    t0 = time.perf_counter()
                    res = pipe.register(pair.source, pair.target)
                    total = time.perf_counter() - t0
                alone = res.info["steps"]["mtpcr"]
                for icp, T, dt in ((False, alone.transformation, res.info["timings"]["mtpcr"]),
                                   (True, res.transformation, total)):
                    rre, rte = pose_errors(T, pair, voxel)
                    rows.append({"dataset": dataset, "band": band, "pose": name, "icp": icp, "pair": pair.name,
                                 "rre": rre, "rte": rte, "time": dt, "ok": is_registered(rre, rte)})
        print(f"{dataset}, {band}: {len(items)} pairs done", flush=True)
    return rows


def summarise(rows, pose, icp, band, dataset=None):
    sel = [r for r in rows if r["pose"] == pose and r["icp"] == icp and r["band"] == band
           and (dataset is None or r["dataset"] == dataset)]
    if not sel:
        return None
    return {"n": len(sel), "ok": int(sum(r["ok"] for r in sel)), "recall": float(np.mean([r["ok"] for r in sel])),
            "rre": float(np.median([r["rre"] for r in sel])), "rte": float(np.median([r["rte"] for r in sel])),
            "time": float(np.median([r["time"] for r in sel]))}


def report(groups, rows, *, command: str, weights: str, max_rotation: float, ransac: dict, model_voxel: float,
           write: bool = True) -> str:
    import torch

    bands = [b for b in BANDS if any(band == b for (_, band) in groups)]
    datasets = sorted({d for (d, _) in groups})
    table = []
    for band in bands:
        for icp in (False, True):
            for pose, (label, _) in POSES.items():
                s = summarise(rows, pose, icp, band)
                parts = [summarise(rows, pose, icp, band, d) for d in datasets]
                table.append([band, label + (" + ICP" if icp else ""), s["n"], f"{s['recall']:.1%}",
                              *(f"{p['ok']}/{p['n']}" for p in parts), f"{s['rre']:.2f}",
                              f"{s['rte']:.2f}", f"{1e3 * s['time']:.0f}"])
    header = ["overlap", "initial pose", "pairs", "recall", *(f"{d}: successes" for d in datasets),
              "median RRE (deg)", "median RTE (voxels)", "median time / pair (ms)"]
    body = (
        f"Weights `{weights}`, trained on: {training_data_text(weights_folder(weights))}. Only `InferenceConfig` "
        "changes between rows.\n\n"
        f"Held-out test pairs of `bench_accuracy.py` (its `make_pairs`), rotations up to {max_rotation:g} degrees. "
        f"RANSAC: 50000 iterations, top 250, `ransac_threshold` "
        f"{ransac['ransac_threshold']:g} and `ransac_filter` {ransac['ransac_filter']:g} model voxels "
        f"({ransac['ransac_threshold'] * model_voxel:g} and {ransac['ransac_filter'] * model_voxel:g} in network units "
        f"at the voxel of {model_voxel:g}; the authors' 3DMatch values). Success: RRE < {RRE_MAX:g} deg and "
        f"RTE < {RTE_MAX_VOXELS:g} classical voxels; RTE in classical voxels. \"Alone\" rows are the MT-PCR step "
        f"of the \"+ ICP\" pipeline (pose and time). torch threads: {torch.get_num_threads()}.\n\n"
        f"{markdown_table(header, table)}\n"
    )
    if write:
        write_report("inference", "Initial pose at inference: SVD, hypotheses, RANSAC", command, body)
    return body


class _StageClock:
    """Wall time spent in each stage of one MT-PCR ``register`` call, by wrapping the callables that make up
    each stage (only while the context is open); what no wrapper covers (SVDs, small glue) is "other"."""

    def __init__(self, reg) -> None:
        import pcreg.metrics as metrics_mod
        import pcreg.nn.coarse as coarse_mod
        import pcreg.registration.classical as classical_mod

        model = reg.model_
        self.totals: dict[str, float] = {}
        patches = [
            (model, "preprocess", "preprocess"), (model.backbone, "forward", "backbone"),
            (model.detector, "forward", "keypoint detection"), (model.coarse, "forward", "coarse blocks"),
            (coarse_mod, "spot_neighborhoods", "spot selection"),
            (model.coarse, "_sparse_attention", "spot selection"),
            (model.keypoint_matching, "forward", "keypoint matching"),
            (model.inlier_filter, "forward", "keypoint matching"),
            (model, "_verified_hypothesis", "pose hypotheses"), (model, "_fine_neighbors", "fine matching"),
            (model.fine_matching, "forward", "fine matching"),
            (metrics_mod, "evaluate_registration", "fitness"),
            (classical_mod, "_evaluate", "fitness"),  # where the fitness was measured before pcreg.metrics had it
        ]
        # a baseline revision (--baseline) may lack some of these callables: its stage then counts as "other"
        self._patches = [(owner, name, stage) for owner, name, stage in patches if hasattr(owner, name)]
        self._saved: list = []

    def __enter__(self) -> "_StageClock":
        nested = {"coarse blocks": ("spot selection",)}  # inner stages are subtracted from the outer one

        def timed(fn, stage):
            def wrapper(*args, **kwargs):
                t0 = time.perf_counter()
                try:
                    return fn(*args, **kwargs)
                finally:
                    self.totals[stage] = self.totals.get(stage, 0.0) + time.perf_counter() - t0
            return wrapper

        for owner, name, stage in self._patches:
            self._saved.append((owner, name, owner.__dict__.get(name, None), name in owner.__dict__))
            setattr(owner, name, timed(getattr(owner, name), stage))
        self._nested = nested
        return self

    def __exit__(self, *exc) -> None:
        for owner, name, value, had in reversed(self._saved):
            if had:
                setattr(owner, name, value)
            else:
                delattr(owner, name)
        for outer, inners in self._nested.items():
            self.totals[outer] = self.totals.get(outer, 0.0) - sum(self.totals.get(i, 0.0) for i in inners)


def _profile_pair():
    from pcreg.data import load_lidar_pair

    pair = load_lidar_pair()
    rng = np.random.default_rng(0)
    return tuple(c[rng.choice(len(c), PROFILE_POINTS, replace=False)] for c in (pair.source, pair.target))


def _first_call_process(weights: str, warm_up: bool = False) -> dict:
    """In a fresh process: the first and a warm ``register`` (seconds) and the peak resident memory (MB); with
    ``warm_up``, after ``MTPCRRegistrator.warm_up()`` (its seconds under "warm_up")."""
    code = f"""
import json, time, warnings
import numpy as np
warnings.simplefilter("ignore")
import sys; sys.path.insert(0, {str(Path(__file__).resolve().parent)!r})
from _common import set_threads
set_threads(1)
from bench_inference import _profile_pair
from pcreg.registration import MTPCRRegistrator
source, target = _profile_pair()
reg = MTPCRRegistrator.from_pretrained({weights!r}, verbose=0, voxel_size=0.3)
def status(key):  # kB -> MB, from /proc/self/status (Linux)
    return next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith(key)) / 1024
base = status("VmRSS")
open("/proc/self/clear_refs", "w").write("5")  # the high-water mark restarts from here
t0 = time.perf_counter()
if {warm_up!r}:
    reg.warm_up()
warm_up = time.perf_counter() - t0
t0 = time.perf_counter(); reg.register(source, target); first = time.perf_counter() - t0
t0 = time.perf_counter(); reg.register(source, target); warm = time.perf_counter() - t0
print(json.dumps(dict(first=first, warm=warm, warm_up=warm_up, peak_mb=status("VmHWM"), before_mb=base)))
"""
    # run where ``import pcreg`` finds the same code as this process (the working tree or a baseline's)
    import pcreg

    cwd = Path(pcreg.__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=cwd)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    # numba's first kernel load sets up its CPU target, whose registries import scipy.linalg (a BLAS check):
    # that import alone, in a fresh process, after numpy and torch as above
    scipy_code = ("import time, numpy, torch\nt0 = time.perf_counter()\nimport scipy.linalg\n"
                  "print(time.perf_counter() - t0)")
    out = subprocess.run([sys.executable, "-c", scipy_code], capture_output=True, text=True, check=True, cwd=cwd)
    return {**result, "scipy_linalg": float(out.stdout.strip().splitlines()[-1]), "numba_setup": _numba_setup()}


def _numba_setup() -> float:
    """Seconds of the first call, in a fresh process (after numpy and torch), of a one-line numba kernel loaded
    from its disk cache: numba's one-time set-up of its CPU target, which any package of cached kernels pays."""
    import tempfile

    kernel = "import numba\n\n@numba.njit(cache=True)\ndef one(x):\n    return x + 1\n"
    call = ("import sys, time, numpy, torch\nsys.path.insert(0, '.')\nimport tiny\nt0 = time.perf_counter()\n"
            "tiny.one(1)\nprint(time.perf_counter() - t0)")
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "tiny.py").write_text(kernel)
        for _ in range(2):  # the first run compiles and fills the cache; the second loads it
            out = subprocess.run([sys.executable, "-c", call], capture_output=True, text=True, check=True, cwd=tmp,
                                 env={**os.environ, "NUMBA_CACHE_DIR": str(Path(tmp) / "cache")})
    return float(out.stdout.strip().splitlines()[-1])


def _warmed_up_process(weights: str) -> dict | None:
    """:func:`_first_call_process` after ``warm_up()``, or None where the code has no ``warm_up``."""
    from pcreg.registration import MTPCRRegistrator

    return _first_call_process(weights, warm_up=True) if hasattr(MTPCRRegistrator, "warm_up") else None


def stage_times(weights: str, repeats: int) -> dict:
    """Median seconds per stage of ``repeats`` warm ``register`` calls (one thread), with "other" and "total",
    and the fresh process's first call, warm call and memory (:func:`_first_call_process`) under "fresh"."""
    from pcreg.registration import MTPCRRegistrator

    source, target = _profile_pair()
    reg = MTPCRRegistrator.from_pretrained(weights, verbose=0, voxel_size=0.3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reg.register(source, target)
        runs = []
        for _ in range(repeats):
            with _StageClock(reg) as clock:
                t0 = time.perf_counter()
                reg.register(source, target)
                total = time.perf_counter() - t0
            runs.append({**clock.totals, "total": total})
    median = {k: float(np.median([r.get(k, 0.0) for r in runs])) for k in (*PROFILE_STAGES, "total")}
    median["other"] = median["total"] - sum(median[k] for k in PROFILE_STAGES)
    return {**median, "fresh": _first_call_process(weights), "warmed_up": _warmed_up_process(weights)}


def _baseline_stage_times(revision: str, weights: str, repeats: int) -> dict:
    """:func:`stage_times` of the package at ``revision`` (``git archive`` into a temporary folder), run by this
    script in a subprocess whose ``import pcreg`` finds that code; a first run fills its numba cache."""
    import tempfile

    from bench_training import extract_baseline

    with tempfile.TemporaryDirectory() as tmp:
        code = extract_baseline(revision, Path(tmp) / "code")
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(code), os.environ.get("PYTHONPATH", "")])}
        cmd = [sys.executable, str(Path(__file__).resolve()), "--profile-worker", "--weights", weights,
               "--repeats", str(repeats)]
        subprocess.run(cmd[:-2] + ["--repeats", "1"], cwd=code, env=env, check=True, capture_output=True)
        out = subprocess.run(cmd, cwd=code, env=env, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def profile(weights: str, repeats: int, baseline: str | None) -> str:
    """The per-stage profile of MT-PCR's ``register`` (median over ``repeats`` warm calls, one thread) of the
    working tree and, with ``baseline``, of that revision's code side by side, with a fresh process's first
    call, warm call and peak memory, as Markdown."""
    after = stage_times(weights, repeats)
    before = _baseline_stage_times(baseline, weights, repeats) if baseline else None
    stages = (*PROFILE_STAGES, "other", "total")
    if before is None:
        header = ["stage", "time (ms)", "share"]
        rows = [[k, f"{1e3 * after[k]:.0f}", f"{100 * after[k] / after['total']:.0f} %"] for k in stages]
    else:
        header = ["stage", f"before: {baseline} (ms)", "after: working tree (ms)", "after share"]
        rows = [[k, f"{1e3 * before[k]:.0f}", f"{1e3 * after[k]:.0f}", f"{100 * after[k] / after['total']:.0f} %"]
                for k in stages]
    fresh = after["fresh"]
    text = (f"`MTPCRRegistrator.from_pretrained(\"{weights}\", voxel_size=0.3).register` on two "
            f"{PROFILE_POINTS:,}-point clouds (random subsets of the bundled LiDAR pair), one torch and numba "
            f"thread, median of {repeats} warm calls"
            + (f"; *before* is the code of revision {baseline}, run by this script in a process of its own "
               "(a stage whose function did not exist there counts in \"other\")" if before else "")
            + ":\n\n" + markdown_table(header, rows)
            + f"\n\nIn a fresh process (one thread): first call {fresh['first']:.2f} s, warm call "
            f"{fresh['warm']:.2f} s. The first call loads the numba kernels from their disk cache, and the first of "
            f"them sets numba's CPU target up: {fresh['numba_setup']:.2f} s for a one-line cached kernel in a fresh "
            "process, outside pcreg, the floor of any package of cached numba kernels (of it, importing "
            f"scipy.linalg for numba's BLAS check: {fresh['scipy_linalg']:.2f} s alone). Peak resident "
            f"memory during the two calls {fresh['peak_mb']:.0f} MB, of which {fresh['before_mb']:.0f} MB before "
            f"them (interpreter, torch, the weights).")
    warmed = after.get("warmed_up")
    if warmed is not None:
        text += (f" After `reg.warm_up()` (which took {warmed['warm_up']:.2f} s, in another fresh process): first "
                 f"call {warmed['first']:.2f} s, warm call {warmed['warm']:.2f} s.")
    if before is not None:
        b = before["fresh"]
        text += (f" Before: first call {b['first']:.2f} s, warm call {b['warm']:.2f} s, peak {b['peak_mb']:.0f} MB "
                 f"({b['before_mb']:.0f} MB before the calls).")
    return text + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--per-group", type=int, default=24, help="pairs per (data set, overlap band); default 24")
    ap.add_argument("--bands", nargs="+", choices=sorted(BAND_KEYS), default=["30-90", "10-30"])
    ap.add_argument("--max-rotation", type=float, default=60.0)
    ap.add_argument("--ransac-threshold", type=float, default=2.0, help="RANSAC inlier distance, model voxels")
    ap.add_argument("--ransac-filter", type=float, default=4.0, help="keypoint filter distance, model voxels")
    ap.add_argument("--threads", type=int, default=1, help="torch and numba threads (default 1)")
    ap.add_argument("--quick", action="store_true", help="2 pairs per group, 30-90 %% only; no report written")
    ap.add_argument("--weights", default=None,
                    help="MT-PCR weights: a pretrained name or a saved folder (default: the recommended weights)")
    ap.add_argument("--profile", action="store_true",
                    help="instead: the per-stage profile of one register call, first call and peak memory "
                         "(writes docs/benchmarks/inference-profile.md unless --quick)")
    ap.add_argument("--baseline", default=None,
                    help=f"with --profile: also profile the code of this revision side by side ({PROFILE_BASELINE}: "
                         "the code before the inference work measured in the report; 'none': no baseline)")
    ap.add_argument("--profile-worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--repeats", type=int, default=7, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.per_group < 1 or args.threads < 1:
        ap.error("--per-group and --threads must be >= 1")
    set_threads(args.threads)
    _quiet_open3d()
    given = argv if argv is not None else sys.argv[1:]
    command = "python benchmarks/bench_inference.py" + (" " + " ".join(given) if given else "")
    weights = args.weights or recommended_weights()
    if args.profile_worker:  # one code tree's stage times, as JSON on the last line (for --baseline)
        set_threads(1)
        print(json.dumps(stage_times(weights, args.repeats)))
        return 0
    if args.profile:
        set_threads(1)
        weights = args.weights or PROFILE_WEIGHTS
        baseline = args.baseline or (None if args.quick else PROFILE_BASELINE)
        body = profile(weights, repeats=3 if args.quick else 7,
                       baseline=None if baseline in (None, "none") else baseline)
        print(body)
        if not args.quick:
            write_report("inference-profile", "MT-PCR inference, stage by stage", command, body)
        return 0
    per_group = 2 if args.quick else args.per_group
    bands = ("30-90 %",) if args.quick else tuple(BAND_KEYS[b] for b in args.bands)
    groups = make_pairs(per_group, args.max_rotation, bands=bands)
    methods, ransac = make_methods(weights, args.ransac_threshold, args.ransac_filter)
    model_voxel = methods["svd"].named_steps["mtpcr"]._model_config().voxel_size
    t0 = time.perf_counter()
    rows = run(groups, methods)
    print(f"{len(rows)} results in {(time.perf_counter() - t0) / 60:.1f} minutes", flush=True)
    body = report(groups, rows, command=command, weights=weights, max_rotation=args.max_rotation, ransac=ransac,
                  model_voxel=model_voxel, write=not args.quick)
    if args.quick:
        print(body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
