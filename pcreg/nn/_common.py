"""Private helpers shared by the modules of :mod:`pcreg.nn`: the tensor check, the norms, the feed-forward and the
tensor-to-numpy view of the kernel wrappers."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..validation import check_option

_NORMS = ("layernorm", "rmsnorm")
"""Accepted ``norm`` of :func:`_make_norm` (and of the Mamba layers)."""


_LIBRARY = torch.library.Library("pcreg", "DEF")  # the operators of pcreg's numba kernels


def cpu_op(qualname: str):
    """Decorator: the type-annotated function as the CPU kernel of a new torch operator ``qualname``
    (``"pcreg::name"``; schema inferred from the annotations, as ``torch.library.custom_op`` does), returned
    as its ``OpOverload``; add ``torch.library.register_fake`` / ``register_autograd`` to it.

    Unlike ``torch.library.custom_op``, a call does not pass through torch's dynamo guard, whose first use
    imports ``torch._dynamo`` (about 2 s of a cold start on a CPU machine).
    """
    def define(fn):
        torch.library.define(qualname, torch.library.infer_schema(fn, mutates_args=()), lib=_LIBRARY)
        torch.library.impl(qualname, "CPU", fn, lib=_LIBRARY)
        namespace, name = qualname.split("::")
        return getattr(getattr(torch.ops, namespace), name).default

    return define


def _np(x: Tensor) -> np.ndarray:
    """A C-contiguous numpy view (a copy when needed) of a CPU tensor, for the numba kernels."""
    return x.detach().contiguous().numpy()


def _shape(x: Any) -> str:
    """The shape of ``x`` for a message (its type name when it has none)."""
    return str(tuple(x.shape)) if hasattr(x, "shape") else type(x).__name__


def _check_tensor(x: Any, name: str, ndim: int | None = None, expected: str | None = None, *,
                  last: int | None = None, floating: bool = False) -> Tensor:
    """Check that ``x`` is a tensor (with ``ndim`` dims and last dim ``last``; real floating point with
    ``floating``) and return it. ``expected`` is the shape as the messages spell it, e.g. ``"(B, N, 3)"``.

    Raises:
        TypeError: not a tensor, or (``floating``) a complex or non-floating dtype.
        ValueError: wrong number of dims, or wrong last dim (with a hint when it looks transposed).
    """
    of_shape = f" of shape {expected}" if expected else ""
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor{of_shape}, got {type(x).__name__}; "
                        "wrap it with torch.as_tensor")
    if ndim is not None and x.ndim != ndim:
        raise ValueError(f"{name} must have shape {expected} ({ndim} dims), got shape {_shape(x)}")
    if last is not None and x.shape[-1] != last:
        hint = " (it looks transposed)" if x.ndim >= 2 and x.shape[-2] == last else ""
        raise ValueError(f"{name} must have shape {expected} with last dim {last}, got {_shape(x)}{hint}")
    if floating:
        if x.is_complex():
            raise TypeError(f"{name} must be real, got the complex dtype {x.dtype}; complex tensors are not "
                            "supported")
        if not x.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor{of_shape}, got dtype {x.dtype}; "
                            "cast it with .float()")
    return x


def _make_norm(norm: str, d_model: int, eps: float) -> nn.Module:
    """``nn.LayerNorm`` or ``nn.RMSNorm`` over the last dim (both with a learnable ``weight``; LayerNorm
    also has a ``bias``). Both add ``eps`` to the variance (the mean square) inside the square root."""
    if check_option(norm, "norm", _NORMS) == "layernorm":
        return nn.LayerNorm(d_model, eps=eps)
    return nn.RMSNorm(d_model, eps=eps)


_FFN_NAMINGS = {
    # (first linear, second linear, norm registered first): the names are the state-dict keys and the
    # registration order is the order of parameters() (hence of the optimizer state) in existing checkpoints
    "cast": ("expand", "squeeze", False),  # GeoTransformer's / CAST's AttentionOutput
    "mamba": ("fc1", "fc2", True),  # mamba-ssm's (init_mamba_weights rescales ``fc2``)
}


class _FeedForward(nn.Module):
    """Residual feed-forward over the last dim, post-norm or pre-norm.

    - post-norm (GeoTransformer's, CAST's and MT-PCR's ``AttentionOutput``):
      ``norm(x + dropout(W2 act(W1 x)))``;
    - pre-norm: ``x + dropout(W2 dropout(act(W1 norm(x))))``.

    Args:
        d_model: token width C.
        hidden: hidden width (None: ``2 * d_model``).
        dropout: dropout probability.
        activation: ``"relu"`` or ``"gelu"``.
        norm: ``"layernorm"`` or ``"rmsnorm"``.
        eps: epsilon of the norm.
        post_norm: post-norm (True) or pre-norm layout.
        naming: ``"cast"`` (``expand``, ``squeeze``, then ``norm``) or ``"mamba"`` (``norm``, then ``fc1``,
            ``fc2``): the parameter names and order of the transformer layers and of the Mamba encoder, kept
            so that their checkpoints load as they are.

    Shape:
        (..., C) -> (..., C)
    """

    def __init__(self, d_model: int, hidden: int | None = None, dropout: float = 0.0, *, activation: str = "relu",
                 norm: str = "layernorm", eps: float = 1e-5, post_norm: bool = True, naming: str = "cast") -> None:
        super().__init__()
        self.activation = check_option(activation, "activation", ("relu", "gelu"))
        first, second, norm_first = _FFN_NAMINGS[check_option(naming, "naming", tuple(_FFN_NAMINGS))]
        self._linears = (first, second)
        self.post_norm = post_norm
        hidden = 2 * d_model if hidden is None else hidden
        if norm_first:
            self.norm = _make_norm(norm, d_model, eps)
        setattr(self, first, nn.Linear(d_model, hidden))
        setattr(self, second, nn.Linear(hidden, d_model))
        self.dropout = nn.Dropout(dropout)
        if not norm_first:
            self.norm = _make_norm(norm, d_model, eps)

    def _inner(self, x: Tensor) -> Tensor:
        first, second = (getattr(self, n) for n in self._linears)
        h = first(x)
        h = F.relu(h) if self.activation == "relu" else F.gelu(h)
        return second(h if self.post_norm else self.dropout(h))

    def forward(self, x: Tensor) -> Tensor:
        if self.post_norm:
            return self.norm(x + self.dropout(self._inner(x)))
        return x + self.dropout(self._inner(self.norm(x)))
