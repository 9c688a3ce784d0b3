"""The estimator layer: :class:`BaseRegistrator` (scikit-learn's contract) and :class:`RegistrationResult`.

Every registration method of pcreg, classical or learned, is a Registrator:

- ``__init__`` stores its keyword parameters as given; ``get_params`` / ``set_params`` (nested ``a__b``);
  ``sklearn.base.clone`` works; validation happens in ``fit`` and ``register``.
- ``fit(pairs=None)`` trains learned methods and validates parameters; it returns ``self``.
- ``register(source, target, *, init=None)`` returns a frozen :class:`RegistrationResult`;
  ``predict`` returns just its (4, 4) ``T_target_source``; ``predict_many`` and ``score`` work on pairs.
- ``save(path)`` writes a folder with ``config.json`` (class, parameters, pcreg version) and weights where
  there are any; :func:`load` reads it back without ever unpickling anything.

Inputs may be numpy arrays, torch tensors, ``open3d.geometry.PointCloud`` objects, or paths to point
cloud files (read with :func:`pcreg.io.read_points`).
"""

from __future__ import annotations

import importlib
import inspect
import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, ClassVar, Iterable, Mapping, Sequence

import numpy as np

from .._version import __version__
from ..config import ConfigSection
from ..exceptions import NotFittedError
from ..validation import check_points, check_transform

__all__ = ["AUTO", "BaseRegistrator", "RegistrationResult", "as_points", "check_voxel_size", "load",
           "resolve_voxel_size", "using_voxel_size"]

CONFIG_NAME = "config.json"
DEFAULT_RRE_THRESHOLD = 15.0
"""Degrees: :meth:`BaseRegistrator.score`'s rotation threshold when no protocol or threshold is given."""
DEFAULT_RTE_THRESHOLD = 0.3
"""Input units: :meth:`BaseRegistrator.score`'s translation threshold when no protocol or threshold is given."""


# ---------------------------------------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------------------------------------


