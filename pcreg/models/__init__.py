"""Assembled networks and their configuration trees.

- :mod:`pcreg.models.mtpcr`: MT-PCR (:class:`~pcreg.models.mtpcr.MTPCR`), its prepared inputs and its output.
- :mod:`pcreg.models.config`: the configuration tree (:class:`~pcreg.models.config.MTPCRConfig` with the
  sections :class:`~pcreg.nn.backbone.BackboneConfig`, :class:`~pcreg.models.config.CoarseConfig`,
  :class:`~pcreg.models.config.KeypointConfig`, :class:`~pcreg.models.config.FineConfig`,
  :class:`~pcreg.models.config.InferenceConfig`) and its presets (:data:`~pcreg.models.config.PRESETS`).
- :mod:`pcreg.models.upstream`: the authors' checkpoints (MT-PCR, CAST) read and mapped onto the
  upstream-exact presets (:func:`~pcreg.models.upstream.load_upstream`, ``MTPCR.from_upstream``).

Importing this package imports torch.
"""

from ..nn.backbone import BackboneConfig
from .config import (
    KEYPOINT_NODE_RADIUS_3DMATCH,
    KEYPOINT_NODE_RADIUS_KITTI,
    PRESETS,
    CoarseConfig,
    FineConfig,
    InferenceConfig,
    KeypointConfig,
    MTPCRConfig,
)
from .mtpcr import MTPCR, MTPCRInputs, MTPCROutput
from .upstream import UNUSED_BY_DESIGN, UPSTREAM_PRESETS, load_upstream

__all__ = ["MTPCR", "MTPCRConfig", "MTPCRInputs", "MTPCROutput", "PRESETS", "BackboneConfig",
           "CoarseConfig", "KeypointConfig", "FineConfig", "InferenceConfig", "KEYPOINT_NODE_RADIUS_3DMATCH",
           "KEYPOINT_NODE_RADIUS_KITTI", "UPSTREAM_PRESETS", "UNUSED_BY_DESIGN", "load_upstream"]
