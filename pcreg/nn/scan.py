"""Selective scan (the S6 recurrence of Mamba) with the mamba-ssm contract, on CPU and GPU.

Three implementations share one contract (:func:`selective_scan`):

- ``"reference"``: :func:`selective_scan_ref`, a readable O(L) torch loop (``unbind``/``stack``, so its
  autograd backward stays O(L)), computed in float32 (float64 when any input is float64). It is the oracle
  and runs on any device, but it materialises (B, D, L, N) tensors (about 2 GB at D=512, N=16, L=8192).
- ``"numba"``: fused CPU kernels exposed as the torch operators ``pcreg::selective_scan_fwd`` and
  ``pcreg::selective_scan_bwd`` (with fake kernels, autograd and FLOP formulas). The backward recomputes the
  states chunk by chunk; memory stays O(B·D·L + B·G·L·N). Results do not depend on the thread count.
- ``"cuda"``: mamba-ssm's ``selective_scan_fn`` when ``mamba_ssm`` is importable and the tensors are on CUDA.

Unlike mamba-ssm, the ``"numba"`` and ``"reference"`` backends propagate the gradient of ``last_state``.
Double backward (``gradgradcheck``) is not supported by the numba backend.

FLOP convention (:func:`scan_flops`): per element of B·D·L·N the forward costs 9 flops (exp counted as one
flop), plus 3 per element of B·D·L (skip term and gate); the backward is counted as 2.5 times the forward.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..validation import check_bool, check_option, check_same_device
from ._common import _check_tensor, _np, cpu_op

__all__ = ["selective_scan", "selective_scan_ref", "scan_flops", "scan_backward_flops", "BACKENDS"]

BACKENDS = ("auto", "reference", "numba", "cuda")
"""Accepted values of ``backend``."""


def scan_flops(batch: int, dim: int, length: int, d_state: int) -> int:
    """FLOPs of one selective-scan forward: ``9·B·D·L·N + 3·B·D·L`` (exp counted as one flop).

    Examples:
        >>> scan_flops(1, 512, 2048, 16)
        154140672
    """
    return 9 * batch * dim * length * d_state + 3 * batch * dim * length


def scan_backward_flops(batch: int, dim: int, length: int, d_state: int) -> int:
    """FLOPs of one selective-scan backward, counted as 2.5 times the forward (:func:`scan_flops`).

    Examples:
        >>> scan_backward_flops(1, 512, 2048, 16)
        385351680
    """
    return (5 * scan_flops(batch, dim, length, d_state)) // 2


# --------------------------------------------------------------------------------------------- validation


def _validate(u, delta, A, B, C, D, z, delta_bias):
    """Check shapes, dtypes and devices; return (batch, dim, length, d_state, kind of B, kind of C)."""
    for name, x in (("u", u), ("delta", delta), ("A", A), ("B", B), ("C", C)):
        _check_tensor(x, name, floating=True)
    for name, x in (("D", D), ("z", z), ("delta_bias", delta_bias)):
        if x is not None:
            _check_tensor(x, name, floating=True)
    check_same_device(u=u, delta=delta, A=A, B=B, C=C, D=D, z=z, delta_bias=delta_bias)
    if u.ndim != 3:
        raise ValueError(f"u must have shape (batch, dim, length), got {tuple(u.shape)}")
    nb, nd, nl = u.shape
    if nl < 1:
        raise ValueError("u must have length >= 1 (its last dimension), got 0")
    for name, x in (("delta", delta), ("z", z)):
        if x is not None and tuple(x.shape) != tuple(u.shape):
            raise ValueError(f"{name} must have the shape of u {tuple(u.shape)}, got {tuple(x.shape)}")
    if A.ndim != 2 or A.shape[0] != nd:
        raise ValueError(f"A must have shape (dim, d_state) = ({nd}, N), got {tuple(A.shape)}")
    ns = A.shape[1]
    kinds = []
    for name, x in (("B", B), ("C", C)):
        if x.ndim == 2 and tuple(x.shape) == (nd, ns):
            kinds.append("fixed")
        elif x.ndim == 3 and tuple(x.shape) == (nb, ns, nl):
            kinds.append("variable")
        elif x.ndim == 4 and x.shape[0] == nb and x.shape[2] == ns and x.shape[3] == nl and x.shape[1] >= 1:
            if nd % x.shape[1]:
                raise ValueError(f"{name} has {x.shape[1]} groups, which must divide dim = {nd}")
            kinds.append("grouped")
        else:
            raise ValueError(
                f"{name} must have shape (dim, N) = ({nd}, {ns}) (fixed), (batch, N, length) = ({nb}, {ns}, {nl}) "
                f"(variable) or (batch, groups, N, length) (grouped), got {tuple(x.shape)}"
            )
    for name, x in (("D", D), ("delta_bias", delta_bias)):
        if x is not None and tuple(x.shape) != (nd,):
            raise ValueError(f"{name} must have shape (dim,) = ({nd},), got {tuple(x.shape)}")
    return nb, nd, nl, ns, kinds[0], kinds[1]


def _compute_dtype(*xs):
    return torch.float64 if any(x is not None and x.dtype == torch.float64 for x in xs) else torch.float32


# ---------------------------------------------------------------------------------------------- reference


def _expand_bc(x, kind, nb, nd):
    """B or C as (batch, dim, N, length) (a view where possible)."""
    if kind == "variable":
        return x.unsqueeze(1)  # broadcasts over dim
    if kind == "grouped":
        return x.repeat_interleave(nd // x.shape[1], dim=1)
    return x.unsqueeze(0).unsqueeze(-1)  # fixed (1, D, N, 1)


def selective_scan_ref(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Optional[Tensor] = None,
    z: Optional[Tensor] = None,
    delta_bias: Optional[Tensor] = None,
    delta_softplus: bool = False,
    return_last_state: bool = False,
) -> Tensor | tuple[Tensor, Tensor]:
    """Reference selective scan: a plain torch loop over time, differentiable by autograd.

    Computes, per batch b, channel d and state n (``δ = softplus(delta + delta_bias)`` when
    ``delta_softplus``)::

        h_t = exp(δ_t A) * h_{t-1} + δ_t u_t B_t,   y_t = <C_t, h_t> + D u_t,   out_t = y_t * silu(z_t)

    Arguments are those of :func:`selective_scan` (without ``backend``). Runs in float32 (float64 if any
    input is float64) on the inputs' device; memory is O(B·D·L·N).

    Shape:
        - u, delta, z: (B, D, L)
        - A: (D, N)
        - B, C: (B, N, L) variable, (B, G, N, L) grouped or (D, N) fixed
        - D, delta_bias: (D,)
        - output: (B, D, L) in u's dtype; last_state: (B, D, N)

    Examples:
        >>> import torch
        >>> u = torch.ones(1, 2, 3); delta = torch.full((1, 2, 3), 0.5); A = -torch.ones(2, 1)
        >>> B = C = torch.ones(1, 1, 3)
        >>> selective_scan_ref(u, delta, A, B, C)
        tensor([[[0.5000, 0.8033, 0.9872],
                 [0.5000, 0.8033, 0.9872]]])
    """
    nb, nd, nl, ns, kb, kc = _validate(u, delta, A, B, C, D, z, delta_bias)
    delta_softplus = check_bool(delta_softplus, "delta_softplus")
    return_last_state = check_bool(return_last_state, "return_last_state")
    ct = _compute_dtype(u, delta, A, B, C, D, z, delta_bias)
    dt = delta.to(ct)
    if delta_bias is not None:
        dt = dt + delta_bias.to(ct)[:, None]
    if delta_softplus:
        dt = F.softplus(dt)  # threshold 20: identity above
    uc = u.to(ct)
    Ac = A.to(ct)
    dA = torch.exp(torch.einsum("bdl,dn->bdln", dt, Ac))
    Bx = _expand_bc(B.to(ct), kb, nb, nd)  # (b|1, d|1, n, l|1)
    dBu = (dt * uc).unsqueeze(2) * Bx  # (b, d, n, l)
    dBu = dBu.expand(nb, nd, ns, nl).transpose(2, 3)  # (b, d, l, n)
    Cx = _expand_bc(C.to(ct), kc, nb, nd).expand(nb, nd, ns, nl).transpose(2, 3)
    h = uc.new_zeros(nb, nd, ns)
    ys = []
    for a_t, b_t, c_t in zip(dA.unbind(2), dBu.unbind(2), Cx.unbind(2)):
        h = a_t * h + b_t
        ys.append((h * c_t).sum(-1))
    y = torch.stack(ys, dim=2)
    if D is not None:
        y = y + uc * D.to(ct)[:, None]
    if z is not None:
        y = y * F.silu(z.to(ct))
    out = y.to(u.dtype)
    return (out, h) if return_last_state else out


# -------------------------------------------------------------------------------------------------- numba


def _kernel_inputs(u, delta, A, B, C, D, z, delta_bias):
    nd = u.shape[1]
    Dv = np.zeros(nd, dtype=np.float64) if D is None else _np(D)
    bias = np.zeros(nd, dtype=np.float64) if delta_bias is None else _np(delta_bias)
    zz = np.zeros((1, 1, 1), dtype=np.float64) if z is None else _np(z)
    Bt = np.ascontiguousarray(B.detach().transpose(-1, -2).numpy())  # (b, g, l, n)
    Ct = np.ascontiguousarray(C.detach().transpose(-1, -2).numpy())
    return _np(u), _np(delta), _np(A), Bt, Ct, Dv, zz, bias


@cpu_op("pcreg::selective_scan_fwd")
def _scan_fwd_op(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Optional[Tensor],
    z: Optional[Tensor],
    delta_bias: Optional[Tensor],
    delta_softplus: bool,
    chunk: int,
) -> tuple[Tensor, Tensor, Tensor]:
    """Numba forward; B and C grouped (batch, G, N, L); all tensors one float dtype.

    Returns (out, last_state, checkpoints): the float64 states at the start of every ``chunk`` steps,
    (batch, D, ceil(L / chunk), N), which the backward recomputes from.
    """
    from ._scan_kernels import scan_forward

    nb, nd, nl = u.shape
    ns = A.shape[1]
    out = torch.empty(nb, nd, nl, dtype=u.dtype)
    last = torch.empty(nb, nd, ns, dtype=u.dtype)
    ckpt = torch.empty(nb, nd, -(-nl // chunk), ns, dtype=torch.float64)
    uu, dd, aa, bb, cc, dv, zz, bias = _kernel_inputs(u, delta, A, B, C, D, z, delta_bias)
    scan_forward(
        uu, dd, aa, bb, cc, dv, zz, bias, z is not None, bool(delta_softplus), chunk, out.numpy(), last.numpy(),
        ckpt.numpy(),
    )
    return out, last, ckpt


@torch.library.register_fake(_scan_fwd_op)
def _(u, delta, A, B, C, D, z, delta_bias, delta_softplus, chunk):
    nb, nd, nl = u.shape
    return (
        u.new_empty(u.shape), u.new_empty(nb, nd, A.shape[1]),
        u.new_empty(nb, nd, -(-nl // chunk), A.shape[1], dtype=torch.float64),
    )


@cpu_op("pcreg::selective_scan_bwd")
def _scan_bwd_op(
    dout: Tensor,
    dlast: Optional[Tensor],
    ckpt: Tensor,
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Optional[Tensor],
    z: Optional[Tensor],
    delta_bias: Optional[Tensor],
    delta_softplus: bool,
    chunk: int,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Numba backward. Returns (du, ddelta, dA, dB, dC, dD, dz, ddelta_bias); dz is empty when z is None."""
    from ._scan_kernels import N_SUBBLOCKS, scan_backward

    nb, nd, nl = u.shape
    ns = A.shape[1]
    ng = B.shape[1]
    nsub = max(1, min(N_SUBBLOCKS, nd // ng))
    dt_ = u.dtype
    uu, dd, aa, bb, cc, dv, zz, bias = _kernel_inputs(u, delta, A, B, C, D, z, delta_bias)
    go = _np(dout.to(dt_))
    gl = np.zeros((nb, nd, ns), dtype=np.float64) if dlast is None else _np(dlast.to(dt_))
    du = np.empty((nb, nd, nl), dtype=uu.dtype)
    ddl = np.empty((nb, nd, nl), dtype=uu.dtype)
    dz = np.empty((nb, nd, nl) if z is not None else (1, 1, 1), dtype=uu.dtype)
    dA_rows = np.empty((nb, nd, ns), dtype=np.float64)
    dD_rows = np.empty((nb, nd), dtype=np.float64)
    db_rows = np.empty((nb, nd), dtype=np.float64)
    dB_part = np.zeros((nsub, nb, ng, nl, ns), dtype=np.float64)
    dC_part = np.zeros((nsub, nb, ng, nl, ns), dtype=np.float64)
    scan_backward(
        go, gl, _np(ckpt), uu, dd, aa, bb, cc, dv, zz, bias, z is not None, bool(delta_softplus), chunk, nsub,
        du, ddl, dz, dA_rows, dD_rows, db_rows, dB_part, dC_part,
    )

    def tt(x):
        return torch.from_numpy(np.ascontiguousarray(x)).to(dt_)

    dB = tt(dB_part.sum(0).transpose(0, 1, 3, 2))
    dC = tt(dC_part.sum(0).transpose(0, 1, 3, 2))
    dz_t = tt(dz) if z is not None else u.new_empty(0)
    return tt(du), tt(ddl), tt(dA_rows.sum(0)), dB, dC, tt(dD_rows.sum(0)), dz_t, tt(db_rows.sum(0))


@torch.library.register_fake(_scan_bwd_op)
def _(dout, dlast, ckpt, u, delta, A, B, C, D, z, delta_bias, delta_softplus, chunk):
    nd = u.shape[1]
    return (
        u.new_empty(u.shape), u.new_empty(u.shape), A.new_empty(A.shape), B.new_empty(B.shape),
        C.new_empty(C.shape), u.new_empty(nd), u.new_empty(u.shape) if z is not None else u.new_empty(0),
        u.new_empty(nd),
    )


def _setup_context(ctx, inputs, output):
    u, delta, A, B, C, D, z, delta_bias, delta_softplus, chunk = inputs
    ctx.save_for_backward(u, delta, A, B, C, D, z, delta_bias, output[2])
    ctx.delta_softplus = delta_softplus
    ctx.chunk = chunk


def _backward(ctx, dout, dlast, dckpt):
    u, delta, A, B, C, D, z, delta_bias, ckpt = ctx.saved_tensors
    if dout is None:
        dout = torch.zeros_like(u)
    du, dd, dA, dB, dC, dD, dz, dbias = _scan_bwd_op(
        dout.contiguous(), None if dlast is None else dlast.contiguous(), ckpt, u, delta, A, B, C, D, z,
        delta_bias, ctx.delta_softplus, ctx.chunk,
    )
    return (
        du, dd, dA, dB, dC, dD if D is not None else None, dz if z is not None else None,
        dbias if delta_bias is not None else None, None, None,
    )


torch.library.register_autograd(_scan_fwd_op, _backward, setup_context=_setup_context)


def _register_flops():
    from torch.utils.flop_counter import register_flop_formula

    @register_flop_formula(torch.ops.pcreg.selective_scan_fwd)
    def _fwd_flops(u_shape, delta_shape, A_shape, *args, out_shape=None, **kwargs) -> int:
        nb, nd, nl = u_shape
        return scan_flops(nb, nd, nl, A_shape[1])

    @register_flop_formula(torch.ops.pcreg.selective_scan_bwd)
    def _bwd_flops(dout_shape, dlast_shape, ckpt_shape, u_shape, delta_shape, A_shape, *args, out_shape=None, **kwargs) -> int:
        nb, nd, nl = u_shape
        return scan_backward_flops(nb, nd, nl, A_shape[1])


_register_flops()


def _scan_numba(u, delta, A, B, C, D, z, delta_bias, delta_softplus, kinds):
    nb, nd, nl = u.shape
    ct = _compute_dtype(u, delta, A, B, C, D, z, delta_bias)

    def cast(x):
        return None if x is None else x.to(ct)

    def grouped(x, kind):
        x = x.to(ct)
        if kind == "variable":
            return x.unsqueeze(1)
        if kind == "fixed":  # one group per channel: memory O(B·D·N·L)
            return x.unsqueeze(0).unsqueeze(-1).expand(nb, nd, x.shape[1], nl)
        return x

    Bg, Cg = grouped(B, kinds[0]), grouped(C, kinds[1])
    if Bg.shape[1] != Cg.shape[1]:  # the kernel takes one group count: refine both to the lcm
        ng = math.lcm(Bg.shape[1], Cg.shape[1])
        Bg = Bg.repeat_interleave(ng // Bg.shape[1], dim=1)
        Cg = Cg.repeat_interleave(ng // Cg.shape[1], dim=1)
    from . import _scan_kernels

    out, last, _ = _scan_fwd_op(
        cast(u), cast(delta), cast(A), Bg, Cg, cast(D), cast(z), cast(delta_bias), bool(delta_softplus),
        int(_scan_kernels.CHUNK),
    )
    return out.to(u.dtype), last


def _cuda_scan_fn():
    """mamba-ssm's ``selective_scan_fn``, or None when mamba_ssm is not importable."""
    try:
        from mamba_ssm.ops.selective_scan_interface import selective_scan_fn
    except Exception:  # ImportError, or a broken CUDA extension
        return None
    return selective_scan_fn


def selective_scan(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Optional[Tensor] = None,
    z: Optional[Tensor] = None,
    delta_bias: Optional[Tensor] = None,
    delta_softplus: bool = False,
    return_last_state: bool = False,
    backend: str = "auto",
) -> Tensor | tuple[Tensor, Tensor]:
    """Selective scan (Mamba's S6) with the mamba-ssm ``selective_scan_fn`` contract.

    Per batch b, channel d and state n, with ``δ = softplus(delta + delta_bias)`` when ``delta_softplus``
    (softplus is the identity above 20)::

        h_t = exp(δ_t A_dn) h_{t-1} + δ_t u_t B_tn,   h_0 = 0
        y_t = Σ_n C_tn h_tn + D_d u_t,                out_t = y_t · silu(z_t)

    Args:
        u: input sequence.
        delta: time step before bias and softplus.
        A: state matrix (real; Mamba passes ``-exp(A_log)``).
        B: input projection: variable, grouped (G groups of D/G channels) or fixed.
        C: output projection, same options as B.
        D: skip weight, or None.
        z: gate, or None (``out = y * silu(z)``).
        delta_bias: added to delta before softplus, or None.
        delta_softplus: apply softplus to delta.
        return_last_state: also return the final state h_L.
        backend: ``"auto"`` (mamba-ssm's CUDA kernel for CUDA tensors when installed, else numba for CPU
            float32/float64, else the reference), ``"reference"``, ``"numba"`` (CPU only) or ``"cuda"``.

    Returns:
        ``out``, or ``(out, last_state)`` when ``return_last_state``. The numba and reference backends
        propagate the gradient of ``last_state``; mamba-ssm's kernel does not.

    Raises:
        ValueError: on a shape mismatch (naming the argument), tensors on different devices, an unknown
            backend, or a backend that cannot run these inputs.
        TypeError: on non-tensor, complex or non-floating inputs, or flags that are not bools.

    Shape:
        - u, delta, z: (B, D, L)
        - A: (D, N)
        - B, C: (B, N, L) variable, (B, G, N, L) grouped or (D, N) fixed
        - D, delta_bias: (D,)
        - output: (B, D, L) in u's dtype; last_state: (B, D, N)

    Examples:
        >>> import torch
        >>> g = torch.Generator().manual_seed(0)
        >>> u, delta, z = (torch.randn(2, 4, 16, generator=g) for _ in range(3))
        >>> A = -torch.arange(1.0, 3.0).repeat(4, 1)
        >>> B, C = torch.randn(2, 2, 16, generator=g), torch.randn(2, 2, 16, generator=g)
        >>> out, last = selective_scan(u, delta, A, B, C, z=z, delta_softplus=True, return_last_state=True)
        >>> out.shape, last.shape
        (torch.Size([2, 4, 16]), torch.Size([2, 4, 2]))
        >>> ref = selective_scan(u, delta, A, B, C, z=z, delta_softplus=True, backend="reference")
        >>> torch.allclose(out, ref, atol=1e-5)
        True
    """
    check_option(backend, "backend", BACKENDS)
    nb, nd, nl, ns, kb, kc = _validate(u, delta, A, B, C, D, z, delta_bias)
    delta_softplus = check_bool(delta_softplus, "delta_softplus")
    return_last_state = check_bool(return_last_state, "return_last_state")
    fast_dtype = all(x is None or x.dtype in (torch.float32, torch.float64) for x in (u, delta, A, B, C, D, z, delta_bias))
    if backend == "auto":
        if u.is_cuda and _cuda_scan_fn() is not None:
            backend = "cuda"
        elif u.device.type == "cpu" and fast_dtype:
            backend = "numba"
        else:
            backend = "reference"
    if backend == "reference":
        return selective_scan_ref(u, delta, A, B, C, D, z, delta_bias, delta_softplus, return_last_state)
    if backend == "cuda":
        fn = _cuda_scan_fn()
        if fn is None or not u.is_cuda:
            raise ValueError(
                "backend='cuda' needs the mamba_ssm package and CUDA tensors; got "
                f"mamba_ssm {'missing' if fn is None else 'installed'}, u on {u.device}; use backend='auto'"
            )
        return fn(u, delta, A, B, C, D, z, delta_bias, delta_softplus, return_last_state)
    # numba
    if u.device.type != "cpu":
        raise ValueError(f"backend='numba' runs on CPU tensors, got u on {u.device}; use backend='auto'")
    if not fast_dtype:
        raise ValueError("backend='numba' needs float32 or float64 inputs; cast them or use backend='reference'")
    out, last = _scan_numba(u, delta, A, B, C, D, z, delta_bias, delta_softplus, (kb, kc))
    return (out, last) if return_last_state else out
