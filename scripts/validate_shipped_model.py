"""Validation recall of MT-PCR weights or checkpoints, for choosing among them without the test pairs.

``benchmarks/bench_accuracy.py`` measures on held-out *test* pairs (the ``"test"`` split of
``benchmarks/real_scans.json``, synthetic seeds 200+). Decisions made during training (continue or stop, which
variant, which post-processing) must not look at those. This script measures on *validation* pairs instead,
built exactly like the benchmark's (``bench_accuracy.make_pairs``: the same three bands, each pair resampled
and registered at its scan's own voxel) from data that neither training nor the benchmark uses:

- *real scans* (``--scans``): :class:`pcreg.data.ScanPairs` seeded 300+, ``--pairs`` pairs per band shared
  evenly among the scans. The default is the ``"validation"`` split (``held-out`` is another name for it);
  ``--scans train`` (or ``in-training``) validates on new crops of the training scans instead, which rewards
  fitting those scans;
- *synthetic* (``--synthetic``, 0 by default): :class:`pcreg.data.SyntheticScenes` seeds 11+ (seed 11 is the
  trainer's per-epoch validation set). Training draws its scenes from other seeds.

For each model: the successes of MT-PCR alone and of MT-PCR + ICP (pcreg's point-to-plane ICP at the
pair's voxel), with the benchmark's success rule (RRE < 15 deg, RTE < 12 voxels), per band, and the sum of
MT-PCR + ICP successes on the real-scan pairs over the bands: the number the selection rule of
``real_scans.json`` compares. With 48 pairs a recall near 70 % has a standard error of about 3 pairs:
differences of a few pairs are noise. ``--pairs-json`` writes every pair's errors, for a failure analysis.

    .venv/bin/python scripts/validate_shipped_model.py                            # the recommended weights
    .venv/bin/python scripts/validate_shipped_model.py --weights cpu-small --checkpoint runs/x/last.pt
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
SCAN_SEED, SYNTHETIC_SEED = 300, 11  # seeds of validation pairs: the trainer and the benchmark use others


def validation_pairs(scans: tuple[str, ...], pairs: int, synthetic: int, bands: list[str], max_rotation: float):
    """{(dataset, band): [(pair, voxel, MT-PCR voxel)]}: ``bench_accuracy.make_pairs`` on the scans ``scans``
    (``pairs`` per band, shared evenly) and ``synthetic`` synthetic pairs per band, with the validation seeds."""
    from bench_accuracy import make_pairs

    return make_pairs(pairs, max_rotation, scans={name: load_scan(name) for name in scans}, synthetic=synthetic,
                      scan_seed=SCAN_SEED, synthetic_seed=SYNTHETIC_SEED, bands=tuple(bands))


def evaluate(reg, groups, vote_angles: tuple[float, ...] = ()) -> tuple[dict, list[dict]]:
    """{(dataset, band): (MT-PCR successes, MT-PCR + ICP successes, [voting successes per angle], pairs)}, and
    one record per pair. For each of ``vote_angles``, also MT-PCR + ICP in a
    :class:`~pcreg.registration.VotingRegistrator` with that ``turn_angle`` (its other defaults: 8 views,
    agreement within 2 degrees and one classical voxel)."""
    from bench_accuracy import is_registered, pose_errors

    from pcreg.registration import ICPRegistrator, VotingRegistrator

    out, records = {}, []
    for (dataset, band), items in groups.items():
        alone = refined = 0
        voted = [0] * len(vote_angles)
        for pair, voxel, data_voxel in items:
            reg.set_params(voxel_size=data_voxel)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                T = reg.register(pair.source, pair.target).transformation
                T_icp = ICPRegistrator(voxel_size=voxel).register(pair.source, pair.target, init=T).transformation
                T_votes = [VotingRegistrator(reg, ICPRegistrator(voxel_size=voxel), turn_angle=angle).register(
                    pair.source, pair.target).transformation for angle in vote_angles]
            errors = pose_errors(T, pair, voxel), pose_errors(T_icp, pair, voxel)
            alone += is_registered(*errors[0])
            refined += is_registered(*errors[1])
            record = dict(data=dataset, band=band, name=pair.name, overlap=float(pair.overlap),
                          rre=float(errors[0][0]), rte_voxels=float(errors[0][1]),
                          rre_icp=float(errors[1][0]), rte_icp_voxels=float(errors[1][1]))
            for k, (angle, T_vote) in enumerate(zip(vote_angles, T_votes)):
                e = pose_errors(T_vote, pair, voxel)
                voted[k] += is_registered(*e)
                suffix = "vote" if k == 0 and len(vote_angles) == 1 else f"vote_{angle:g}"
                record.update({f"rre_{suffix}": float(e[0]), f"rte_{suffix}_voxels": float(e[1])})
            records.append(record)
        out[(dataset, band)] = (alone, refined, voted, len(items))
    return out, records


def _default_turn_angle() -> float:
    import inspect

    from pcreg.registration import VotingRegistrator

    return float(inspect.signature(VotingRegistrator).parameters["turn_angle"].default)


def _models(weights: list[str], checkpoints: list[Path]):
    """Yield ``(label, registrator)`` for each ``weights`` (a shipped name or a saved folder; none and no
    checkpoints: the recommended weights) and each training checkpoint (loaded into the network of the first
    weights, which must be the same network)."""
    from bench_accuracy import load_mtpcr, recommended_weights

    from pcreg.training import load_checkpoint

    names = weights or [recommended_weights()]
    for name in names if weights or not checkpoints else []:
        yield (name if weights else f"{name} (recommended)"), load_mtpcr(name)
    for ckpt in checkpoints:
        reg = load_mtpcr(names[0])
        data = load_checkpoint(ckpt)
        reg.model_.load_state_dict(data["model"])
        st = data["state"]
        yield f"{ckpt} (epoch {st['epoch']}, step {st['global_step']})", reg


def main(argv=None) -> int:
    from bench_accuracy import BENCH_BANDS

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", nargs="+", default=[],
                    help="shipped weights names or Registrator folders (default: the recommended weights)")
    ap.add_argument("--checkpoint", type=Path, nargs="+", default=[],
                    help="training checkpoints (last.pt), loaded into the network of the first --weights")
    ap.add_argument("--scans", nargs="+", default=["validation"],
                    help="scan names of benchmarks/real_scans.json, or 'validation' (that split, the default; also "
                         "'held-out') or 'train' (the training scans; also 'in-training')")
    ap.add_argument("--pairs", type=int, default=48, help="real-scan pairs per band, shared evenly among the scans")
    ap.add_argument("--synthetic", type=int, default=0, help="synthetic pairs per band (default 0)")
    ap.add_argument("--pairs-json", type=Path, default=None, help="write every pair's errors there (JSON)")
    ap.add_argument("--bands", nargs="+", default=list(BENCH_BANDS), choices=list(BENCH_BANDS))
    ap.add_argument("--max-rotation", type=float, default=60.0, help="rotation bound of the bounded bands (degrees)")
    ap.add_argument("--threads", type=int, default=1, help="torch and numba threads (default 1)")
    ap.add_argument("--vote", action="store_true",
                    help="also measure MT-PCR + ICP in a VotingRegistrator (8 views: about 8 times slower)")
    ap.add_argument("--vote-turn-angle", type=float, nargs="+", default=None,
                    help="with --vote: the VotingRegistrator turn_angle(s) to measure, degrees (default its own)")
    ap.add_argument("--pose-hypotheses", type=int, default=None,
                    help="override inference.num_hypotheses (0: inference.pose='svd', CAST's single weighted SVD)")
    args = ap.parse_args(argv)
    if args.pairs < 1 or args.synthetic < 0:
        ap.error("--pairs must be >= 1 and --synthetic >= 0")
    if args.pose_hypotheses is not None and args.pose_hypotheses < 0:
        ap.error("--pose-hypotheses must be >= 0")
    scans = tuple(name for entry in args.scans for name in SCAN_SETS.get(entry, (entry,)))
    test_scans = set(scan_names("test"))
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

    if args.vote_turn_angle is not None and not args.vote:
        ap.error("--vote-turn-angle needs --vote")
    if args.vote_turn_angle is not None and not all(0 < a <= 180 for a in args.vote_turn_angle):
        ap.error("--vote-turn-angle: angles in (0, 180] degrees")
    angles = () if not args.vote else tuple(args.vote_turn_angle or (_default_turn_angle(),))
    set_threads(args.threads)
    groups = validation_pairs(scans, args.pairs, args.synthetic, args.bands, args.max_rotation)
    rows, totals, records = [], [], []
    for name, reg in _models(args.weights, args.checkpoint):
        if args.pose_hypotheses is not None:
            inference = dict(inference__pose="svd") if args.pose_hypotheses == 0 else \
                dict(inference__pose="hypotheses", inference__num_hypotheses=args.pose_hypotheses)
            reg.model_.config = reg.model_.config.replace(**inference)
        counts, pair_records = evaluate(reg, groups, vote_angles=angles)
        records.extend(dict(model=name, **r) for r in pair_records)
        for (dataset, band), (alone, refined, voted, n) in counts.items():
            rows.append([name, dataset, band, n, f"{alone} ({alone / n:.1%})", f"{refined} ({refined / n:.1%})"]
                        + [f"{v} ({v / n:.1%})" for v in voted])
        real = [(refined, voted, n) for (dataset, _), (_, refined, voted, n) in counts.items()
                if dataset == "real scans"]
        pairs = sum(n for _, _, n in real)
        totals.append([name, f"{sum(r for r, _, _ in real)} / {pairs}"]
                      + [f"{sum(v[k] for _, v, _ in real)} / {pairs}" for k in range(len(angles))])
    voting = [f"MT-PCR + ICP, voting {a:g} deg" for a in angles]
    print(markdown_table(["model", "data", "band", "pairs", "MT-PCR", "MT-PCR + ICP"] + voting, rows))
    print()
    print(markdown_table(["model", "MT-PCR + ICP successes, real scans, all bands"]
                         + [f"{v}, all bands" for v in voting], totals))
    if args.pairs_json is not None:
        write_text_atomic(args.pairs_json, json.dumps(records, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
