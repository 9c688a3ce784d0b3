"""Registering many pairs on several processes: ``predict_many(n_jobs=...)`` and ``pcreg register --jobs``.

Each worker process receives the Registrator once, runs torch and numba on one thread, and registers the
pairs it is sent; results come back in input order. Workers come from a ``forkserver`` (``spawn`` where
there is none): never a fork of the caller, whose numba or OpenMP threads may hold locks; the server imports
pcreg's registration layer (and torch, when the caller runs it) and sets numba's CPU target up, once per
process (:mod:`._forkserver`), so workers start without doing either. A pair's result depends only on
the Registrator and the pair (an int ``random_state`` is reseeded on every ``register`` call), so it is
the same as in a one-at-a-time loop on one thread.
"""

from __future__ import annotations

import os
import pickle
from typing import Any, Callable, Iterable, Iterator, NamedTuple, Sequence

import numpy as np

from .base import BaseRegistrator, using_voxel_size

__all__ = ["Outcome", "check_n_jobs", "extras_voxel", "no_voxel", "register_each", "registered"]

_WORKER: dict[str, Any] = {}


class Outcome(NamedTuple):
    """One pair's result, as the workers send it back (picklable; the full ``info`` stays behind)."""

    transformation: np.ndarray | None
    fitness: float
    inlier_rmse: float
    converged: bool
    voxel_size: float | None
    seconds: float
    error: BaseException | None


def check_n_jobs(n_jobs: Any) -> int:
    """The number of processes of ``n_jobs``: None or 1 -> 1, -1 -> every core, k >= 1 -> k."""
    if n_jobs is None:
        return 1
    if isinstance(n_jobs, bool) or not isinstance(n_jobs, (int, np.integer)) or (n_jobs < 1 and n_jobs != -1):
        raise ValueError(f"n_jobs must be None, -1 (every core) or an integer >= 1, got {n_jobs!r}")
    return (os.cpu_count() or 1) if n_jobs == -1 else int(n_jobs)


def _check_seeds(registrator: BaseRegistrator) -> None:
    """A ``numpy.random.Generator`` as ``random_state`` makes each result depend on the calls before it."""
    for key, value in registrator.get_params(deep=True).items():
        if key.split("__")[-1] == "random_state" and isinstance(value, np.random.Generator):
            raise ValueError(f"{key} is a numpy Generator, whose draws depend on the order of the calls: with "
                             "n_jobs > 1 pass an int seed (every pair then gets the same stream)")


def _one(registrator: BaseRegistrator, source: Any, target: Any, voxel: float | None) -> Outcome:
    import time

    t0 = time.perf_counter()
    try:
        if voxel is None:
            result = registrator.register(source, target)
        else:
            with using_voxel_size(registrator, voxel):
                result = registrator.register(source, target)
    except Exception as exc:  # the caller decides: raise (predict_many) or record (register --pairs)
        return Outcome(None, float("nan"), float("nan"), False, voxel, time.perf_counter() - t0, exc)
    used = result.info.get("voxel_size", voxel)
    return Outcome(np.array(result.transformation), result.fitness, result.inlier_rmse, result.converged,
                   None if used is None else float(used), time.perf_counter() - t0, None)


def _init_worker(payload: bytes) -> None:
    import warnings

    import numba

    numba.set_num_threads(1)
    registrator = pickle.loads(payload)
    import sys

    if "torch" in sys.modules:
        import torch

        torch.set_num_threads(1)
    warnings.simplefilter("ignore")  # a worker's warnings would print out of order; results carry `converged`
    _WORKER["registrator"] = registrator


def _run(registrator: BaseRegistrator, task: tuple) -> tuple[int, Outcome]:
    """Register the pair of one task of :func:`_tasks` (or pass on the error that reading it raised)."""
    index, source, target, voxel, error = task
    if error is not None:  # the pair could not be read: its error, in its place
        return index, Outcome(None, float("nan"), float("nan"), False, None, 0.0, error)
    return index, _one(registrator, source, target, voxel)


def _work(task: tuple) -> tuple[int, Outcome]:
    return _run(_WORKER["registrator"], task)


def _tasks(pairs: Sequence[Any], voxel: Callable[[Any, int], float | None]) -> Iterator[tuple]:
    """``(index, source, target, voxel, error)`` for each pair, read here one at a time (a worker gets one
    pair's arrays, never the whole sequence); ``error`` is what reading the pair raised, else None."""
    from .base import _pair_arrays

    for i in range(len(pairs)):
        try:
            pair = pairs[i]
            source, target, _ = _pair_arrays(pair, i)
            v = voxel(pair, i)
        except Exception as exc:
            yield i, None, None, None, exc
        else:
            yield i, source, target, v, None


def no_voxel(pair: Any, index: int) -> None:
    """The pair's voxel for :func:`register_each`: none (the Registrator's own)."""
    return None


def extras_voxel(pair: Any, index: int) -> float | None:
    """The pair's voxel for :func:`register_each`: its ``extras["voxel_size"]``, if any."""
    voxel = (getattr(pair, "extras", None) or {}).get("voxel_size")
    return None if voxel is None else float(voxel)


def register_each(registrator: BaseRegistrator, pairs: Sequence[Any], *, n_jobs: int = 1,
                  voxel: Callable[[Any, int], float | None] = no_voxel) -> Iterator[tuple[int, Outcome]]:
    """Register every pair of ``pairs`` (a sequence, indexed lazily), yielding ``(index, Outcome)`` as each
    finishes (input order with one process). ``voxel(pair, index)`` gives a pair's own voxel size (None: the
    Registrator's), applied with :func:`using_voxel_size`. With ``n_jobs > 1`` the pairs are read here, one
    at a time, and registered in ``n_jobs`` worker processes.

    Raises:
        ValueError: ``n_jobs`` > 1 with a Generator ``random_state`` somewhere in the Registrator.
    """
    jobs = min(n_jobs, len(pairs))
    if jobs <= 1:
        for task in _tasks(pairs, voxel):
            yield _run(registrator, task)
        return
    _check_seeds(registrator)
    from concurrent.futures import ProcessPoolExecutor

    payload = pickle.dumps(registrator)
    with ProcessPoolExecutor(jobs, mp_context=_context(), initializer=_init_worker,
                             initargs=(payload,)) as pool:
        yield from pool.map(_work, _tasks(pairs, voxel), chunksize=1)


def _context():
    """The forkserver context (``spawn`` where there is none); its server imports what workers need, once."""
    import multiprocessing as mp
    import sys

    if "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    preload = ["numba", "pcreg.registration", "pcreg.registration._forkserver", "pcreg.ops", "pcreg.features",
               "pcreg.solvers"]
    if "torch" in sys.modules:  # this process runs torch: so will the workers (learned methods)
        preload += ["torch", "pcreg.nn", "pcreg.models"]
    ctx.set_forkserver_preload(preload)  # takes effect when the server first starts
    return ctx


def registered(outcomes: Iterable[tuple[int, Outcome]]) -> Iterator[tuple[int, Outcome]]:
    """``outcomes`` with the first error raised (as ``predict_many`` wants)."""
    for index, outcome in outcomes:
        if outcome.error is not None:
            raise outcome.error
        yield index, outcome
