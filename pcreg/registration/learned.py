"""The learned Registrator: MT-PCR behind the estimator contract (``fit`` trains, ``predict`` registers).

Units: the network works at its configuration's voxel size (``"cpu-small"``: KITTI's 0.3 m). Set
``voxel_size`` to the voxel that suits *your* data (e.g. 0.025 for 3DMatch-like indoor scans in metres): the
clouds are scaled by ``model voxel / voxel_size`` before the network and the translation is scaled back, so
one trained model serves data in any unit. Training pairs that carry ``extras["voxel_size"]`` (pairs from
:class:`~pcreg.data.ScanPairs` and :class:`~pcreg.data.SyntheticScenes` do) are scaled by their own voxel.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from ..exceptions import ConvergenceWarning
from .base import BaseRegistrator, RegistrationResult, check_voxel_size, load, resolve_voxel_size

__all__ = ["MTPCRRegistrator", "PRETRAINED", "RECOMMENDED", "WEIGHTS_NAME"]

logger = logging.getLogger(__name__)

WEIGHTS_NAME = "weights.pt"
"""File of the network weights inside a saved MTPCRRegistrator folder (``torch.load(weights_only=True)``-safe)."""

PRETRAINED = {"cpu-small": "cpu-small", "cpu-small-so3": "cpu-small-so3"}
"""Shipped weights by name: folders under ``pcreg/weights/`` written by :meth:`MTPCRRegistrator.save`."""

RECOMMENDED = "cpu-small-so3"
"""The shipped weights that :meth:`MTPCRRegistrator.from_pretrained` loads with no name, and the command
line's MT-PCR methods use: those with the most MT-PCR + ICP successes on the validation pairs (the selection
rule of ``benchmarks/real_scans.json``)."""


class _ScaledPairs(Sequence):
    """A view of a pair dataset in the network's units (each pair scaled by model voxel / its voxel)."""

    def __init__(self, pairs: Sequence[Any], model_voxel: float, data_voxel: float) -> None:
        self.pairs, self.model_voxel, self.data_voxel = pairs, model_voxel, data_voxel

    def set_epoch(self, epoch: int) -> None:
        if hasattr(self.pairs, "set_epoch"):
            self.pairs.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, i: int) -> Any:
        from ..data import RegistrationPair

        pair = self.pairs[i]
        if not isinstance(pair, RegistrationPair):
            src, tgt, *rest = pair
            pair = RegistrationPair(np.asarray(src, dtype=np.float64), np.asarray(tgt, dtype=np.float64),
                                    rest[0] if rest else None)
        voxel = pair.extras.get("voxel_size")
        voxel = resolve_voxel_size(self.data_voxel, pair.source, pair.target) if voxel is None else float(voxel)
        s = self.model_voxel / voxel
        T = None
        if pair.T_target_source is not None:
            T = pair.T_target_source.copy()
            T[:3, 3] *= s
        extras = {k: v for k, v in pair.extras.items() if not isinstance(v, np.ndarray)}
        extras["voxel_size"] = self.model_voxel
        return RegistrationPair(pair.source * s, pair.target * s, T, name=pair.name, overlap=pair.overlap,
                                extras=extras)


