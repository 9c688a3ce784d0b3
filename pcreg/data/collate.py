"""Batches of registration pairs as packed torch tensors: :class:`PairBatch` and :func:`collate_pairs`.

The clouds of a batch of ``B`` pairs are packed into one ``(sum of sizes, 3)`` tensor, in the order
``[target_0, source_0, target_1, source_1, ...]``, with the ``(2B,)`` sizes in ``lengths``: the layout of
the packed-batch ops of :mod:`pcreg.ops` (``lengths=``) and of KPConv-style backbones. :func:`collate_pairs`
is a ``collate_fn`` for ``torch.utils.data.DataLoader``. torch is imported only when a batch is made.

Examples:
    >>> import numpy as np
    >>> from pcreg.data import RegistrationPair
    >>> from pcreg.data.collate import collate_pairs
    >>> rng = np.random.default_rng(0)
    >>> pairs = [RegistrationPair(rng.random((5, 3)), rng.random((4, 3)), np.eye(4), name=f"p{b}") for b in range(2)]
    >>> batch = collate_pairs(pairs)
    >>> batch.points.shape, batch.lengths.tolist(), batch.names
    (torch.Size([18, 3]), [4, 5, 4, 5], ('p0', 'p1'))
    >>> target, source = batch.split()[1]
    >>> bool(np.allclose(source.numpy(), pairs[1].source))
    True
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..validation import check_bool
from .pair import RegistrationPair

__all__ = ["PairBatch", "collate_pairs"]


@dataclass(frozen=True)
class PairBatch:
    """A batch of ``B`` registration pairs as packed torch tensors.

    Attributes:
        points: every cloud, packed ``[target_0, source_0, target_1, source_1, ...]``, float32.
        lengths: size of each packed cloud, int64 (``lengths[2b]`` target ``b``, ``lengths[2b + 1]`` source ``b``).
        T_target_source: ground-truth poses, float64, never NaN: the identity where ``has_pose`` is False.
        has_pose: which pairs have a ground truth, bool.
        overlaps: overlap of each pair, float64; NaN where unknown.
        names: the pairs' names.

    Shape:
        - points: (sum(lengths), 3)
        - lengths: (2B,)
        - T_target_source: (B, 4, 4)
        - has_pose, overlaps: (B,)

    Examples:
        >>> import numpy as np
        >>> from pcreg.data import RegistrationPair
        >>> from pcreg.data.collate import collate_pairs
        >>> batch = collate_pairs([RegistrationPair(np.zeros((3, 3)), np.ones((2, 3)), np.eye(4))])
        >>> batch.batch_size, batch.pair_slices()
        (1, [(slice(0, 2, None), slice(2, 5, None))])
    """

    points: Any
    lengths: Any
    T_target_source: Any
    has_pose: Any
    overlaps: Any
    names: tuple[str, ...]

    @property
    def batch_size(self) -> int:
        """Number of pairs ``B``."""
        return len(self.names)

    @property
    def device(self) -> Any:
        """The device of the tensors."""
        return self.points.device

    def pair_slices(self) -> list[tuple[slice, slice]]:
        """Row slices of ``points`` holding each pair's ``(target, source)``.

        Returns:
            A list of ``B`` tuples ``(target slice, source slice)``.
        """
        bounds = np.concatenate([[0], np.cumsum(self.lengths.cpu().numpy())]).tolist()
        return [(slice(bounds[2 * b], bounds[2 * b + 1]), slice(bounds[2 * b + 1], bounds[2 * b + 2]))
                for b in range(self.batch_size)]

    def split(self) -> list[tuple[Any, Any]]:
        """Each pair's ``(target, source)`` points, views into ``points``.

        Returns:
            A list of ``B`` tuples of (M_b, 3) and (N_b, 3) tensors.
        """
        return [(self.points[t], self.points[s]) for t, s in self.pair_slices()]

    def to(self, device: Any, non_blocking: bool = False) -> PairBatch:
        """The batch with every tensor moved to ``device``.

        Args:
            device: a torch device or its name (``"cuda"``, ``"cpu"``).
            non_blocking: passed to ``Tensor.to``.

        Returns:
            A new :class:`PairBatch`.
        """
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        moved = {k: v.to(device, non_blocking=non_blocking) if hasattr(v, "to") else v for k, v in fields.items()}
        return PairBatch(**moved)

    def pin_memory(self) -> PairBatch:
        """The batch in pinned memory (called by a ``DataLoader`` with ``pin_memory=True``).

        Returns:
            A new :class:`PairBatch`.
        """
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return PairBatch(**{k: v.pin_memory() if hasattr(v, "pin_memory") else v for k, v in fields.items()})


def collate_pairs(pairs: Any, *, require_pose: bool = True) -> PairBatch:
    """Pack a list of :class:`RegistrationPair` into a :class:`PairBatch` (a ``DataLoader`` ``collate_fn``).

    Args:
        pairs: a non-empty sequence of pairs (a single pair counts as a batch of one).
        require_pose: if True (default), every pair must have ``T_target_source`` (training needs it);
            if False, pairs without one get the identity and ``has_pose=False``.

    Returns:
        The batch, on the CPU: points float32, lengths int64, poses and overlaps float64.

    Shape:
        - points: (sum of the 2B cloud sizes, 3), ``[target_0, source_0, target_1, source_1, ...]``
        - lengths: (2B,)
        - T_target_source: (B, 4, 4)

    Raises:
        TypeError: items that are not :class:`RegistrationPair`; ``require_pose`` not a bool.
        ValueError: an empty batch; a pair without ground truth when ``require_pose`` is True.

    Examples:
        >>> import numpy as np
        >>> from pcreg.data import RegistrationPair
        >>> from pcreg.data.collate import collate_pairs
        >>> batch = collate_pairs([RegistrationPair(np.zeros((3, 3)), np.ones((2, 3)))], require_pose=False)
        >>> batch.has_pose.tolist(), batch.overlaps.isnan().tolist()
        ([False], [True])
    """
    import torch

    require_pose = check_bool(require_pose, "require_pose")
    if isinstance(pairs, RegistrationPair):
        pairs = [pairs]
    try:
        pairs = list(pairs)
    except TypeError:
        raise TypeError(f"pairs must be a list of RegistrationPair, got {type(pairs).__name__}") from None
    if not pairs:
        raise ValueError("pairs is empty; a batch needs at least one RegistrationPair")
    for b, pair in enumerate(pairs):
        if not isinstance(pair, RegistrationPair):
            raise TypeError(f"pairs[{b}] must be a RegistrationPair, got {type(pair).__name__}")
        if require_pose and pair.T_target_source is None:
            raise ValueError(
                f"pairs[{b}] ({pair.name!r}) has no T_target_source; training batches need ground truth: drop such "
                "pairs or pass require_pose=False (they then get the identity and has_pose=False)"
            )
    clouds = [c for pair in pairs for c in (pair.target, pair.source)]
    points = torch.from_numpy(np.concatenate(clouds, axis=0).astype(np.float32))
    lengths = torch.tensor([c.shape[0] for c in clouds], dtype=torch.int64)
    poses = np.stack([np.eye(4) if p.T_target_source is None else p.T_target_source for p in pairs])
    has_pose = torch.tensor([p.T_target_source is not None for p in pairs], dtype=torch.bool)
    overlaps = torch.tensor([np.nan if p.overlap is None else float(p.overlap) for p in pairs], dtype=torch.float64)
    return PairBatch(
        points=points,
        lengths=lengths,
        T_target_source=torch.from_numpy(poses.astype(np.float64)),
        has_pose=has_pose,
        overlaps=overlaps,
        names=tuple(p.name for p in pairs),
    )
