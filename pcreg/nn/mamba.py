"""Mamba layers for serialized superpoints: the selective-scan mixer, the pre-norm block and the encoder.

:class:`MambaMixer` is the Mamba mixer of mamba-ssm (``modules/mamba_simple.py``): input projection into an
SSM branch and a gate, a causal depthwise convolution, the input-dependent selective scan and an output
projection, with Mamba's initialisation. :class:`MambaBlock` wraps it in a pre-norm residual,
``x + drop_path(mixer(norm(x)))``. :class:`MambaEncoder` is the MT-PCR replacement of CAST's superpoint
self-attention: at every layer it serializes the superpoints along a space-filling curve
(:func:`pcreg.serialization.serialize`), runs a Mamba block and a feed-forward layer over each cloud in
curve order, and scatters the result back to the input order.

The scan itself is :func:`pcreg.nn.scan.selective_scan`; ``backend`` is passed through to it.

MT-PCR's code builds its layer differently; :class:`MambaEncoder` computes it with ``mamba_layer="post-norm"``
(``LN(x + Linear(Mamba(x)))``, then a post-norm feed-forward) and initialises it as its code does with
``mamba_init="default"``. The mixer itself is the same in both (MT-PCR's ``models/mamba/vanilla_mamba.py`` is
mamba-ssm's ``Mamba``: same shapes, same forward).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..serialization import ORDERS, serialize
from ..validation import check_bool, check_option, check_scalar
from ._common import _FeedForward, _make_norm

__all__ = ["MambaMixer", "MambaBlock", "MambaEncoder", "init_mamba_weights", "MAMBA_LAYERS", "MAMBA_INITS"]

MAMBA_LAYERS = ("pre-norm", "post-norm")
"""Accepted ``mamba_layer`` of :class:`MambaEncoder` (and ``layout`` of :class:`MambaBlock`).

