"""CAST's compatibility-graph filter trained on FPFH matches, against RANSAC, on scans held out of its training.

The question: the filter (:class:`pcreg.nn.compatibility.CompatibilityGraphFilter`) sees a correspondence set
only through rigid-invariant quantities, so a filter trained on the FPFH matches of some scans might choose
inliers on other sensors better than RANSAC does. This script trains one and measures it.

- **Pairs**: :func:`bench_accuracy.make_pairs` (``ScanPairs`` at each scan's voxel, noise, crops) on the
  ``"train"`` scans of ``benchmarks/real_scans.json`` for training (``--train-pairs`` per band, seeds 1000+),
  on the ``"validation"`` scans to choose (``--per-band``, seeds 300+) and the ``"test"`` scans to report
  (the seeds of ``bench_accuracy``: the same pairs as its table). Bands 30-90 % and 10-30 % overlap (rotations up
  to 60 degrees) and 30-90 % at any rotation.
- **Candidates and inputs**: :func:`pcreg.models.match_filter.match_candidates` on the FPFH of
  :class:`pcreg.registration.FPFHRansacRegistrator` (its voxel, normal and feature radii): nearest descriptors
  in both directions, the 1000 best by ratio test, five rigid-invariant inputs each;
  :class:`~pcreg.models.match_filter.MatchFilter` (``centering="none"``: geometry enters only through the
  compatibility ``beta``, at 1.5 voxels).
- **Label**: residual under the true pose < 1.5 voxels (:func:`~pcreg.models.match_filter.label_candidates`);
  :func:`~pcreg.models.match_filter.fit_match_filter` (class-balanced binary cross-entropy).
- **Poses** on the same pairs, each followed by pcreg's point-to-plane ICP at one voxel:
  ``ransac``: ``FPFHRansacRegistrator()`` (mutual matches, 100k iterations); ``filter + ransac``:
  ``FPFHRansacRegistrator(match_filter=the trained filter)``, pcreg's RANSAC on the candidates the filter keeps
  (probability >= 0.5, at least the best 20); ``filter + svd``: one SVD on the kept candidates, weighted by
  their probability.

Ablations on the same candidates: ``candidates + ransac`` (RANSAC on all of them, no filter) and ``compatible +
ransac`` (RANSAC on as many as the filter keeps, ranked by their compatible fraction: no learning).

Decision rule, written before the first measurement: the filter becomes an option of
``FPFHRansacRegistrator`` when one of its two poses has more successes than ``ransac`` summed over the three
validation bands (the better of the two by that sum being the option's pose); the test rows only report.

Success: RRE < 15 deg and RTE < 12 voxels (as ``bench_accuracy``). Run:
``.venv/bin/python benchmarks/bench_match_filter.py --export pcreg/weights/fpfh-filter`` (trains the shipped
filter, about 7 minutes on one core, saves it there and writes ``docs/benchmarks/match-filter.md``; without
``--export`` the filter goes to ``benchmarks/out/match-filter``; ``--quick``: a few pairs and one epoch, no
report).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import markdown_table, set_threads, write_report  # noqa: E402
from _scans import load_split  # noqa: E402
from bench_accuracy import BENCH_BANDS, RRE_MAX, RTE_MAX_VOXELS, SCAN_SEED, make_pairs  # noqa: E402

OUT = Path(__file__).resolve().parent / "out"

MIN_KEEP = 20  # as FPFHRansacRegistrator(match_filter=...)
POSES = ("ransac", "filter + ransac", "filter + svd", "candidates + ransac", "compatible + ransac")
SEEDS = {"train": 1000, "validation": 300, "test": SCAN_SEED}


def fpfh_of(points: np.ndarray, voxel: float):
    """Downsampled points, normals and FPFH exactly as ``FPFHRansacRegistrator``'s defaults compute them."""
    from pcreg.registration.classical import FPFHRansacRegistrator

    d = FPFHRansacRegistrator().describe(points, voxel)
    return d.points, d.normals, d.features


def prepare(pair, voxel):
    """One pair's labelled candidates (``pcreg.models.match_filter``) and the target normals for ICP."""
    from pcreg.models.match_filter import label_candidates, match_candidates

    src, _, fs = fpfh_of(np.asarray(pair.source, float), voxel)
    tgt, nt, ft = fpfh_of(np.asarray(pair.target, float), voxel)
    sample = label_candidates(match_candidates(src, tgt, fs, ft, voxel), src, tgt, voxel, pair.T_target_source)
    return sample, nt


def _errors(T, gt):
    from pcreg.metrics import rotation_error, translation_error

    return float(rotation_error(T, gt)), float(translation_error(T, gt))


def _refine(sample, normals, T):
    from pcreg.solvers import icp

    out = icp(sample.source, sample.target, T, max_correspondence_distance=sample.voxel_size,
              method="point_to_plane", max_iterations=30, target_normals=normals)
    return np.asarray(out.transformation)


