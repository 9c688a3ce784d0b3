"""Accuracy of the shipped MT-PCR against the classical pipelines, on held-out real-scan and synthetic pairs.

Methods, in one run on the same pairs:

- **Open3D**: FPFH + Open3D RANSAC + Open3D point-to-plane ICP (``FPFHRansacRegistrator(engine="open3d")``);
- **pcreg classical**: FPFH + pcreg's RANSAC + ICP (``engine="pcreg"``);
- **MT-PCR**: ``MTPCRRegistrator.from_pretrained("cpu-small")`` (the shipped weights);
- **MT-PCR + ICP**: the same, refined by pcreg's point-to-plane ICP (a ``RegistrationPipeline``);
- **MT-PCR + ICP, voting**: ``VotingRegistrator(MT-PCR, ICP)``, its defaults: eight views (the pair, the source
  turned by 45 degrees both ways about x, y and z, the swapped pair), each refined by ICP, the pose most of
  them agree on (2 degrees, one classical voxel). Eight times the cost.

Data (none of it seen in training, see ``scripts/train_shipped_model.py``):

- *real scans*: pairs cut by :class:`pcreg.data.ScanPairs` from the held-out scans armadillo and building
  (centred, scaled to a bounding-box diagonal of 1, resampled at twice the median spacing, noise 0.2
  resampling voxels, exactly as ``bench_classical.py``), seeds 100+;
- *synthetic*: held-out :class:`pcreg.data.SyntheticScenes` (seeds 200+; training used 1 and 11).

Each in two overlap bands: 30-90 % and 10-30 %. The source is moved by a random rotation of up to
``--max-rotation`` degrees (60 by default: the range the shipped model was trained on, 3DMatch-like; pass 180
for uniformly random rotations) and a translation up to its own size.

Voxels: the classical methods use ``bench_classical``'s registration voxel (scan diagonal / 80, at least 1.5
resampling voxels; 1.5 x 2.5 cm on the synthetic scenes); MT-PCR gets the data voxel it was trained at
(diagonal / 80 on the scans, 2.5 cm on the synthetic scenes). A pair is registered when RRE < 15 degrees
and RTE < 12 classical voxels (0.45 m on the synthetic scenes; 3DMatch's 0.3 m is 12 of its 2.5 cm voxels).
Times are those of ``register`` (pair generation excluded) after one warm-up call of every method.

Run: ``.venv/bin/python benchmarks/bench_accuracy.py`` (``--quick``: 2 pairs per group, a smoke run;
``--pairs-json benchmarks/out/accuracy_pairs.json``: every pair's result, for a failure analysis).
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
from _common import markdown_table, write_report, write_text_atomic  # noqa: E402
from bench_classical import _quiet_open3d, load_scan, registration_voxel  # noqa: E402

HELD_OUT_SCANS = ("armadillo", "building")
BANDS = {"30-90 %": (0.3, 0.9), "10-30 %": (0.1, 0.3)}
SCAN_DATA_VOXEL = 1.0 / 80.0  # the data voxel the shipped model saw on diagonal-1 scans
SYNTHETIC_VOXEL = 0.025
RRE_MAX, RTE_MAX_VOXELS = 15.0, 12.0
METHODS = ("open3d", "pcreg", "mtpcr", "mtpcr-icp", "mtpcr-vote")
LEARNED = ("mtpcr", "mtpcr-icp", "mtpcr-vote")
LABEL = {"open3d": "Open3D FPFH+RANSAC+ICP", "pcreg": "pcreg FPFH+RANSAC+ICP", "mtpcr": "MT-PCR (cpu-small)",
         "mtpcr-icp": "MT-PCR + ICP", "mtpcr-vote": "MT-PCR + ICP, voting"}


def make_pairs(per_group: int, max_rotation: float, *, scans: tuple[str, ...] = HELD_OUT_SCANS,
               scan_seed: int = 100, synthetic_seed: int = 200, per_scan: int | None = None,
               bands: tuple[str, ...] = tuple(BANDS)):
    """{(dataset, band): [(pair, classical voxel, mtpcr voxel)]}.

    The defaults are the benchmark's held-out test pairs; ``scripts/validate_shipped_model.py`` builds its
    validation pairs the same way from other scans and seeds. ``per_scan`` defaults to ``per_group`` split
    over the scans; the synthetic group has ``per_group`` pairs.
    """
    from pcreg.data import ScanPairs, SyntheticScenes

    groups = {}
    n_scan = max(1, per_group // len(scans)) if per_scan is None else per_scan
    for b, (band, rng) in enumerate(BANDS.items()):
        if band not in bands:
            continue
        items = []
        for k, name in enumerate(scans):
            sp = ScanPairs(load_scan(name), num_pairs=n_scan, overlap_range=rng, max_rotation=max_rotation,
                           random_state=scan_seed + 10 * b + k, names=[name])
            items.extend((p, registration_voxel(p), SCAN_DATA_VOXEL) for p in sp)
        groups[("real scans", band)] = items
        syn = SyntheticScenes(per_group, overlap_range=rng, max_rotation=max_rotation, random_state=synthetic_seed + b)
        groups[("synthetic", band)] = [(p, 1.5 * SYNTHETIC_VOXEL, SYNTHETIC_VOXEL) for p in syn]
    return groups


def make_methods():
    from pcreg.registration import ICPRegistrator, MTPCRRegistrator, RegistrationPipeline, VotingRegistrator
    from pcreg.registration.classical import FPFHRansacRegistrator

    mtpcr = MTPCRRegistrator.from_pretrained("cpu-small", verbose=0)
    return {
        "open3d": FPFHRansacRegistrator(engine="open3d", random_state=0),
        "pcreg": FPFHRansacRegistrator(engine="pcreg", random_state=0),
        "mtpcr": mtpcr,
        "mtpcr-icp": RegistrationPipeline([("mtpcr", MTPCRRegistrator.from_pretrained("cpu-small", verbose=0)),
                                           ("icp", ICPRegistrator(voxel_size=0.1))]),
        "mtpcr-vote": VotingRegistrator(MTPCRRegistrator.from_pretrained("cpu-small", verbose=0),
                                        ICPRegistrator(voxel_size=0.1)),
    }


def _configure(name: str, reg, voxel: float, data_voxel: float) -> None:
    if name in ("open3d", "pcreg"):
        reg.set_params(voxel_size=voxel)
    elif name == "mtpcr":
        reg.set_params(voxel_size=data_voxel)
    elif name == "mtpcr-icp":
        reg.set_params(mtpcr__voxel_size=data_voxel, icp__voxel_size=voxel)
    else:
        reg.set_params(registrator__voxel_size=data_voxel, refiner__voxel_size=voxel)


def pose_errors(T, pair, voxel: float) -> tuple[float, float]:
    """(RRE in degrees, RTE in classical voxels) of the estimate ``T`` (4, 4) against ``pair``'s ground truth."""
    from pcreg.metrics import rotation_error, translation_error

    return (float(rotation_error(T, pair.T_target_source)),
            float(translation_error(T, pair.T_target_source)) / voxel)


