"""The sequence protocol shared by every pair dataset of :mod:`pcreg.data`."""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..validation import check_random_state
from .pair import RegistrationPair


class PairSequence(Sequence):
    """Base of the pair datasets: integer (negative too) and slice indexing over ``_make_pair(i)``.

    Subclasses implement ``__len__`` and ``_make_pair(i)`` for ``0 <= i < len(self)``.
    """

    def _make_pair(self, i: int) -> RegistrationPair:  # pragma: no cover - abstract
        raise NotImplementedError

    def __getitem__(self, index: Any) -> Any:
        n = len(self)
        if isinstance(index, slice):
            return [self._make_pair(i) for i in range(*index.indices(n))]
        if isinstance(index, bool) or not isinstance(index, (numbers.Integral, np.integer)):
            raise TypeError(f"{type(self).__name__} indices must be integers or slices, got {type(index).__name__}")
        i = int(index)
        if not -n <= i < n:
            raise IndexError(f"pair index {i} is out of range for {type(self).__name__} of {n} pairs")
        return self._make_pair(i % n)


def _seed_of(random_state: Any) -> int:
    """An integer seed fixed at construction (None: fresh entropy), so every item is reproducible on its own."""
    if isinstance(random_state, (numbers.Integral, np.integer)) and not isinstance(random_state, bool):
        check_random_state(random_state)  # rejects negative seeds
        return int(random_state)
    if random_state is None:
        return int(np.random.SeedSequence().entropy)
    return int(check_random_state(random_state).integers(2**63))
