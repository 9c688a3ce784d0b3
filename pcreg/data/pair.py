"""The pair type every dataset, loader and benchmark of pcreg exchanges."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..validation import check_points, check_transform

__all__ = ["RegistrationPair"]


@dataclass(frozen=True)
class RegistrationPair:
    """A source and a target cloud, with the ground-truth pose when known.

    Attributes:
        source: source points.
        target: target points.
        T_target_source: ground truth, ``target ≈ source @ R.T + t``; None when unknown.
        name: a label for reports.
        overlap: fraction of the source that overlaps the target, when known.
        extras: per-point attributes, e.g. ``{"source_intensity": (N,), "target_intensity": (M,)}``.

    Shape:
        source: (N, 3) float64. target: (M, 3) float64. T_target_source: (4, 4) float64.
    """

    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray | None = None
    name: str = ""
    overlap: float | None = None
    extras: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "source", check_points(self.source, "source"))
        object.__setattr__(self, "target", check_points(self.target, "target"))
        if self.T_target_source is not None:
            object.__setattr__(self, "T_target_source", check_transform(self.T_target_source, "T_target_source"))
