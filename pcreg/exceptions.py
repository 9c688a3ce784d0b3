"""Error and warning classes of pcreg.

Every error subclasses the builtin a caller would naturally catch (``ValueError``, ``TypeError``), so
``except ValueError`` keeps working for code that does not know pcreg's own classes.
"""

from __future__ import annotations

__all__ = [
    "PcregWarning",
    "ConvergenceWarning",
    "NotFittedError",
    "DegenerateInputError",
    "UnsafePickleError",
]


class PcregWarning(UserWarning):
    """Base class of the warnings pcreg emits."""


class ConvergenceWarning(PcregWarning):
    """An iterative algorithm (RANSAC, ICP, training) stopped without meeting its criterion."""


class NotFittedError(ValueError, AttributeError):
    """A learned estimator was used before ``fit`` (or ``load``) gave it its fitted state."""


class DegenerateInputError(ValueError):
    """The input is well formed but geometrically degenerate for the requested operation.

    Example: Kabsch on collinear points, where the rotation about the line is undetermined.
    """


class UnsafePickleError(ValueError):
    """A pickle referenced a global outside the data-only allow-list (it could run code): it was not loaded.

    Raised by :func:`pcreg.data.load_pickle` and :func:`pcreg.data.load_pth`; the message names the global.
    """