- ``"pre-norm"`` (pcreg): ``x + Mamba(LN(x))``, then ``x + FFN(LN(x))``.
- ``"post-norm"`` (MT-PCR's ``RPEMambaLayer``): ``LN(x + Linear(Mamba(x)))`` (the Linear has a bias), then
  ``LN(x + FFN(x))`` (its ``AttentionOutput``).
"""

MAMBA_INITS = ("rescaled", "default")
"""Accepted ``mamba_init`` of :class:`MambaEncoder`.

- ``"rescaled"`` (pcreg): :func:`init_mamba_weights` after construction (zero Linear biases, GPT-2 rescaled
  residual projections).
- ``"default"`` (MT-PCR's code): what mamba-ssm's ``Mamba`` and torch's layers do at construction, drawn in the
  order MT-PCR's layer builds them (see :meth:`MambaMixer.reset_parameters`).
"""


def _selective_scan(*args: Any, **kwargs: Any) -> Tensor:
    """Call :func:`pcreg.nn.scan.selective_scan` (imported on first use)."""
    from .scan import selective_scan

    return selective_scan(*args, **kwargs)


class MambaMixer(nn.Module):
    """The Mamba selective-state-space mixer (mamba-ssm's ``Mamba``), with its initialisation.

    ``x, z = in_proj(h)``; ``x = silu(causal_depthwise_conv(x))``; ``(dt, B, C) = x_proj(x)``;
    ``y = selective_scan(x, dt_proj.weight @ dt, A=-exp(A_log), B, C, D, z=z, delta_bias=dt_proj.bias,
    delta_softplus=True)``; ``out = out_proj(y)``. The gate ``silu(z)`` is applied inside the scan. The
    mixer is causal along the sequence: output ``t`` depends on inputs ``0..t`` only.

    Args:
        d_model: token width.
        d_state: SSM state size N per channel.
        d_conv: kernel size of the causal depthwise convolution.
        expand: ``d_inner = expand * d_model``.
        dt_rank: rank of the Δ projection; ``"auto"`` is ``ceil(d_model / 16)``.
        dt_min: smallest initial step Δ (log-uniform in [dt_min, dt_max]), so ``softplus(dt_proj.bias)``
            starts in that range.
        dt_max: largest initial step Δ.
        dt_init: ``"random"`` (``dt_proj.weight ~ U(-s, s)``) or ``"constant"`` (all ``s``),
            ``s = dt_rank**-0.5 * dt_scale``.
        dt_scale: scale of the Δ projection weight.
        dt_init_floor: lower clamp of the initial Δ.
        conv_bias: bias in the depthwise convolution.
        bias: bias in ``in_proj`` and ``out_proj``.
        backend: selective-scan backend, passed to :func:`pcreg.nn.scan.selective_scan`.

    Shape:
        - Input: (B, L, d_model)
        - Output: (B, L, d_model), same dtype and device.

    Examples:
        >>> import torch
        >>> from pcreg.nn.mamba import MambaMixer
        >>> mixer = MambaMixer(32, d_state=4)
        >>> mixer(torch.randn(2, 10, 32)).shape
        torch.Size([2, 10, 32])
        >>> mixer.dt_rank, mixer.d_inner
        (2, 64)
    """

    def __init__(
        self,
        d_model: int,
        d_state: int = 16,
        d_conv: int = 4,
        expand: int = 2,
        dt_rank: int | str = "auto",
        dt_min: float = 1e-3,
        dt_max: float = 0.1,
        dt_init: str = "random",
        dt_scale: float = 1.0,
        dt_init_floor: float = 1e-4,
        conv_bias: bool = True,
        bias: bool = False,
        backend: str = "auto",
    ) -> None:
        super().__init__()
        self.d_model = check_scalar(d_model, "d_model", kind=int, min=1)
        self.d_state = check_scalar(d_state, "d_state", kind=int, min=1)
        self.d_conv = check_scalar(d_conv, "d_conv", kind=int, min=1)
        self.expand = check_scalar(expand, "expand", kind=int, min=1)
        self.d_inner = self.expand * self.d_model
        if dt_rank == "auto":
            dt_rank = math.ceil(self.d_model / 16)
        self.dt_rank = check_scalar(dt_rank, "dt_rank (or 'auto')", kind=int, min=1)
        if dt_init not in ("random", "constant"):
            raise ValueError(f"dt_init must be one of 'random', 'constant'; got {dt_init!r}")
        if not 0 < dt_min <= dt_max:
            raise ValueError(f"need 0 < dt_min <= dt_max, got dt_min={dt_min!r}, dt_max={dt_max!r}")
        self._dt_init = (float(dt_min), float(dt_max), dt_init, float(dt_scale), float(dt_init_floor))
        from .scan import BACKENDS

        self.backend = check_option(backend, "backend", BACKENDS)

        self.in_proj = nn.Linear(self.d_model, 2 * self.d_inner, bias=bias)
        self.conv1d = nn.Conv1d(
            self.d_inner,
            self.d_inner,
            kernel_size=self.d_conv,
            groups=self.d_inner,
            padding=self.d_conv - 1,
            bias=conv_bias,
        )
        self.x_proj = nn.Linear(self.d_inner, self.dt_rank + 2 * self.d_state, bias=False)
        self.dt_proj = nn.Linear(self.dt_rank, self.d_inner, bias=True)
        self.out_proj = nn.Linear(self.d_inner, self.d_model, bias=bias)

        # Δ projection: weight U(-s, s) (or constant s); bias = softplus^-1(dt), dt log-uniform in [dt_min, dt_max].
        s = self.dt_rank**-0.5 * dt_scale
        with torch.no_grad():
            if dt_init == "constant":
                self.dt_proj.weight.fill_(s)
            else:
                self.dt_proj.weight.uniform_(-s, s)
            u = torch.rand(self.d_inner, dtype=torch.float64)
            dt = torch.exp(u * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min)).clamp(min=dt_init_floor)
            inv_softplus = dt + torch.log(-torch.expm1(-dt))
            self.dt_proj.bias.copy_(inv_softplus.to(self.dt_proj.bias.dtype))
        self.dt_proj.bias._no_reinit = True

        # S4D-real: A = -(1..N) for every channel, stored as log in fp32; skip D = 1.
        a = torch.arange(1, self.d_state + 1, dtype=torch.float32).repeat(self.d_inner, 1)
        self.A_log = nn.Parameter(torch.log(a))
        self.A_log._no_weight_decay = True
        self.D = nn.Parameter(torch.ones(self.d_inner, dtype=torch.float32))
        self.D._no_weight_decay = True

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """Re-initialise every parameter exactly as mamba-ssm's ``Mamba.__init__`` does, in its order.

        torch's default init of ``in_proj``, ``conv1d``, ``x_proj``, ``dt_proj`` (in that order), then
        ``dt_proj.weight ~ U(-s, s)`` (or ``s``), then the Δ bias ``softplus^-1(dt)`` with ``dt`` log-uniform in
        ``[dt_min, dt_max]`` drawn in float32, then ``out_proj``'s default init; ``A_log = log(1..N)``, ``D = 1``.
        From the same random state it draws the same numbers as ``Mamba(d_model, ...)`` of mamba-ssm (and of
        MT-PCR's copy). The constructor keeps its own (float64) draw of the Δ bias, so calling this changes the
        values; :class:`MambaEncoder` calls it for ``mamba_init="default"``.

        Examples:
            >>> import torch
            >>> m = MambaMixer(16, d_state=4)
            >>> m.reset_parameters()
            >>> bool(torch.equal(m.A_log, torch.log(torch.arange(1.0, 5.0)).repeat(32, 1)))
            True
        """
        dt_min, dt_max, dt_init, dt_scale, dt_floor = self._dt_init
        self.in_proj.reset_parameters()
        self.conv1d.reset_parameters()
        self.x_proj.reset_parameters()
        self.dt_proj.reset_parameters()
        s = self.dt_rank**-0.5 * dt_scale
        if dt_init == "constant":
            nn.init.constant_(self.dt_proj.weight, s)
        else:
            nn.init.uniform_(self.dt_proj.weight, -s, s)
        u = torch.rand(self.d_inner, device=self.dt_proj.bias.device)  # float32, as mamba-ssm
        dt = torch.exp(u * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min)).clamp(min=dt_floor)
        self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))
        self.dt_proj.bias._no_reinit = True
        a = torch.arange(1, self.d_state + 1, dtype=torch.float32, device=self.A_log.device).repeat(self.d_inner, 1)
        self.A_log.copy_(torch.log(a))
        self.D.fill_(1.0)
        self.out_proj.reset_parameters()

    def forward(self, x: Tensor) -> Tensor:
        if not isinstance(x, Tensor):
            raise TypeError(f"x must be a torch.Tensor of shape (B, L, {self.d_model}), got {type(x).__name__}")
        if x.ndim != 3 or x.shape[-1] != self.d_model:
            raise ValueError(f"x must have shape (B, L, {self.d_model}), got {tuple(x.shape)}")
        length = x.shape[1]
        xz = self.in_proj(x).transpose(1, 2)  # (B, 2*d_inner, L)
        u, z = xz.chunk(2, dim=1)
        u = F.silu(self.conv1d(u)[..., :length])  # causal: keep the first L outputs
        x_dbl = self.x_proj(u.transpose(1, 2))  # (B, L, dt_rank + 2N)
        dt, b, c = torch.split(x_dbl, [self.dt_rank, self.d_state, self.d_state], dim=-1)
        delta = (dt @ self.dt_proj.weight.t()).transpose(1, 2)  # (B, d_inner, L), bias goes to the scan
        b = b.transpose(1, 2).contiguous()  # (B, N, L)
        c = c.transpose(1, 2).contiguous()
        a_log = self.A_log.float() if self.A_log.dtype in (torch.float16, torch.bfloat16) else self.A_log
        y = _selective_scan(
            u.contiguous(),
            delta.contiguous(),
            -torch.exp(a_log),
            b,
            c,
            D=self.D,
            z=z.contiguous(),
            delta_bias=self.dt_proj.bias,
            delta_softplus=True,
            backend=self.backend,
        )
        return self.out_proj(y.transpose(1, 2).to(x.dtype))

    def extra_repr(self) -> str:
        return (
            f"d_model={self.d_model}, d_state={self.d_state}, d_conv={self.d_conv}, expand={self.expand}, "
            f"dt_rank={self.dt_rank}, backend={self.backend!r}"
        )


def init_mamba_weights(
    module: nn.Module,
    n_layer: int,
    rescale_prenorm_residual: bool = True,
    initializer_range: float = 0.02,
    n_residuals_per_layer: int = 1,
) -> nn.Module:
    """Model-level Mamba initialisation (mamba-ssm's ``_init_weights``), in place.

    Zeroes every ``nn.Linear`` bias not flagged ``_no_reinit`` (the Δ bias keeps its value), draws
    embeddings from ``N(0, initializer_range)``, and, with ``rescale_prenorm_residual``, re-draws every
    ``out_proj.weight`` and ``fc2.weight`` (the last layer of each residual branch) with kaiming-uniform
    (``a=sqrt(5)``) divided by ``sqrt(n_residuals_per_layer * n_layer)`` (GPT-2 scheme).

    Args:
        module: the model (or one block).
        n_layer: number of layers of the model.
        rescale_prenorm_residual: rescale the residual output projections.
        initializer_range: standard deviation for embeddings.
        n_residuals_per_layer: residual branches per layer (2 with a feed-forward after each mixer).

    Returns:
        ``module``.

    Examples:
        >>> from pcreg.nn.mamba import MambaBlock, init_mamba_weights
        >>> block = init_mamba_weights(MambaBlock(32, d_state=4), n_layer=4)
        >>> bool(block.mixer.dt_proj.bias.abs().min() > 0)  # the Δ bias is kept
        True
    """
    n_layer = check_scalar(n_layer, "n_layer", kind=int, min=1)
    n_residuals_per_layer = check_scalar(n_residuals_per_layer, "n_residuals_per_layer", kind=int, min=1)
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, nn.Linear) and m.bias is not None and not getattr(m.bias, "_no_reinit", False):
                m.bias.zero_()
            elif isinstance(m, nn.Embedding):
                nn.init.normal_(m.weight, std=initializer_range)
        if rescale_prenorm_residual:
            scale = math.sqrt(n_residuals_per_layer * n_layer)
            for m in module.modules():
                for name in ("out_proj", "fc2"):
                    lin = getattr(m, name, None)
                    if isinstance(lin, nn.Linear):
                        nn.init.kaiming_uniform_(lin.weight, a=math.sqrt(5))
                        lin.weight.div_(scale)
    return module


class _DropPath(nn.Module):
    """Stochastic depth: zero the whole residual branch of a sample with probability p (training only)."""

    def __init__(self, p: float = 0.0) -> None:
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"drop_path must be in [0, 1), got {p!r}")
        self.p = float(p)

    def forward(self, x: Tensor) -> Tensor:
        if self.p == 0.0 or not self.training:
            return x
        keep = 1.0 - self.p
        mask = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep)
        return x * mask / keep

    def extra_repr(self) -> str:
        return f"p={self.p}"


class MambaBlock(nn.Module):
    """Residual Mamba block: pre-norm ``x + drop_path(mixer(norm(x)))`` or post-norm ``norm(x + proj(mixer(x)))``.

    Pre-norm (default), with ``F' = norm(F)``: ``F1 = SiLU(DWConv(Linear(F')))``, ``F2 = SiLU(Linear(F'))``,
    ``F = Linear(SSM(F1) * F2) + F``; with dropout, ``x + dropout(drop_path(mixer(norm(x))))``. Post-norm
    (``layout="post-norm"``, MT-PCR's ``RPEMambaLayer`` without its feed-forward):
    ``norm(x + drop_path(dropout(proj(mixer(x)))))`` with ``proj`` a ``Linear(d_model, d_model)`` with bias.
    Dropout and drop path (stochastic depth) are the identity in eval mode.

    Args:
        d_model: token width.
        norm: ``"layernorm"`` (``nn.LayerNorm``) or ``"rmsnorm"`` (``nn.RMSNorm``).
        drop_path: probability of dropping the residual branch per sample while training.
        norm_eps: epsilon of the norm.
        layout: ``"pre-norm"`` or ``"post-norm"`` (see :data:`MAMBA_LAYERS`).
        dropout: dropout probability on the residual branch, in [0, 1).
        **mixer_kwargs: passed to :class:`MambaMixer` (``d_state``, ``d_conv``, ``expand``, ``backend``, ...).

    Shape:
        - Input: (B, L, d_model)
        - Output: (B, L, d_model)

    Examples:
        >>> import torch
        >>> from pcreg.nn.mamba import MambaBlock
        >>> block = MambaBlock(16, d_state=4).eval()
        >>> block(torch.randn(1, 7, 16)).shape
        torch.Size([1, 7, 16])
        >>> sorted(n for n, _ in MambaBlock(16, d_state=4, layout="post-norm").named_children())
        ['drop_path', 'dropout', 'mixer', 'norm', 'proj']
    """

    def __init__(
        self,
        d_model: int,
        norm: str = "layernorm",
        drop_path: float = 0.0,
        norm_eps: float = 1e-5,
        layout: str = "pre-norm",
        dropout: float = 0.0,
        **mixer_kwargs: Any,
    ) -> None:
        super().__init__()
        d_model = check_scalar(d_model, "d_model", kind=int, min=1)
        self.layout = check_option(layout, "layout", MAMBA_LAYERS)
        dropout = check_scalar(dropout, "dropout", min=0.0, max=1.0, include_max=False)
        if self.layout == "pre-norm":
            self.norm = _make_norm(norm, d_model, norm_eps)
            self.mixer = MambaMixer(d_model, **mixer_kwargs)
        else:  # construction order of MT-PCR's layer: mixer, linear, norm
            self.mixer = MambaMixer(d_model, **mixer_kwargs)
            self.proj = nn.Linear(d_model, d_model)
            self.norm = _make_norm(norm, d_model, norm_eps)
        self.drop_path = _DropPath(drop_path)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        if self.layout == "post-norm":
            return self.norm(x + self.drop_path(self.dropout(self.proj(self.mixer(x)))))
        return x + self.dropout(self.drop_path(self.mixer(self.norm(x))))


def _check_order_list(orders: Any, num_layers: int) -> tuple[str, ...]:
    if isinstance(orders, str):
        orders = [orders]
    if not isinstance(orders, (list, tuple)) or not orders:
        raise TypeError(
            f"orders must be a str or a non-empty list of str from {', '.join(map(repr, ORDERS))}; got {orders!r}"
        )
    for i, o in enumerate(orders):
        if o not in ORDERS:
            raise ValueError(f"orders[{i}] must be one of {', '.join(map(repr, ORDERS))}; got {o!r}")
    return tuple(orders[i % len(orders)] for i in range(num_layers))


class MambaEncoder(nn.Module):
    """Stack of Mamba blocks over serialized superpoints (MT-PCR's replacement of superpoint self-attention).

    For layer ``i`` the points are serialized along ``orders[i]`` (orders cycle over the layers), the
    features are gathered into curve order, each cloud is run as its own sequence (clouds never mix; a
    packed batch is right-padded, which is exact because the mixer is causal), a :class:`MambaBlock` and a
    residual feed-forward are applied, and the result is scattered back to the input order. Permutations are
    computed once per distinct order per forward, from ``points.detach()``, for each cloud on its own (so a
    packed batch equals running the clouds one by one).
    With ``order_indicator`` each distinct order has a learnable per-channel affine ``x * γ + β``
    (``γ ~ N(1, 0.02)``, ``β ~ N(0, 0.02)``, PointMamba) applied to the tokens before its layer's block.

    The layer is ``mamba_layer="pre-norm"`` (pcreg: ``x + dropout(Mamba(LN(x)))``, then
    ``x + FFN(LN(x))``) or ``"post-norm"`` (MT-PCR's code: ``LN(x + dropout(Linear(Mamba(x))))``, then
    ``LN(x + dropout(FFN(x)))``), with ``FFN = Linear(C, ffn_ratio * C), ReLU, Linear(ffn_ratio * C, C)``.
    MT-PCR's coarse module uses one post-norm layer per block, ``ffn_ratio=2``, LayerNorm eps 1e-5, the
    default mixer (``d_state=16, d_conv=4, expand=2``, ``dt_rank = ceil(C / 16)``), ``mamba_init="default"``,
    ``cell_alignment="world"``, ``grid_size=0.02`` and ``orders="z"`` (its adaptive depth is ``depth=None``;
    for ``"z"`` any depth that holds the cells gives the same codes).

    Because serialization depends only on the point coordinates (stable ties), the encoder is
    equivariant to permutations of the input points with distinct grid cells.

    Args:
        d_model: feature width C.
        num_layers: number of (Mamba block + feed-forward) layers.
        orders: a serialization order from :data:`pcreg.serialization.ORDERS`, or a list cycled over layers.
        grid_size: serializer cell size (MT-PCR: 0.02; None fits each cloud into ``2**depth`` cells per axis).
        depth: serializer curve depth (None with a ``grid_size`` picks the smallest that fits).
        order_indicator: add the per-order affine indicator.
        ffn_ratio: hidden width of the feed-forward as a multiple of ``d_model``; 0 or None disables it.
        dropout: dropout after the mixer and in the feed-forward.
        drop_path: stochastic-depth probability of the Mamba blocks.
        norm: ``"layernorm"`` or ``"rmsnorm"``.
        final_norm: apply a norm after the last layer.
        backend: selective-scan backend.
        mamba_layer: ``"pre-norm"`` or ``"post-norm"`` (MT-PCR's code), see :data:`MAMBA_LAYERS`.
        mamba_init: ``"rescaled"`` or ``"default"`` (MT-PCR's code), see :data:`MAMBA_INITS`. With
            ``"default"`` the random draws are those of MT-PCR's layer constructed from the same random state:
            the encoder rewinds torch's CPU generator to its state on entry and re-initialises each layer in
            that order (mixer, then the post-norm Linear, then the feed-forward), so only those draws are
            consumed.
        cell_alignment: ``"cloud"`` or ``"world"`` (MT-PCR's grid), see :func:`pcreg.serialization.quantize`.
        **mixer_kwargs: passed to :class:`MambaMixer` (``d_state``, ``d_conv``, ``expand``, ...).

    Shape:
        - features: (N, C), the superpoints of one cloud or of several clouds packed one after another.
        - points: (N, 3)
        - lengths: (B,) with ``sum(lengths) == N``, or None for one cloud.
        - Output: (N, C), in the input order, dtype and device of ``features``.

    Examples:
        >>> import torch
        >>> from pcreg.nn.mamba import MambaEncoder
        >>> enc = MambaEncoder(16, num_layers=2, orders=["z", "hilbert"], d_state=4).eval()
        >>> pts, feats = torch.rand(30, 3), torch.randn(30, 16)
        >>> enc(feats, pts).shape
        torch.Size([30, 16])
        >>> enc(feats, pts, lengths=[12, 18]).shape  # two clouds packed
        torch.Size([30, 16])
        >>> mtpcr = MambaEncoder(16, num_layers=1, mamba_layer="post-norm", mamba_init="default",
        ...                      cell_alignment="world").eval()
        >>> mtpcr(feats, pts).shape
        torch.Size([30, 16])
    """

    def __init__(
        self,
        d_model: int = 128,
        num_layers: int = 3,
        orders: str | Sequence[str] = ("z", "z", "z"),
        grid_size: float | None = 0.02,
        depth: int | None = 16,
        order_indicator: bool = False,
        ffn_ratio: float | None = 2,
        dropout: float = 0.0,
        drop_path: float = 0.0,
        norm: str = "layernorm",
        final_norm: bool = False,
        backend: str = "auto",
        mamba_layer: str = "pre-norm",
        mamba_init: str = "rescaled",
        cell_alignment: str = "cloud",
        **mixer_kwargs: Any,
    ) -> None:
        super().__init__()
        self.d_model = check_scalar(d_model, "d_model", kind=int, min=1)
        self.num_layers = check_scalar(num_layers, "num_layers", kind=int, min=1)
        self.orders = _check_order_list(orders, self.num_layers)
        self.distinct_orders = tuple(dict.fromkeys(self.orders))
        self.grid_size = grid_size
        self.depth = depth
        self.mamba_layer = check_option(mamba_layer, "mamba_layer", MAMBA_LAYERS)
        self.mamba_init = check_option(mamba_init, "mamba_init", MAMBA_INITS)
        from ..serialization.core import CELL_ALIGNMENTS

        self.cell_alignment = check_option(cell_alignment, "cell_alignment", CELL_ALIGNMENTS)
        if self.cell_alignment == "world" and grid_size is None:
            raise ValueError("cell_alignment='world' needs a grid_size (MT-PCR: 0.02); got grid_size=None")
        post = self.mamba_layer == "post-norm"
        rng_state = torch.random.get_rng_state() if self.mamba_init == "default" else None
        self.blocks = nn.ModuleList(
            MambaBlock(d_model, norm=norm, drop_path=drop_path, layout=self.mamba_layer, dropout=dropout,
                       backend=backend, **mixer_kwargs)
            for _ in range(self.num_layers)
        )
        if ffn_ratio:
            if ffn_ratio < 0:
                raise ValueError(f"ffn_ratio must be >= 0 (0 or None disables the feed-forward), got {ffn_ratio!r}")
            hidden = max(1, round(ffn_ratio * d_model))
            self.ffns = nn.ModuleList(
                _FeedForward(d_model, hidden, dropout, norm=norm, post_norm=post, naming="mamba")
                for _ in range(self.num_layers)
            )
        else:
            self.ffns = None
        order_indicator = check_bool(order_indicator, "order_indicator")
        self.final_norm = _make_norm(norm, d_model, 1e-5) if check_bool(final_norm, "final_norm") else None
        if rng_state is None:
            init_mamba_weights(self, self.num_layers, n_residuals_per_layer=2 if self.ffns is not None else 1)
        else:
            torch.random.set_rng_state(rng_state)
            self._reset_like_mtpcr()
        if order_indicator:
            k = len(self.distinct_orders)
            self.order_scale = nn.Parameter(torch.empty(k, d_model).normal_(1.0, 0.02))
            self.order_shift = nn.Parameter(torch.empty(k, d_model).normal_(0.0, 0.02))
        else:
            self.register_parameter("order_scale", None)
            self.register_parameter("order_shift", None)

    @torch.no_grad()
    def _reset_like_mtpcr(self) -> None:
        """``mamba_init="default"``: each layer's parameters drawn in the order MT-PCR's layer builds them."""
        for i, block in enumerate(self.blocks):
            block.mixer.reset_parameters()
            if block.layout == "post-norm":
                block.proj.reset_parameters()
            block.norm.reset_parameters()
            if self.ffns is not None:
                self.ffns[i].norm.reset_parameters()
                self.ffns[i].fc1.reset_parameters()
                self.ffns[i].fc2.reset_parameters()
        if self.final_norm is not None:
            self.final_norm.reset_parameters()

    @property
    def order_indicator(self) -> bool:
        """Whether the per-order affine indicator is used."""
        return self.order_scale is not None

    def _check_inputs(self, features: Any, points: Any, lengths: Any) -> tuple[Tensor, list[int]]:
        if not isinstance(features, Tensor):
            raise TypeError(
                f"features must be a torch.Tensor of shape (N, {self.d_model}), got {type(features).__name__}"
            )
        if features.ndim != 2 or features.shape[1] != self.d_model:
            hint = " (looks transposed)" if features.ndim == 2 and features.shape[0] == self.d_model else ""
            raise ValueError(f"features must have shape (N, {self.d_model}), got {tuple(features.shape)}{hint}")
        n = features.shape[0]
        if n == 0:
            raise ValueError("features must hold at least one superpoint, got N=0")
        if not isinstance(points, Tensor):
            points = torch.as_tensor(points)
        elif points.device != features.device:
            raise ValueError(
                f"points and features must be on the same device, got {points.device} and {features.device}; "
                "move one with .to(...)"
            )
        if points.ndim != 2 or points.shape[1] != 3:
            hint = " (looks transposed)" if points.ndim == 2 and points.shape[0] == 3 else ""
            raise ValueError(f"points must have shape (N, 3), got {tuple(points.shape)}{hint}")
        if points.shape[0] != n:
            raise ValueError(f"points and features must have the same N, got {points.shape[0]} points and {n} features")
        if lengths is None:
            return points, [n]
        if isinstance(lengths, Tensor):
            if lengths.ndim != 1 or lengths.dtype.is_floating_point or lengths.dtype == torch.bool:
                raise ValueError(f"lengths must be a 1-D integer tensor or list of ints, got {lengths!r}")
            lengths = lengths.tolist()
        try:
            lens = [int(v) for v in lengths]
            ok = all(int(v) == v for v in lengths)
        except (TypeError, ValueError):
            raise TypeError(f"lengths must be a list of ints (one per cloud), got {lengths!r}") from None
        if not ok or not lens:
            raise ValueError(f"lengths must be a non-empty list of ints, got {lengths!r}")
        if min(lens) < 1:
            raise ValueError(f"every cloud needs at least one superpoint, got lengths={lens}")
        if sum(lens) != n:
            raise ValueError(f"lengths must sum to N={n} (the rows of features), got sum({lens}) = {sum(lens)}")
        return points, lens

    def _permutations(self, points: Tensor, lens: list[int]) -> tuple[Tensor, Tensor]:
        """Curve-order permutations of every distinct order, (k, N) each; clouds stay contiguous, in order.

        Each cloud is serialized on its own (own origin, grid and depth), so a packed batch gives exactly
        what each cloud gives alone.
        """
        perms, invs = [], []
        start = 0
        for n in lens:
            s = serialize(
                points[start : start + n], order=self.distinct_orders, grid_size=self.grid_size, depth=self.depth,
                cell_alignment=self.cell_alignment,
            )
            perms.append(s.order + start)
            invs.append(s.inverse + start)
            start += n
        if len(lens) == 1:
            return perms[0], invs[0]
        return torch.cat(perms, dim=1), torch.cat(invs, dim=1)

    def forward(self, features: Tensor, points: Tensor, lengths: Sequence[int] | Tensor | None = None) -> Tensor:
        points, lens = self._check_inputs(features, points, lengths)
        device = features.device
        perm, inv = self._permutations(points.detach(), lens)
        perm, inv = perm.to(device), inv.to(device)
        row = {o: i for i, o in enumerate(self.distinct_orders)}
        # Clouds stay contiguous (cloud 0 first) in every order: pad them into (B, Lmax, C) on the right.
        mask = None
        if len(lens) > 1 and len(set(lens)) > 1:
            ar = torch.arange(max(lens), device=device)
            mask = ar[None, :] < torch.tensor(lens, device=device)[:, None]
        x = features
        for i, (block, order) in enumerate(zip(self.blocks, self.orders)):
            k = row[order]
            h = x[perm[k]]
            if self.order_scale is not None:
                h = h * self.order_scale[k] + self.order_shift[k]
            if mask is None:
                seq = h.reshape(len(lens), lens[0], self.d_model)
            else:
                seq = h.new_zeros(len(lens), max(lens), self.d_model).masked_scatter(mask[..., None], h)
            seq = block(seq)
            if self.ffns is not None:
                seq = self.ffns[i](seq)
            h = seq.reshape(-1, self.d_model) if mask is None else seq[mask]
            x = h[inv[k]]
        if self.final_norm is not None:
            x = self.final_norm(x)
        return x

    def extra_repr(self) -> str:
        return (
            f"orders={self.orders}, grid_size={self.grid_size}, depth={self.depth}, "
            f"order_indicator={self.order_indicator}, mamba_layer={self.mamba_layer!r}, "
            f"mamba_init={self.mamba_init!r}, cell_alignment={self.cell_alignment!r}"
        )
