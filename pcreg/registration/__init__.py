"""Registrators: estimator objects with ``fit`` / ``register`` / ``predict`` / ``score`` / ``save``.

See :class:`BaseRegistrator` for the contract every method follows.
"""

from .base import BaseRegistrator, RegistrationResult, as_points, load
from .classical import FPFHRansacRegistrator, ICPRegistrator
from .pipeline import RegistrationPipeline

__all__ = [
    "BaseRegistrator",
    "RegistrationResult",
    "RegistrationPipeline",
    "FPFHRansacRegistrator",
    "ICPRegistrator",
    "as_points",
    "load",
]
