"""The ``pcreg`` command line: ``register``, ``evaluate``, ``train``, ``demo``, ``bench`` and ``--version``.

Bad input ends with a one-line error on stderr and exit code 2; a registration that the method reports
as failed (``converged=False``) exits with 1 after printing its result.

Data specs of ``evaluate --data`` and ``train --data`` (see :data:`DATA_SPECS`): ``lidar``,
``synthetic:N[:seed]``, ``scans:N:path1,path2,...``, ``3dmatch:ROOT[:benchmark]``, ``kitti:ROOT[:split]``,
``eth:ROOT``, ``pairs:DIR`` / ``pairs:MANIFEST.csv``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np

from ._version import __version__
from .exceptions import describe_error, error_message

__all__ = ["main", "METHODS", "Method", "DATA_SPECS", "TRANSFORM_COLUMNS", "build_parser", "build_registrator",
           "load_data"]


AUTO = "auto"
"""``--voxel-size auto`` (the default of ``register`` and ``evaluate``): each pair's voxel is estimated from its
points (:func:`pcreg.ops.estimate_voxel_size`), unless the pair carries its own ``voxel_size``."""

def _fpfh_ransac(voxel_size: float | None, seed: int, weights: str | None = None):
    from .registration.classical import FPFHRansacRegistrator

    return FPFHRansacRegistrator(voxel_size=voxel_size, random_state=seed)


def _fpfh_filter_ransac(voxel_size: float | None, seed: int, weights: str | None = None):
    from .registration.classical import FPFHRansacRegistrator

    return FPFHRansacRegistrator(voxel_size=voxel_size, match_filter="fpfh-filter", random_state=seed)


def _fpfh_ransac_open3d(voxel_size: float | None, seed: int, weights: str | None = None):
    from .registration.classical import FPFHRansacRegistrator

    return FPFHRansacRegistrator(voxel_size=voxel_size, engine="open3d", random_state=seed)


def _icp(voxel_size: float | None, seed: int, weights: str | None = None):
    from .registration import ICPRegistrator

    return ICPRegistrator(voxel_size=voxel_size)


def _load_mtpcr(voxel_size: float | None, seed: int, weights: str | None):
    from .registration.base import CONFIG_NAME, load
    from .registration.learned import PRETRAINED, RECOMMENDED, MTPCRRegistrator

    if weights is None or weights in PRETRAINED:
        name = RECOMMENDED if weights is None else weights
        try:
            reg = MTPCRRegistrator.from_pretrained(name)
        except FileNotFoundError:
            raise _Failure(f"the shipped {name!r} weights are not installed (pcreg/weights/{PRETRAINED[name]}); "
                           "pass --weights FOLDER (a folder written by pcreg train)") from None
    else:
        path = Path(weights)
        if not path.exists():
            raise _Failure(f"--weights {weights}: does not exist; give a shipped name ({', '.join(PRETRAINED)}), "
                           "a folder written by pcreg train or a weights.pt file")
        folder = path if path.is_dir() else path.parent
        if (folder / CONFIG_NAME).is_file():
            reg = load(folder)
            if not isinstance(reg, MTPCRRegistrator):
                raise _Failure(f"--weights {weights}: holds a {type(reg).__name__}, not an MTPCRRegistrator")
        elif path.is_file():
            reg = MTPCRRegistrator(weights=str(path)).fit()
        else:
            raise _Failure(f"--weights {weights}: a folder without {CONFIG_NAME}; give a folder written by "
                           "pcreg train or a weights.pt file")
    return reg.set_params(random_state=seed, verbose=0, voxel_size=voxel_size)


def _mtpcr(voxel_size: float | None, seed: int, weights: str | None = None):
    return _load_mtpcr(voxel_size, seed, weights)


def _mtpcr_and_icp(voxel_size: float | None, seed: int, weights: str | None):
    """MT-PCR and a point-to-plane ICP, both at ``voxel_size``."""
    from .registration import ICPRegistrator

    reg = _load_mtpcr(voxel_size, seed, weights)
    return reg, ICPRegistrator(voxel_size=voxel_size)


def _mtpcr_icp(voxel_size: float | None, seed: int, weights: str | None = None):
    from .registration import RegistrationPipeline

    reg, icp = _mtpcr_and_icp(voxel_size, seed, weights)
    return RegistrationPipeline([("mtpcr", reg), ("icp", icp)])


def _mtpcr_vote(voxel_size: float | None, seed: int, weights: str | None = None):
    from .registration import VotingRegistrator

    return VotingRegistrator(*_mtpcr_and_icp(voxel_size, seed, weights))


WEIGHTS_HELP = ("for the mtpcr methods: shipped weights by name, a folder written by pcreg train or a weights.pt "
                "file (default: the recommended shipped weights, pcreg.registration.learned.RECOMMENDED)")


class Method(NamedTuple):
    """One registration method of the command line (an entry of :data:`METHODS`)."""

    factory: Callable[[float | None, int, str | None], object]
    """``factory(voxel_size, seed, weights)`` -> a Registrator; ``voxel_size``: a number or ``"auto"``."""
    description: str
    learned: bool
    """Whether ``--weights`` applies (the MT-PCR methods)."""


METHODS: dict[str, Method] = {
    "fpfh-ransac": Method(_fpfh_ransac, "global: FPFH features, pcreg's RANSAC, point-to-plane ICP refinement",
                          False),
    "fpfh-filter-ransac": Method(_fpfh_filter_ransac, "the same, RANSAC on the FPFH matches the shipped learned "
                                 "filter keeps (match_filter='fpfh-filter')", False),
    "fpfh-ransac-open3d": Method(_fpfh_ransac_open3d, "the same pipeline with Open3D's RANSAC and ICP", False),
    "icp": Method(_icp, "local: point-to-plane ICP from --init (identity by default)", False),
    "mtpcr": Method(_mtpcr, "learned: MT-PCR with the recommended shipped weights, or --weights NAME|FOLDER", True),
    "mtpcr-icp": Method(_mtpcr_icp, "MT-PCR followed by point-to-plane ICP (a RegistrationPipeline)", True),
    "mtpcr-vote": Method(_mtpcr_vote, "MT-PCR + ICP from 8 turned starts, the pose most agree on "
                                      "(VotingRegistrator)", True),
}
"""Registration methods of ``pcreg register`` and ``pcreg evaluate`` (``--method``): name -> :class:`Method`.

