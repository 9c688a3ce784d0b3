"""Training losses of MT-PCR (CAST's loss terms): one function and one ``nn.Module`` per term, and the total.

- :mod:`pcreg.losses.labels`: ground-truth labels built from geometry and ``T_target_source`` (no gradient):
  :func:`node_overlap`, :func:`matching_weights`, :func:`candidate_labels`.
- :mod:`pcreg.losses.terms`: :func:`probabilistic_chamfer_loss`, :func:`matching_nll_loss`,
  :func:`spot_matching_loss`, :func:`overlap_head_loss`, :func:`coarse_matching_loss`, :func:`descriptor_loss`,
  :func:`correspondence_loss`, :func:`inlier_loss`, :func:`pose_loss` and their modules.
- :mod:`pcreg.losses.total`: :class:`LossConfig`, :data:`LOSS_PRESETS` and :class:`MTPCRLoss`.

Importing this package imports torch. Every term follows its inputs' device and dtype (float64 works).

Examples:
    >>> import torch
    >>> from pcreg.losses import node_overlap
    >>> node_overlap(torch.zeros(1, 3), torch.tensor([[0.075, 0.0, 0.0]]), torch.eye(4), sigma=0.075)
    tensor([[0.3125]])
"""

from . import labels, terms, total
from .labels import *  # noqa: F401,F403
from .terms import *  # noqa: F401,F403
from .total import *  # noqa: F401,F403

__all__ = [*labels.__all__, *terms.__all__, *total.__all__]
