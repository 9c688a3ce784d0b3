"""Chaining Registrators: each step starts from the previous step's estimate."""

from __future__ import annotations

import time
from typing import Any, Sequence

import numpy as np

from .base import BaseRegistrator, RegistrationResult

__all__ = ["RegistrationPipeline"]


class RegistrationPipeline(BaseRegistrator):
    """Run Registrators in sequence, passing each result on as the next ``init``.

    Args:
        steps: list of ``(name, registrator)``; names are unique, without ``"__"``. Nested parameters
            are addressed as ``name__param`` in ``get_params`` / ``set_params``.
        verbose: progress bar in ``predict_many`` when > 0.

    The result is the last step's, with ``info["steps"]`` holding every step's result and
    ``info["timings"]`` each step's total time under its name.

    Examples:
        >>> from pcreg.registration import ICPRegistrator, RegistrationPipeline
        >>> pipe = RegistrationPipeline([("coarse", ICPRegistrator(voxel_size=0.5)),
        ...                              ("fine", ICPRegistrator(voxel_size=0.1))])
        >>> pipe.set_params(fine__max_iterations=30).get_params()["fine__max_iterations"]
        30
    """

    def __init__(self, steps: Sequence[tuple[str, BaseRegistrator]], *, verbose: int = 0):
        self.steps = steps
        self.verbose = verbose

    def _validate_params(self) -> None:
        if not isinstance(self.steps, (list, tuple)) or not self.steps:
            raise ValueError("steps must be a non-empty list of (name, registrator) tuples")
        names = []
        for i, step in enumerate(self.steps):
            if not (isinstance(step, tuple) and len(step) == 2 and isinstance(step[0], str)):
                raise TypeError(f"steps[{i}] must be a (name, registrator) tuple, got {step!r}")
            name, reg = step
            if not isinstance(reg, BaseRegistrator):
                raise TypeError(f"steps[{i}] ({name!r}) must hold a pcreg Registrator, got {type(reg).__name__}")
            if "__" in name or not name:
                raise ValueError(f"step name {name!r} must be non-empty and must not contain '__'")
            names.append(name)
        if len(set(names)) != len(names):
            raise ValueError(f"step names must be unique, got {names}")

    @property
    def named_steps(self) -> dict[str, BaseRegistrator]:
        """The steps by name."""
        return dict(self.steps)

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        out = {"steps": self.steps, "verbose": self.verbose}
        if deep and isinstance(self.steps, (list, tuple)):
            for name, reg in self.steps:
                out[name] = reg
                out.update((f"{name}__{k}", v) for k, v in reg.get_params(deep=True).items())
        return out

    def set_params(self, **params: Any) -> "RegistrationPipeline":
        step_names = {name for name, _ in self.steps} if isinstance(self.steps, (list, tuple)) else set()
        own = {k: params.pop(k) for k in list(params) if k in ("steps", "verbose")}
        for key, value in own.items():
            setattr(self, key, value)
        replaced = {k: params.pop(k) for k in list(params) if k in step_names}
        if replaced:
            self.steps = [(n, replaced.get(n, r)) for n, r in self.steps]
        return super().set_params(**params) if params else self

    def _sub_registrators(self) -> dict[str, BaseRegistrator]:
        self._validate_params()  # the steps' types first: a bad step gets its message, not an AttributeError
        return {f"step-{i}": reg for i, (_, reg) in enumerate(self.steps)}

    def _register(self, source: np.ndarray, target: np.ndarray, init: np.ndarray | None) -> RegistrationResult:
        results, timings = [], {}
        current = init
        for name, reg in self.steps:
            t0 = time.perf_counter()
            result = reg.register(source, target, init=current)
            timings[name] = time.perf_counter() - t0
            results.append(result)
            current = result.transformation
        last = results[-1]
        info = {**last.info, "steps": dict(zip((n for n, _ in self.steps), results)), "timings": timings}
        return RegistrationResult(last.transformation, last.fitness, last.inlier_rmse, last.correspondences,
                                  last.converged, info)