Every method defaults to ``voxel_size="auto"`` (:data:`AUTO`).
"""


def build_registrator(method: str, voxel_size: float | str = AUTO, seed: int = 0, weights: str | None = None):
    """The Registrator of the command line's ``--method`` (with ``--voxel-size``, ``--seed``, ``--weights``);
    ``voxel_size`` a number or ``"auto"`` (None: ``"auto"``)."""
    if method not in METHODS:
        raise _Failure(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    entry = METHODS[method]
    if weights is not None and not entry.learned:
        learned = ", ".join(k for k, m in METHODS.items() if m.learned)
        raise _Failure(f"--weights is for the learned methods ({learned}), not {method!r}")
    return entry.factory(AUTO if voxel_size is None else voxel_size, seed, weights)


def _methods_epilog() -> str:
    return "methods:\n" + "\n".join(f"  {k:20s} {m.description}" for k, m in METHODS.items())


class _Failure(Exception):
    """A user-facing error: printed as one line, exit code 2."""


def _format_matrix(T: np.ndarray) -> str:
    return "\n".join(" ".join(f"{v: .9f}" for v in row) for row in T)


TRANSFORM_COLUMNS = ("name", "source", "target", *(f"t{i}{j}" for i in range(4) for j in range(4)), "fitness",
                     "inlier_rmse", "converged", "seconds", "voxel_size", "error")
"""Columns of the CSV that ``pcreg register --pairs`` writes: one row per pair, ``t00..t33`` the estimated
``T_target_source`` row by row (empty, with ``error`` set, for a pair that could not be registered)."""


def _register_pairs(args: argparse.Namespace) -> int:
    """``pcreg register --pairs MANIFEST -o transforms.csv``: every pair in turn; a failed pair is a row with
    its error and the run goes on; the CSV is written at the end, atomically."""
    import csv
    import io as _io

    from .data import PairFiles
    from .io import _atomic_write

    for flag, value in (("SOURCE/TARGET", args.source or args.target), ("--init", args.init), ("--png", args.png)):
        if value:
            raise _Failure(f"{flag} cannot be combined with --pairs (each row of the manifest names its clouds)")
    if not args.output:
        raise _Failure("--pairs needs -o/--output: the CSV of the estimated transforms, one row per pair")
    try:
        pairs = PairFiles(args.pairs, require_pose=False)
    except (FileNotFoundError, ValueError) as exc:
        raise _Failure(f"--pairs {args.pairs}: {error_message(exc)}") from None
    from .registration._parallel import check_n_jobs, extras_voxel, register_each

    registrator = build_registrator(args.method, args.voxel_size, args.seed, args.weights)
    rows, failed = [], 0
    from tqdm.auto import tqdm

    try:
        jobs = check_n_jobs(args.jobs)
    except ValueError:
        raise _Failure(f"--jobs must be -1 (every core) or >= 1, got {args.jobs}") from None
    outcomes = register_each(registrator, pairs, n_jobs=jobs, voxel=extras_voxel)
    for i, outcome in tqdm(outcomes, total=len(pairs), desc=f"register --method {args.method}", unit="pair",
                           disable=args.quiet):
        source_path, target_path, _ = pairs.files[i]
        row: dict[str, Any] = {"name": pairs.names[i], "source": str(source_path), "target": str(target_path),
                               "voxel_size": outcome.voxel_size if outcome.voxel_size is not None else
                               "" if args.voxel_size == AUTO else args.voxel_size,
                               "seconds": f"{outcome.seconds:.3f}"}
        if outcome.error is None:
            T = outcome.transformation
            row.update({f"t{a}{b}": repr(float(T[a, b])) for a in range(4) for b in range(4)})
            row.update(fitness=outcome.fitness, inlier_rmse=outcome.inlier_rmse, converged=outcome.converged,
                       error="")
        else:  # this pair only: record it and go on
            failed += 1
            row.update(error=describe_error(outcome.error), converged=False)
        rows.append(row)
    text = _io.StringIO()
    writer = csv.DictWriter(text, fieldnames=TRANSFORM_COLUMNS, restval="", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    _atomic_write(args.output, lambda fh: fh.write(text.getvalue().encode()), name="--output")
    print(f"registered {len(rows) - failed} of {len(rows)} pairs ({failed} failed); wrote {args.output}")
    return 0 if failed == 0 else 1


def _register(args: argparse.Namespace) -> int:
    from .io import read_points, read_transform, write_transform

    if args.pairs:
        return _register_pairs(args)
    if args.jobs != 1:
        raise _Failure("--jobs is for --pairs (one pair runs in one process)")
    if not (args.source and args.target):
        raise _Failure("give SOURCE and TARGET clouds, or --pairs MANIFEST.csv")
    registrator = build_registrator(args.method, args.voxel_size, args.seed, args.weights)
    source = read_points(args.source)
    target = read_points(args.target)
    init = None
    if args.init:
        try:
            init = read_transform(args.init)
        except ValueError as exc:
            raise _Failure(f"--init {args.init}: {exc}") from None
    result = registrator.register(source, target, init=init)
    print(_format_matrix(result.transformation))
    print(f"fitness {result.fitness:.4f}  inlier_rmse {result.inlier_rmse:.4g}  converged {result.converged}")
    timings = ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in result.info.get("timings", {}).items())
    print(f"timings: {timings}")
    if args.output:
        write_transform(args.output, result.transformation)
        print(f"wrote {args.output}")
    if args.png:
        from .viz import render_registration

        render_registration(source, target, result.transformation, args.png, T_init=init,
                            title=f"pcreg register --method {args.method}")
        print(f"wrote {args.png}")
    return 0 if result.converged else 1


def _demo(args: argparse.Namespace) -> int:
    from .demo import main as demo_main

    return demo_main(["--png", args.png] if args.png else [])


def _benchmarks_dir() -> Path:
    here = Path(__file__).resolve().parent.parent / "benchmarks"
    if not here.is_dir():
        raise _Failure("the benchmark scripts live in pcreg's source checkout (benchmarks/); "
                       "clone the repository to run them")
    return here


def _bench(args: argparse.Namespace) -> int:
    folder = _benchmarks_dir()
    available = sorted(p.stem[len("bench_"):] for p in folder.glob("bench_*.py"))
    if args.name is None:
        print("benchmarks: " + ", ".join(available))
        return 0
    if args.name not in available:
        raise _Failure(f"unknown benchmark {args.name!r}; available: {', '.join(available)}")
    cmd = [sys.executable, str(folder / f"bench_{args.name}.py"), *args.extra]
    return subprocess.call(cmd, cwd=folder.parent)


# ---------------------------------------------------------------------------------------------------------
# data specs
# ---------------------------------------------------------------------------------------------------------

DATA_SPECS: dict[str, str] = {
    "lidar": "the bundled real LiDAR pair (1 pair)",
    "synthetic:N[:seed]": "N SyntheticScenes pairs (indoor-like, metres; seed default --seed)",
    "scans:N:path1,path2,...": "N ScanPairs views cut from point cloud files",
    "3dmatch:ROOT[:benchmark]": "ThreeDMatchPairs (benchmark 3DMatch or 3DLoMatch, default 3DMatch)",
    "kitti:ROOT[:split]": "KITTIPairs (split train, val or test; default test for evaluate, train for train)",
    "eth:ROOT": "ETHPairs (the four ETH test scenes)",
    "pairs:DIR|MANIFEST.csv": "your pairs (PairFiles): a folder of .npz files (source, target, T_target_source"
                              "[, voxel_size]) or a CSV of source,target,T_target_source[,voxel_size] paths",
}
"""The ``--data`` specs of ``pcreg evaluate`` and ``pcreg train``: spec -> description."""


class _ConcatPairs:
    """Several pair datasets as one sequence (lazy; passes ``set_epoch`` on)."""

    def __init__(self, parts: list) -> None:
        self.parts = parts
        self._offsets = np.cumsum([0] + [len(p) for p in parts])

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def __getitem__(self, i: int):
        if not 0 <= i < len(self):
            raise IndexError(f"pair index {i} out of range for {len(self)} pairs")
        k = int(np.searchsorted(self._offsets, i, side="right") - 1)
        return self.parts[k][i - int(self._offsets[k])]

    def set_epoch(self, epoch: int) -> None:
        for p in self.parts:
            if hasattr(p, "set_epoch"):
                p.set_epoch(epoch)


def _spec_int(text: str, spec: str, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise _Failure(f"--data {spec}: {what} must be an integer, got {text!r}") from None
    if value < (1 if what == "N" else 0):
        raise _Failure(f"--data {spec}: {what} must be >= {1 if what == 'N' else 0}, got {value}")
    return value


def _one_spec(spec: str, *, seed: int, voxel_size: float | None, kitti_split: str):
    kind, _, rest = spec.partition(":")
    kind = kind.lower()
    known = ", ".join(DATA_SPECS)
    if kind == "lidar":
        from .data import load_lidar_pair

        if rest:
            raise _Failure(f"--data {spec}: 'lidar' takes no arguments")
        return [load_lidar_pair()]
    if kind == "synthetic":
        from .data import SyntheticScenes

        n, _, s = rest.partition(":")
        if not n:
            raise _Failure(f"--data {spec}: expected synthetic:N[:seed], e.g. synthetic:8")
        return SyntheticScenes(_spec_int(n, spec, "N"), random_state=_spec_int(s, spec, "seed") if s else seed)
    if kind == "scans":
        from .data import ScanPairs
        from .io import read_points

        n, _, paths = rest.partition(":")
        if not n or not paths:
            raise _Failure(f"--data {spec}: expected scans:N:path1,path2,..., e.g. scans:16:room.ply")
        files = [Path(p) for p in paths.split(",") if p]
        for f in files:
            if not f.is_file():
                raise _Failure(f"--data {spec}: file {str(f)!r} does not exist")
        clouds = [read_points(f) for f in files]
        return ScanPairs(clouds, num_pairs=_spec_int(n, spec, "N"), voxel_size=voxel_size, random_state=seed,
                         names=[f.stem for f in files])
    if kind == "pairs":
        from .data import PairFiles

        if not rest:
            raise _Failure(f"--data {spec}: expected pairs:DIR (a folder of .npz pairs) or pairs:MANIFEST.csv")
        try:
            return PairFiles(rest)
        except (FileNotFoundError, ValueError) as exc:
            raise _Failure(f"--data {spec}: {error_message(exc)}") from None
    if kind in ("3dmatch", "kitti", "eth"):
        if not rest:
            raise _Failure(f"--data {spec}: expected {kind}:ROOT (the dataset folder)")
        if kind == "eth":
            from .data import ETHPairs

            return ETHPairs(rest)
        root, _, option = rest.partition(":")
        if not Path(root).is_dir():
            raise _Failure(f"--data {spec}: folder {root!r} does not exist")
        if kind == "3dmatch":
            from .data import ThreeDMatchPairs

            return ThreeDMatchPairs(root, option or "3DMatch")
        from .data import KITTIPairs

        return KITTIPairs(root, option or kitti_split)
    raise _Failure(f"unknown --data spec {spec!r}; use one of: {known}")


def load_data(specs: Sequence[str], *, seed: int = 0, voxel_size: float | None = None,
              kitti_split: str = "test") -> Sequence:
    """The pairs that ``--data`` specs name (see :data:`DATA_SPECS`), concatenated lazily.

    Args:
        specs: the specs, e.g. ``["lidar", "synthetic:8:1"]``.
        seed: random_state of generated data (``synthetic`` without a seed, ``scans``).
        voxel_size: voxel size of ``scans`` pairs (None: ScanPairs' default).
        kitti_split: split of a ``kitti:ROOT`` spec without one.

    Returns:
        One dataset, or a lazy concatenation of several (``len`` and indexing).

    Raises:
        ValueError: an unknown or malformed spec, or a missing file or folder (one line, naming ``--data``).

    Examples:
        >>> len(load_data(["lidar", "synthetic:2"]))
        3
    """
    parts = []
    for spec in specs:
        try:
            parts.append(_one_spec(spec, seed=seed, voxel_size=voxel_size, kitti_split=kitti_split))
        except _Failure as exc:
            raise ValueError(str(exc)) from None
        except (ValueError, TypeError, OSError) as exc:
            raise ValueError(f"--data {spec}: {error_message(exc)}") from None
    return parts[0] if len(parts) == 1 else _ConcatPairs(parts)


# ---------------------------------------------------------------------------------------------------------
# evaluate and train
# ---------------------------------------------------------------------------------------------------------


def _evaluate(args: argparse.Namespace) -> int:
    from .registration.evaluation import EVALUATION_CONVENTIONS, evaluate

    convention = None
    if args.convention is not None:
        if args.convention not in EVALUATION_CONVENTIONS:
            raise _Failure(f"unknown --convention {args.convention!r}; choose one of "
                           f"{', '.join(EVALUATION_CONVENTIONS)}")
        convention = EVALUATION_CONVENTIONS[args.convention]
    registrator = build_registrator(args.method, args.voxel_size, args.seed, args.weights)
    pairs = load_data(args.data, seed=args.seed, voxel_size=None if args.voxel_size == AUTO else args.voxel_size)
    if convention is not None and isinstance(pairs, _ConcatPairs):  # each 3dmatch spec gets the pair list
        pairs = _ConcatPairs([convention.select(part) for part in pairs.parts])
    report = evaluate(registrator, pairs, protocol=args.protocol, rre_threshold=args.rre_threshold,
                      rte_threshold=args.rte_threshold, inlier_threshold=args.inlier_threshold,
                      fmr_threshold=args.fmr_threshold, convention=convention,
                      method=args.method, verbose=0 if args.quiet else 1)
    print(report.to_markdown())
    if args.json:
        report.to_json(args.json)
        print(f"wrote {args.json}")
    return 0


def _format_history(history: Sequence[dict]) -> str:
    if not history:
        return "(no finished epoch)"
    keys: list[str] = []
    for record in history:
        keys += [k for k in record if k not in keys]
    cells = [[_cell(r.get(k)) for k in keys] for r in history]
    widths = [max(len(k), *(len(c[j]) for c in cells)) for j, k in enumerate(keys)]
    lines = ["  ".join(k.rjust(w) for k, w in zip(keys, widths))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(row, widths)) for row in cells]
    return "\n".join(lines)


def _cell(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return f"{float(value):.4g}"
    return str(value)


def _json_or_name(value: str, flag: str, names: Any, what: str) -> str | dict:
    """A preset name, or the JSON object in the file ``value`` (ending in .json)."""
    import json

    if value.endswith(".json"):
        path = Path(value)
        if not path.is_file():
            raise _Failure(f"{flag} {value}: file does not exist")
        try:
            loaded = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise _Failure(f"{flag} {value}: not valid JSON ({exc})") from None
        if not isinstance(loaded, dict):
            raise _Failure(f"{flag} {value}: expected a JSON object of {what}")
        return loaded
    if value not in names:
        raise _Failure(f"unknown {flag} {value!r}; choose a preset ({', '.join(sorted(names))}) or a .json file of "
                       f"{what}")
    return value


def _train_config(args: argparse.Namespace) -> tuple[Any, Any]:
    """The configuration tree and the training recipe the ``train`` arguments ask for."""
    from .models import PRESETS, MTPCRConfig
    from .training import RECIPES, TrainingRecipe, as_recipe

    raw = _json_or_name(args.config, "--config", PRESETS, "MTPCRConfig sections")
    try:
        config = MTPCRConfig.preset(raw) if isinstance(raw, str) else MTPCRConfig.from_dict(raw)
        if args.max_points is not None:
            config = config.replace(backbone__max_points=args.max_points)
    except (TypeError, ValueError) as exc:
        raise _Failure(f"--config {args.config}: {exc}") from None
    name = args.recipe or (args.config if args.config in RECIPES else None)
    raw_recipe = None if name is None else _json_or_name(name, "--recipe", RECIPES, "TrainingRecipe fields")
    try:
        recipe = TrainingRecipe() if raw_recipe is None else as_recipe(raw_recipe)
        changes = {k: v for k, v in (("epochs", args.epochs), ("lr", args.lr),
                                     ("max_steps_per_epoch", args.max_steps_per_epoch)) if v is not None}
        if args.augmentation is not None:
            changes["augmentation"] = None if args.augmentation == "none" else args.augmentation
        recipe = recipe.replace(**changes)
    except (TypeError, ValueError) as exc:
        raise _Failure(f"--recipe: {exc}") from None
    return config, recipe


def _train(args: argparse.Namespace) -> int:
    if args.resume and not args.checkpoint_dir:
        raise _Failure("--resume needs --checkpoint-dir (the folder of the interrupted run's checkpoint)")
    from .registration.learned import PRETRAINED

    if args.weights is not None and args.weights not in PRETRAINED and not Path(args.weights).exists():
        raise _Failure(f"--weights {args.weights}: does not exist")
    config, recipe = _train_config(args)
    data_voxel = None if args.voxel_size == AUTO else args.voxel_size  # of the scans: pairs; "auto": ScanPairs'
    pairs = load_data(args.data, seed=args.seed, voxel_size=data_voxel, kitti_split="train")
    validation = None if not args.validation else load_data(args.validation, seed=args.seed + 1,
                                                             voxel_size=data_voxel, kitti_split="val")
    from .registration.learned import MTPCRRegistrator
    from .training import init_distributed

    rank, world = init_distributed()
    reg = MTPCRRegistrator(
        config=config, recipe=recipe, weights=args.weights, voxel_size=args.voxel_size,
        checkpoint_dir=args.checkpoint_dir, max_time=args.max_time, device=args.device, random_state=args.seed,
        verbose=0 if (args.quiet or rank != 0) else 1,
    )
    reg.fit(pairs, validation=validation, resume=args.resume)
    if rank == 0:
        reg.save(args.out)
        print(_format_history(reg.history_))
        stopped = " (stopped early: --max-time; continue with --resume)" if getattr(reg, "stopped_early_", False) else ""
        print(f"wrote {args.out}{stopped}")
    if world > 1:
        import torch.distributed as dist

        dist.barrier()  # the other ranks wait until rank 0 has saved
        dist.destroy_process_group()
    return 0


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _positive_int(text: str) -> int:
    value = _non_negative_int(text)
    if value == 0:
        raise argparse.ArgumentTypeError("must be > 0, got 0")
    return value


def _voxel_size(text: str) -> float | str:
    return AUTO if text == AUTO else _positive_float(text)


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not np.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``pcreg`` command."""
    parser = argparse.ArgumentParser(prog="pcreg", description="Rigid point cloud registration.")
    parser.add_argument("--version", action="version", version=f"pcreg {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    reg = sub.add_parser("register", help="register SOURCE onto TARGET and print T_target_source",
                         description="Estimate T_target_source (target ≈ R source + t) for two point cloud files, "
                                     "or for every pair of a manifest (--pairs).",
                         formatter_class=argparse.RawDescriptionHelpFormatter,
                         epilog=_methods_epilog())
    reg.add_argument("source", nargs="?", help="source cloud (.ply, .pcd, .xyz, .npy, .npz, .bin, .las/.laz)")
    reg.add_argument("target", nargs="?", help="target cloud")
    reg.add_argument("--pairs", metavar="MANIFEST.csv",
                     help="register many pairs: a CSV with the columns source,target[,voxel_size] (or a folder of "
                          ".npz pairs); needs -o, which gets one row per pair (a failed pair: its error)")
    reg.add_argument("--quiet", action="store_true", help="no progress bar (with --pairs)")
    reg.add_argument("--jobs", type=int, default=1, metavar="N",
                     help="with --pairs: register in N worker processes of one thread each (-1: every core); the "
                          "rows are those of N=1, in manifest order (default 1)")
    reg.add_argument("--method", choices=list(METHODS), default="fpfh-ransac", help="default: fpfh-ransac")
    reg.add_argument("--weights", metavar="NAME|PATH", help=WEIGHTS_HELP)
    reg.add_argument("--voxel-size", type=_voxel_size, default=AUTO,
                     help="voxel size in the clouds' units, every radius derives from it; 'auto' (default): "
                          "estimated for each pair from its points (pcreg.ops.estimate_voxel_size); a manifest's "
                          "voxel_size column wins")
    reg.add_argument("--init", metavar="T.txt", help="initial 4x4 T_target_source (for icp)")
    reg.add_argument("-o", "--output", metavar="T.txt",
                     help="write the estimated 4x4 matrix here (with --pairs: the CSV of every pair's transform)")
    reg.add_argument("--png", metavar="PATH", help="write a before/after picture")
    reg.add_argument("--seed", type=int, default=0, help="random_state of randomized methods (default 0)")
    reg.set_defaults(func=_register)

    data_help = "data spec (repeatable): " + "; ".join(DATA_SPECS)
    spec_epilog = "data specs:\n" + "\n".join(f"  {k:26s} {d}" for k, d in DATA_SPECS.items())
    ev = sub.add_parser("evaluate", help="benchmark a method on pairs with ground truth (RR, RRE, RTE, IR, FMR, ...)",
                        description="Register every pair of the --data specs and print the papers' metrics.",
                        formatter_class=argparse.RawDescriptionHelpFormatter,
                        epilog=_methods_epilog() + "\n" + spec_epilog)
    ev.add_argument("--method", choices=list(METHODS), required=True, help="registration method")
    ev.add_argument("--weights", metavar="NAME|PATH", help=WEIGHTS_HELP)
    ev.add_argument("--data", action="append", required=True, metavar="SPEC", help=data_help)
    ev.add_argument("--voxel-size", type=_voxel_size, default=AUTO,
                    help="voxel size of the data; 'auto' (default): estimated for each pair; a pair's own "
                         "voxel_size (ScanPairs, SyntheticScenes, pairs: files) wins, as in training")
    ev.add_argument("--protocol", help="recall protocol: 3dmatch, 3dlomatch, kitti, eth, eth-0.3m-2deg, ... "
                                       "(default RRE < 15 deg and RTE < 0.3)")
    ev.add_argument("--rre-threshold", type=_positive_float, help="degrees; replaces the protocol's")
    ev.add_argument("--rte-threshold", type=_positive_float, help="data units; replaces the protocol's")
    ev.add_argument("--inlier-threshold", type=_positive_float,
                    help="correspondence inlier distance of IR/FMR, data units (default 0.1)")
    ev.add_argument("--fmr-threshold", type=_positive_float,
                    help="FMR counts a pair when its inlier ratio exceeds this (default 0.05, or the convention's)")
    ev.add_argument("--convention", metavar="NAME",
                    help="a paper's 3DMatch evaluation: cast (FMR 0.05, CAST's 1279 pairs) or mtpcr (FMR 0.1, "
                         "MT-PCR's 7-scene list of 830 pairs); sets the protocol, pair list and thresholds "
                         "not given (see pcreg.registration.evaluation.EVALUATION_CONVENTIONS)")
    ev.add_argument("--json", metavar="OUT.json", help="also write the full report (per-pair records) here")
    ev.add_argument("--seed", type=int, default=0, help="random_state of methods and generated data (default 0)")
    ev.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    ev.set_defaults(func=_evaluate)

    tr = sub.add_parser("train", help="train MT-PCR on pairs and save the fitted Registrator folder",
                        description="Train an MTPCRRegistrator (works under torchrun --nproc_per_node=K -m pcreg "
                                    "train ...; rank 0 saves) and print the per-epoch history.",
                        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=spec_epilog)
    tr.add_argument("--config", default="cpu-small",
                    help="MT-PCR preset (cpu-small, 3dmatch, kitti, cast-3dmatch, ...; see pcreg.models.PRESETS) or "
                         "a .json of MTPCRConfig sections (MTPCRConfig.to_dict())")
    tr.add_argument("--recipe", default=None,
                    help="training recipe (a name of pcreg.training.RECIPES or a .json of TrainingRecipe fields; "
                         "default: the one named like --config)")
    tr.add_argument("--data", action="append", required=True, metavar="SPEC", help=data_help)
    tr.add_argument("--out", required=True, metavar="FOLDER", help="where to save the fitted Registrator")
    tr.add_argument("--epochs", type=_non_negative_int, default=None, help="training epochs (default: the recipe's)")
    tr.add_argument("--lr", type=_positive_float, default=None, help="AdamW learning rate (default: the recipe's)")
    tr.add_argument("--voxel-size", type=_voxel_size, default=None,
                    help="voxel size of the data, or 'auto' (estimated per pair); default: each pair's own, else "
                         "the model's")
    tr.add_argument("--max-points", type=_positive_int, default=None,
                    help="override the config's backbone.max_points per cloud (small values train fast)")
    tr.add_argument("--max-steps-per-epoch", type=_positive_int, default=None, help="cap on pairs per epoch")
    tr.add_argument("--augmentation", choices=["none", "3dmatch", "kitti", "geotransformer_3dmatch"], default=None,
                    help="joint augmentation of the training pairs (default: the recipe's)")
    tr.add_argument("--checkpoint-dir", metavar="DIR", help="folder of the training checkpoint (for --resume)")
    tr.add_argument("--resume", action="store_true", help="continue the run in --checkpoint-dir")
    tr.add_argument("--max-time", type=_positive_float, default=None, metavar="SECONDS",
                    help="stop after this many seconds (with a checkpoint)")
    tr.add_argument("--weights", metavar="PATH", help="start from these weights (file, folder or pretrained name)")
    tr.add_argument("--validation", action="append", metavar="SPEC", help="validation data spec (repeatable)")
    tr.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:<i> (default auto)")
    tr.add_argument("--seed", type=int, default=0, help="random_state of training and generated data (default 0)")
    tr.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    tr.set_defaults(func=_train)

    demo = sub.add_parser("demo", help="register the bundled real LiDAR pair and draw it",
                          description="Register the bundled LiDAR pair, print the errors against its ground "
                                      "truth and write a before/after PNG.")
    demo.add_argument("--png", metavar="PATH", help="where to write the picture (default pcreg-demo.png)")
    demo.set_defaults(func=_demo)

    bench = sub.add_parser("bench", help="run a benchmark script from benchmarks/",
                           description="Run benchmarks/bench_NAME.py (from a source checkout); "
                                       "without NAME, list them.")
    bench.add_argument("name", nargs="?", help="benchmark name, e.g. serialization, ops, classical")
    bench.add_argument("extra", nargs=argparse.REMAINDER, help="arguments passed to the script")
    bench.set_defaults(func=_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``pcreg`` console script; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (_Failure, ValueError, TypeError, OSError, ImportError) as exc:
        print(f"pcreg {args.command}: error: {error_message(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # pragma: no cover
        return 130


if __name__ == "__main__":  # pragma: no cover
    os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")
    sys.exit(main())
