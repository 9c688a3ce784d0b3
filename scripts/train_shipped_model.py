"""Train the shipped ``cpu-small`` MT-PCR weights (``pcreg/weights/cpu-small``), resumable in chunks.

Training data (nothing of the held-out benchmark data):
- ``SyntheticScenes`` (seed 1): indoor-like rooms seen by two virtual depth cameras, metres, 2.5 cm voxels;
- ``ScanPairs`` (seed 2) cut from the ``"train"`` scans of ``benchmarks/real_scans.json`` (read from
  ``$PCREG_DATA``, default ``/work/shared/data``): one ``ScanPairs`` per scan, in the scan's own unit (centred),
  resampled at the scan's own registration voxel, which each pair carries in ``extras["voxel_size"]`` and by
  which the registrator scales it to the network's voxel; ``--num-scan`` pairs shared evenly among the scans.
Held out: the ``"validation"`` and ``"test"`` scans of that file (``scripts/validate_shipped_model.py``,
``benchmarks/bench_accuracy.py``), the bundled LiDAR pair (in no split), and the synthetic seeds of those
scripts. Rotations up to ``--max-rotation`` degrees, overlaps 10-90 %.

Each run trains for at most ``--hours`` and checkpoints (atomically) into ``--run``; run the same command
again to continue exactly where it stopped. ``--export`` writes the current weights as a Registrator
folder (config.json + weights.pt) plus ``training_log.json``.

A new *phase* (other learning-rate settings, which a resumed run refuses) is a new ``--run`` folder that
starts from exported weights (``--warm-start``) with changed ``--recipe`` entries; pass the same
``--warm-start`` to ``--export`` so that the log and the curve keep every phase. ``--pool K`` with new seeds
draws every epoch's pairs afresh from K times as many (the default repeats the same pairs each epoch).
``--scale-jitter LOW HIGH`` stretches each scan pair by per-axis factors in ``[LOW, HIGH]``: new shapes.

    .venv/bin/python scripts/train_shipped_model.py --run runs/cpu-small --hours 1.4
    .venv/bin/python scripts/train_shipped_model.py --run runs/cpu-small --export pcreg/weights/cpu-small
    .venv/bin/python scripts/train_shipped_model.py --run runs/phase2 --warm-start WEIGHTS --recipe '{"lr": 2e-4}'
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path

os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from _common import markdown_table, set_threads, write_report, write_text_atomic  # noqa: E402
from _scans import data_folder, load_split, scan_names, scan_voxels  # noqa: E402

TRAIN_SCANS = scan_names("train")
"""Names of the training scans: the ``"train"`` split of ``benchmarks/real_scans.json``."""
RECIPE = dict(epochs=23, lr=3e-4, weight_decay=1e-4, lr_step=2, lr_gamma=0.8, grad_clip=0.5, pretrain_epochs=1,
              checkpoint_every=100, random_state=0, max_steps_per_epoch=None)
RUN_SETTINGS = ("checkpoint_every", "random_state")
"""Entries of :data:`RECIPE` that are MTPCRRegistrator run settings; the others are TrainingRecipe fields."""


def registrator_kwargs(recipe: dict) -> dict:
    """MTPCRRegistrator keyword arguments of a recipe dict: the TrainingRecipe and the run settings."""
    from pcreg.training import TrainingRecipe

    fields = {k: v for k, v in recipe.items() if k not in RUN_SETTINGS}
    return {"recipe": TrainingRecipe.preset("cpu-small", **fields), **{k: recipe[k] for k in RUN_SETTINGS}}
#: Changes of the code's training behaviour during the run of the shipped weights (step: what changed).
RUN_CHANGES = {5000: "the 'cpu-small' loss preset weights the pose term 0.01 instead of 1 (LossConfig.pose_weight: "
                     "its gradient drowned the matching terms' under clipping; see docs/guide/losses.md)"}


def scan_training_pairs(num_pairs: int, max_rotation: float, *, seed: int = 2, scans: dict | None = None):
    """``num_pairs`` training pairs from the ``"train"`` scans, shared evenly (the first scans take the rest).

    One :class:`~pcreg.data.ScanPairs` per scan (``scans``: ``{name: (points, voxel)}``, default
    ``load_split("train")``), in the scan's own unit and resampled at its own voxel, seeded by ``(seed, k)``
    for the ``k``-th scan; pairs are named ``"<scan>:<i>"`` and carry the voxel in ``extras["voxel_size"]``.
    """
    from pcreg.data import ScanPairs

    scans = load_split("train") if scans is None else scans
    base, extra = divmod(num_pairs, len(scans))
    parts = []
    for k, (name, (points, voxel)) in enumerate(scans.items()):
        n = base + (k < extra)
        if n:
            parts.append(ScanPairs(points, num_pairs=n, overlap_range=(0.1, 0.9), voxel_size=voxel,
                                   max_rotation=max_rotation, random_state=np.random.default_rng([seed, k]),
                                   names=[name]))
    return Concat(*parts)


class Concat:
    """Pairs of several datasets one after the other."""

    def __init__(self, *parts):
        self.parts = parts
        self.offsets = np.cumsum([0] + [len(p) for p in parts])

    def __len__(self):
        return int(self.offsets[-1])

    def __getitem__(self, i):
        k = int(np.searchsorted(self.offsets, i, side="right") - 1)
        return self.parts[k][i - int(self.offsets[k])]

    def set_epoch(self, epoch: int) -> None:
        for part in self.parts:
            if hasattr(part, "set_epoch"):
                part.set_epoch(epoch)


def training_data(num_synthetic: int, num_scan: int, max_rotation: float, *, pool: int = 1,
                  synthetic_seed: int = 1, scan_seed: int = 2, scale_jitter: tuple[float, float] | None = None,
                  so3: bool = False):
    """The training pairs (``pool`` times the pairs of one epoch) and the trainer's validation pairs.

    The scan pairs are :func:`scan_training_pairs` of the ``"train"`` split. ``scale_jitter=(low, high)``
    stretches every scan pair by per-axis factors in that range (``RandomScale(per_axis=True)``, drawn afresh
    each epoch): shapes the training scans do not have. ``so3``: every pair's source is turned about its
    centroid by a uniform (Haar) random rotation, drawn afresh each epoch, so the pairs' rotations are uniform
    on SO(3) whatever ``max_rotation`` (the validation pairs then have any rotation too).
    """
    from pcreg.data import AugmentedPairs, RandomScale, RandomTransform, SyntheticScenes

    synthetic = SyntheticScenes(pool * num_synthetic, overlap_range=(0.1, 0.9), max_rotation=max_rotation,
                                random_state=synthetic_seed)
    parts = [synthetic]
    if num_scan:
        scan_pairs = scan_training_pairs(pool * num_scan, max_rotation, seed=scan_seed)
        if scale_jitter is not None:
            scan_pairs = AugmentedPairs(scan_pairs, RandomScale(*scale_jitter, per_axis=True),
                                        random_state=scan_seed)
        parts.append(scan_pairs)
    validation = SyntheticScenes(24, overlap_range=(0.3, 0.9), max_rotation=180.0 if so3 else max_rotation,
                                 random_state=11)
    pairs = Concat(*parts)
    if so3:
        pairs = AugmentedPairs(pairs, RandomTransform(None, center="centroid"), random_state=synthetic_seed + 100)
    return pairs, validation


def _curve_rows(history: list[dict], phase: int) -> list[list]:
    return [[phase, int(h["epoch"]), int(h["steps"]), "yes" if h["teacher_forced"] else "no", f"{h['lr']:.2e}",
             f"{h['total']:.2f}", f"{h['coarse']:.2f}", f"{h['descriptor']:.2f}", f"{h['pose']:.2f}",
             f"{h.get('val_recall', float('nan')):.1%}", f"{h.get('val_rre_median', float('nan')):.1f}",
             f"{h['seconds'] / 60:.1f}"] for h in history]


def _phases(log: dict) -> list[dict]:
    """The training phases of an exported log, first to last (a warm-started run lists its parent's first)."""
    return [*log.get("warm_start", []), log]


def _stage_data(data: dict) -> str:
    """A stage's training pairs, from its logged ``data``: counts, scans, rotations."""
    scans = ", ".join(sorted(data.get("scans", []))) or "not logged"
    rotation = ("uniform random rotations (SO(3))" if data.get("so3")
                else f"rotations up to {data.get('max_rotation', 60.0):g} deg")
    jitter = f", per-axis stretches {data['scale_jitter']}" if data.get("scale_jitter") else ""
    return (f"{data.get('synthetic', '?')} SyntheticScenes + {data.get('scan', '?')} ScanPairs pairs per epoch "
            f"(scans {scans}), {rotation}{jitter}")


def write_curve(log: dict, args) -> None:
    """docs/benchmarks/training.md: the recipe and the per-epoch curve of the exported weights, every stage.

    A stage is one run folder (``_phases``: a warm-started run lists its parent's first), described from its
    own logged data; its commands are in ``training_log.json`` and the weights' README, not in the report.
    """
    name = args.export.name
    phases = _phases(log)
    rows = [row for k, ph in enumerate(phases, 1) for row in _curve_rows(ph["history"], k)]
    table = markdown_table(["stage", "epoch", "steps", "teacher forced", "lr", "loss", "coarse", "descriptor", "pose",
                            "val. recall", "val. median RRE (deg)", "minutes"], rows)
    text = []
    for k, ph in enumerate(phases, 1):
        st = ph["state"]
        partial = f" + {st['position']} pairs" if st["position"] else ""
        start = "from scratch" if k == 1 else f"warm-started from the weights of stage {k - 1}"
        data = ph.get("data", {})
        pool, seeds = data.get("pool", 1), (data.get("synthetic_seed", 1), data.get("scan_seed", 2))
        drawn = (f"each epoch's pairs drawn afresh from {pool} times as many" if pool > 1
                 else "the same pairs every epoch")
        text.append(f"Stage {k} ({start}): {st['global_step']} steps ({st['epoch']} full epochs{partial}), "
                    f"{_stage_data(data)}, data seeds {seeds[0]} (synthetic) / {seeds[1]} (scans), {drawn}; "
                    f"recipe `{json.dumps(ph['recipe'])}`.\n\n"
                    + "".join(f"From step {s} of stage {k} on: {v}.\n\n"
                              for s, v in ph.get("changes", {}).items()))
    body = (f"Shipped `{name}` weights (`pcreg/weights/{name}`), overlaps 10-90 % in every stage. Validation "
            f"during training: 24 held-out synthetic pairs (seed 11), RRE < 15 deg and RTE < 12 voxels. Each "
            f"stage runs in chunks of `--hours`, resuming exactly from the `last.pt` of its run folder; the commands "
            f"are in the weights' README.\n\n" + "".join(text) + f"{table}\n")
    write_report("training", f"Training curve of the shipped {name} weights",
                 f"python scripts/train_shipped_model.py --run RUN ... --export pcreg/weights/{name}", body)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, default=Path("runs/cpu-small"), help="checkpoint folder")
    ap.add_argument("--hours", type=float, default=2.0, help="stop (with a checkpoint) after this long")
    ap.add_argument("--num-synthetic", type=int, default=384)
    ap.add_argument("--num-scan", type=int, default=384)
    ap.add_argument("--max-rotation", type=float, default=60.0)
    ap.add_argument("--so3", action="store_true",
                    help="turn every training pair's source by a uniform random rotation (the SO(3) variant)")
    ap.add_argument("--pool", type=int, default=1,
                    help="draw each epoch's pairs from POOL times as many (new pairs every epoch)")
    ap.add_argument("--synthetic-seed", type=int, default=1, help="seed of the SyntheticScenes training pairs")
    ap.add_argument("--scan-seed", type=int, default=2, help="seed of the ScanPairs training pairs")
    ap.add_argument("--scale-jitter", type=float, nargs=2, default=None, metavar=("LOW", "HIGH"),
                    help="stretch each scan pair by per-axis factors in [LOW, HIGH] (shape augmentation)")
    ap.add_argument("--export", type=Path, default=None, help="write the current weights there and exit")
    ap.add_argument("--threads", type=int, default=None, help="torch and numba threads (default: all cores)")
    ap.add_argument("--warm-start", type=Path, default=None,
                    help="start a new phase (a new --run folder) from these exported weights")
    ap.add_argument("--recipe", type=json.loads, default={},
                    help="JSON of RECIPE entries to change for this run, e.g. '{\"lr\": 2e-4}'")
    ap.add_argument("--change", action="append", default=[], metavar="STEP=TEXT",
                    help="with --export: record that the run's data or recipe changed at STEP (repeatable)")
    args = ap.parse_args(argv)
    changes = {}
    for item in args.change:
        step, sep, text = item.partition("=")
        if not sep or not step.strip().isdigit() or not text.strip():
            ap.error(f"--change must be STEP=TEXT with an integer step, got {item!r}")
        changes[int(step)] = text.strip()
    if changes and args.export is None:
        ap.error("--change only annotates an --export")
    unknown = sorted(set(args.recipe) - set(RECIPE))
    if unknown:
        ap.error(f"--recipe: unknown entries {unknown}; known: {sorted(RECIPE)}")
    if args.pool < 1:
        ap.error(f"--pool must be at least 1, got {args.pool}")
    if args.scale_jitter is not None and not 0 < args.scale_jitter[0] <= args.scale_jitter[1]:
        ap.error(f"--scale-jitter needs 0 < LOW <= HIGH, got {args.scale_jitter}")
    # seeds of pairs never trained on: the trainer's validation (11) and validate_shipped_model.py's 10-30 %
    # scenes (12); bench_accuracy.make_pairs' test seeds (100+, 200+) and its validation crops (300+)
    held_out = {11, 12} | set(range(100, 400))
    for flag, seed in (("--synthetic-seed", args.synthetic_seed), ("--scan-seed", args.scan_seed)):
        if seed in held_out:
            ap.error(f"{flag} {seed} is a seed of held-out pairs (11, 12, 100-399): pick another")
    if args.export is None and args.num_scan:
        try:  # before torch: a missing data folder is an error of the command, not a traceback
            data_folder()
        except FileNotFoundError as exc:
            ap.error(str(exc))
    recipe = {**RECIPE, **args.recipe}
    if args.pool > 1 and "max_steps_per_epoch" not in args.recipe:  # a new subset of the pool, the usual size
        recipe["max_steps_per_epoch"] = args.num_synthetic + args.num_scan

    from pcreg.registration import MTPCRRegistrator
    from pcreg.training import CHECKPOINT_NAME, load_checkpoint

    if args.threads:
        set_threads(args.threads)
    reg = MTPCRRegistrator("cpu-small", weights=args.warm_start, checkpoint_dir=args.run,
                           max_time=args.hours * 3600, verbose=1, **registrator_kwargs(recipe))
    if args.export is not None:
        from pcreg.models import MTPCRConfig

        # the full configuration (not the preset's name, which may change) and no run-specific paths
        ckpt = load_checkpoint(args.run / CHECKPOINT_NAME)
        # the run's own settings (the checkpoint's; it does not store checkpoint_every)
        run_recipe = {**recipe, **{k: v for k, v in ckpt["recipe"].items() if k in RECIPE}}
        if run_recipe["max_steps_per_epoch"] != recipe["max_steps_per_epoch"]:  # the log records args' data
            ap.error(f"the run drew {run_recipe['max_steps_per_epoch'] or 'all'} pairs per epoch, these arguments "
                     f"{recipe['max_steps_per_epoch'] or 'all'}: pass the run's --pool, --num-synthetic, --num-scan")
        reg = MTPCRRegistrator(MTPCRConfig.preset("cpu-small"), verbose=0, **registrator_kwargs(run_recipe))
        model = reg._new_model()
        model.load_state_dict(ckpt["model"])
        reg.model_ = model.eval()
        reg.history_ = ckpt["state"]["history"]
        parent = None
        if args.warm_start is not None:  # read before saving: the export may replace the warm-start folder
            parent = json.loads((args.warm_start / "training_log.json").read_text())
        reg.save(args.export)
        log = {"command": "python scripts/train_shipped_model.py " + shlex.join(sys.argv[1:] if argv is None else argv),
               "recipe": run_recipe,
               "changes": {str(k): v for k, v in sorted({**(RUN_CHANGES if parent is None else {}), **changes}.items())},
               "state": {k: ckpt["state"][k] for k in ("epoch", "position", "global_step")},
               "history": ckpt["state"]["history"], "data": {"synthetic": args.num_synthetic, "scan": args.num_scan,
                                                             "max_rotation": args.max_rotation,
                                                             "scans": sorted(TRAIN_SCANS),
                                                             "scan_voxels": scan_voxels("train"), "pool": args.pool,
                                                             "synthetic_seed": args.synthetic_seed,
                                                             "scan_seed": args.scan_seed,
                                                             "scale_jitter": args.scale_jitter, "so3": args.so3}}
        if parent is not None:
            log["warm_start"] = _phases(parent)
            for ph in log["warm_start"]:
                ph.pop("warm_start", None)
        write_text_atomic(args.export / "training_log.json", json.dumps(log, indent=1) + "\n")
        write_curve(log, args)
        print(f"exported epoch {ckpt['state']['epoch']} step {ckpt['state']['global_step']} to {args.export}")
        return 0
    train, validation = training_data(args.num_synthetic, args.num_scan, args.max_rotation, pool=args.pool,
                                      synthetic_seed=args.synthetic_seed, scan_seed=args.scan_seed,
                                      scale_jitter=args.scale_jitter, so3=args.so3)
    t0 = time.time()
    reg.fit(train, validation=validation, resume=True)
    for rec in reg.history_:
        print(json.dumps({k: round(v, 4) for k, v in rec.items()}))
    print(f"stopped early: {reg.stopped_early_}; {time.time() - t0:.0f} s this run")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
