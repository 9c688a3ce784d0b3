"""Numpy/torch interoperability: take an array of either kind, compute in numpy, give back the input's kind.

Components accept numpy arrays and torch tensors and return the kind they got, on the same device. The
numba kernels work on numpy; :func:`to_numpy` records where the input came from and :meth:`ArrayKind.wrap`
puts a numpy result back there.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["ArrayKind", "is_tensor", "to_numpy"]


def is_tensor(x: Any) -> bool:
    """True if ``x`` is a ``torch.Tensor`` (without importing torch when it is not loaded)."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


@dataclass(frozen=True)
class ArrayKind:
    """Where an input array came from: numpy, or a torch tensor on ``device``."""

    torch: bool = False
    device: Any = None

    @classmethod
    def of(cls, *arrays: Any) -> ArrayKind:
        """The kind of the first tensor among ``arrays`` (None entries allowed), numpy when there is none."""
        first = next((x for x in arrays if is_tensor(x)), None)
        return cls(torch=True, device=first.device) if first is not None else cls()

    def wrap(self, array: np.ndarray):
        """Return ``array`` as the kind recorded here (a tensor on the same device, or numpy as is)."""
        if not self.torch:
            return array
        import torch

        return torch.from_numpy(np.ascontiguousarray(array)).to(self.device)


def to_numpy(x: Any) -> tuple[Any, ArrayKind]:
    """Return ``(numpy view or copy of x, kind of x)``. Non-arrays pass through for validation to judge.

    Tensors are detached and copied to the host; a tensor that requires grad is fine here because the
    functions that use this helper are not differentiable (the differentiable ones stay in torch).
    """
    if is_tensor(x):
        return x.detach().cpu().numpy(), ArrayKind(torch=True, device=x.device)
    return x, ArrayKind()
