"""The MT-PCR training loop: AdamW, step decay, gradient clipping, teacher forcing, checkpoints, resume, DDP.

One optimisation step per pair (batch size 1, as CAST). The data order of epoch ``e`` is a permutation drawn
from ``(random_state, e)``, and every step's randomness (the ``max_points`` subsets, dropout) derives from
``(random_state, global step)`` inside a forked RNG, so a run resumed from a checkpoint continues exactly as
if it had never stopped. Checkpoints are written atomically every ``checkpoint_every`` steps, at the end of
each epoch, when ``max_time`` runs out and at the end.

Under ``torchrun`` (``torch.distributed`` initialised, world size > 1) the model is wrapped in
:class:`torch.nn.parallel.DistributedDataParallel` (gloo on CPU, nccl on GPUs): each step trains ``world``
pairs of the epoch's order, one per rank, grouped by size (:func:`rank_split`: every step waits for its
slowest rank), gradients are averaged by DDP, rank 0 validates and writes the checkpoints.

Throughput (``benchmarks/bench_training.py``): by default a run uses one torch and one numba thread
(``num_threads=1``) and prepares the next pair in a background thread while the current step trains
(``prefetch=True``); neither changes a result (see :class:`Trainer`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from ..losses import LOSS_TERMS, LossConfig, MTPCRLoss
from ..metrics import rotation_error, translation_error
from ..validation import check_bool, check_scalar
from ._prefetch import StepPrefetcher, prefetch_supported, thread_limit
from .checkpoint import load_checkpoint, save_checkpoint
from .recipe import TrainingRecipe

__all__ = ["Trainer", "TrainingState", "CHECKPOINT_NAME", "VALIDATION_RTE_VOXELS", "as_recipe", "rank_split"]

logger = logging.getLogger(__name__)

CHECKPOINT_NAME = "last.pt"
"""File name of the rolling checkpoint inside ``checkpoint_dir``."""

CHECKPOINT_FORMAT = "pcreg-mtpcr-checkpoint-2"
"""Format tag of the checkpoints written now (a configuration tree and a recipe; format 1 still loads)."""

VALIDATION_RTE_VOXELS = 12.0
"""Default validation translation threshold in input voxels (3DMatch's 0.3 m at 2.5 cm voxels)."""

_MAX_SKIPS = 8


@dataclass
class TrainingState:
    """Where a run stands; saved in every checkpoint.

    Attributes:
        epoch: current epoch (0-based).
        position: pairs of the current epoch's order already used by this rank.
        global_step: optimisation steps taken so far.
        history: one dict per finished epoch (mean loss terms, validation recall, seconds).
        running: sums of the loss terms of the current epoch, their count and the step time so far.
    """

    epoch: int = 0
    position: int = 0
    global_step: int = 0
    history: list[dict[str, float]] = field(default_factory=list)
    running: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form for the checkpoint."""
        return {"epoch": self.epoch, "position": self.position, "global_step": self.global_step,
                "history": [dict(h) for h in self.history], "running": dict(self.running)}


class _LossModule(nn.Module):
    """Model + loss in one forward, so DDP sees a dict of tensors."""

    def __init__(self, model: nn.Module, criterion: nn.Module) -> None:
        super().__init__()
        self.model = model
        self.criterion = criterion

    def forward(self, inputs: Any, T: Tensor, coarse_mask: Tensor | None, pose: bool) -> dict[str, Tensor]:
        out = self.model(inputs, coarse_mask=coarse_mask)
        return self.criterion(out, T, pose=pose)


def _distributed() -> tuple[int, int]:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


_DEFAULT_THREADS = 1
"""Default ``num_threads`` of :class:`Trainer` (see its docstring for the measurements behind it)."""


def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1, dtype=np.uint64)[0] >> 1)


BALANCE_WINDOW = 16
"""Steps per window of :func:`rank_split`: pairs are grouped by size only among ``BALANCE_WINDOW * world``
neighbours of the epoch's order, so the epoch's order still decides which pairs share a step, roughly."""


def rank_split(order: np.ndarray, world: int, sizes: np.ndarray | None = None, *,
               window: int = BALANCE_WINDOW) -> np.ndarray:
    """The pairs of each distributed step: row ``s`` holds the ``world`` pairs step ``s`` trains, column ``r``
    rank ``r``'s.

    Without ``sizes``: strided, row ``s`` is ``order[s * world:(s + 1) * world]``. With ``sizes`` (the cost
    of each pair, e.g. its point count): the order is cut into windows of ``window * world`` pairs; in each,
    the pairs sorted by decreasing size (ties keep the epoch's order) are dealt out ``world`` at a time, so
    that the pairs of a step are of similar size (DDP makes every rank wait for the slowest one at every
    step), and the window's steps run in the order of their earliest pair in ``order``. Pairs past the
    last whole step (``len(order) % world``) are left out, as in the strided split.

    Args:
        order: the epoch's order (a permutation of the pair indices).
        world: number of ranks, >= 1.
        sizes: cost of every pair, indexed by pair index (None: strided).
        window: steps per window, >= 1.

    Returns:
        int64 pair indices.

    Shape:
        - order: (P,); sizes: (>= max(order) + 1,) -> (P // world, world)

    Raises:
        ValueError: ``world`` or ``window`` below 1, ``order`` not 1-D or negative, ``sizes`` not 1-D or
            shorter than ``max(order) + 1``.
        TypeError: ``world`` or ``window`` not an integer.

    Examples:
        >>> rank_split(np.arange(6), 2).tolist()
        [[0, 1], [2, 3], [4, 5]]
        >>> rank_split(np.arange(6), 2, np.array([9, 1, 8, 2, 7, 3])).tolist()
        [[0, 2], [3, 1], [4, 5]]
    """
    world = check_scalar(world, "world", kind=int, min=1)
    window = check_scalar(window, "window", kind=int, min=1)
    order = np.asarray(order, dtype=np.int64)
    if order.ndim != 1 or (order.size and order.min() < 0):
        raise ValueError(f"order must be a 1-D array of pair indices >= 0, got shape {order.shape}")
    steps = len(order) // world
    table = order[: steps * world].reshape(steps, world)
    if sizes is None or world == 1:
        return table.copy()
    sizes = np.asarray(sizes)
    if sizes.ndim != 1 or (order.size and len(sizes) <= order.max()):
        raise ValueError(f"sizes must be 1-D with one entry per pair index (at least {int(order.max()) + 1}), "
                         f"got shape {sizes.shape}")
    out = np.empty_like(table)
    for start in range(0, steps, window):
        chunk = order[start * world: min(start + window, steps) * world]
        position = np.arange(len(chunk))
        ranked = np.lexsort((position, -sizes[chunk]))  # largest first, ties in the epoch's order
        groups = ranked.reshape(-1, world)
        groups = groups[np.argsort(groups.min(axis=1), kind="stable")]  # steps in order of their first pair
        out[start: start + len(groups)] = chunk[groups]
    return out


class Trainer:
    """Train an :class:`~pcreg.models.MTPCR` on pairs with known ``T_target_source`` (CAST's recipe).

    Args:
        model: the network (trained in place).
        recipe: the :class:`~pcreg.training.TrainingRecipe` (schedule, loss, teacher forcing), a name of
            :data:`~pcreg.training.RECIPES`, or a dict of its fields; None: ``TrainingRecipe()``. Its
            ``augmentation`` is applied by the caller (:class:`~pcreg.registration.MTPCRRegistrator`), not here.
        checkpoint_dir: folder of the rolling checkpoint ``last.pt`` (None: no checkpoints, no resume).
        checkpoint_every: steps between checkpoints.
        max_time: stop (with a checkpoint) after this many seconds; ``fit(resume=True)`` continues.
        validation_rre: rotation threshold of the validation recall, degrees.
        validation_rte: translation threshold of the validation recall, input units (None: 12 voxels).
        random_state: integer seed of the data order and of every step.
        verbose: 0 silent, 1 progress bars.
        on_epoch_end: optional callback ``f(trainer, record)`` after each epoch (rank 0).
        prefetch: prepare the next step in a background thread while the current one trains (default True):
            fetch its pair from ``train``, :meth:`~pcreg.models.MTPCR.preprocess` it (voxelization, the
            pyramid's numba neighbour searches, which release the GIL) with the step's seed, and build its
            teacher-forcing mask. What is prepared depends only on the epoch's order, the position and the
            step's seed, never on the weights, so the results are exactly those of ``prefetch=False``. It
            runs one step ahead and never into the next epoch (``set_epoch``); the first step of an epoch
            and the first after a resume are prepared in the loop's thread, and a step prefetched past a
            stop (``max_time``, an error, a kill) is dropped and prepared again on resume, from the same
            inputs. Only that thread reads ``train`` during an epoch: a dataset whose items draw from
            torch's global generator (pcreg's draw from their own numpy generators) needs ``prefetch=False``.
        num_threads: torch intra-op threads and numba threads while :meth:`fit` runs (restored afterwards;
            the prefetching thread uses as many numba threads); None leaves the process's settings as they
            are. Default 1: on the 2-core benchmark machine one thread trained the cpu-small network faster
            than two, idle or beside another job (``docs/benchmarks/throughput.md``), and one thread makes
            a run's result independent of the machine's core count (torch's reductions round differently
            with other thread counts). To train on more cores, run DDP ranks of one thread each
            (``torchrun --nproc_per_node=N``): N pairs per step, a batch of N.
        balance_ranks: under DDP, group the pairs of each step by size (:func:`rank_split` with every pair's
            point count, ``min(points, max_points)`` per cloud) instead of taking every ``world``-th pair. The
            pairs' step times vary about tenfold (0.2-3 s for the shipped model's data), and DDP waits for the
            slowest rank at every step (``docs/benchmarks/throughput.md``). The sizes are read from ``train``
            once per :meth:`fit`, each rank reading its share; a dataset with ``set_epoch`` (new pairs every
            epoch) keeps the strided split, since reading its sizes every epoch would cost about what the
            grouping saves. Each epoch still trains the same pairs; which of them share a step changes, so a
            DDP run resumes exactly only with the setting it was written with. No effect in one process.
            Default True.

    Attributes:
        recipe: the :class:`~pcreg.training.TrainingRecipe` in use.
        state: the :class:`TrainingState` (saved in every checkpoint).
        stopped_early: True when the last :meth:`fit` stopped on ``max_time``.
        optimizer: the AdamW optimizer. scheduler: the StepLR schedule (stepped at each epoch's end, and
            every ``recipe.lr_step_iterations`` iterations when set).

    Shape:
        Training pairs: ``source`` (N, 3), ``target`` (M, 3), ``T_target_source`` (4, 4), in the network's
        unit (its config's ``voxel_size``; :class:`~pcreg.registration.MTPCRRegistrator` rescales for you).

    Raises:
        ValueError, TypeError: a parameter out of range or of the wrong type (named in the message).

    Examples:
        >>> import numpy as np, torch
        >>> from pcreg.data import RegistrationPair
        >>> from pcreg.geometry import apply_transform, random_transform
        >>> from pcreg.models import MTPCR, MTPCRConfig
        >>> pts = np.random.default_rng(0).uniform(0, 30, (1500, 3)) * [1, 1, 0.1]
        >>> T = random_transform(max_angle=10, max_translation=1, rng=0)
        >>> pairs = [RegistrationPair(pts, apply_transform(pts, T), T)]
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> cfg = MTPCRConfig.preset("cpu-small", backbone__max_points=800, coarse__num_blocks=1, coarse__orders=("z",))
        >>> history = Trainer(MTPCR(cfg), TrainingRecipe.preset("cpu-small", epochs=1), verbose=0).fit(pairs)
        >>> sorted(history[0])[:3]
        ['coarse', 'correspondence', 'descriptor']
    """

    def __init__(
        self,
        model: nn.Module,
        recipe: TrainingRecipe | str | dict | None = None,
        *,
        checkpoint_dir: str | Path | None = None,
        checkpoint_every: int = 200,
        max_time: float | None = None,
        validation_rre: float = 15.0,
        validation_rte: float | None = None,
        random_state: int = 0,
        verbose: int = 1,
        on_epoch_end: Callable[[Trainer, dict[str, float]], None] | None = None,
        prefetch: bool = True,
        num_threads: int | None = _DEFAULT_THREADS,
        balance_ranks: bool = True,
    ) -> None:
        self.model = model
        self.config = model.config
        self.recipe = as_recipe(recipe)
        self.checkpoint_dir = None if checkpoint_dir is None else Path(checkpoint_dir)
        self.checkpoint_every = check_scalar(checkpoint_every, "checkpoint_every", kind=int, min=1)
        self.max_time = check_scalar(max_time, "max_time", min=0.0, include_min=False, allow_none=True)
        self.validation_rre = check_scalar(validation_rre, "validation_rre", min=0.0, include_min=False)
        self.validation_rte = (VALIDATION_RTE_VOXELS * self.config.voxel_size if validation_rte is None
                               else check_scalar(validation_rte, "validation_rte", min=0.0, include_min=False))
        self.random_state = check_scalar(random_state, "random_state", kind=int, min=0)
        self.verbose = verbose
        self.on_epoch_end = on_epoch_end
        self.prefetch = check_bool(prefetch, "prefetch")
        self.num_threads = check_scalar(num_threads, "num_threads", kind=int, min=1, allow_none=True)
        self.balance_ranks = check_bool(balance_ranks, "balance_ranks")
        r = self.recipe
        loss = dataclasses.replace(LossConfig.preset(r.loss), use_overlap_head=self.config.coarse.use_overlap_head)
        self.criterion = MTPCRLoss(loss)
        # fused: one kernel over all parameters instead of a loop over them (the same update; a 1M-parameter
        # step measured 3 ms against 21 ms on one CPU thread)
        self.optimizer = torch.optim.AdamW(model.parameters(), lr=r.lr, weight_decay=r.weight_decay, fused=True)
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimizer, step_size=r.lr_step, gamma=r.lr_gamma)
        self.state = TrainingState()
        self.stopped_early = False

    # -- checkpoints -------------------------------------------------------------------------------------

    @property
    def checkpoint_path(self) -> Path | None:
        """The rolling checkpoint file, or None without ``checkpoint_dir``."""
        return None if self.checkpoint_dir is None else self.checkpoint_dir / CHECKPOINT_NAME

    def save(self) -> Path | None:
        """Write the checkpoint now (rank 0 only); returns its path."""
        if self.checkpoint_path is None or _distributed()[0] != 0:
            return None
        state = {"format": CHECKPOINT_FORMAT, "config": self.config.to_dict(), "recipe": self.recipe.to_dict(),
                 "random_state": self.random_state, "balance_ranks": self.balance_ranks,
                 "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                 "scheduler": self.scheduler.state_dict(), "state": self.state.to_dict()}
        return save_checkpoint(state, self.checkpoint_path)

    def _resume(self) -> None:
        path = self.checkpoint_path
        if path is None:
            raise ValueError("resume=True needs checkpoint_dir (the folder of the run to continue)")
        if not path.exists():
            logger.info("no checkpoint at %s: starting a new run", path)
            return
        ckpt = load_checkpoint(path)
        saved_config, saved_recipe, saved_seed = _checkpoint_settings(ckpt)
        mine = self.config.training_fields()
        saved = {} if saved_config is None else saved_config.training_fields()
        if saved != mine:
            diff = sorted(_differences(saved, mine)) if saved else "unreadable"
            raise ValueError(f"the checkpoint {str(path)!r} was written for another model configuration "
                             f"(differs in {diff}); use the same config (or another checkpoint_dir)")
        theirs, ours = saved_recipe.resume_fields(), self.recipe.resume_fields()
        if theirs != ours or saved_seed != self.random_state:
            diff = sorted(k for k in ours if theirs.get(k) != ours[k]) + (
                ["random_state"] if saved_seed != self.random_state else [])
            raise ValueError(f"the checkpoint {str(path)!r} was written with other training settings ({diff}); "
                             "resume with the same ones (epochs may grow)")
        state = TrainingState(**ckpt["state"])
        saved_balance = bool(ckpt.get("balance_ranks", False))  # older checkpoints: the strided split
        if _distributed()[1] > 1 and state.position > 0 and saved_balance != self.balance_ranks:
            raise ValueError(f"the checkpoint {str(path)!r} stopped inside an epoch of a DDP run with "
                             f"balance_ranks={saved_balance}: resume it with balance_ranks={saved_balance}, which "
                             "decides the pairs of each rank")
        self.model.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        for group in self.optimizer.param_groups:  # a checkpoint written by the unfused optimizer resumes fused
            group.update(fused=True, foreach=None)
        self.scheduler.load_state_dict(ckpt["scheduler"])
        self.state = state
        logger.info("resumed from %s at epoch %d, step %d", path, self.state.epoch, self.state.global_step)

    def _pair_sizes(self, train: Sequence[Any], rank: int, world: int) -> np.ndarray:
        """Points the network takes from each pair of ``train`` (``min(points, max_points)`` per cloud): each rank
        reads every ``world``-th pair, the ranks gather them."""
        import torch.distributed as dist

        limit = self.config.backbone.max_points or math.inf
        share = {}
        for index in range(rank, len(train), world):
            pair = train[index]
            share[index] = int(min(len(pair.source), limit) + min(len(pair.target), limit))
        shares: list[Any] = [None] * world
        dist.all_gather_object(shares, share)
        sizes = np.zeros(len(train), dtype=np.int64)
        for part in shares:
            for index, size in part.items():
                sizes[index] = size
        return sizes

    # -- one step ----------------------------------------------------------------------------------------

    def _prepare(self, pair: Any, step_seed: int) -> tuple[Any, Tensor]:
        inputs = self.model.preprocess(pair.source, pair.target, random_state=step_seed)
        T = torch.as_tensor(pair.T_target_source, dtype=torch.float32, device=inputs.target_nodes.device)
        return inputs, T

    def _prepare_step(self, train: Sequence[Any], order: np.ndarray, pos: int, global_step: int,
                      teacher: bool) -> tuple[Any, Tensor, Tensor | None]:
        """The inputs, pose and teacher mask of the step ``global_step`` at ``pos`` of the epoch's ``order``.

        A function of its arguments and the data only (never of the weights): the prefetcher computes it
        ahead in its thread and gets what the step would compute itself.
        """
        step_seed = _seed(self.random_state, global_step)
        last_error: Exception | None = None
        for skip in range(_MAX_SKIPS):  # a pair too small for the network: take the next one (all ranks agree)
            index = int(order[(pos + skip) % len(order)])
            pair = train[index]
            if getattr(pair, "T_target_source", None) is None:
                raise ValueError(f"train[{index}] ({getattr(pair, 'name', '')!r}) has no T_target_source: every "
                                 "training pair needs its ground-truth pose")
            try:
                inputs, T = self._prepare(pair, step_seed)
                break
            except ValueError as exc:
                last_error = exc
                logger.warning("skipping pair %r: %s", getattr(pair, "name", "?"), exc)
        else:
            raise ValueError(f"{_MAX_SKIPS} consecutive training pairs could not be prepared (last error: "
                             f"{last_error}); check the data scale against voxel_size={self.config.voxel_size}")
        mask = self.model.teacher_mask(inputs, T, sigma_r=self.criterion.config.sigma_r,
                                       threshold=self.recipe.overlap_threshold) if teacher else None
        return inputs, T, mask

    def _step(self, net: nn.Module, train: Sequence[Any], order: np.ndarray, pos: int, teacher: bool,
              prepared: tuple[Any, Tensor, Tensor | None] | None = None) -> dict[str, float]:
        st = self.state
        step_seed = _seed(self.random_state, st.global_step)
        if prepared is None:
            prepared = self._prepare_step(train, order, pos, st.global_step, teacher)
        inputs, T, mask = prepared
        self.model.train()
        device = inputs.target_nodes.device
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
            torch.manual_seed(step_seed)
            terms = net(inputs, T, mask, not teacher)
            self.optimizer.zero_grad(set_to_none=True)
            terms["total"].backward()
        finite = torch.isfinite(terms["total"].detach()).to(torch.float32)  # on the model's device (nccl needs it)
        rank, world = _distributed()
        if world > 1:
            import torch.distributed as dist

            dist.all_reduce(finite, op=dist.ReduceOp.MIN)
        if finite.item() > 0:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.recipe.grad_clip)
            self.optimizer.step()
        else:
            logger.warning("non-finite loss at step %d: step skipped", st.global_step)
        return {k: float(v.detach()) for k, v in terms.items()}

    def _out_of_time(self, start: float, world: int) -> bool:
        """``max_time`` spent; under DDP the ranks agree (one stopping alone would leave the others waiting)."""
        if self.max_time is None:
            return False
        device = next(self.model.parameters()).device  # nccl reduces CUDA tensors only
        late = torch.tensor(float(time.perf_counter() - start > self.max_time), device=device)
        if world > 1:
            import torch.distributed as dist

            dist.all_reduce(late, op=dist.ReduceOp.MAX)
        return bool(late.item() > 0)

    # -- validation --------------------------------------------------------------------------------------

    @torch.no_grad()
    def validate(self, pairs: Sequence[Any]) -> dict[str, float]:
        """Registration recall and median errors on ``pairs`` (RRE < ``validation_rre``, RTE < ``validation_rte``).

        A pair the network cannot process counts as a failure (identity pose). Returns
        ``{"val_recall", "val_rre_median", "val_rte_median"}``.
        """
        self.model.eval()
        rre, rte = [], []
        for i, pair in enumerate(pairs):
            try:
                inputs, _ = self._prepare(pair, _seed(self.random_state, 10**9 + i))
                T = self.model(inputs).transform.double().cpu().numpy()
            except ValueError:
                T = np.eye(4)
            rre.append(float(rotation_error(T, pair.T_target_source)))
            rte.append(float(translation_error(T, pair.T_target_source)))
        rre_a, rte_a = np.asarray(rre), np.asarray(rte)
        ok = (rre_a < self.validation_rre) & (rte_a < self.validation_rte)
        return {"val_recall": float(ok.mean()) if len(ok) else float("nan"),
                "val_rre_median": float(np.median(rre_a)) if len(ok) else float("nan"),
                "val_rte_median": float(np.median(rte_a)) if len(ok) else float("nan")}

    # -- the loop ----------------------------------------------------------------------------------------

    def fit(self, train: Sequence[Any], validation: Sequence[Any] | None = None, *, resume: bool = False
            ) -> list[dict[str, float]]:
        """Train on ``train`` (a sequence of pairs with ground truth); returns the per-epoch history.

        Args:
            train: :class:`~pcreg.data.RegistrationPair` sequence (``set_epoch(e)`` is called when it has one).
            validation: pairs for the per-epoch validation recall (rank 0), or None.
            resume: continue from ``checkpoint_dir/last.pt`` when it exists (a new run when it does not).

        Returns:
            The history: one dict per finished epoch (mean loss terms and ``total``, ``epoch``, ``steps``,
            ``lr``, ``seconds`` (the epoch's training-step time, summed over the chunks of a resumed run),
            ``teacher_forced``, and ``val_recall`` / ``val_rre_median`` /
            ``val_rte_median`` with ``validation``).

        Raises:
            ValueError: no pairs; a pair without ``T_target_source``; ``resume`` without ``checkpoint_dir``;
                a checkpoint of another configuration or training recipe; too many unusable pairs in a row.
            TypeError: ``resume`` is not a bool.
        """
        if len(train) == 0:
            raise ValueError("train has no pairs")
        if check_bool(resume, "resume"):
            self._resume()
        rank, world = _distributed()
        net: nn.Module = _LossModule(self.model, self.criterion)
        if world > 1:
            from torch.nn.parallel import DistributedDataParallel

            net = DistributedDataParallel(net, find_unused_parameters=True)
        with thread_limit(self.num_threads):
            prefetcher = StepPrefetcher(numba_threads=self.num_threads) if self.prefetch else None
            try:
                return self._fit(net, train, validation, rank, world, prefetcher)
            finally:
                if prefetcher is not None:
                    prefetcher.close()

    def _fit(self, net: nn.Module, train: Sequence[Any], validation: Sequence[Any] | None, rank: int, world: int,
             prefetcher: StepPrefetcher | None) -> list[dict[str, float]]:
        start = time.perf_counter()
        st = self.state
        balance = world > 1 and self.balance_ranks and not hasattr(train, "set_epoch")
        sizes = None  # the pairs' point counts, read once per fit when balancing
        while st.epoch < self.recipe.epochs:
            if hasattr(train, "set_epoch"):
                train.set_epoch(st.epoch)
            order = np.random.default_rng(_seed(self.random_state, st.epoch)).permutation(len(train))
            if len(order) < world:
                raise ValueError(f"{len(train)} training pairs cannot be split over {world} processes")
            if balance and sizes is None:
                sizes = self._pair_sizes(train, rank, world)
            mine = rank_split(order, world, sizes)[:, rank]
            if self.recipe.max_steps_per_epoch is not None:
                mine = mine[: self.recipe.max_steps_per_epoch]
            teacher = st.epoch < self.recipe.pretrain_epochs
            bar = None
            if self.verbose and rank == 0:
                from tqdm.auto import tqdm

                bar = tqdm(total=len(mine), initial=st.position, desc=f"epoch {st.epoch + 1}/{self.recipe.epochs}",
                           unit="pair", leave=False)
            while st.position < len(mine):
                t_step = time.perf_counter()
                prepared = None
                if prefetcher is not None:
                    # the inputs of this step (prefetched during the previous one, or prepared now), then the next
                    # step's in the background: both are functions of (epoch order, position, step) only
                    prepared = prefetcher.take((st.epoch, st.position, st.global_step), self._prepare_step,
                                               train, mine, st.position, st.global_step, teacher)
                    if st.position + 1 < len(mine) and prefetch_supported():  # never into the next epoch
                        prefetcher.submit((st.epoch, st.position + 1, st.global_step + 1), self._prepare_step,
                                          train, mine, st.position + 1, st.global_step + 1, teacher)
                terms = self._step(net, train, mine, st.position, teacher, prepared)
                st.position += 1
                st.global_step += 1
                for k, v in terms.items():
                    st.running[k] = st.running.get(k, 0.0) + (v if math.isfinite(v) else 0.0)
                st.running["_count"] = st.running.get("_count", 0.0) + 1
                # the epoch's step time, carried by the checkpoint across a kill and resume
                st.running["_seconds"] = st.running.get("_seconds", 0.0) + time.perf_counter() - t_step
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{terms['total']:.3f}", teacher=teacher)
                every = self.recipe.lr_step_iterations
                if every is not None and st.position % every == 0:  # the authors' extra step within an epoch
                    self.scheduler.step()
                if st.global_step % self.checkpoint_every == 0:
                    self.save()
                if self._out_of_time(start, world):
                    self.stopped_early = True
                    self.save()
                    if bar is not None:
                        bar.close()
                    logger.info("max_time reached at epoch %d, step %d: checkpoint written", st.epoch,
                                st.global_step)
                    return st.history
            if bar is not None:
                bar.close()
            count = max(st.running.pop("_count", 1.0), 1.0)
            seconds = st.running.pop("_seconds", 0.0)
            record = {k: st.running.get(k, 0.0) / count for k in (*LOSS_TERMS, "total")}
            record.update(epoch=float(st.epoch + 1), steps=float(st.global_step), lr=self.optimizer.param_groups[0]["lr"],
                          seconds=seconds, teacher_forced=float(teacher))
            if validation is not None and rank == 0:
                record.update(self.validate(validation))
            with warnings.catch_warnings():  # a run resumed at an epoch end has not stepped the optimizer yet
                warnings.filterwarnings("ignore", message=r"Detected call of `lr_scheduler\.step\(\)`")
                self.scheduler.step()
            st.history.append(record)
            st.epoch += 1
            st.position = 0
            st.running = {}
            if rank == 0 and self.on_epoch_end is not None:
                self.on_epoch_end(self, record)
            self.save()
        return st.history


def as_recipe(recipe: Any) -> TrainingRecipe:
    """A :class:`TrainingRecipe` from a recipe, a name of :data:`RECIPES`, a dict of fields, or None (defaults).

    Raises:
        TypeError: any other kind of value.
    """
    if recipe is None:
        return TrainingRecipe()
    if isinstance(recipe, TrainingRecipe):
        return recipe
    if isinstance(recipe, str):
        return TrainingRecipe.preset(recipe)
    if isinstance(recipe, dict):
        return TrainingRecipe.from_dict(recipe)
    raise TypeError(f"recipe must be a TrainingRecipe, a recipe name or a dict of its fields, got "
                    f"{type(recipe).__name__}")


def _differences(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        x, y = a.get(k), b.get(k)
        if isinstance(x, dict) and isinstance(y, dict):
            out += _differences(x, y, f"{prefix}{k}.")
        elif x != y:
            out.append(prefix + k)
    return out


def _checkpoint_settings(ckpt: dict[str, Any]) -> tuple[Any, TrainingRecipe, int | None]:
    """The model configuration (None when unreadable), recipe and seed a checkpoint was written with.

    Checkpoints of format 1 hold the flat configuration and a recipe dict with the Trainer's former
    arguments; they are converted (their loss name, teacher-forcing threshold and pre-training epochs came
    from the flat configuration).
    """
    from ..models.config import MTPCRConfig, is_legacy_config, legacy_config

    raw = ckpt.get("config") or {}
    recipe = dict(ckpt.get("recipe") or {})
    try:
        if is_legacy_config(raw):
            config, from_config = legacy_config(raw)
        else:
            config, from_config = MTPCRConfig.from_dict(raw), {}
    except (TypeError, ValueError):
        config, from_config = None, {}
    if ckpt.get("format") == CHECKPOINT_FORMAT:
        seed = ckpt.get("random_state")
        return config, TrainingRecipe.from_dict(recipe), seed
    seed = recipe.pop("random_state", None)
    if recipe.get("pretrain_epochs") is None:
        recipe.pop("pretrain_epochs", None)
    fields = {**from_config, **recipe}
    return config, TrainingRecipe(**{k: v for k, v in fields.items() if k in TrainingRecipe.field_names()}), seed