def _frozen_array(a: Any, dtype: Any) -> np.ndarray:
    a = np.array(a, dtype=dtype, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class RegistrationResult:
    """What a Registrator returns for one pair.

    Attributes:
        transformation: ``T_target_source``, ``target ≈ source @ R.T + t`` (read-only float64).
        fitness: fraction of source points with a target point within the method's inlier distance.
        inlier_rmse: RMSE of those inlier distances (inf when there are none).
        correspondences: (source index, target index) pairs the estimate rests on (read-only).
        converged: False when the method knows it failed (then a ConvergenceWarning was emitted).
        info: details, read-only; ``info["timings"]`` maps each stage name to seconds (and ``"total"``).

    Shape:
        transformation: (4, 4). correspondences: (K, 2) int64.
    """

    transformation: np.ndarray
    fitness: float = float("nan")
    inlier_rmse: float = float("nan")
    correspondences: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    converged: bool = True
    info: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        T = check_transform(self.transformation, "transformation", atol=1e-4)
        object.__setattr__(self, "transformation", _frozen_array(T, np.float64))
        corr = np.asarray(self.correspondences)
        if corr.size == 0:
            corr = np.zeros((0, 2), dtype=np.int64)
        elif corr.ndim != 2 or corr.shape[1] != 2:
            raise ValueError(f"correspondences must have shape (K, 2), got {corr.shape}")
        object.__setattr__(self, "correspondences", _frozen_array(corr, np.int64))
        object.__setattr__(self, "fitness", float(self.fitness))
        object.__setattr__(self, "inlier_rmse", float(self.inlier_rmse))
        object.__setattr__(self, "converged", bool(self.converged))
        object.__setattr__(self, "info", MappingProxyType(dict(self.info)))


# ---------------------------------------------------------------------------------------------------------
# Inputs
# ---------------------------------------------------------------------------------------------------------


def as_points(cloud: Any, name: str = "source", *, min_points: int = 1) -> np.ndarray:
    """Turn any accepted cloud into a validated (N, 3) float64 numpy array.

    Args:
        cloud: numpy array or array-like (N, 3), torch tensor (any device), ``open3d.geometry.PointCloud``,
            or a path (str / ``os.PathLike``) to a file :func:`pcreg.io.read_points` reads.
        name: argument name used in messages.
        min_points: fewest points accepted.

    Returns:
        (N, 3) float64 contiguous array.

    Raises:
        TypeError: an unsupported object. ValueError: bad shape, too few points, NaN/inf.
        FileNotFoundError: a path that does not exist.

    Examples:
        >>> import numpy as np
        >>> from pcreg.registration import as_points
        >>> as_points(np.zeros((5, 3), dtype=np.float32)).dtype
        dtype('float64')
    """
    if isinstance(cloud, (str, os.PathLike)):
        from ..io import read_points

        if not Path(cloud).is_file():
            raise FileNotFoundError(f"{name} {str(cloud)!r} does not exist or is not a file")
        try:
            cloud = read_points(cloud)
        except ValueError as exc:
            raise ValueError(f"{name}: {exc}") from None
    elif type(cloud).__module__.startswith("open3d") and hasattr(cloud, "points"):
        cloud = np.asarray(cloud.points)
    else:
        from .._array import to_numpy

        cloud, _ = to_numpy(cloud)
    return check_points(cloud, name, min_points=min_points)


def _pair_arrays(pair: Any, index: int) -> tuple[Any, Any, np.ndarray | None]:
    """(source, target, T_target_source or None) from a RegistrationPair-like object or a tuple."""
    if hasattr(pair, "source") and hasattr(pair, "target"):
        return pair.source, pair.target, getattr(pair, "T_target_source", None)
    if isinstance(pair, (tuple, list)) and len(pair) in (2, 3):
        return pair[0], pair[1], (pair[2] if len(pair) == 3 else None)
    raise TypeError(
        f"pairs[{index}] must be a RegistrationPair or a tuple (source, target[, T_target_source]), "
        f"got {type(pair).__name__}"
    )


# ---------------------------------------------------------------------------------------------------------
# The base estimator
# ---------------------------------------------------------------------------------------------------------


class BaseRegistrator:
    """Base class of every Registrator (scikit-learn's estimator contract, without depending on it).

    Subclasses list their parameters as keyword arguments of ``__init__``, store each unchanged under
    its own name, and implement :meth:`_register` (and :meth:`_validate_params`, :meth:`_fit` where
    needed). Learned subclasses set ``_requires_fit = True`` and keep fitted state in attributes
    ending in ``_``.
    """

    _requires_fit: ClassVar[bool] = False
    _registry: ClassVar[dict[str, type]] = {}

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        BaseRegistrator._registry[f"{cls.__module__}.{cls.__qualname__}"] = cls

    # -- parameters --------------------------------------------------------------------------------------

    @classmethod
    def _get_param_names(cls) -> list[str]:
        init = cls.__init__
        if init is object.__init__:
            return []
        params = inspect.signature(init).parameters.values()
        for p in params:
            if p.kind == p.VAR_POSITIONAL:
                raise TypeError(f"{cls.__name__}.__init__ must not take *args (scikit-learn contract)")
        return sorted(p.name for p in params if p.name != "self" and p.kind != p.VAR_KEYWORD)

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """Parameters of this Registrator; with ``deep``, nested ones too as ``name__param``."""
        out: dict[str, Any] = {}
        for key in self._get_param_names():
            value = getattr(self, key)
            if deep and hasattr(value, "get_params") and not isinstance(value, type):
                out.update((f"{key}__{k}", v) for k, v in value.get_params(deep=True).items())
            out[key] = value
        return out

    def set_params(self, **params: Any) -> "BaseRegistrator":
        """Set parameters (nested ones as ``name__param``) and return ``self``.

        Raises:
            ValueError: an unknown parameter name, listing the valid ones.
        """
        if not params:
            return self
        valid = self.get_params(deep=True)
        nested: dict[str, dict[str, Any]] = {}
        for key, value in params.items():
            head, sep, rest = key.partition("__")
            if head not in valid:
                raise ValueError(
                    f"invalid parameter {head!r} for {type(self).__name__}; "
                    f"valid parameters are: {', '.join(self._get_param_names())}"
                )
            if sep:
                nested.setdefault(head, {})[rest] = value
            else:
                setattr(self, head, value)
                valid[head] = value
        targets = {head: self._expand_param(head, valid[head]) for head in nested}  # before any changes
        for head, sub in nested.items():
            target = targets[head]
            if not hasattr(target, "set_params"):
                raise ValueError(f"parameter {head!r} = {target!r} has no nested parameters to set")
            changed = target.set_params(**sub)
            if isinstance(target, ConfigSection):  # immutable: set_params returned the changed copy
                setattr(self, head, changed)
        return self

    def _expand_param(self, name: str, value: Any) -> Any:
        """The object behind parameter ``name`` for nested ``set_params`` (e.g. a preset name -> its tree)."""
        return value

    @classmethod
    def _upgrade_params(cls, params: dict[str, Any]) -> dict[str, Any]:
        """Parameters of a ``config.json`` written by an earlier release, in today's form (default: unchanged)."""
        return params

    def __repr__(self) -> str:
        init = inspect.signature(type(self).__init__).parameters
        shown = []
        for name in self._get_param_names():
            value = getattr(self, name)
            default = init[name].default
            if default is inspect.Parameter.empty or not _same(value, default):
                shown.append(f"{name}={value!r}")
        return f"{type(self).__name__}({', '.join(shown)})"

    # -- hooks for subclasses ----------------------------------------------------------------------------

    def _validate_params(self) -> None:
        """Check parameter values; raise ValueError/TypeError naming the parameter. Called by fit/register."""

    def _fit(self, pairs: Sequence[Any] | None) -> None:
        """Training: here, fitting the Registrators held. Learned subclasses override."""
        for reg in self._sub_registrators().values():
            reg.fit(pairs)

    def _register(self, source: np.ndarray, target: np.ndarray, init: np.ndarray | None) -> RegistrationResult:
        raise NotImplementedError

    def _sub_registrators(self) -> dict[str, BaseRegistrator]:
        """The Registrators this one holds as parameters, by the subfolder their fitted state is saved in."""
        return {name: value for name in self._get_param_names()
                if isinstance(value := getattr(self, name), BaseRegistrator)}

    def _save_state(self, folder: Path) -> None:
        """Write fitted state into ``folder``: here, that of the Registrators held (one subfolder each).

        Learned subclasses override it to write their weights.
        """
        for name, reg in self._sub_registrators().items():
            sub = folder / name
            sub.mkdir()
            reg._save_state(sub)
            if not any(sub.iterdir()):
                sub.rmdir()

    def _load_state(self, folder: Path) -> None:
        """Read fitted state written by :meth:`_save_state`."""
        for name, reg in self._sub_registrators().items():
            if (folder / name).is_dir():
                reg._load_state(folder / name)

    # -- public API --------------------------------------------------------------------------------------

    def _check_is_fitted(self) -> None:
        if self._requires_fit and not any(k.endswith("_") and not k.startswith("_") for k in vars(self)):
            raise NotFittedError(
                f"this {type(self).__name__} is not fitted yet; call fit(...) with training pairs or "
                "weights, or load a saved one with pcreg.registration.load(path)"
            )
        for reg in self._sub_registrators().values():
            reg._check_is_fitted()

    def fit(self, pairs: Sequence[Any] | None = None) -> "BaseRegistrator":
        """Validate the parameters and, for learned methods, train on ``pairs``. Returns ``self``."""
        self._validate_params()
        self._fit(pairs)
        return self

    def register(self, source: Any, target: Any, *, init: Any = None) -> RegistrationResult:
        """Estimate ``T_target_source`` for one pair.

        Args:
            source: the cloud to move (any input :func:`as_points` accepts).
            target: the fixed cloud.
            init: optional (4, 4) rigid initial guess of ``T_target_source``.

        Returns:
            A :class:`RegistrationResult`; ``info["timings"]`` holds per-stage seconds and ``"total"``.

        Raises:
            NotFittedError: a learned method used before ``fit``/``load``.
            ValueError, TypeError: bad inputs or parameters (named in the message).
        """
        self._check_is_fitted()
        self._validate_params()
        t0 = time.perf_counter()
        src = as_points(source, "source")
        tgt = as_points(target, "target")
        T0 = None if init is None else check_transform(init, "init")
        result = self._register(src, tgt, T0)
        timings = dict(result.info.get("timings", {}))
        timings["total"] = time.perf_counter() - t0
        return _with_info(result, timings=timings)

    def predict(self, source: Any, target: Any) -> np.ndarray:
        """``T_target_source`` (4, 4) float64 for one pair; see :meth:`register`."""
        return np.array(self.register(source, target).transformation)

    def predict_many(self, pairs: Iterable[Any], *, n_jobs: int | None = None) -> np.ndarray:
        """Transforms for many pairs (RegistrationPair objects or ``(source, target[, T])`` tuples).

        Shows a tqdm progress bar when the Registrator has ``verbose > 0``. With ``n_jobs`` > 1 (-1: every
        core) the pairs are registered in that many worker processes, each on one torch and numba thread:
        use it when the method itself runs on one thread. The results are those of a one-at-a-time loop on
        one thread, in input order (an int ``random_state`` is reseeded on every call; a numpy Generator is
        refused). The first pair that raises stops the run with its error, as in the loop.

        Returns:
            (P, 4, 4) float64.

        Raises:
            ValueError: bad ``n_jobs``; ``n_jobs`` > 1 with a Generator ``random_state``.
        """
        from ._parallel import check_n_jobs, register_each, registered

        jobs = check_n_jobs(n_jobs)
        pairs = list(pairs)
        self._check_is_fitted()
        self._validate_params()
        iterator: Iterable[Any] = registered(register_each(self, pairs, n_jobs=jobs))
        if getattr(self, "verbose", 0):
            from tqdm.auto import tqdm

            iterator = tqdm(iterator, total=len(pairs), desc=type(self).__name__, unit="pair")
        out = [outcome.transformation for _, outcome in iterator]
        return np.stack(out) if out else np.zeros((0, 4, 4))

    def score(
        self,
        pairs: Iterable[Any],
        *,
        protocol: str | None = None,
        rre_threshold: float | None = None,
        rte_threshold: float | None = None,
    ) -> float:
        """Registration recall on pairs with known ground truth.

        With no protocol and no thresholds a pair succeeds when RRE < 15 degrees and RTE < 0.3 (input
        units). Pass ``protocol="kitti"`` (or another of :data:`pcreg.metrics.PROTOCOLS`) and/or explicit
        thresholds to change it; see :func:`pcreg.metrics.registration_recall`.

        Raises:
            ValueError: a pair without ``T_target_source``.
        """
        from ..metrics import registration_recall

        pairs = list(pairs)
        gts = []
        for i, p in enumerate(pairs):
            T = _pair_arrays(p, i)[2]
            if T is None:
                raise ValueError(f"pairs[{i}] has no ground truth T_target_source; score needs it for every pair")
            gts.append(check_transform(T, f"pairs[{i}].T_target_source"))
        estimates = self.predict_many(pairs)
        if protocol is None and rre_threshold is None and rte_threshold is None:
            rre_threshold, rte_threshold = DEFAULT_RRE_THRESHOLD, DEFAULT_RTE_THRESHOLD
        return float(registration_recall(estimates, np.stack(gts), protocol, rre_threshold=rre_threshold,
                                         rte_threshold=rte_threshold))

    # -- persistence -------------------------------------------------------------------------------------

    def save(self, path: str | os.PathLike) -> Path:
        """Write this Registrator to the folder ``path`` (replaced atomically if it exists).

        The folder holds ``config.json`` (class, parameters, pcreg version) and, for learned methods,
        their weights. Returns the folder path.
        """
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
        try:
            config = {"pcreg_version": __version__, **_describe(self)}
            (tmp / CONFIG_NAME).write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
            self._save_state(tmp)
            if target.exists():
                old = target.with_name(f".{target.name}.old-{os.getpid()}")
                os.replace(target, old)
                os.replace(tmp, target)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(tmp, target)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return target

    @classmethod
    def load(cls, path: str | os.PathLike) -> "BaseRegistrator":
        """Read a Registrator written by :meth:`save` (see :func:`load`); checks it is a ``cls``."""
        obj = load(path)
        if not isinstance(obj, cls):
            raise TypeError(f"{str(path)!r} holds a {type(obj).__name__}, not a {cls.__name__}")
        return obj


def _same(a: Any, b: Any) -> bool:
    try:
        return bool(a is b or (type(a) is type(b) and a == b))
    except Exception:
        return False


def _with_info(result: RegistrationResult, **updates: Any) -> RegistrationResult:
    info = dict(result.info)
    info.update(updates)
    return RegistrationResult(result.transformation, result.fitness, result.inlier_rmse,
                              result.correspondences, result.converged, info)


# ---------------------------------------------------------------------------------------------------------
# Voxel sizes: a number, "auto" (estimated from each pair) or None
# ---------------------------------------------------------------------------------------------------------

AUTO = "auto"
"""``voxel_size=AUTO``: each pair's voxel is :func:`pcreg.ops.estimate_voxel_size` of its source and target."""


def check_voxel_size(value: Any, name: str = "voxel_size", *, allow_none: bool = True) -> Any:
    """``value`` if it is a positive number, ``"auto"`` or (with ``allow_none``) None; else a clear error."""
    from ..validation import check_scalar

    if isinstance(value, str):
        if value != AUTO:
            choices = f"a positive number, {AUTO!r} or None" if allow_none else f"a positive number or {AUTO!r}"
            raise ValueError(f"{name} must be {choices}, got {value!r}")
        return value
    if value is None and not allow_none:
        raise ValueError(f"{name} must be a positive number or {AUTO!r}, got None")
    return check_scalar(value, name, min=0.0, include_min=False, allow_none=allow_none)


def resolve_voxel_size(voxel_size: Any, source: Any, target: Any) -> float | None:
    """The voxel of one pair: ``voxel_size`` as a float (None stays None), or, for ``"auto"``, the estimate of
    :func:`pcreg.ops.estimate_voxel_size` on ``source`` and ``target`` ((N, 3) and (M, 3) arrays)."""
    if isinstance(voxel_size, str) and voxel_size == AUTO:
        from ..ops import estimate_voxel_size

        return estimate_voxel_size(source, target)
    return None if voxel_size is None else float(voxel_size)


class using_voxel_size:  # noqa: N801 - a context manager, used like a function
    """``with using_voxel_size(reg, v):`` sets the ``voxel_size`` of ``reg`` and of every Registrator it holds
    (pipeline steps, a voting's registrator and refiner) to ``v``, and restores them on exit: how a pair's own
    ``extras["voxel_size"]`` is applied, as training applies it. The network configuration's voxel of a
    learned model is not a ``voxel_size`` parameter and stays as it is."""

    def __init__(self, registrator: BaseRegistrator, voxel_size: float) -> None:
        self.registrator, self.voxel_size = registrator, check_voxel_size(voxel_size, allow_none=False)
        self._saved: list[tuple[BaseRegistrator, Any]] = []

    def __enter__(self) -> BaseRegistrator:
        def owners(reg: BaseRegistrator) -> list[BaseRegistrator]:
            own = [reg] if "voxel_size" in reg._get_param_names() else []
            return own + [o for sub in reg._sub_registrators().values() for o in owners(sub)]

        self._saved = [(reg, reg.voxel_size) for reg in owners(self.registrator)]
        for reg, _ in self._saved:
            reg.voxel_size = self.voxel_size
        return self.registrator

    def __exit__(self, *exc: Any) -> None:
        for reg, value in self._saved:
            reg.voxel_size = value


# ---------------------------------------------------------------------------------------------------------
# JSON description of parameters (no pickling anywhere)
# ---------------------------------------------------------------------------------------------------------


def _encode_value(value: Any, where: str) -> Any:
    if isinstance(value, BaseRegistrator):
        return {"__registrator__": _describe(value)}
    if isinstance(value, ConfigSection):
        cls = type(value)
        return {"__section__": f"{cls.__module__}.{cls.__qualname__}", "fields": value.to_dict()}
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, (np.integer, np.floating, np.bool_)):
        return value.item()
    if isinstance(value, tuple):
        return {"__tuple__": [_encode_value(v, f"{where}[{i}]") for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [_encode_value(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        return {"__dict__": {k: _encode_value(v, f"{where}[{k!r}]") for k, v in value.items()}}
    if isinstance(value, np.ndarray):
        return {"__array__": value.tolist(), "dtype": str(value.dtype)}
    raise TypeError(
        f"parameter {where} = {value!r} cannot be saved to config.json; use plain numbers, strings, "
        "lists, tuples, dicts or Registrators (a random_state Generator cannot be saved: pass an int)"
    )


def _decode_value(value: Any) -> Any:
    if isinstance(value, list):
        return [_decode_value(v) for v in value]
    if isinstance(value, dict):
        if "__registrator__" in value:
            return _build(value["__registrator__"])
        if "__section__" in value:
            cls = ConfigSection.registered(str(value["__section__"]))
            if cls is None:
                raise ValueError(f"config.json names configuration section {value['__section__']!r}, which is not "
                                 "a pcreg section")
            return cls.from_dict(value.get("fields", {}))
        if "__tuple__" in value:
            return tuple(_decode_value(v) for v in value["__tuple__"])
        if "__dict__" in value:
            return {k: _decode_value(v) for k, v in value["__dict__"].items()}
        if "__array__" in value:
            return np.asarray(value["__array__"], dtype=value["dtype"])
        raise ValueError(f"config.json holds an unknown object {sorted(value)}")
    return value


def _describe(reg: BaseRegistrator) -> dict[str, Any]:
    cls = type(reg)
    params = {k: _encode_value(getattr(reg, k), k) for k in reg._get_param_names()}
    return {"class": f"{cls.__module__}.{cls.__qualname__}", "params": params}


def _build(description: Mapping[str, Any]) -> BaseRegistrator:
    """Instantiate the Registrator a config describes.

    Classes already imported (pcreg's own, or a user's subclass whose module the user imported) are
    found in the registry; only modules of pcreg itself are imported on demand, never a module named by
    the file alone.
    """
    name = description.get("class")
    if not isinstance(name, str):
        raise ValueError(f"config.json must name a Registrator class, got {name!r}")
    if name not in BaseRegistrator._registry:
        if not name.startswith("pcreg."):
            raise ValueError(
                f"config.json names class {name!r}, which is not a registered Registrator; only pcreg "
                "Registrators and subclasses whose module is already imported can be loaded (import it first)"
            )
        try:
            importlib.import_module(name.rsplit(".", 1)[0])  # a pcreg module: registers its classes
        except ImportError:
            pass
    cls = BaseRegistrator._registry.get(name)
    if cls is None:
        raise ValueError(f"config.json names class {name!r}, which is not a pcreg Registrator")
    params = {k: _decode_value(v) for k, v in dict(description.get("params", {})).items()}
    return cls(**cls._upgrade_params(params))


def load(path: str | os.PathLike) -> BaseRegistrator:
    """Read a Registrator saved with :meth:`BaseRegistrator.save`.

    Only pcreg's own Registrator classes are instantiated and weights are read with safe loaders:
    nothing is unpickled.

    Raises:
        FileNotFoundError: no ``config.json`` in ``path``.
        ValueError: a config that does not describe a pcreg Registrator.

    Examples:
        >>> import tempfile
        >>> from pcreg.registration import ICPRegistrator, load
        >>> with tempfile.TemporaryDirectory() as d:
        ...     _ = ICPRegistrator(max_iterations=20).save(f"{d}/icp")
        ...     load(f"{d}/icp")
        ICPRegistrator(max_iterations=20)
    """
    folder = Path(path)
    config_path = folder / CONFIG_NAME
    if not config_path.is_file():
        raise FileNotFoundError(f"{str(folder)!r} is not a saved Registrator: it has no {CONFIG_NAME}")
    try:
        config = json.loads(config_path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{str(config_path)!r} is not valid JSON ({exc})") from None
    reg = _build(config)
    reg._load_state(folder)
    return reg
