"""Ablations of MT-PCR's coarse matching (the paper's ablation tables), trained from scratch at small scale.

Configurations (each a :class:`pcreg.models.MTPCRConfig` built from the ``"cpu-small"`` preset with the
shared overrides below and one change; the MT-PCR row, hybrid blocks over Z-order without order
indicator, is the reference of all the ablations):

- (a) coarse block: ``"hybrid"`` (MT-PCR: Mamba then Transformer cross-attention), ``"mamba"`` (Mamba
  only), ``"transformer"`` (plain self- and cross-attention), ``"geometric"`` (CAST's geometric
  self-attention with GeoTransformer's structure embedding);
- (b) serialization order of the three hybrid blocks: ``("z",) * 3`` (MT-PCR), ``("hilbert",) * 3``,
  ``("xyz",) * 3`` (lexicographic);
- (c) order indicator (PointMamba's per-order affine): off (MT-PCR) vs on;
- (d) seed criterion of the consistency-aware self-attention: seeds among the nodes whose compatibility is
  at or above 0.3 x the maximum (``"above"``, pcreg's default, the stated idea) vs below it (``"below"``,
  what CAST's code does).

Recipe, the same for every configuration: shared overrides ``backbone.max_points=1500``, ``coarse.num_blocks=3``;
:class:`pcreg.registration.learned.MTPCRRegistrator` with ``voxel_size=0.025``, ``--steps`` optimizer
steps (batch of one pair) split into ``--epochs`` epochs of ``steps / epochs`` pairs
(``max_steps_per_epoch``), the first epoch teacher-forced without the pose loss (``pretrain_epochs=1``),
AdamW lr 3e-4, weight decay 1e-4, lr x 0.8 every 2 epochs, gradient clip 0.5, ``random_state=0`` (same
initial seed, same pair order). Training pairs: the first ``steps / epochs`` pairs of
``SyntheticScenes(random_state=21, overlap_range=(0.3, 0.9), max_rotation=30)`` (indoor rooms seen by two
virtual depth cameras, metres, 2.5 cm voxels), rendered once and shared; each epoch visits them in a
seeded order. Held out: 16 pairs of ``SyntheticScenes(random_state=22)`` with the same settings.

Metrics on the held-out pairs (means over pairs unless said otherwise):

- **loss**: mean total training loss of the last epoch (the last epoch is never teacher-forced unless
  ``--epochs 1``);
- **PIR**: fraction of the coarse (semi-dense node) correspondences whose source node, moved by the
  ground truth, lies within 0.1 m (4 voxels, about one node spacing at level 2) of its target node;
- **IR**: fraction of the keypoint correspondences with a ground-truth residual below 0.1 m, among the
  250 with the highest inlier weights that are above 0.1 x the largest (CAST's IR@250 selection);
- **RR**: fraction of pairs with RRE < 15 degrees and RTE < 0.3 m; **RRE / RTE**: medians over pairs;
- **train s**: wall time of ``fit``; **params**: trainable parameters of the network.

Sizing: the default of 72 steps (4 epochs of 18 pairs) keeps the full run of 8 configurations near 20
minutes on one thread. A first 20-step MT-PCR trial took about 2.4 s per training step on one thread of a
2-core Xeon that was also running another training job; the full default run then took 18.4 minutes there
(84-161 s of training per configuration, 319 s for the geometric block, 7-14 s for the 16 held-out pairs).
``--quick`` also lowers ``backbone.max_points`` to 600 (a smoke run of the machinery, not a measurement).

Such short training ranks the configurations by how fast they learn on tiny data, not by their final
accuracy: read the table as a sanity check of the ablation machinery and of trends, not as the paper's
numbers. Threads: ``--threads`` for torch and numba (default 1, so the run shares the machine).

Run: ``.venv/bin/python benchmarks/bench_ablations.py --threads 1`` (``--quick``: 2 configurations x 3
steps, 2 evaluation pairs; writes only with ``--out``).
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402
from _common import markdown_table, set_threads, write_report  # noqa: E402

VOXEL = 0.025
BASE_OVERRIDES = dict(backbone__max_points=1500, coarse__num_blocks=3)
RECIPE = dict(preset="cpu-small", lr=3e-4, weight_decay=1e-4, lr_step=2, lr_gamma=0.8, grad_clip=0.5, pretrain_epochs=1)
DATA = dict(overlap_range=(0.3, 0.9), max_rotation=30.0)
TRAIN_SEED, EVAL_SEED = 21, 22
PIR_RADIUS = 0.1  # metres: 4 voxels, about the level-2 node spacing
IR_THRESHOLD, IR_TOP_K, IR_MIN_RELATIVE = 0.1, 250, 0.1
RRE_MAX, RTE_MAX = 15.0, 0.3

# name -> (ablation, label, config change)
CONFIGS = {
    "mtpcr": ("a, b, c", "MT-PCR: hybrid, z-order, no indicator", {}),
    "mamba": ("a", "Mamba only", dict(coarse__block="mamba")),
    "transformer": ("a", "Transformer only", dict(coarse__block="transformer")),
    "geometric": ("a", "CAST geometric self-attention", dict(coarse__block="geometric")),
    "hilbert": ("b", "hybrid, Hilbert order", dict(coarse__orders=("hilbert",) * 3)),
    "xyz": ("b", "hybrid, xyz (lexicographic) order", dict(coarse__orders=("xyz",) * 3)),
    "indicator": ("c", "hybrid, z-order, order indicator on", dict(coarse__order_indicator=True)),
    "seeds-below": ("d", "hybrid, seeds below the compatibility threshold (CAST's code)",
                    dict(coarse__seed_criterion="below")),
}
DEFAULT_CONFIGS = ("mtpcr", "mamba", "transformer", "geometric", "hilbert", "xyz", "indicator", "seeds-below")
QUICK_CONFIGS = ("mtpcr", "transformer")
QUICK_MAX_POINTS = 600  # --quick only: a smoke run, not a measurement


def make_registrator(name: str, epochs: int, steps_per_epoch: int, base: dict = BASE_OVERRIDES):
    """The untrained registrator of configuration ``name`` with the shared recipe."""
    from pcreg.registration.learned import MTPCRRegistrator

    config = dict(preset="cpu-small", **base, **CONFIGS[name][2])
    recipe = dict(RECIPE, epochs=epochs, max_steps_per_epoch=steps_per_epoch)
    return MTPCRRegistrator(config=config, recipe=recipe, voxel_size=VOXEL, verbose=0, random_state=0)


def evaluate(reg, pairs) -> dict:
    """Registration and correspondence metrics of a fitted registrator on ``pairs``."""
    from pcreg.metrics import inlier_ratio, patch_inlier_ratio, rotation_error, translation_error

    pir, ir, rre, rte, failed = [], [], [], [], 0
    for pair in pairs:
        T_gt = pair.T_target_source
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = reg.register(pair.source, pair.target)
        failed += not res.converged
        cc = res.info["coarse_correspondences"]
        pir.append(patch_inlier_ratio(cc["source"], cc["target"], T_gt, radius=PIR_RADIUS))
        kc = res.info["keypoint_correspondences"]
        ir.append(inlier_ratio(kc["source"], kc["target"], T_gt, threshold=IR_THRESHOLD, scores=kc["weights"],
                               top_k=IR_TOP_K, min_relative_score=IR_MIN_RELATIVE))
        rre.append(float(rotation_error(res.transformation, T_gt)))
        rte.append(float(translation_error(res.transformation, T_gt)))
    rre, rte = np.asarray(rre), np.asarray(rte)
    return {"pir": float(np.mean(pir)), "ir": float(np.mean(ir)),
            "rr": float(np.mean((rre < RRE_MAX) & (rte < RTE_MAX))),
            "rre": float(np.median(rre)), "rte": float(np.median(rte)), "failed": failed}


def run_config(name: str, train, test, epochs: int, steps_per_epoch: int, base: dict = BASE_OVERRIDES) -> dict:
    """Train configuration ``name`` from scratch on ``train`` and evaluate it on ``test``."""
    reg = make_registrator(name, epochs, steps_per_epoch, base)
    t0 = time.perf_counter()
    reg.fit(train)
    seconds = time.perf_counter() - t0
    params = sum(p.numel() for p in reg.model_.parameters() if p.requires_grad)
    t1 = time.perf_counter()
    metrics = evaluate(reg, test)
    return {"loss": float(reg.history_[-1]["total"]), "train_s": seconds, "eval_s": time.perf_counter() - t1,
            "params": params, **metrics}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=None, help="optimizer steps per configuration (default 72)")
    parser.add_argument("--epochs", type=int, default=None, help="epochs the steps are split into (default 4)")
    parser.add_argument("--eval-pairs", type=int, default=None, help="held-out pairs (default 16)")
    parser.add_argument("--threads", type=int, default=1, help="torch and numba threads (default 1)")
    parser.add_argument("--configs", nargs="+", choices=sorted(CONFIGS), help="run these configurations only")
    parser.add_argument("--quick", action="store_true",
                        help="smoke run: 2 configurations x 3 steps, 2 evaluation pairs; no report unless --out")
    parser.add_argument("--out", type=Path, default=None,
                        help="write the report to this .md file instead of docs/benchmarks/ablations.md")
    args = parser.parse_args(argv)

    steps = args.steps if args.steps is not None else (3 if args.quick else 72)
    epochs = args.epochs if args.epochs is not None else (1 if args.quick else 4)
    eval_pairs = args.eval_pairs if args.eval_pairs is not None else (2 if args.quick else 16)
    if steps < 1 or epochs < 1 or eval_pairs < 1 or args.threads < 1:
        parser.error("--steps, --epochs, --eval-pairs and --threads must be >= 1")
    if steps % epochs:
        parser.error(f"--steps ({steps}) must be a multiple of --epochs ({epochs})")
    per_epoch = steps // epochs
    names = list(args.configs or (QUICK_CONFIGS if args.quick else DEFAULT_CONFIGS))

    base = dict(BASE_OVERRIDES, backbone__max_points=QUICK_MAX_POINTS) if args.quick else dict(BASE_OVERRIDES)
    set_threads(args.threads)
    from pcreg.data import SyntheticScenes
    from pcreg.models import MTPCRConfig

    t0 = time.perf_counter()
    train = list(SyntheticScenes(per_epoch, random_state=TRAIN_SEED, **DATA))
    test = list(SyntheticScenes(eval_pairs, random_state=EVAL_SEED, **DATA))
    data_s = time.perf_counter() - t0
    print(f"{len(train)} training and {len(test)} held-out pairs rendered in {data_s:.1f} s", flush=True)

    results = {}
    start = time.perf_counter()
    for name in names:
        results[name] = r = run_config(name, train, test, epochs, per_epoch, base)
        print(f"{name:12s} loss {r['loss']:.3f}  PIR {r['pir']:.3f}  IR {r['ir']:.3f}  RR {r['rr']:.3f}  "
              f"RRE {r['rre']:.2f}  RTE {r['rte']:.3f}  train {r['train_s']:.0f} s  eval {r['eval_s']:.0f} s",
              flush=True)
    total_s = time.perf_counter() - start

    header = ["ablation", "configuration", "loss", "PIR", "IR", "RR", "median RRE (deg)", "median RTE (m)",
              "train s", "params"]
    rows = [[CONFIGS[n][0], CONFIGS[n][1], f"{r['loss']:.3f}", f"{r['pir']:.3f}", f"{r['ir']:.3f}",
             f"{r['rr']:.3f}", f"{r['rre']:.2f}", f"{r['rte']:.3f}", f"{r['train_s']:.0f}", f"{r['params']:,}"]
            for n, r in results.items()]
    failed = {n: r["failed"] for n, r in results.items() if r["failed"]}
    sizes = np.array([[len(p.source), len(p.target)] for p in train + test])
    body = [
        f"Each configuration trained from scratch with the same recipe and data: {steps} steps (one pair "
        f"each) in {epochs} epochs of {per_epoch} pairs, the first teacher-forced; AdamW lr {RECIPE['lr']}, "
        f"weight decay {RECIPE['weight_decay']}, lr x {RECIPE['lr_gamma']} every {RECIPE['lr_step']} epochs, "
        f"gradient clip {RECIPE['grad_clip']}, seed 0; the `cpu-small` preset with "
        f"max_points {base['backbone__max_points']}, {base['coarse__num_blocks']} coarse blocks, "
        f"voxel_size {VOXEL} m.",
        "",
        f"Trained on the first {per_epoch} pairs of `SyntheticScenes(random_state={TRAIN_SEED}, "
        f"overlap_range=(0.3, 0.9), max_rotation=30)` (synthetic indoor rooms seen by two virtual depth "
        f"cameras, metres, 2.5 cm voxels; {int(sizes.min())}-{int(sizes.max())} points per cloud); evaluated "
        f"on {len(test)} held-out pairs of the same generator with `random_state={EVAL_SEED}`, with the "
        f"preset's inference (initial pose chosen among "
        f"{MTPCRConfig.preset('cpu-small', **base).inference.num_hypotheses} pose hypotheses, "
        "`inference.pose=\"hypotheses\"`).",
        "",
        f"PIR: coarse node correspondences within {PIR_RADIUS} m under the ground truth; IR: keypoint "
        f"correspondences with residual < {IR_THRESHOLD} m among the {IR_TOP_K} with the highest inlier "
        f"weights above {IR_MIN_RELATIVE} x the largest; RR: RRE < {RRE_MAX:.0f} deg and RTE < {RTE_MAX} m; "
        f"means over pairs, RRE/RTE medians; loss: mean total training loss of the last epoch. "
        f"{args.threads} thread(s) for torch and numba; {total_s / 60:.1f} minutes in all.",
        "",
        markdown_table(header, rows),
        "",
    ]
    if failed:
        body += ["Pairs reported as not converged (pose unreliable): "
                 + ", ".join(f"{n} {k}/{len(test)}" for n, k in failed.items()) + ".", ""]
    body += [
        "At this scale (minutes of CPU training on a few dozen pairs) the numbers rank how quickly each "
        "variant learns, with pair-to-pair noise of several points on 16 pairs; they are not the paper's "
        "converged results.",
        "",
    ]
    command = "python benchmarks/bench_ablations.py " + " ".join(shlex.quote(a) for a in
                                                                 (sys.argv[1:] if argv is None else argv))
    title = "Ablations: coarse block, serialization order, order indicator, seed criterion"
    if args.out is not None:
        out = args.out.resolve()
        _common.RESULTS_DIR = out.parent  # write_report writes RESULTS_DIR/<name>.md
        write_report(out.stem, title, command.strip(), "\n".join(body))
    elif args.quick:
        print("\n".join(body))
    else:
        write_report("ablations", title, command.strip(), "\n".join(body))
    return 0


if __name__ == "__main__":
    sys.exit(main())
