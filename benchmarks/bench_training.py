"""Training throughput of the shipped ``cpu-small`` MT-PCR: training steps and pairs per hour, before / after.

What is timed: one epoch of :class:`pcreg.training.Trainer` (the loop behind ``MTPCRRegistrator.fit``) over a
fixed list of training pairs, the data the shipped weights train on (``scripts/train_shipped_model.py``):
the first ``--pairs / 2`` ``SyntheticScenes`` pairs (seed 1) and the first ``--pairs / 2`` ``ScanPairs`` pairs
(seed 2) of its ``training_data(384, 384, 60)``, in the network's unit. They are built once and saved;
every variant loads the same file (the ``-live`` variants render the same pairs on access instead).
Network ``PRESETS["cpu-small"]`` (seeded initialisation), recipe ``RECIPES["cpu-small"]`` with one epoch
and ``pretrain_epochs=0`` (the regime of all epochs but the first), ``random_state=0``, no validation,
no checkpoints.

Each variant runs in a fresh process (its thread settings and environment its own): a warm-up fit on 2
pairs (numba's cached kernels, the allocator), then the timed fit, wall clock. ``--rounds`` rounds run
every variant once each, in a rotated order, so the variants share the machine's state side by side; the
tables give medians over rounds, and each ratio is the median of the per-round ratios against ``before``
of the same round. ``CPU s`` is the user + system time of the variant's processes during the timed fit
(a spinning OpenMP team shows here); ``load`` the 1-minute load average when the variant started.

Two machine states (``--regimes``), because the machine is shared and the answer depends on it:

- ``idle``: the benchmark starts nothing else (other users' jobs may still run: read the load);
- ``beside-job``: the benchmark first starts one other training job (this loop on 1 thread over the same
  pairs, as another engineer's ``train_shipped_model.py --threads 1``) and stops it at the end.

Variants (``--variants``; the default is ``before after``; ``--levers`` runs them all). ``before`` variants run
the training code of the baseline revision (``--baseline``, default :data:`BASELINE`: the code before the fused
coarse-matching and KPConv kernels), extracted with ``git archive``; the others run the working tree's:

- ``before``: the baseline's loop on 1 torch + 1 numba thread (``OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1``), as
  ``scripts/train_shipped_model.py --threads 1`` trains the shipped weights;
- ``before-2-threads``: the baseline's loop with torch's and numba's defaults (all cores: 2 + 2 threads);
- ``after``: the Trainer's defaults now: ``num_threads=1`` (one torch intra-op thread, one numba thread)
  and ``prefetch=True`` (the next pair fetched, voxelized, its pyramid and teacher mask built in a
  background thread while the current step trains);
- ``after-2-threads``: ``num_threads=2``, ``prefetch=True``;
- ``ddp-2x1``: two gloo DDP ranks under ``torchrun``, each ``num_threads=1``, ``prefetch=True`` (a step
  carries two pairs, one per rank; a different optimisation: batch of 2), with the Trainer's default
  ``balance_ranks=True`` (the two pairs of a step are of similar size: :func:`pcreg.training.rank_split`);
- ``ddp-2x1-strided``: ``ddp-2x1`` with ``balance_ranks=False`` (rank ``r`` takes every second pair of the
  epoch's order, whatever their sizes);
- ``ddp-2x1-live``: ``ddp-2x1`` over pairs rendered or cut on access (the ranks read every pair's size first,
  each its half, then render each pair again when they train it);
- ``after-live``: ``after`` with every pair rendered (SyntheticScenes) or cut (ScanPairs) when the loop reads
  it, as in ``scripts/train_shipped_model.py`` (the same pairs).

A last table times the fused CPU kernels of a step alone against their torch paths (spot attention, KPConv,
the coarse matching's compatibility), forward and backward, at the network's training sizes (:func:`kernel_rows`).

Run: ``.venv/bin/python benchmarks/bench_training.py`` (``--levers`` for every variant, ``--rounds``,
``--pairs``, ``--regimes``; ``--quick``: 4 pairs, 1 round, prints only; ``--out FILE`` writes there instead
of ``docs/benchmarks/throughput.md``).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
import _common  # noqa: E402
from _common import markdown_table, write_report  # noqa: E402

BASELINE = "1336000"
"""Default ``--baseline``: the revision whose training code the ``before`` variants run."""

_ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
VARIANTS = {
    # name: (Trainer options, extra environment, DDP ranks, pairs rendered on access, baseline code)
    "before": ({}, _ONE_THREAD, 1, False, True),
    "before-2-threads": ({}, {}, 1, False, True),
    "after": ({}, {}, 1, False, False),
    "after-2-threads": ({"num_threads": 2}, {}, 1, False, False),
    "ddp-2x1": ({}, {}, 2, False, False),
    "ddp-2x1-strided": ({"balance_ranks": False}, {}, 2, False, False),
    "ddp-2x1-live": ({}, {}, 2, True, False),
    "after-live": ({}, {}, 1, True, False),
}
DESCRIPTIONS = {
    "before": "baseline code, 1 thread (how the shipped weights train)",
    "before-2-threads": "baseline code, torch's default 2 threads",
    "after": "current code, defaults: 1 thread, prefetch",
    "after-2-threads": "current code, 2 threads, prefetch",
    "ddp-2x1": "current code, 2 DDP ranks x 1 thread, prefetch, pairs of a step grouped by size (2 pairs a step)",
    "ddp-2x1-strided": "ddp-2x1 with balance_ranks=False: rank r takes every 2nd pair of the order",
    "ddp-2x1-live": "ddp-2x1 with the pairs rendered on access (each rank reads its share of sizes first)",
    "after-live": "current code, defaults, pairs rendered on access",
}


# ---------------------------------------------------------------------------------------------------------
# the pairs


class LivePairs:
    """The benchmark's pairs as the shipped model's training sees them: each rendered (or cut) on access.

    The first n/2 SyntheticScenes and n/2 ScanPairs pairs of ``training_data(384, 384, 60)``, in the network's
    unit (what ``MTPCRRegistrator.fit`` feeds the Trainer).
    """

    def __init__(self, n: int) -> None:
        sys.path.insert(0, str(ROOT / "scripts"))
        from train_shipped_model import training_data

        from pcreg.models import MTPCRConfig
        from pcreg.registration.learned import _ScaledPairs

        cfg = MTPCRConfig.preset("cpu-small")
        train, _ = training_data(384, 384, 60.0)
        self.pairs = _ScaledPairs(train, cfg.voxel_size, cfg.voxel_size)
        self.index = [*range(n // 2), *range(384, 384 + n - n // 2)]

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, k: int):
        return self.pairs[self.index[k]]


def build_pairs(n: int, path: Path) -> None:
    """Save the pairs of :class:`LivePairs` (the fixed list every variant loads)."""
    live = LivePairs(n)
    arrays = {}
    for k in range(n):
        p = live[k]
        arrays[f"source{k}"], arrays[f"target{k}"], arrays[f"T{k}"] = p.source, p.target, p.T_target_source
    np.savez(path, n=n, **arrays)


def load_pairs(path: Path) -> list:
    from pcreg.data import RegistrationPair

    data = np.load(path)
    return [RegistrationPair(data[f"source{k}"], data[f"target{k}"], data[f"T{k}"], name=f"pair{k}")
            for k in range(int(data["n"]))]


# ---------------------------------------------------------------------------------------------------------
# one variant (a worker process)


def worker(variant: str, pairs_path: Path, out: Path) -> None:
    import torch

    from pcreg.models import MTPCR, MTPCRConfig
    from pcreg.training import Trainer, TrainingRecipe, init_distributed

    import inspect

    options, _, ranks, live, _ = VARIANTS[variant]
    accepted = inspect.signature(Trainer).parameters
    options = {k: v for k, v in options.items() if k in accepted}  # the baseline may predate an option
    rank, world = init_distributed("gloo") if ranks > 1 else (0, 1)
    pairs = load_pairs(pairs_path)
    if live:
        pairs = LivePairs(len(pairs))
    config = MTPCRConfig.preset("cpu-small")

    def model():
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            return MTPCR(config)

    # warm-up: numba's cached kernels, torch's allocator, the process group
    recipe = TrainingRecipe.preset("cpu-small", epochs=1, pretrain_epochs=0)
    Trainer(model(), recipe.replace(max_steps_per_epoch=1), verbose=0, **options).fit(
        [pairs[k] for k in range(2 * world)])
    # where the time goes: the preparation of a step (in the loop's thread or ahead in the prefetching thread)
    # and the rest of the step (forward, loss, backward, clipping, AdamW), wall clock
    spent = {"prepare_loop": 0.0, "prepare_background": 0.0, "step": 0.0}
    step = Trainer._step
    prepare_step = getattr(Trainer, "_prepare_step", None)  # absent from older code: counted in the step

    def timed_prepare(self, *a):
        t = time.perf_counter()
        try:
            return prepare_step(self, *a)
        finally:
            main = threading.current_thread() is threading.main_thread()
            spent["prepare_loop" if main else "prepare_background"] += time.perf_counter() - t

    def timed_step(self, *a):
        t = time.perf_counter()
        try:
            return step(self, *a)
        finally:
            spent["step"] += time.perf_counter() - t

    Trainer._step = timed_step
    if prepare_step is not None:
        Trainer._prepare_step = timed_prepare
    net = model()
    trainer = Trainer(net, recipe, verbose=0, random_state=0, **options)
    if world > 1:
        torch.distributed.barrier()
    cpu0, t0 = os.times(), time.perf_counter()
    history = trainer.fit(pairs)
    if world > 1:
        torch.distributed.barrier()
    seconds, cpu1 = time.perf_counter() - t0, os.times()
    result = {"variant": variant, "seconds": seconds, "steps": trainer.state.global_step, "pairs": len(pairs),
              "world": world, "cpu": (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system),
              "loss": history[-1]["total"], "torch_threads": torch.get_num_threads(),
              "prepare_loop": spent["prepare_loop"], "prepare_background": spent["prepare_background"],
              "train": spent["step"] - spent["prepare_loop"]}  # _step includes the preparation it does itself
    cpus = [None] * world
    if world > 1:
        torch.distributed.all_gather_object(cpus, result["cpu"])
        result["cpu"] = float(sum(cpus))
        torch.distributed.destroy_process_group()
    if rank == 0:
        out.write_text(json.dumps(result))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def extract_baseline(revision: str, folder: Path) -> Path:
    """The package and benchmark helpers of ``revision`` (``git archive``) in ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(["git", "archive", revision, "pcreg", "benchmarks", "scripts"], cwd=ROOT,
                             capture_output=True, check=False)
    if archive.returncode != 0:
        raise SystemExit(f"error: --baseline {revision!r} is not a revision of this repository "
                         f"({archive.stderr.decode().strip()})")
    subprocess.run(["tar", "x", "-C", str(folder)], input=archive.stdout, check=True)
    return folder


