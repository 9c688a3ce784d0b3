"""Torch layers of pcreg (importing this package imports torch).

- :mod:`pcreg.nn.scan`: the selective scan (reference loop, fused numba kernels, mamba-ssm's CUDA kernel).
- :mod:`pcreg.nn.mamba`: Mamba mixer, block and the serialized-superpoint encoder.
- :mod:`pcreg.nn.attention`: multi-head, geometric (GeoTransformer), linear and CAST's sparse attentions.
- :mod:`pcreg.nn.hybrid`: the coarse-matching blocks of MT-PCR and of its ablations.
- :mod:`pcreg.nn.kpconv`, :mod:`pcreg.nn.backbone`: rigid KPConv, its blocks and the KPConv-FPN backbone.
- :mod:`pcreg.nn.keypoints`: the keypoint detector (position, uncertainty, descriptor per node).
- :mod:`pcreg.nn.matching`: dual softmax, mutual nearest, compatibility confidence, keypoint and fine matching.
- :mod:`pcreg.nn.compatibility`: the compatibility-graph outlier filter.
- :mod:`pcreg.nn.coarse`: the spot-guided coarse matcher of MT-PCR.
- :mod:`pcreg.nn.flops`: FLOP counting that includes the scan and CPU fused attention.

Every layer follows its input's device and dtype; shapes are in each docstring.
"""

from . import attention, backbone, coarse, compatibility, flops, hybrid, keypoints, kpconv, mamba, matching, scan
from .attention import *  # noqa: F401,F403
from .backbone import *  # noqa: F401,F403
from .coarse import *  # noqa: F401,F403
from .compatibility import *  # noqa: F401,F403
from .flops import *  # noqa: F401,F403
from .hybrid import *  # noqa: F401,F403
from .keypoints import *  # noqa: F401,F403
from .kpconv import *  # noqa: F401,F403
from .mamba import *  # noqa: F401,F403
from .matching import *  # noqa: F401,F403
from .scan import *  # noqa: F401,F403

__all__ = [*scan.__all__, *mamba.__all__, *attention.__all__, *hybrid.__all__, *kpconv.__all__, *backbone.__all__,
           *keypoints.__all__, *matching.__all__, *compatibility.__all__, *coarse.__all__, *flops.__all__]
