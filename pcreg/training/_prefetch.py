"""Helpers of the training loop: the next step's inputs prepared in a background thread; thread settings.

:class:`StepPrefetcher` runs the preparation of one training step (fetching the pair from the dataset,
:meth:`~pcreg.models.MTPCR.preprocess` with the step's seed, the teacher-forcing mask) in one worker thread
while the current step trains. What it computes depends only on the step's key (epoch, position, global
step) and on the data, never on the model's weights, so a prefetched step gets exactly the inputs the
plain loop would compute for it. The numba kernels of the preprocessing release the GIL, so the worker
runs on the second core while torch runs the step on the first.

:func:`thread_limit` pins torch's intra-op threads and the calling thread's numba threads for the
duration of a run and restores them afterwards.
"""

from __future__ import annotations

import contextlib
import logging
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable, Hashable, Iterator

__all__ = ["StepPrefetcher", "thread_limit", "prefetch_supported"]

logger = logging.getLogger(__name__)


def prefetch_supported() -> bool:
    """Whether numba's threading layer lets two threads launch parallel kernels at the same time.

    The ``workqueue`` layer (numba's fallback when neither OpenMP nor TBB loads) is not thread-safe: the
    training step (selective scan) and the preprocessing (neighbour searches) must then not overlap. False
    until the layer is known (numba picks it at the first parallel kernel, which the first step runs).
    """
    import numba

    try:
        return numba.threading_layer() != "workqueue"
    except ValueError:  # no parallel kernel has run yet
        return False


class StepPrefetcher:
    """Prepare the next training step in one background thread (at most one step ahead).

    Args:
        numba_threads: numba threads of the worker thread (None: numba's default).

    Use :meth:`submit` for the step after the current one, then :meth:`take` when it comes; a step that
    was not submitted (the first of an epoch, one after a resume) is prepared at :meth:`take` in the
    calling thread. An exception of the preparation is raised by :meth:`take` of that step, as the plain
    loop would have raised it there.
    """

    def __init__(self, numba_threads: int | None = None) -> None:
        self._numba_threads = numba_threads
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="pcreg-prefetch",
                                            initializer=self._init_worker)
        self._pending: tuple[Hashable, Future] | None = None

    def _init_worker(self) -> None:
        if self._numba_threads is not None:
            import numba

            numba.set_num_threads(max(1, min(self._numba_threads, numba.config.NUMBA_NUM_THREADS)))

    def submit(self, key: Hashable, fn: Callable[..., Any], *args: Any) -> None:
        """Start computing ``fn(*args)`` for the step ``key`` (replacing a pending one never taken)."""
        self._discard()
        self._pending = (key, self._executor.submit(fn, *args))

    def take(self, key: Hashable, fn: Callable[..., Any], *args: Any) -> Any:
        """The result of step ``key``: the prefetched one (waiting for it), else ``fn(*args)`` now."""
        if self._pending is not None and self._pending[0] == key:
            future = self._pending[1]
            self._pending = None
            return future.result()
        self._discard()
        return fn(*args)

    def _discard(self) -> None:
        if self._pending is not None:
            _, future = self._pending
            self._pending = None
            if not future.cancel():
                with contextlib.suppress(Exception):  # its error belongs to a step that will not run
                    future.result()

    def close(self) -> None:
        """Drop a pending step and stop the worker thread."""
        self._discard()
        self._executor.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> StepPrefetcher:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


@contextlib.contextmanager
def thread_limit(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads and ``n`` numba threads (this thread), then restore.

    ``n=None`` changes nothing.
    """
    if n is None:
        yield
        return
    import numba
    import torch

    old_torch, old_numba = torch.get_num_threads(), numba.get_num_threads()
    torch.set_num_threads(n)
    numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        torch.set_num_threads(old_torch)
        numba.set_num_threads(old_numba)