def run_variant(variant: str, pairs_path: Path, tmp: Path, baseline: Path) -> dict:
    _, extra_env, ranks, _, old_code = VARIANTS[variant]
    out = tmp / f"{variant}.json"
    out.unlink(missing_ok=True)
    code = baseline if old_code else ROOT
    env = {k: v for k, v in os.environ.items()
           if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS", "WORLD_SIZE", "RANK", "LOCAL_RANK")}
    env.update(PYTHONPATH=os.pathsep.join([str(code), os.environ.get("PYTHONPATH", "")]), **extra_env)
    args = [str(Path(__file__).resolve()), "--worker", variant, "--pairs-file", str(pairs_path), "--result", str(out)]
    if ranks > 1:
        cmd = [sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={ranks}", "--master_addr=127.0.0.1",
               f"--master_port={_free_port()}", *args]
    else:
        cmd = [sys.executable, *args]
    load = os.getloadavg()[0]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    if proc.returncode != 0 or not out.exists():
        raise RuntimeError(f"variant {variant} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return {**json.loads(out.read_text()), "load": load}


# ---------------------------------------------------------------------------------------------------------
# the kernels, alone


def kernel_rows(repeats: int = 7) -> list[list[str]]:
    """Forward and backward time of the fused CPU kernels against their torch paths, at training sizes.

    One torch and one numba thread; median of ``repeats`` calls after a warm-up; the sizes are those of the
    cpu-small network on the benchmark's pairs (nodes N = M = 1500, spots S = 60, 4 heads of 16 channels;
    KPConv on 5000 points, 35 neighbours, 64 -> 64 channels).
    """
    import torch

    from pcreg._numba import num_threads
    from pcreg.nn.attention import spot_attention
    from pcreg.nn.kpconv import kernel_point_conv, load_kernel_points
    from pcreg.nn.matching import _compat

    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    n, s, h, d = 1500, 60, 4, 16
    q = torch.randn(1, h, n, d, generator=g, requires_grad=True)
    k = torch.randn(1, n, h * d, generator=g, requires_grad=True)
    v = torch.randn(1, n, h * d, generator=g, requires_grad=True)
    idx = torch.stack([torch.randperm(n, generator=g)[:s] for _ in range(n)])[None]
    pad = torch.rand(1, n, s, generator=g) < 0.2
    pts = torch.rand(5000, 3, generator=g)
    nbrs = torch.randint(0, 5000, (5000, 35), generator=g)
    kp = torch.from_numpy(load_kernel_points(15, 0.05)).float()
    feats = torch.randn(5000, 64, generator=g, requires_grad=True)
    w = torch.randn(15, 64, 64, generator=g, requires_grad=True)
    dist = torch.cdist(pts[:n], pts[:n]) ** 2
    match = torch.randint(0, n, (n,), generator=g)

    def spot(backend):
        out, _ = spot_attention(q, k, v, idx, padding_mask=pad, backend=backend)
        return out, (q, k, v)

    def kpconv(backend):
        return kernel_point_conv(feats, pts, pts, nbrs, kp, w, 0.05, backend=backend), (feats, w)

    def compat(fused):
        if fused:
            return _compat(dist, dist, match, 0.15), ()
        return torch.relu(1.0 - (dist - dist[match][:, match]).abs() / 0.15).mean(dim=1), ()

    def timed(fn, arg):
        fwd, bwd = [], []
        for r in range(repeats + 1):
            t0 = time.perf_counter()
            out, inputs = fn(arg)
            t1 = time.perf_counter()
            if inputs:
                torch.autograd.grad(out.square().sum(), inputs)
            t2 = time.perf_counter()
            if r:
                fwd.append(t1 - t0)
                bwd.append(t2 - t1)
        return float(np.median(fwd)) * 1e3, float(np.median(bwd)) * 1e3

    rows = []
    with num_threads(1):
        for name, fn, (old, new) in (("spot attention (N = M = 1500, S = 60, 4 x 16)", spot, ("torch", "numba")),
                                     ("KPConv (5000 points, K = 35, 64 -> 64)", kpconv, ("torch", "numba")),
                                     ("matching compatibility (1500 x 1500)", compat, (False, True))):
            (f0, b0), (f1, b1) = timed(fn, old), timed(fn, new)
            rows.append([name, f"{f0:.1f}", f"{b0:.1f}" if b0 > 0.05 else "-", f"{f1:.1f}",
                         f"{b1:.1f}" if b1 > 0.05 else "-", f"{(f0 + b0) / (f1 + b1):.1f}x"])
    return rows


# ---------------------------------------------------------------------------------------------------------
# the table


REGIMES = {
    "idle": "nothing else started by the benchmark (other users' jobs may run beside it: see the load)",
    "beside-job": "beside one other 1-thread training job that the benchmark starts (the shared machine's usual state)",
}


def hog(pairs_path: Path, parent: int) -> None:
    """Another training job: the plain loop on 1 thread over the pairs, until the benchmark stops it (or dies)."""
    import torch

    from pcreg.models import MTPCR, MTPCRConfig
    from pcreg.training import Trainer, TrainingRecipe

    class Guarded(list):
        def __getitem__(self, i):
            if os.getppid() != parent:  # the benchmark is gone: stop too
                os._exit(0)
            return super().__getitem__(i)

    torch.manual_seed(1)
    recipe = TrainingRecipe.preset("cpu-small", epochs=10**6, pretrain_epochs=0)
    Trainer(MTPCR(MTPCRConfig.preset("cpu-small")), recipe, verbose=0, prefetch=False, num_threads=1,
            max_time=4 * 3600.0).fit(Guarded(load_pairs(pairs_path)))


def _tables(results: dict[str, list[dict]], variants: list[str], n: int) -> str:
    rounds = len(results[variants[0]])
    rows = []
    for v in variants:
        rs = results[v]
        sec = float(np.median([x["seconds"] for x in rs]))
        ratio = float(np.median([(x["pairs"] / x["seconds"]) / (b["pairs"] / b["seconds"])
                                 for x, b in zip(rs, results["before"])]))
        rows.append([v, DESCRIPTIONS[v], f"{sec:.1f}", f"{float(np.median([x['cpu'] for x in rs])):.1f}",
                     f"{rs[0]['steps'] * 3600 / sec:.0f}", f"{n * 3600 / sec:.0f}", f"{ratio:.2f}x",
                     " / ".join(f"{x['load']:.1f}" for x in rs)])
    table = markdown_table(["variant", "what", "epoch s", "CPU s", "steps/hour", "pairs/hour", "pairs/hour vs before",
                            "load per round"], rows)

    def per_step(v, key):
        return f"{float(np.median([x[key] / x['steps'] for x in results[v]])):.3f}"

    profile = markdown_table(
        ["variant", "step s", "prepare, loop thread", "prepare, background", "forward + backward + optimizer"],
        [[v, per_step(v, "seconds"), per_step(v, "prepare_loop"), per_step(v, "prepare_background"),
          per_step(v, "train")] for v in variants])
    per_round = markdown_table(["round", *variants],
                               [[r + 1, *(f"{results[v][r]['seconds']:.1f}" for v in variants)] for r in range(rounds)])
    return (f"{table}\n\nWhere a step's time goes (seconds per step, medians over rounds; \"prepare\" is fetching "
            f"the pair, `MTPCR.preprocess` and the teacher mask; a DDP step is one rank's):\n\n{profile}\n\n"
            f"Epoch seconds per round:\n\n{per_round}\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=24, help="training pairs (half synthetic, half scans; default 24)")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of every variant per regime (default 3)")
    ap.add_argument("--variants", nargs="+", choices=sorted(VARIANTS), default=["before", "after"])
    ap.add_argument("--levers", action="store_true", help="run every variant")
    ap.add_argument("--regimes", nargs="+", choices=list(REGIMES), default=list(REGIMES),
                    help="machine states to measure in (default both)")
    ap.add_argument("--baseline", default=BASELINE,
                    help=f"revision whose code the before variants run (default {BASELINE})")
    ap.add_argument("--quick", action="store_true", help="4 pairs, 1 round, print only (a smoke run)")
    ap.add_argument("--out", type=Path, default=None, help="write the report there instead of docs/benchmarks/")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--hog", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--pairs-file", type=Path, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--result", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker is not None:
        worker(args.worker, args.pairs_file, args.result)
        return 0
    if args.hog is not None:
        hog(args.pairs_file, args.hog)
        return 0
    variants = list(VARIANTS) if args.levers else list(dict.fromkeys(["before", *args.variants]))
    n, rounds = (4, 1) if args.quick else (args.pairs, args.rounds)
    results: dict[str, dict[str, list[dict]]] = {g: {v: [] for v in variants} for g in args.regimes}
    with tempfile.TemporaryDirectory(prefix="bench_training.") as tmp_name:
        tmp = Path(tmp_name)
        pairs_path = tmp / "pairs.npz"
        build_pairs(n, pairs_path)
        baseline = extract_baseline(args.baseline, tmp / "baseline")
        for regime in args.regimes:
            job = None
            if regime == "beside-job":
                env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
                job = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--hog", str(os.getpid()),
                                        "--pairs-file", str(pairs_path)], cwd=ROOT, env=env,
                                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                time.sleep(15)  # its imports and first steps
            try:
                for r in range(rounds):
                    k = r % len(variants)
                    for v in variants[k:] + variants[:k]:  # rotated: no variant always runs first
                        res = run_variant(v, pairs_path, tmp, baseline)
                        results[regime][v].append(res)
                        print(f"{regime} round {r + 1}/{rounds} {v:20s} {res['seconds']:7.1f} s  {res['steps']} steps  "
                              f"cpu {res['cpu']:7.1f} s  load {res['load']:.2f}", flush=True)
            finally:
                if job is not None:
                    job.terminate()
                    job.wait(timeout=60)
    def speedup(res: dict[str, list[dict]], v: str) -> float:
        return float(np.median([(a["pairs"] / a["seconds"]) / (b["pairs"] / b["seconds"])
                                for a, b in zip(res[v], res["before"])]))

    def line(regime: str, res: dict[str, list[dict]]) -> str:
        text = f"{regime}: {speedup(res, 'after'):.2f}x `before`"
        if "before-2-threads" in res:
            best = [max(a["pairs"] / a["seconds"], b["pairs"] / b["seconds"])
                    for a, b in zip(res["before"], res["before-2-threads"])]
            ratio = float(np.median([(x["pairs"] / x["seconds"]) / y for x, y in zip(res["after"], best)]))
            text += f", {ratio:.2f}x the faster of `before` and `before-2-threads`"
        return text

    summary = "; ".join(line(regime, res) for regime, res in results.items() if "after" in res)
    body = (f"One epoch of {n} training pairs of the shipped model's data ({n // 2} SyntheticScenes + {n - n // 2} "
            f"ScanPairs, network unit) through `pcreg.training.Trainer` (cpu-small network and recipe, no teacher "
            f"forcing), each variant in a fresh process; `before` variants run the code of revision "
            f"{args.baseline}. Medians over {rounds} rounds run side by side (rotated order); ratios are medians "
            f"of per-round ratios against `before` of the same round. A DDP step carries one pair per rank; the "
            f"variants are described in the docstring of `benchmarks/bench_training.py`.\n\n"
            + (f"Pairs per hour of `after`: {summary}.\n\n" if summary else "")
            + "".join(f"#### {regime}: {REGIMES[regime]}\n\n{_tables(res, variants, n)}\n"
                      for regime, res in results.items())
            + "#### Fused CPU kernels of a training step, alone (1 thread, ms per call, median of 7)\n\n"
            + markdown_table(["operation", "torch forward", "torch backward", "fused forward", "fused backward",
                              "speed-up"], kernel_rows()) + "\n")
    command = ".venv/bin/python benchmarks/bench_training.py " + shlex.join(sys.argv[1:] if argv is None else argv)
    title = "Training throughput (cpu-small, steps and pairs per hour)"
    if args.out is not None:
        out = args.out.resolve()
        _common.RESULTS_DIR = out.parent
        write_report(out.stem, title, command.strip(), body)
    elif args.quick:
        print(body)
    else:
        write_report("throughput", title, command.strip(), body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