def is_registered(rre: float, rte_voxels: float) -> bool:
    """The success rule: RRE < ``RRE_MAX`` degrees and RTE < ``RTE_MAX_VOXELS`` classical voxels."""
    return bool(rre < RRE_MAX and rte_voxels < RTE_MAX_VOXELS)


def run(per_group: int, max_rotation: float):
    _quiet_open3d()
    groups = make_pairs(per_group, max_rotation)
    methods = make_methods()
    first = next(iter(groups.values()))[0]
    for name, reg in methods.items():  # warm-up: numba compilation, Open3D's first call
        _configure(name, reg, first[1], first[2])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            reg.register(first[0].source, first[0].target)
    rows = []
    for (dataset, band), items in groups.items():
        for i, (pair, voxel, data_voxel) in enumerate(items):
            order = METHODS if i % 2 == 0 else METHODS[::-1]
            for name in order:
                reg = methods[name]
                _configure(name, reg, voxel, data_voxel)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    t0 = time.perf_counter()
                    res = reg.register(pair.source, pair.target)
                    dt = time.perf_counter() - t0
                rre, rte = pose_errors(res.transformation, pair, voxel)
                rows.append({"dataset": dataset, "band": band, "method": name, "pair": pair.name,
                             "overlap": pair.overlap, "rre": rre, "rte": rte, "time": dt,
                             "ok": is_registered(rre, rte)})
    return groups, rows


def summarise(rows, method, dataset=None, band=None):
    sel = [r for r in rows if r["method"] == method and (dataset is None or r["dataset"] == dataset)
           and (band is None or r["band"] == band)]
    if not sel:
        return None
    return {"n": len(sel), "recall": float(np.mean([r["ok"] for r in sel])),
            "rre": float(np.median([r["rre"] for r in sel])), "rte": float(np.median([r["rte"] for r in sel])),
            "time": float(np.median([r["time"] for r in sel]))}


