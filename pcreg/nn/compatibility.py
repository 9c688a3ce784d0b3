"""CAST's correspondence outlier filter: attention guided by pairwise length compatibility (PointDSC-like).

:class:`CompatibilityGraphFilter` (CAST's ``CompatibilityGraphEmbedding``, CAST, Huang et al., NeurIPS 2024)
scores K putative keypoint correspondences ``(p_i, x_i)`` (target point, source point) with inlier logits; the
weights of the initial pose are ``sigmoid(logits)``. :func:`length_compatibility` is its compatibility matrix
``beta``. One correspondence set at a time (unbatched, as CAST).

Examples:
    >>> import torch
    >>> from pcreg.nn.compatibility import CompatibilityGraphFilter
    >>> filt = CompatibilityGraphFilter(16, 16, sigma=0.1, group_norm=4)
    >>> filt(torch.randn(20, 16), torch.rand(20, 3), torch.rand(20, 3)).shape
    torch.Size([20])
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..validation import check_bool, check_option, check_scalar
from ._common import _check_tensor, _shape
from .attention import MultiHeadAttention
from .matching import _unary_block

__all__ = ["FILTER_SIGMA_3DMATCH", "FILTER_SIGMA_KITTI", "length_compatibility", "CompatibilityGraphFilter"]

FILTER_SIGMA_3DMATCH = 0.1
"""CAST's ``filter_sigma_d`` on 3DMatch (m, a plain Euclidean length difference)."""

FILTER_SIGMA_KITTI = 1.0
"""CAST's ``filter_sigma_d`` on KITTI (m)."""


def _check_points(x, name: str, k: int | None) -> Tensor:
    _check_tensor(x, name, 2, "(K, 3)", last=3)
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor of shape (K, 3), got dtype {x.dtype}; use .float()")
    if k is not None and x.shape[0] != k:
        raise ValueError(f"{name} must have shape (K, 3) with K = {k} rows like features, got {_shape(x)}")
    return x


@torch.no_grad()
def length_compatibility(target_points: Tensor, source_points: Tensor, sigma: float) -> Tensor:
    """Pairwise compatibility ``beta_ij = max(0, 1 - (||p_i - p_j|| - ||x_i - x_j||)^2 / sigma^2)``.

    Plain Euclidean distances (as PointDSC and CAST's filter); 1 on the diagonal and for any pair that a rigid
    motion maps consistently. No gradient (CAST computes it under ``no_grad``).

    Args:
        target_points: Target ends ``p`` of the correspondences.
        source_points: Source ends ``x``.
        sigma: Length-difference scale (m), > 0.

    Returns:
        The symmetric compatibility matrix.

    Shape:
        - target_points, source_points: (K, 3) -> (K, K)

    Examples:
        >>> import torch
        >>> p = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 2, 0]])
        >>> length_compatibility(p, p + 5.0, 0.1).tolist()
        [[1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0]]
    """
    _check_points(target_points, "target_points", None)
    _check_points(source_points, "source_points", target_points.shape[0])
    sigma = check_scalar(sigma, "sigma", min=0.0, include_min=False)
    diff = torch.cdist(target_points, target_points) - torch.cdist(source_points, source_points)
    return torch.clamp(1.0 - diff**2 / sigma**2, min=0.0)


