"""Error and warning classes of pcreg.

Every error subclasses the builtin a caller would naturally catch (``ValueError``, ``TypeError``), so
``except ValueError`` keeps working for code that does not know pcreg's own classes. :func:`error_message` and
:func:`describe_error` give an error as the one line that the command line and the reports show.
"""

from __future__ import annotations

__all__ = [
    "PcregWarning",
    "ConvergenceWarning",
    "NotFittedError",
    "DegenerateInputError",
    "UnsafePickleError",
    "error_message",
    "describe_error",
]


def error_message(exc: BaseException) -> str:
    """The first line of an error's message, or its type's name when the message is empty.

    Examples:
        >>> error_message(ValueError("bad voxel_size\\nsecond line"))
        'bad voxel_size'
        >>> error_message(KeyError())
        'KeyError'
    """
    return _first_line(exc) or type(exc).__name__


def describe_error(exc: BaseException) -> str:
    """``"TypeName: first line of the message"`` (the type's name alone when the message is empty).

    Examples:
        >>> describe_error(ValueError("a cloud has 1 points\\nmore"))
        'ValueError: a cloud has 1 points'
        >>> describe_error(RuntimeError())
        'RuntimeError'
    """
    first = _first_line(exc)
    return f"{type(exc).__name__}: {first}" if first else type(exc).__name__


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else ""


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