def ablation_poses(model, sample, normals, seed: int):
    """({pose: T or None}, {pose: seconds}, probabilities (K,)) of the poses other than the Registrators'."""
    from pcreg.solvers import kabsch, ransac

    t0 = time.perf_counter()
    prob = model.probabilities(sample.candidates, sample.source, sample.target, sample.voxel_size)
    t_filter = time.perf_counter() - t0
    count = max(MIN_KEEP, int((prob >= 0.5).sum()))
    keep = np.argsort(-prob, kind="stable")[:count]
    pairs = sample.candidates.pairs
    poses, times = {}, {}

    def timed(name, fn, base):
        t = time.perf_counter()
        poses[name] = fn()
        times[name] = time.perf_counter() - t + base

    def ransac_pose(subset):
        res = ransac(sample.source, sample.target, subset, distance_threshold=1.5 * sample.voxel_size,
                     random_state=seed)
        return _refine(sample, normals, np.asarray(res.transformation)) if res.converged else None

    def svd_pose():
        try:
            T = kabsch(sample.source[pairs[keep, 0]], sample.target[pairs[keep, 1]], prob[keep])
        except ValueError:
            return None
        return _refine(sample, normals, np.asarray(T))

    by_compatibility = np.argsort(-sample.candidates.inputs[:, 4], kind="stable")[:count]  # no learning
    timed("filter + svd", svd_pose, t_filter)
    timed("candidates + ransac", lambda: ransac_pose(pairs), 0.0)  # no filter
    timed("compatible + ransac", lambda: ransac_pose(pairs[by_compatibility]), 0.0)
    return poses, times, prob


def evaluate(model, folder, groups, seed: int, log=print):
    """{band: {pose: (successes, pairs, median ms)}} and {band: mean precision of the filter's kept matches}.

    ``ransac`` and ``filter + ransac`` are ``FPFHRansacRegistrator`` without and with ``match_filter=folder``
    (their whole ``register`` time); the ablations reuse one computation of the candidates (their time: the
    filter, where used, and their own RANSAC or SVD and ICP).
    """
    from pcreg.registration import FPFHRansacRegistrator

    plain = FPFHRansacRegistrator(random_state=seed)
    filtered = FPFHRansacRegistrator(match_filter=str(folder), random_state=seed)
    table, precision = {}, {}
    for (_, band), entries in groups.items():
        counts: dict[str, list] = {}
        kept_precision = []
        for pair, voxel, _ in entries:
            gt = np.asarray(pair.T_target_source, float)
            poses, times = {}, {}
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                for name, reg in (("ransac", plain), ("filter + ransac", filtered)):
                    t0 = time.perf_counter()
                    res = reg.set_params(voxel_size=voxel).register(pair.source, pair.target)
                    times[name] = time.perf_counter() - t0
                    poses[name] = res.transformation if res.converged else None
                sample, normals = prepare(pair, voxel)
                more, more_times, prob = ablation_poses(model, sample, normals, seed)
            poses.update(more)
            times.update(more_times)
            for name in POSES:
                ok = False
                if poses[name] is not None:
                    rre, rte = _errors(poses[name], gt)
                    ok = rre < RRE_MAX and rte < RTE_MAX_VOXELS * voxel
                counts.setdefault(name, []).append((ok, times[name]))
            kept = prob >= 0.5
            if kept.any():
                kept_precision.append(float(sample.labels[kept].mean()))
        table[band] = {m: (sum(o for o, _ in v), len(v), 1000 * float(np.median([t for _, t in v])))
                       for m, v in counts.items()}
        precision[band] = float(np.mean(kept_precision)) if kept_precision else math.nan
        log(f"  {band}: " + ", ".join(f"{m} {s}/{n}" for m, (s, n, _) in table[band].items()))
    return table, precision


def _groups(split: str, per_band: int):
    return make_pairs(per_band, 60.0, scans=load_split(split), synthetic=0, scan_seed=SEEDS[split],
                      bands=tuple(BENCH_BANDS))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--train-pairs", type=int, default=240, help="training pairs per band (train scans)")
    ap.add_argument("--per-band", type=int, default=48, help="validation and test pairs per band")
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--export", default=str(OUT / "match-filter"),
                    help="folder the trained filter is saved to and measured from (pcreg/weights/fpfh-filter: "
                         "the shipped one)")
    ap.add_argument("--quick", action="store_true", help="a smoke run: 2 pairs per band, 1 epoch, no report")
    ap.add_argument("--out", default=None, help="report name under docs/benchmarks (default match-filter)")
    args = ap.parse_args(argv)
    from pcreg.models.match_filter import fit_match_filter

    set_threads(1)
    if args.quick:
        args.train_pairs, args.per_band, args.epochs = 4, 2, 1
        args.export = str(OUT / "match-filter-quick")
    t0 = time.perf_counter()
    samples = [prepare(p, v)[0] for group in _groups("train", args.train_pairs).values() for p, v, _ in group]
    true = np.array([s.labels.sum() for s in samples])
    print(f"{len(samples)} training pairs, {np.mean([len(s.labels) for s in samples]):.0f} candidates and "
          f"{true.mean():.1f} true ones on average ({time.perf_counter() - t0:.0f} s)")
    model = fit_match_filter(samples, epochs=args.epochs, random_state=args.seed)
    training = {"scans": sorted(load_split("train")), "pairs": len(samples), "pairs_per_band": args.train_pairs,
                "bands": list(BENCH_BANDS), "scan_seed": SEEDS["train"], "epochs": args.epochs, "seed": args.seed,
                "command": "python benchmarks/bench_match_filter.py" + _export_argument(args.export)}
    model.save(args.export, extra={"training": training})
    results = {}
    for split in ("validation", "test"):
        print(f"{split}:")
        results[split] = evaluate(model, args.export, _groups(split, args.per_band), args.seed)
    body = _report(results, args, len(samples), float(true.mean()))
    print(body)
    _write_readme(Path(args.export), training, results)
    if not args.quick or args.out:
        path = write_report(args.out or "match-filter", "FPFH matches: learned compatibility filter against RANSAC",
                            training["command"], body)
        print(f"wrote {path}")