class CompatibilityGraphFilter(nn.Module):
    """CAST's ``CompatibilityGraphEmbedding``: inlier logits of keypoint correspondences.

    - Geometry input ``g_i = [p_i, x_i]`` (6 values). ``centering="row"`` subtracts from each row the mean of its
      own 6 numbers, exactly what CAST does (a quirk: it is not a centroid, so the input is not translation
      invariant); ``"centroid"`` subtracts each cloud's centroid from its points instead (translation invariant);
      ``"none"`` leaves the coordinates out of the input, so that geometry enters only through ``beta``: the logits
      are then invariant to any rigid motion of either cloud (for correspondences from rotation-invariant
      descriptors, e.g. FPFH matches at any rotation).
    - ``Linear(feature_dim + 6 -> hidden_dim)`` of ``[features, g]`` (``Linear(feature_dim -> hidden_dim)`` with
      ``"none"``).
    - ``num_layers`` times: ``Unary(hidden -> hidden)`` (GroupNorm over all K rows, LeakyReLU(0.1)), then a
      single-head attention layer whose scaled logits ``q_i . k_j / sqrt(hidden)`` are **multiplied** by
      :func:`length_compatibility` ``beta_ij`` (an incompatible pair gets logit 0, it is not masked), with output
      projection and ``LayerNorm(x + attn)`` (CAST's ``AttentionLayer``).
    - L2-normalise, then ``Linear(hidden -> 32), ReLU, Linear(32 -> 32), ReLU, Linear(32 -> 1)``: the logits.
      CAST applies the sigmoid inside; here it is left to the caller (``torch.sigmoid(logits)``, or a
      ``BCEWithLogits`` loss).

    The output is permutation equivariant. ``K = 0`` gives an empty output.

    CAST's code (``CompatibilityGraphEmbedding`` and its call in the assembled model) differs in three places, each
    an option: its unary blocks' Linear has a **bias** (``unary_bias=True``: parameters ``unaries.{i}.linear.bias``);
    the model passes it **detached** points (``detach_points=True``: no gradient reaches ``target_points`` and
    ``source_points`` through this module); and its ``sigma`` is a frozen float32 *parameter* ``sigma_spat``, so
    ``beta`` divides by ``sigma_spat ** 2`` computed from float32 ``sigma`` (``float32(0.1) ** 2`` is one float32
    step above ``float32(0.01)``), and a checkpoint's value replaces the configured one (``sigma_as_parameter=True``
    registers it, non-trainable, under the same name). CAST's classifier ends with the sigmoid (here
    ``torch.sigmoid`` of the output); its returned normalised feature is unused.

    Args:
        feature_dim: Width of the correspondence features (CAST: 64).
        hidden_dim: Hidden width (CAST: 64).
        num_layers: Unary + attention layers (CAST: 3).
        sigma: ``beta``'s length scale in metres (:data:`FILTER_SIGMA_3DMATCH` = 0.1,
            :data:`FILTER_SIGMA_KITTI` = 1.0).
        centering: ``"row"`` (CAST), ``"centroid"`` or ``"none"``.
        group_norm: Groups of the unary blocks' GroupNorm (dividing ``hidden_dim``; CAST: 32).
        unary_bias: Give the unary blocks' Linear a bias (CAST: True). Default False.
        detach_points: Use the points without their gradient (CAST's model: True). Default False.
        sigma_as_parameter: Keep ``sigma`` as CAST does, a frozen parameter ``sigma_spat`` created in float32 (it
            follows the module's dtype conversions and loads from a state dict); default False: a Python float.

    Shape:
        - features: (K, feature_dim); target_points, source_points: (K, 3)
        - output: (K,) inlier logits

    Examples:
        >>> import torch
        >>> filt = CompatibilityGraphFilter(8, 8, num_layers=1, sigma=0.1, centering="centroid", group_norm=2)
        >>> p = torch.rand(6, 3)
        >>> torch.sigmoid(filt(torch.randn(6, 8), p, p + 1.0)).shape
        torch.Size([6])
    """

    def __init__(self, feature_dim: int = 64, hidden_dim: int = 64, *, num_layers: int = 3, sigma: float,
                 centering: str = "row", group_norm: int = 32, unary_bias: bool = False,
                 detach_points: bool = False, sigma_as_parameter: bool = False) -> None:
        super().__init__()
        self.feature_dim = check_scalar(feature_dim, "feature_dim", kind=int, min=1)
        self.hidden_dim = check_scalar(hidden_dim, "hidden_dim", kind=int, min=1)
        self.num_layers = check_scalar(num_layers, "num_layers", kind=int, min=0)
        self.sigma = check_scalar(sigma, "sigma", min=0.0, include_min=False)
        self.centering = check_option(centering, "centering", ("row", "centroid", "none"))
        self.unary_bias = check_bool(unary_bias, "unary_bias")
        self.detach_points = check_bool(detach_points, "detach_points")
        self.sigma_as_parameter = check_bool(sigma_as_parameter, "sigma_as_parameter")
        g = check_scalar(group_norm, "group_norm", kind=int, min=1)
        if hidden_dim % g:
            raise ValueError(f"group_norm ({g}) must divide hidden_dim ({hidden_dim})")
        h = self.hidden_dim
        self.input = nn.Linear(self.feature_dim + (0 if self.centering == "none" else 6), h)
        self.unaries = nn.ModuleList([_unary_block(h, h, g, bias=self.unary_bias) for _ in range(self.num_layers)])
        self.attentions = nn.ModuleList([MultiHeadAttention(h, 1) for _ in range(self.num_layers)])
        self.norms = nn.ModuleList([nn.LayerNorm(h) for _ in range(self.num_layers)])
        self.classifier = nn.Sequential(nn.Linear(h, 32), nn.ReLU(), nn.Linear(32, 32), nn.ReLU(), nn.Linear(32, 1))
        if self.sigma_as_parameter:
            self.sigma_spat = nn.Parameter(torch.tensor(self.sigma, dtype=torch.float32), requires_grad=False)

    def extra_repr(self) -> str:
        extra = ", unary_bias=True" if self.unary_bias else ""
        extra += ", detach_points=True" if self.detach_points else ""
        extra += ", sigma_as_parameter=True" if self.sigma_as_parameter else ""
        return (f"{self.feature_dim}, {self.hidden_dim}, num_layers={self.num_layers}, sigma={self.sigma}, "
                f"centering={self.centering!r}{extra}")

    def forward(self, features: Tensor, target_points: Tensor, source_points: Tensor) -> Tensor:
        """Inlier logits of the correspondences ``(target_points[i], source_points[i])``."""
        f = self.feature_dim
        _check_tensor(features, "features", 2, f"(K, {f})", last=f)
        if not features.is_floating_point():
            raise TypeError(f"features must be a floating-point tensor, got dtype {features.dtype}; use .float()")
        k = features.shape[0]
        _check_points(target_points, "target_points", k)
        _check_points(source_points, "source_points", k)
        if self.detach_points:
            target_points, source_points = target_points.detach(), source_points.detach()
        if self.centering == "none":
            x = self.input(features)
        else:
            if self.centering == "row":
                geo = torch.cat([target_points, source_points], dim=1)
                geo = geo - geo.mean(dim=1, keepdim=True)
            else:
                geo = torch.cat([target_points - target_points.mean(dim=0, keepdim=True),
                                 source_points - source_points.mean(dim=0, keepdim=True)], dim=1)
            x = self.input(torch.cat([features, geo.to(features.dtype)], dim=1))
        if self.sigma_as_parameter:
            with torch.no_grad():
                diff = torch.cdist(target_points, target_points) - torch.cdist(source_points, source_points)
                beta = torch.clamp(1.0 - diff**2 / self.sigma_spat**2, min=0.0).to(x.dtype)
        else:
            beta = length_compatibility(target_points, source_points, self.sigma).to(x.dtype)
        scale = 1.0 / math.sqrt(self.hidden_dim)
        for unary, att, norm in zip(self.unaries, self.attentions, self.norms):
            x = unary(x)
            q, key, v = att.proj_q(x), att.proj_k(x), att.proj_v(x)
            w = torch.softmax((q @ key.T) * scale * beta, dim=-1) if k else q.new_zeros(0, 0)
            x = norm(x + att.proj_out(w @ v))
        x = F.normalize(x, p=2, dim=-1)
        return self.classifier(x).squeeze(-1)
