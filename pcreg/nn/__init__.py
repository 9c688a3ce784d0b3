"""Torch layers of pcreg (importing this package imports torch).

- :mod:`pcreg.nn.scan`: the selective scan (reference loop, fused numba kernels, mamba-ssm's CUDA kernel).
- :mod:`pcreg.nn.mamba`: Mamba mixer, block and the serialized-superpoint encoder.
- :mod:`pcreg.nn.attention`: multi-head, geometric (GeoTransformer), linear and CAST's sparse attentions.
- :mod:`pcreg.nn.hybrid`: the coarse-matching blocks of MT-PCR and of its ablations.
- :mod:`pcreg.nn.kpconv`, :mod:`pcreg.nn.backbone`: rigid KPConv, its blocks and the KPConv-FPN backbone.
- :mod:`pcreg.nn.flops`: FLOP counting that includes the scan and CPU fused attention.

Every layer follows its input's device and dtype; shapes are in each docstring.
"""

from . import attention, backbone, flops, hybrid, kpconv, mamba, scan
from .attention import *  # noqa: F401,F403
from .backbone import *  # noqa: F401,F403
from .flops import *  # noqa: F401,F403
from .hybrid import *  # noqa: F401,F403
from .kpconv import *  # noqa: F401,F403
from .mamba import *  # noqa: F401,F403
from .scan import *  # noqa: F401,F403

__all__ = [*scan.__all__, *mamba.__all__, *attention.__all__, *hybrid.__all__, *kpconv.__all__, *backbone.__all__,
           *flops.__all__]
