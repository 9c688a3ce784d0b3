"""Registrators: estimator objects with ``fit`` / ``register`` / ``predict`` / ``score`` / ``save``.

See :class:`BaseRegistrator` for the contract every method follows. :class:`MTPCRRegistrator` (the learned
MT-PCR) loads lazily: it imports torch.
"""

from typing import TYPE_CHECKING

from .base import BaseRegistrator, RegistrationResult, as_points, load
from .classical import FPFHDescription, FPFHRansacRegistrator, ICPRegistrator
from .evaluation import EVALUATION_CONVENTIONS, EvaluationConvention, EvaluationReport, evaluate
from .pipeline import RegistrationPipeline
from .voting import VotingRegistrator

if TYPE_CHECKING:
    from .learned import MTPCRRegistrator

__all__ = [
    "BaseRegistrator",
    "RegistrationResult",
    "RegistrationPipeline",
    "VotingRegistrator",
    "FPFHRansacRegistrator",
    "FPFHDescription",
    "ICPRegistrator",
    "MTPCRRegistrator",
    "EvaluationReport",
    "EvaluationConvention",
    "EVALUATION_CONVENTIONS",
    "evaluate",
    "as_points",
    "load",
]


def __getattr__(name: str):
    if name == "MTPCRRegistrator":
        from .learned import MTPCRRegistrator

        return MTPCRRegistrator
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
