"""Data types, sample data and pair generators.

- :class:`RegistrationPair`: the (source, target, ground truth) type every dataset yields.
- :func:`load_lidar_pair`: the bundled real LiDAR pair.
- :class:`ScanPairs`: seeded partial-view pairs cut from any real scan; :func:`overlap_ratio`.

The pair generators load lazily (they need the numba kernels of :mod:`pcreg.ops`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .pair import RegistrationPair
from .samples import SAMPLES, load_lidar_pair, sample_path

if TYPE_CHECKING:
    from .scan_pairs import ScanPairs, overlap_ratio

__all__ = ["RegistrationPair", "SAMPLES", "load_lidar_pair", "sample_path", "ScanPairs", "overlap_ratio"]

_LAZY = {"ScanPairs": "scan_pairs", "overlap_ratio": "scan_pairs"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
