"""Start PyTorch's distributed engine from the environment ``torchrun`` sets."""

from __future__ import annotations

import os

import torch

__all__ = ["init_distributed"]


def init_distributed(backend: str | None = None) -> tuple[int, int]:
    """Initialise ``torch.distributed`` when launched by ``torchrun`` (``WORLD_SIZE`` > 1); returns (rank, world).

    Args:
        backend: ``"gloo"`` (CPU) or ``"nccl"`` (GPUs); None picks nccl when CUDA is available, gloo otherwise.

    Without ``torchrun`` (no ``WORLD_SIZE`` or 1) nothing happens and ``(0, 1)`` is returned; an already
    initialised process group is reused.

    Examples:
        >>> init_distributed()  # a plain process
        (0, 1)
    """
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    if backend is None:
        backend = "nccl" if torch.cuda.is_available() else "gloo"
    if backend not in ("gloo", "nccl"):
        raise ValueError(f"backend must be 'gloo' or 'nccl', got {backend!r}")
    dist.init_process_group(backend=backend)
    if backend == "nccl":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    return dist.get_rank(), dist.get_world_size()
