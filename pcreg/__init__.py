"""pcreg: rigid point cloud registration (MT-PCR and classical baselines) in scikit style.

Subpackages are imported lazily, so ``import pcreg`` stays fast; ``pcreg.serialization`` and friends load
on first use.

Example:
    >>> import pcreg
    >>> pair = pcreg.data.load_lidar_pair()
    >>> pair.source.shape
    (69792, 3)
"""

from __future__ import annotations

import importlib

from ._version import __version__

__all__ = [
    "__version__",
    "data",
    "exceptions",
    "geometry",
    "metrics",
    "ops",
    "serialization",
    "solvers",
    "validation",
]

_SUBMODULES = frozenset(__all__) - {"__version__"}


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module 'pcreg' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | _SUBMODULES)