def report(groups, rows, command: str, max_rotation: float, write: bool = True) -> str:
    import torch

    table_rows = []
    for (dataset, band) in groups:
        for m in METHODS:
            s = summarise(rows, m, dataset, band)
            table_rows.append([dataset, band, LABEL[m], s["n"], f"{s['recall']:.1%}", f"{s['rre']:.2f}",
                               f"{s['rte']:.2f}", f"{1e3 * s['time']:.0f}"])
    main = markdown_table(["data", "overlap", "method", "pairs", "recall", "median RRE (deg)",
                           "median RTE (voxels)", "median time / pair (ms)"], table_rows)
    overall = []
    for band in BANDS:
        for m in METHODS:
            s = summarise(rows, m, band=band)
            overall.append([band, LABEL[m], s["n"], f"{s['recall']:.1%}", f"{s['rre']:.2f}", f"{s['rte']:.2f}",
                            f"{1e3 * s['time']:.0f}"])
    overall_table = markdown_table(["overlap", "method", "pairs", "recall", "median RRE (deg)", "median RTE (voxels)",
                                    "median time / pair (ms)"], overall)

    def rec(m, band):
        return summarise(rows, m, band=band)["recall"]

    hi, lo = "30-90 %", "10-30 %"
    best_classical_hi = max(rec("open3d", hi), rec("pcreg", hi))
    best_classical_lo = max(rec("open3d", lo), rec("pcreg", lo))
    t_o3d = summarise(rows, "open3d")["time"]

    def verdict(ok):
        return "met" if ok else "MISSED"

    def per_config(fmt):
        return ", ".join(f"{LABEL[m]} {fmt(m)}" for m in LEARNED)

    def time_of(m):
        return summarise(rows, m)["time"]

    best_hi = max(LEARNED, key=lambda m: rec(m, hi))
    fast = [m for m in LEARNED if time_of(m) <= t_o3d]
    both = [m for m in fast if rec(m, hi) >= best_classical_hi and rec(m, lo) > best_classical_lo]
    targets = markdown_table(["target", "measured", "status"], [
        ["30-90 %: MT-PCR recall >= best classical",
         f"{per_config(lambda m: f'{rec(m, hi):.1%}')} vs {best_classical_hi:.1%}",
         verdict(rec(best_hi, hi) >= best_classical_hi)],
        ["30-90 %: MT-PCR recall >= 90 %", f"best {rec(best_hi, hi):.1%} ({LABEL[best_hi]})",
         verdict(rec(best_hi, hi) >= 0.9)],
        ["10-30 %: MT-PCR recall > classical",
         f"{per_config(lambda m: f'{rec(m, lo):.1%}')} vs {best_classical_lo:.1%}",
         verdict(max(rec(m, lo) for m in LEARNED) > best_classical_lo)],
        ["median time / pair <= Open3D's",
         f"{per_config(lambda m: f'{1e3 * time_of(m):.0f}')} vs {1e3 * t_o3d:.0f} ms", verdict(bool(fast))],
        ["one configuration meets both recall-vs-classical targets and the time target",
         ", ".join(LABEL[m] for m in both) or "none", verdict(bool(both))],
    ])
    body = (
        f"Held-out pairs, rotations up to {max_rotation:g} degrees (see the script's docstring for the protocol). "
        f"RTE in classical registration voxels; success: RRE < {RRE_MAX:g} deg and RTE < {RTE_MAX_VOXELS:g} voxels. "
        f"torch threads: {torch.get_num_threads()}.\n\n"
        f"### By data set and overlap\n\n{main}\n\n### All held-out pairs\n\n{overall_table}\n\n"
        f"### Targets of the issue\n\n{targets}\n"
    )
    if write:
        write_report("accuracy", "Accuracy: MT-PCR vs classical pipelines", command, body)
    return body


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--per-group", type=int, default=24, help="pairs per (data set, overlap band)")
    ap.add_argument("--max-rotation", type=float, default=60.0)
    ap.add_argument("--quick", action="store_true", help="2 pairs per group; no report written")
    ap.add_argument("--pairs-json", type=Path, default=None,
                    help="also write every (pair, method) result there: RRE, RTE (voxels), time, success")
    args = ap.parse_args(argv)
    per_group = 2 if args.quick else args.per_group
    groups, rows = run(per_group, args.max_rotation)
    command = "python benchmarks/bench_accuracy.py" + (" " + " ".join(argv if argv is not None else sys.argv[1:])
                                                       if (argv if argv is not None else sys.argv[1:]) else "")
    print(report(groups, rows, command, args.max_rotation, write=not args.quick))
    if args.pairs_json is not None:
        import json

        write_text_atomic(args.pairs_json, json.dumps({"command": command, "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
