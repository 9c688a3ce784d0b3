"""Validation recall of ``cpu-small`` weights or checkpoints, for choosing among them without the test pairs.

``benchmarks/bench_accuracy.py`` measures the shipped model on held-out *test* pairs (the scans armadillo and
building, synthetic seeds 200+). Decisions made during training (continue or stop, which phase, which
post-processing) must not look at those. This script measures on *validation* pairs instead, built exactly
like the benchmark's, from data the benchmark never uses:

- *real scans*: :class:`pcreg.data.ScanPairs` cut from the training scans (bunny, dragon, kitten, hippo, autzen,
  lion; new crops, motions and noise: seeds 300+), ``--per-scan`` pairs per scan and band;
- *synthetic*: :class:`pcreg.data.SyntheticScenes` seed 11 (30-90 %: the trainer's per-epoch validation set)
  and seed 12 (10-30 %), ``--synthetic`` pairs.

For each model: recall of MT-PCR alone and of MT-PCR + ICP (pcreg's point-to-plane ICP at the classical voxel),
with the benchmark's success rule (RRE < 15 deg, RTE < 12 classical voxels). With 96 pairs a recall near 75 %
has a standard error of about 4 pairs: differences of a few pairs are noise.

    .venv/bin/python scripts/validate_shipped_model.py                        # the shipped weights
    .venv/bin/python scripts/validate_shipped_model.py --checkpoint runs/cpu-small/last.pt other/last.pt
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path

os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from _common import markdown_table, set_threads  # noqa: E402

VALIDATION_SCANS = ("bunny", "dragon", "kitten", "hippo", "autzen", "lion")  # = the training scans


def validation_pairs(per_scan: int, synthetic: int, bands: list[str], max_rotation: float):
    """{(dataset, band): [(pair, classical voxel, MT-PCR data voxel)]}, built as the benchmark's test pairs."""
    from bench_accuracy import make_pairs

    return make_pairs(synthetic, max_rotation, scans=VALIDATION_SCANS, scan_seed=300, synthetic_seed=11,
                      per_scan=per_scan, bands=tuple(bands))


def evaluate(reg, groups) -> dict:
    """{(dataset, band): (MT-PCR successes, MT-PCR + ICP successes, pairs)}."""
    from bench_accuracy import is_registered, pose_errors

    from pcreg.registration import ICPRegistrator

    def ok(T, pair, voxel):
        return is_registered(*pose_errors(T, pair, voxel))

    out = {}
    for key, items in groups.items():
        alone = refined = 0
        for pair, voxel, data_voxel in items:
            reg.set_params(voxel_size=data_voxel)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                T = reg.register(pair.source, pair.target).transformation
                T_icp = ICPRegistrator(voxel_size=voxel).register(pair.source, pair.target, init=T).transformation
            alone += ok(T, pair, voxel)
            refined += ok(T_icp, pair, voxel)
        out[key] = (alone, refined, len(items))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", type=Path, default=None, help="Registrator folder (default: the shipped one)")
    ap.add_argument("--checkpoint", type=Path, nargs="+", default=[], help="training checkpoints (last.pt) instead")
    ap.add_argument("--per-scan", type=int, default=12, help="real-scan pairs per training scan and band")
    ap.add_argument("--synthetic", type=int, default=24, help="synthetic pairs per band")
    ap.add_argument("--bands", nargs="+", default=["30-90 %"], choices=["30-90 %", "10-30 %"])
    ap.add_argument("--max-rotation", type=float, default=60.0)
    ap.add_argument("--threads", type=int, default=1, help="torch and numba threads (default 1)")
    ap.add_argument("--pose-hypotheses", type=int, default=None,
                    help="override MTPCRConfig.pose_hypotheses (0: CAST's single weighted SVD)")
    args = ap.parse_args(argv)
    if args.per_scan < 1 or args.synthetic < 1:
        ap.error("--per-scan and --synthetic must be >= 1")
    if args.pose_hypotheses is not None and args.pose_hypotheses < 0:
        ap.error("--pose-hypotheses must be >= 0")

    set_threads(args.threads)
    from pcreg.registration import MTPCRRegistrator, load
    from pcreg.training import load_checkpoint

    reg = load(args.weights) if args.weights is not None else MTPCRRegistrator.from_pretrained("cpu-small", verbose=0)
    if args.pose_hypotheses is not None:
        reg.model_.config = reg.model_.config.replace(pose_hypotheses=args.pose_hypotheses)
    groups = validation_pairs(args.per_scan, args.synthetic, args.bands, args.max_rotation)
    models = [(str(args.weights or "shipped cpu-small"), None)] if not args.checkpoint else \
        [(str(c), c) for c in args.checkpoint]
    rows = []
    for name, ckpt in models:
        if ckpt is not None:
            ckpt_data = load_checkpoint(ckpt)
            reg.model_.load_state_dict(ckpt_data["model"])
            st = ckpt_data["state"]
            name = f"{name} (epoch {st['epoch']}, step {st['global_step']})"
        for (dataset, band), (alone, refined, n) in evaluate(reg, groups).items():
            rows.append([name, dataset, band, n, f"{alone} ({alone / n:.1%})", f"{refined} ({refined / n:.1%})"])
    print(markdown_table(["model", "data", "overlap", "pairs", "MT-PCR", "MT-PCR + ICP"], rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
