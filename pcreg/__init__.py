"""pcreg: rigid point cloud registration (MT-PCR and classical baselines) in scikit style.

Subpackages and the estimators are imported lazily, so ``import pcreg`` stays fast; ``pcreg.serialization``,
``pcreg.FPFHRansacRegistrator`` and friends load on first use.

Examples:
    >>> import pcreg
    >>> pair = pcreg.data.load_lidar_pair()
    >>> pair.source.shape
    (69792, 3)
"""

from __future__ import annotations

import importlib

from ._version import __version__

_SUBMODULES = frozenset(
    {"data", "exceptions", "features", "geometry", "io", "losses", "metrics", "models", "nn", "ops", "registration",
     "serialization", "solvers", "training", "validation", "viz"}
)
# Estimators, their result, loading and evaluation, re-exported from pcreg.registration.
_ESTIMATORS = frozenset(
    {"BaseRegistrator", "FPFHRansacRegistrator", "ICPRegistrator", "MTPCRRegistrator", "RegistrationPipeline",
     "RegistrationResult", "VotingRegistrator", "evaluate", "load"}
)

__all__ = ["__version__", *sorted(_ESTIMATORS), *sorted(_SUBMODULES)]


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    if name in _ESTIMATORS:
        return getattr(importlib.import_module(f"{__name__}.registration"), name)
    raise AttributeError(f"module 'pcreg' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | _SUBMODULES | _ESTIMATORS)