class MTPCRRegistrator(BaseRegistrator):
    """MT-PCR (hybrid Mamba-Transformer coarse-to-fine registration) as a Registrator.

    Args:
        config: the network's configuration: an :class:`~pcreg.models.MTPCRConfig` tree, a name of
            :data:`pcreg.models.PRESETS` (``"cpu-small"``, ``"3dmatch"``, ``"kitti"``, ``"cast-3dmatch"``, ...),
            or a dict (``MTPCRConfig.to_dict()``; a ``"preset"`` key picks the base and the rest overrides it).
        recipe: the training recipe: a :class:`~pcreg.training.TrainingRecipe`, a name of
            :data:`pcreg.training.RECIPES`, or a dict of its fields; None: the recipe named like ``config``
            when that is a preset name, else ``TrainingRecipe()``.
        weights: a weights file (``weights.pt``), a saved MTPCRRegistrator folder, or a :data:`PRETRAINED`
            name; loaded by ``fit`` (as the starting point when training data is given).
        voxel_size: voxel size of the user's data, in its unit; ``"auto"``: estimated for each pair
            (:func:`pcreg.ops.estimate_voxel_size`, reported in ``info["voxel_size"]``); None: the model's own
            (the data is in the network's unit already). Training pairs with ``extras["voxel_size"]`` use theirs.
        checkpoint_dir: folder of the training checkpoint (needed for ``fit(..., resume=True)``).
        checkpoint_every: steps between checkpoints.
        max_time: stop training after this many seconds (with a checkpoint); resume later.
        device: ``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"`` or ``"cuda:<i>"``.
        random_state: integer seed of initialisation, data order and every training step.
        verbose: 0 silent; 1 progress bars.

    Nested parameters reach into both trees: ``set_params(config__coarse__num_seeds=32, recipe__epochs=3)``
    (a preset name is expanded to its tree first).

    Attributes:
        model_: the fitted :class:`~pcreg.models.MTPCR` (in eval mode).
        history_: per-epoch training records (losses, validation recall); empty after loading weights.
        stopped_early_: after training, True when ``max_time`` stopped it (continue with ``resume=True``).

    Shape:
        - :meth:`register` / :meth:`predict`: source (N, 3), target (M, 3) in the data's unit -> (4, 4)
          ``T_target_source`` (translation in the data's unit).
        - training pairs: source (N, 3), target (M, 3), ``T_target_source`` (4, 4).

    Raises:
        NotFittedError: ``register`` / ``predict`` / ``save`` before ``fit`` or ``load``.

    Examples:
        >>> from pcreg.registration import MTPCRRegistrator
        >>> reg = MTPCRRegistrator(voxel_size=0.025, recipe={"epochs": 1}, random_state=0)  # 3DMatch-like, metres
        >>> reg.get_params()["voxel_size"], reg.set_params(recipe__epochs=3).recipe.epochs
        (0.025, 3)
        >>> reg.set_params(config__coarse__num_seeds=32).config.coarse.num_seeds
        32
        >>> reg.predict(np.zeros((100, 3)), np.zeros((100, 3)))
        Traceback (most recent call last):
          ...
        pcreg.exceptions.NotFittedError: this MTPCRRegistrator is not fitted yet; call fit(...) with training pairs or weights, or load a saved one with pcreg.registration.load(path)

        Train with ``reg.fit(pairs)`` (see the training guide) or load shipped weights with
        ``MTPCRRegistrator.from_pretrained("cpu-small")``.
    """

    _requires_fit = True

    def __init__(
        self,
        config: Any = "cpu-small",
        weights: str | os.PathLike | None = None,
        *,
        recipe: Any = None,
        voxel_size: float | str | None = None,
        checkpoint_dir: str | os.PathLike | None = None,
        checkpoint_every: int = 200,
        max_time: float | None = None,
        device: str = "auto",
        random_state: int = 0,
        verbose: int = 1,
    ) -> None:
        self.config = config
        self.weights = weights
        self.recipe = recipe
        self.voxel_size = voxel_size
        self.checkpoint_dir = checkpoint_dir
        self.checkpoint_every = checkpoint_every
        self.max_time = max_time
        self.device = device
        self.random_state = random_state
        self.verbose = verbose

    # -- parameters ------------------------------------------------------------------------------------------

    def _model_config(self):
        from ..models import MTPCRConfig

        cfg = self.config
        if isinstance(cfg, str):
            return MTPCRConfig.preset(cfg)
        if isinstance(cfg, MTPCRConfig):
            return cfg
        if isinstance(cfg, dict):
            return MTPCRConfig.from_dict(cfg)
        raise TypeError(f"config must be an MTPCRConfig, a preset name or a dict of its sections, got "
                        f"{type(cfg).__name__}")

    def _training_recipe(self):
        from ..training import RECIPES, TrainingRecipe, as_recipe

        if self.recipe is None:
            name = self.config if isinstance(self.config, str) else None
            return RECIPES[name] if name in RECIPES else TrainingRecipe()
        return as_recipe(self.recipe)

    def _expand_param(self, name: str, value: Any) -> Any:
        if name == "config":
            return self._model_config()
        if name == "recipe":
            return self._training_recipe()
        return value

    #: parameters of earlier releases that now live in the training recipe, by their recipe name
    _LEGACY_RECIPE_PARAMS: ClassVar[dict[str, str]] = {
        "epochs": "epochs", "lr": "lr", "weight_decay": "weight_decay", "lr_step": "lr_step",
        "lr_gamma": "lr_gamma", "grad_clip": "grad_clip", "pretrain_epochs": "pretrain_epochs",
        "augmentation": "augmentation", "max_steps_per_epoch": "max_steps_per_epoch"}

    @classmethod
    def _upgrade_params(cls, params: dict[str, Any]) -> dict[str, Any]:
        """Read a ``config.json`` of an earlier release: flat config and training parameters become the trees."""
        from ..models.config import is_legacy_config, legacy_config

        params = dict(params)
        old = {cls._LEGACY_RECIPE_PARAMS[k]: params.pop(k) for k in list(params) if k in cls._LEGACY_RECIPE_PARAMS}
        config = params.get("config")
        from_config: dict[str, Any] = {}
        if is_legacy_config(config):
            params["config"], from_config = legacy_config(config)
        if old or from_config:
            from ..training import TrainingRecipe

            fields = {**from_config, **{k: v for k, v in old.items() if v is not None}}
            params["recipe"] = TrainingRecipe(**fields)
        return params

    def _validate_params(self) -> None:
        from ..validation import check_scalar

        self._model_config()
        self._training_recipe()
        check_voxel_size(self.voxel_size)
        if not isinstance(self.device, str) or not (self.device in ("auto", "cpu", "cuda")
                                                     or self.device.startswith("cuda:")):
            raise ValueError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:<index>', got {self.device!r}")
        check_scalar(self.random_state, "random_state", kind=int, min=0)

    def _torch_device(self):
        import torch

        if self.device == "auto":
            if torch.cuda.is_available():
                return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
            return torch.device("cpu")
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError(f"device={self.device!r} but CUDA is not available here; use device='cpu' or 'auto'")
        return torch.device(self.device)

    def _data_voxel(self, source: np.ndarray, target: np.ndarray) -> float:
        """The voxel of the pair in the user's unit (``voxel_size``, its estimate, or the model's own)."""
        voxel = resolve_voxel_size(self.voxel_size, source, target)
        return self._model_config().voxel_size if voxel is None else voxel

    # -- building and loading --------------------------------------------------------------------------------

    def _new_model(self):
        import torch

        from ..models import MTPCR

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.random_state)
            model = MTPCR(self._model_config())
        return model.to(self._torch_device())

    def _load_weights(self, model) -> None:
        import torch

        path = _resolve_weights(self.weights)
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # UnpicklingError (refused object), RuntimeError / EOFError (not a torch file)
            raise ValueError(f"weights {str(path)!r} is not a readable weights file: {exc}") from exc
        if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
            raise ValueError(f"weights {str(path)!r} does not hold a state dict (name -> tensor)")
        hint = "use the config they were trained with (see the config.json beside them)"
        try:
            missing, unexpected = model.load_state_dict(state, strict=False)
        except RuntimeError as exc:  # tensors of other shapes
            raise ValueError(f"the weights in {str(path)!r} do not fit config {self.config!r}: {exc}; {hint}") from None
        if missing or unexpected:
            raise ValueError(
                f"the weights in {str(path)!r} do not fit config {self.config!r}: {len(missing)} missing "
                f"(e.g. {missing[:3]}), {len(unexpected)} unexpected (e.g. {unexpected[:3]}) tensors; {hint}"
            )

    @classmethod
    def from_pretrained(cls, name: str = RECOMMENDED, **params: Any) -> MTPCRRegistrator:
        """A fitted Registrator with the shipped weights ``name`` (see :data:`PRETRAINED`; default
        :data:`RECOMMENDED`); ``params`` override.

        The result has ``weights=name``, so ``sklearn.base.clone(reg).fit(pairs)`` fine-tunes the shipped
        weights and ``clone(reg).fit()`` loads them again.

        Raises:
            ValueError: an unknown ``name``.
            FileNotFoundError: the weights of ``name`` are not installed.

        Examples:
            >>> MTPCRRegistrator.from_pretrained("no-such-model")
            Traceback (most recent call last):
              ...
            ValueError: unknown pretrained model 'no-such-model'; available: ['cpu-small', 'cpu-small-so3']
        """
        if not isinstance(name, str) or name not in PRETRAINED:
            raise ValueError(f"unknown pretrained model {name!r}; available: {sorted(PRETRAINED)}")
        folder = _weights_folder() / PRETRAINED[name]
        if not (folder / WEIGHTS_NAME).is_file():
            raise FileNotFoundError(f"the shipped weights {name!r} are not installed (no {folder / WEIGHTS_NAME}); "
                                    "reinstall pcreg or train your own with MTPCRRegistrator.fit")
        reg = load(folder)
        if not isinstance(reg, cls):
            raise TypeError(f"the shipped {name!r} folder holds a {type(reg).__name__}")
        params.setdefault("weights", name)
        reg.set_params(**params)
        if params.keys() & {"device", "config"}:
            reg._validate_params()
            reg._load_state(folder)  # on the requested device (a config that does not fit raises)
        return reg

    @classmethod
    def from_upstream(cls, path: str | os.PathLike, preset: str = "3dmatch", **params: Any) -> MTPCRRegistrator:
        """A fitted Registrator with the network of an authors' checkpoint (MT-PCR or CAST).

        ``config`` is the upstream-exact preset (``"3dmatch"``, ``"kitti"``, ``"cast-3dmatch"``,
        ``"cast-kitti"``), so the result computes the authors' function; ``params`` set the other parameters
        (``voxel_size`` for data in other units, ``device``, ...). It saves and loads like any
        MTPCRRegistrator (the weights then in pcreg's layout).

        Raises:
            FileNotFoundError, ValueError: see :meth:`pcreg.models.MTPCR.from_upstream`.

        Examples:
            >>> MTPCRRegistrator.from_upstream("no-such-file.pth.tar")
            Traceback (most recent call last):
              ...
            FileNotFoundError: no upstream checkpoint at 'no-such-file.pth.tar'
        """
        from ..models import MTPCR

        reg = cls(config=preset, **params)
        reg._validate_params()
        model = MTPCR.from_upstream(path, reg._model_config(), device=reg._torch_device())
        reg.model_ = model.eval()
        reg.history_ = []
        return reg

    # -- training --------------------------------------------------------------------------------------------

    def _training_pairs(self, pairs: Sequence[Any], *, augment: bool = True) -> Sequence[Any]:
        """``pairs`` in the network's units, augmented (training) or not (validation)."""
        from ..data import AUGMENTATION_PRESETS, AugmentedPairs

        cfg = self._model_config()
        data_voxel = cfg.voxel_size if self.voxel_size is None else self.voxel_size  # "auto": per pair
        augmentation = self._training_recipe().augmentation
        if augment and augmentation is not None:
            pairs = AugmentedPairs(pairs, AUGMENTATION_PRESETS[augmentation], random_state=self.random_state)
        return _ScaledPairs(pairs, cfg.voxel_size, data_voxel)

    def _trainer(self, model):
        from ..training import Trainer

        return Trainer(model, self._training_recipe(), checkpoint_dir=self.checkpoint_dir,
                       checkpoint_every=self.checkpoint_every, max_time=self.max_time,
                       random_state=self.random_state, verbose=self.verbose)

    def fit(self, pairs: Sequence[Any] | None = None, *, validation: Sequence[Any] | None = None,
            resume: bool = False) -> MTPCRRegistrator:
        """Train on ``pairs`` (with ground truth), or just load ``weights`` when ``pairs`` is None.

        Args:
            pairs: training pairs (:class:`~pcreg.data.RegistrationPair` or ``(source, target, T)``), or None.
            validation: pairs for the per-epoch validation recall.
            resume: continue the run in ``checkpoint_dir`` exactly where it stopped.

        Returns:
            ``self``, with ``model_`` and ``history_``.

        Raises:
            ValueError: neither pairs nor weights; bad parameters; a checkpoint of another configuration.
        """
        self._validate_params()
        if pairs is not None and not hasattr(pairs, "__len__"):
            pairs = list(pairs)  # an iterator of pairs
        if pairs is not None and len(pairs) == 0:
            raise ValueError("pairs is empty: give training pairs, or pairs=None with weights= to just load weights")
        if pairs is None:
            if self.weights is None:
                raise ValueError("fit() needs training pairs, or weights= (a file, a folder or a pretrained name) "
                                 "to load; see MTPCRRegistrator.from_pretrained")
            model = self._new_model()
            self._load_weights(model)
            self.model_ = model.eval()
            self.history_ = []
            return self
        model = self._new_model()
        if self.weights is not None:
            self._load_weights(model)
        trainer = self._trainer(model)
        val = None if validation is None else self._training_pairs(validation, augment=False)
        self.history_ = trainer.fit(self._training_pairs(pairs), val, resume=resume)
        self.stopped_early_ = trainer.stopped_early
        self.model_ = model.eval()
        return self

    def fit_unsupervised(self, clouds: Any, *, num_pairs: int = 64, overlap_range: tuple[float, float] = (0.3, 0.9),
                         resume: bool = False) -> MTPCRRegistrator:
        """Unsupervised domain adaptation: train on each cloud against a rotated, cropped copy of itself.

        No poses are needed: :class:`~pcreg.data.ScanPairs` cuts two partial views of every cloud,
        resamples them independently, moves one by a random rigid motion and records that motion as the
        ground truth. Training starts from ``weights`` (or the current ``model_``) and follows the same
        recipe as :meth:`fit` (``recipe``).

        Args:
            clouds: one cloud, a list of clouds, or a dict ``name -> cloud`` ((N, 3) arrays, in the data's unit).
            num_pairs: self-supervised pairs per epoch.
            overlap_range: overlap ratios of the cut views.
            resume: continue a killed adaptation from ``checkpoint_dir``.

        Returns:
            ``self``.
        """
        from ..data import ScanPairs

        self._validate_params()
        cfg = self._model_config()
        if isinstance(self.voxel_size, str):  # "auto": one voxel for every cloud, the coarsest estimate
            from ..ops import estimate_voxel_size

            arrays = list(clouds.values()) if isinstance(clouds, dict) else \
                [clouds] if np.ndim(clouds) == 2 and not isinstance(clouds, (list, tuple)) else list(clouds)
            voxel = estimate_voxel_size(*arrays)
        else:
            voxel = cfg.voxel_size if self.voxel_size is None else float(self.voxel_size)
        pairs = ScanPairs(clouds, num_pairs=num_pairs, overlap_range=overlap_range, voxel_size=voxel,
                          random_state=self.random_state)
        current = getattr(self, "model_", None)
        model = self._new_model()
        if current is not None:
            model.load_state_dict(current.state_dict())
        elif self.weights is not None:
            self._load_weights(model)
        trainer = self._trainer(model)
        self.history_ = trainer.fit(self._training_pairs(pairs), resume=resume)
        self.stopped_early_ = trainer.stopped_early
        self.model_ = model.eval()
        return self

    # -- inference -------------------------------------------------------------------------------------------

    def _register(self, source: np.ndarray, target: np.ndarray, init: np.ndarray | None) -> RegistrationResult:
        import warnings

        import torch

        model = self._current_model()
        t0 = time.perf_counter()
        voxel = self._data_voxel(source, target)  # of the given clouds, before init
        s = model.config.voxel_size / voxel  # from the user's unit to the network's
        src = source if init is None else source @ init[:3, :3].T + init[:3, 3]
        with torch.inference_mode():  # no autograd bookkeeping at all: about 8 % faster than no_grad on small pairs
            inputs = model.preprocess(src * s, target * s, random_state=self.random_state)
            t1 = time.perf_counter()
            out = model(inputs)
        t2 = time.perf_counter()
        T = out.transform.double().cpu().numpy()
        T[:3, 3] /= s
        if init is not None:
            T = T @ init
        w = out.inlier_weights.double().cpu().numpy()
        to_np = lambda x: x.double().cpu().numpy() / s  # noqa: E731
        info = {
            "timings": {"preprocess": t1 - t0, "network": t2 - t1},
            "keypoint_correspondences": {"source": to_np(out.virtual_points), "target": to_np(out.anchor_points),
                                         "weights": w},
            "coarse_correspondences": {"source": to_np(out.source_nodes[out.coarse_correspondences[:, 1]]),
                                       "target": to_np(out.target_nodes[out.coarse_correspondences[:, 0]])},
            **out.info,
            "voxel_size": voxel,
        }
        from ..metrics import evaluate_registration
        from ..ops import downsample

        # on the clouds downsampled at the data's voxel, as the classical Registrators measure it (the full
        # clouds would cost more than the network on a dense scan)
        fitness, rmse, _ = evaluate_registration(downsample(source, voxel)[0], downsample(target, voxel)[0], T,
                                                 2.0 * voxel)
        if not out.converged:
            warnings.warn("MT-PCR found too few or degenerate correspondences; the pose is unreliable",
                          ConvergenceWarning, stacklevel=3)
        return RegistrationResult(T, fitness=fitness, inlier_rmse=rmse, converged=out.converged, info=info)

    def warm_up(self) -> MTPCRRegistrator:
        """Pay the one-time costs of a process's first :meth:`register` now, on a small synthetic pair.

        Those costs: numba's set-up of its CPU target (its registries, which import ``scipy.linalg`` for a BLAS
        check), loading the cached numba kernels a registration uses, and torch's first-call costs; about
        0.7 s on the benchmark machine (``docs/benchmarks/inference-profile.md``). A process that loads the model
        and then answers requests calls it after loading, so that the first request takes about what the
        others do; a script that registers once gains nothing (the same costs, paid earlier). It changes no
        result and no parameter.

        Returns:
            self.

        Raises:
            NotFittedError: no weights yet (``fit`` or ``from_pretrained`` first).

        Examples:
            >>> reg = MTPCRRegistrator.from_pretrained(verbose=0).warm_up()
        """
        import warnings

        self._check_is_fitted()
        rng = np.random.default_rng(0)
        xy = rng.uniform(0.0, 40.0, (3000, 2))  # a wavy 40 x 40-voxel sheet and a shifted, noisy copy
        source = np.column_stack([xy, 2.0 * np.sin(xy[:, 0] / 6.0) * np.cos(xy[:, 1] / 5.0)])
        target = source + [1.5, -0.5, 0.2] + rng.normal(0.0, 0.1, source.shape)
        unit = self._data_voxel(source, target)  # from voxels to the user's unit, as register resolves it
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.register(source * unit, target * unit)
        return self

    def _current_model(self):
        """``model_`` with the inference options of ``config`` (changing them needs no refit).

        Raises:
            ValueError: ``config`` changed in a section that the fitted weights depend on.
        """
        model = self.model_
        cfg = self._model_config()
        if cfg != model.config:
            if cfg.training_fields() != model.config.training_fields():
                raise ValueError("config changed since this MTPCRRegistrator was fitted, outside its inference "
                                 "section; fit again (or load the weights with fit()) to use the new network")
            model.config = cfg
        return model

    # -- persistence -----------------------------------------------------------------------------------------

    def save(self, path: str | os.PathLike) -> Path:
        """Write the fitted Registrator to the folder ``path``: ``config.json`` and ``weights.pt`` (see :func:`load`).

        Path-valued parameters (``weights``, ``checkpoint_dir``) are stored as strings.

        Raises:
            NotFittedError: nothing to save yet.
        """
        self._check_is_fitted()
        return super().save(path)

    def _save_state(self, folder: Path) -> None:
        import torch

        self._check_is_fitted()
        state = {k: v.detach().cpu() for k, v in self.model_.state_dict().items()}
        torch.save(state, folder / WEIGHTS_NAME)

    def _load_state(self, folder: Path) -> None:
        path = folder / WEIGHTS_NAME
        if not path.is_file():
            raise FileNotFoundError(f"{str(folder)!r} has no {WEIGHTS_NAME}")
        previous = self.weights
        self.weights = path
        try:
            model = self._new_model()
            self._load_weights(model)
        finally:
            self.weights = previous
        self.model_ = model.eval()
        self.history_ = []


def _weights_folder() -> Path:
    return Path(__file__).resolve().parents[1] / "weights"


def _resolve_weights(weights: Any) -> Path:
    if isinstance(weights, str) and weights in PRETRAINED:
        return _weights_folder() / PRETRAINED[weights] / WEIGHTS_NAME
    if not isinstance(weights, (str, os.PathLike)):
        raise TypeError(f"weights must be a path (a {WEIGHTS_NAME} file or a saved MTPCRRegistrator folder) or one "
                        f"of {sorted(PRETRAINED)}, got {type(weights).__name__}")
    p = Path(weights)
    if p.is_dir():
        p = p / WEIGHTS_NAME
    if not p.is_file():
        raise FileNotFoundError(f"weights {str(weights)!r} not found: give a {WEIGHTS_NAME} file, a saved "
                                f"MTPCRRegistrator folder or one of {sorted(PRETRAINED)}")
    return p
