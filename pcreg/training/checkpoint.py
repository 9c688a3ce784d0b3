"""Atomic, pickle-free checkpoints.

A checkpoint is one file written by ``torch.save`` into a temporary file beside the destination and moved
into place with ``os.replace``, so a run killed while saving leaves the previous checkpoint intact. It is
read back with ``torch.load(weights_only=True)``: only tensors and plain Python containers, strings and
numbers, never arbitrary objects.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch

__all__ = ["save_checkpoint", "load_checkpoint"]


def save_checkpoint(state: dict[str, Any], path: str | os.PathLike) -> Path:
    """Write ``state`` to ``path`` atomically (parent folders are created).

    Args:
        state: tensors, numbers, strings, and lists / tuples / dicts of them (state dicts of modules and
            optimizers qualify).
        path: destination file.

    Returns:
        The path written.

    Examples:
        >>> import tempfile, torch
        >>> from pathlib import Path
        >>> p = save_checkpoint({"step": 3, "w": torch.ones(2)}, Path(tempfile.mkdtemp()) / "last.pt")
        >>> load_checkpoint(p)["step"]
        3
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return target


def load_checkpoint(path: str | os.PathLike, map_location: Any = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` (``weights_only=True``: no code runs).

    Args:
        path: a file written by :func:`save_checkpoint`.
        map_location: where tensors go (``torch.load``'s ``map_location``; default the CPU).

    Returns:
        The saved dict.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is not a pcreg checkpoint (unreadable or refused by the safe loader).

    Examples:
        >>> import tempfile, torch
        >>> from pathlib import Path
        >>> p = save_checkpoint({"w": torch.zeros(3)}, Path(tempfile.mkdtemp()) / "c.pt")
        >>> load_checkpoint(p)["w"].shape
        torch.Size([3])
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint {str(p)!r} does not exist")
    try:
        state = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, EOFError...
        raise ValueError(f"{str(p)!r} is not a readable pcreg checkpoint: {exc}") from exc
    if not isinstance(state, dict):
        raise ValueError(f"{str(p)!r} holds a {type(state).__name__}, not a checkpoint dict")
    return state
