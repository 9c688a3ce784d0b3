"""Space-filling-curve serialization of point clouds: Morton (Z-order) and Hilbert codes, axis orders.

Quantize points to an integer grid, encode each cell as an int64 code along a curve, and sort: points that
are close in space end up close in the sequence, which is what the Mamba and windowed-attention layers of
MT-PCR consume. Kernels are numba-compiled; numpy and torch inputs both work and come back as their own kind.
Codes match Pointcept (PTv3) bit for bit for "z", "z-trans", "hilbert" and "hilbert-trans".

Example:
    >>> import numpy as np
    >>> from pcreg.serialization import serialize
    >>> pts = np.random.default_rng(0).random((500, 3))
    >>> s = serialize(pts, order="hilbert", depth=10)
    >>> s.order.shape
    (1, 500)
"""

from .core import (
    MAX_DEPTH,
    ORDERS,
    Quantization,
    Serialization,
    decode,
    encode,
    hilbert_decode,
    hilbert_encode,
    morton_decode,
    morton_encode,
    quantize,
    serialize,
)

__all__ = [
    "MAX_DEPTH",
    "ORDERS",
    "Quantization",
    "Serialization",
    "decode",
    "encode",
    "hilbert_decode",
    "hilbert_encode",
    "morton_decode",
    "morton_encode",
    "quantize",
    "serialize",
]
