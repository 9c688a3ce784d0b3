"""Assembled networks.

- :mod:`pcreg.models.mtpcr`: MT-PCR (:class:`~pcreg.models.mtpcr.MTPCR`), its configuration
  (:class:`~pcreg.models.mtpcr.MTPCRConfig`, presets ``"3dmatch"``, ``"kitti"``, ``"cpu-small"``), its
  prepared inputs and its output.

Importing this package imports torch.
"""

from .mtpcr import CONFIG_PRESETS, MTPCR, MTPCRConfig, MTPCRInputs, MTPCROutput

__all__ = ["MTPCR", "MTPCRConfig", "MTPCRInputs", "MTPCROutput", "CONFIG_PRESETS"]