def _export_argument(export: str) -> str:
    """`` --export FOLDER`` as given relative to the repository (empty for the default folder)."""
    path = Path(export).resolve()
    if path == (OUT / "match-filter").resolve():
        return ""
    root = Path(__file__).resolve().parents[1]
    return f" --export {path.relative_to(root) if path.is_relative_to(root) else path}"


def _write_readme(folder: Path, training: dict, results) -> None:
    """The weights folder's README: what the filter is, its recipe, and what it measured."""
    from pcreg.io import _atomic_write

    sums = {split: {m: sum(cells[m][0] for cells in table.values()) for m in ("ransac", "filter + ransac")}
            for split, (table, _) in results.items()}
    pairs = {split: sum(cells["ransac"][1] for cells in table.values()) for split, (table, _) in results.items()}
    text = f"""# fpfh-filter

A learned inlier filter for FPFH matches (`pcreg.models.match_filter.MatchFilter`: CAST's compatibility-graph
filter with `centering="none"`, 3 layers of width 32, length agreement within 1.5 voxels). Use it with
`FPFHRansacRegistrator(match_filter="fpfh-filter")`.

## Recipe

| | |
|---|---|
| data | {training["pairs"]} pairs cut by `ScanPairs` from the training scans of `benchmarks/real_scans.json` ({", ".join(training["scans"])}), {training["pairs_per_band"]} per band over the bands {", ".join(training["bands"])}, seeds from {training["scan_seed"]} |
| candidates | `match_candidates` on the FPFH of `FPFHRansacRegistrator`'s defaults at each scan's voxel |
| labels | residual under the true pose below 1.5 voxels (`label_candidates`) |
| training | `fit_match_filter`: class-balanced binary cross-entropy, Adam 1e-3 halved every 3 epochs, {training["epochs"]} epochs, seed {training["seed"]} |
| command | `{training["command"]}` |

## Measured

Successes (RRE < 15 deg, RTE < 12 voxels) over the three bands, against `FPFHRansacRegistrator()` on the
same pairs: validation scans {sums["validation"]["filter + ransac"]} against {sums["validation"]["ransac"]} of
{pairs["validation"]} pairs; test scans {sums["test"]["filter + ransac"]} against {sums["test"]["ransac"]} of
{pairs["test"]}. The table, with times and ablations, is in `docs/benchmarks/match-filter.md`.
"""
    _atomic_write(folder / "README.md", lambda fh: fh.write(text.encode()), "folder")


def _report(results, args, n_train: int, mean_true: float) -> str:
    from pcreg.models.match_filter import INPUTS

    rows = []
    for split, (table, precision) in results.items():
        for band, cells in table.items():
            rows.append([split, band, *(f"{cells[m][0]}/{cells[m][1]}" for m in POSES),
                         *(f"{cells[m][2]:.0f}" for m in POSES[:2]), f"{precision[band]:.2f}"])
        sums = [sum(cells[m][0] for cells in table.values()) for m in POSES]
        rows.append([split, "**sum**", *(f"**{v}**" for v in sums), "", "", ""])
    header = ["split", "band", "RANSAC + ICP", "filter + RANSAC + ICP", "filter + SVD + ICP",
              "candidates + RANSAC + ICP", "most compatible + RANSAC + ICP", "RANSAC + ICP ms",
              "filter + RANSAC + ICP ms", "true share of kept"]
    return (f"The filter was trained on {n_train} pairs of the training scans ({args.train_pairs} per band, "
            f"{mean_true:.1f} true candidates per pair on average), {args.epochs} epochs, seed {args.seed}; "
            f"inputs: {'; '.join(INPUTS)}. Each cell counts the successes among the pairs of its band "
            f"(RRE < {RRE_MAX:g} deg, RTE < {RTE_MAX_VOXELS:g} voxels); times are medians per pair on one thread. "
            "RANSAC + ICP is `FPFHRansacRegistrator()` and filter + RANSAC + ICP "
            "`FPFHRansacRegistrator(match_filter=...)`; the other columns are ablations on the same candidates "
            "(see the script's docstring).\n\n" + markdown_table(header, rows))


if __name__ == "__main__":
    main()
