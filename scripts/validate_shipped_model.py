"""Validation recall of ``cpu-small`` weights or checkpoints, for choosing among them without the test pairs.

``benchmarks/bench_accuracy.py`` measures the shipped model on held-out *test* pairs (the scans armadillo and
building, synthetic seeds 200+). Decisions made during training (continue or stop, which phase, which
post-processing) must not look at those. This script measures on *validation* pairs instead, built exactly
like the benchmark's, from data the benchmark never uses:

- *real scans* (``--scans``): :class:`pcreg.data.ScanPairs` (seeds 300+), ``--per-scan`` pairs per scan and
  band, cut as the benchmark's (resampled at twice the median spacing, noise 0.2 resampling voxels) from each
  scan in its own unit (centred), which MT-PCR registers at the scan's own voxel of
  ``benchmarks/real_scans.json``; the classical voxel (ICP, RTE) is that voxel, but at least 1.5 resampling
  voxels. The default is the ``"validation"`` split of that file (``held-out`` is another name for it): scans
  of several sensors that neither training nor the benchmark uses (``hippo2`` is a second scan of the object
  of the training scan ``hippo``, so only partly unseen). ``--scans train`` (or ``in-training``) validates on
  new crops of the training scans instead: it rewards fitting those scans and, for the choice of 8 against 16
  phase-2 epochs, pointed the other way from the unseen test scans (see ``docs/benchmarks.md``);
- *synthetic*: :class:`pcreg.data.SyntheticScenes` seed 11 (30-90 %: the trainer's per-epoch validation set)
  and seed 12 (10-30 %), ``--synthetic`` pairs. Training draws its scenes from other seeds.

For each model: recall of MT-PCR alone and of MT-PCR + ICP (pcreg's point-to-plane ICP at the classical voxel),
with the benchmark's success rule (RRE < 15 deg, RTE < 12 classical voxels). The defaults are 24 pairs per
validation scan and 48 synthetic pairs per band, both bands (the shipped weights were chosen on 24 hippo2
pairs, then scaled to a diagonal of 1 and registered at 1/80 of it). With 48 pairs a recall
near 70 % has a standard error of about 3 pairs: differences of a few pairs are noise. ``--pairs-json`` writes every
pair's errors, for a failure analysis.

    .venv/bin/python scripts/validate_shipped_model.py                        # the shipped weights
    .venv/bin/python scripts/validate_shipped_model.py --checkpoint runs/cpu-small/last.pt other/last.pt
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings
from pathlib import Path

os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from _common import markdown_table, set_threads, write_text_atomic  # noqa: E402
from _scans import data_folder, load_scan, scan_names, split_table  # noqa: E402

HELD_OUT_SCANS = scan_names("validation")  # in no training pairs and no test pairs
TRAINING_SCANS = scan_names("train")
SCAN_SETS = {"validation": HELD_OUT_SCANS, "held-out": HELD_OUT_SCANS, "train": TRAINING_SCANS,
             "in-training": TRAINING_SCANS}
MIN_RATIO = 1.5  # classical voxel: at least 1.5 resampling voxels of the pair (as bench_classical.py)


def validation_pairs(scans: tuple[str, ...], per_scan: int, synthetic: int, bands: list[str], max_rotation: float):
    """{(dataset, band): [(pair, classical voxel, MT-PCR data voxel)]}, built as the benchmark's test pairs.

    Real scans: ``ScanPairs`` seeded ``300 + 10 * band + k`` for the ``k``-th scan, in the scan's own unit;
    MT-PCR's voxel is the scan's of ``real_scans.json``, the classical one that voxel or 1.5 resampling
    voxels, whichever is larger. Synthetic: ``SyntheticScenes`` seeds 11 + band, as the benchmark's.
    """
    from bench_accuracy import BANDS, SYNTHETIC_VOXEL

    from pcreg.data import ScanPairs, SyntheticScenes

    loaded = {name: load_scan(name) for name in scans}
    groups = {}
    for b, (band, rng) in enumerate(BANDS.items()):
        if band not in bands:
            continue
        items = []
        for k, (name, (points, voxel)) in enumerate(loaded.items()):
            sp = ScanPairs(points, num_pairs=per_scan, overlap_range=rng, max_rotation=max_rotation,
                           random_state=300 + 10 * b + k, names=[name])
            items.extend((p, max(voxel, MIN_RATIO * p.extras["voxel_size"]), voxel) for p in sp)
        groups[("real scans", band)] = items
        syn = SyntheticScenes(synthetic, overlap_range=rng, max_rotation=max_rotation, random_state=11 + b)
        groups[("synthetic", band)] = [(p, 1.5 * SYNTHETIC_VOXEL, SYNTHETIC_VOXEL) for p in syn]
    return groups


def evaluate(reg, groups, vote: bool = False) -> tuple[dict, list[dict]]:
    """{(dataset, band): (MT-PCR successes, MT-PCR + ICP successes, voting successes or None, pairs)}, and one
    record per pair. With ``vote``, also MT-PCR + ICP in a :class:`~pcreg.registration.VotingRegistrator` (its
    defaults: 8 views, agreement within 2 degrees and one classical voxel)."""
    from bench_accuracy import is_registered, pose_errors

    from pcreg.registration import ICPRegistrator, VotingRegistrator

    out, records = {}, []
    for (dataset, band), items in groups.items():
        alone = refined = voted = 0
        for pair, voxel, data_voxel in items:
            reg.set_params(voxel_size=data_voxel)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                T = reg.register(pair.source, pair.target).transformation
                T_icp = ICPRegistrator(voxel_size=voxel).register(pair.source, pair.target, init=T).transformation
                T_vote = VotingRegistrator(reg, ICPRegistrator(voxel_size=voxel)).register(
                    pair.source, pair.target).transformation if vote else None
            errors = pose_errors(T, pair, voxel), pose_errors(T_icp, pair, voxel)
            alone += is_registered(*errors[0])
            refined += is_registered(*errors[1])
            record = dict(data=dataset, band=band, name=pair.name, overlap=float(pair.overlap),
                          rre=float(errors[0][0]), rte_voxels=float(errors[0][1]),
                          rre_icp=float(errors[1][0]), rte_icp_voxels=float(errors[1][1]))
            if vote:
                e = pose_errors(T_vote, pair, voxel)
                voted += is_registered(*e)
                record.update(rre_vote=float(e[0]), rte_vote_voxels=float(e[1]))
            records.append(record)
        out[(dataset, band)] = (alone, refined, voted if vote else None, len(items))
    return out, records


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", type=Path, default=None, help="Registrator folder (default: the shipped one)")
    ap.add_argument("--checkpoint", type=Path, nargs="+", default=[], help="training checkpoints (last.pt) instead")
    ap.add_argument("--scans", nargs="+", default=["validation"],
                    help="scan names of benchmarks/real_scans.json, or 'validation' (that split, the default; also "
                         "'held-out') or 'train' (the training scans; also 'in-training')")
    ap.add_argument("--per-scan", type=int, default=24, help="real-scan pairs per scan and band")
    ap.add_argument("--synthetic", type=int, default=48, help="synthetic pairs per band")
    ap.add_argument("--pairs-json", type=Path, default=None, help="write every pair's errors there (JSON)")
    ap.add_argument("--bands", nargs="+", default=["30-90 %", "10-30 %"], choices=["30-90 %", "10-30 %"])
    ap.add_argument("--max-rotation", type=float, default=60.0)
    ap.add_argument("--threads", type=int, default=1, help="torch and numba threads (default 1)")
    ap.add_argument("--vote", action="store_true",
                    help="also measure MT-PCR + ICP in a VotingRegistrator (8 views: about 8 times slower)")
    ap.add_argument("--pose-hypotheses", type=int, default=None,
                    help="override inference.num_hypotheses (0: inference.pose='svd', CAST's single weighted SVD)")
    args = ap.parse_args(argv)
    if args.per_scan < 1 or args.synthetic < 1:
        ap.error("--per-scan and --synthetic must be >= 1")
    if args.pose_hypotheses is not None and args.pose_hypotheses < 0:
        ap.error("--pose-hypotheses must be >= 0")
    scans = tuple(name for entry in args.scans for name in SCAN_SETS.get(entry, (entry,)))
    from bench_accuracy import HELD_OUT_SCANS as BENCH_TEST_SCANS

    test_scans = set(scan_names("test")) | set(BENCH_TEST_SCANS)
    if set(scans) & test_scans:
        ap.error(f"--scans: {sorted(set(scans) & test_scans)} are the benchmark's test scans; validate on others")
    table = split_table()["scans"]
    unsplit = sorted(name for name in scans if name in table and table[name]["split"] is None)
    if unsplit:
        ap.error(f"--scans: {unsplit} are in no split of benchmarks/real_scans.json (the demo's pair); "
                 "validate on others")
    known = sorted(HELD_OUT_SCANS + TRAINING_SCANS)
    unknown = [name for name in scans if name not in known]
    if unknown:
        ap.error(f"--scans: unknown {unknown}; use 'validation', 'train' or scan names from {known}")
    try:
        data_folder()
    except FileNotFoundError as exc:
        ap.error(str(exc))

    set_threads(args.threads)
    from pcreg.registration import MTPCRRegistrator, load
    from pcreg.training import load_checkpoint

    reg = load(args.weights) if args.weights is not None else MTPCRRegistrator.from_pretrained("cpu-small", verbose=0)
    if args.pose_hypotheses is not None:
        inference = dict(inference__pose="svd") if args.pose_hypotheses == 0 else \
            dict(inference__pose="hypotheses", inference__num_hypotheses=args.pose_hypotheses)
        reg.model_.config = reg.model_.config.replace(**inference)
    groups = validation_pairs(scans, args.per_scan, args.synthetic, args.bands, args.max_rotation)
    models = [(str(args.weights or "shipped cpu-small"), None)] if not args.checkpoint else \
        [(str(c), c) for c in args.checkpoint]
    rows, records = [], []
    for name, ckpt in models:
        if ckpt is not None:
            ckpt_data = load_checkpoint(ckpt)
            reg.model_.load_state_dict(ckpt_data["model"])
            st = ckpt_data["state"]
            name = f"{name} (epoch {st['epoch']}, step {st['global_step']})"
        counts, pair_records = evaluate(reg, groups, vote=args.vote)
        records.extend(dict(model=name, **r) for r in pair_records)
        for (dataset, band), (alone, refined, voted, n) in counts.items():
            rows.append([name, dataset, band, n, f"{alone} ({alone / n:.1%})", f"{refined} ({refined / n:.1%})"]
                        + ([f"{voted} ({voted / n:.1%})"] if args.vote else []))
    print(markdown_table(["model", "data", "overlap", "pairs", "MT-PCR", "MT-PCR + ICP"]
                         + (["MT-PCR + ICP, voting"] if args.vote else []), rows))
    if args.pairs_json is not None:
        write_text_atomic(args.pairs_json, json.dumps(records, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
