"""The configuration tree of MT-PCR (and of CAST, its Transformer-only parent): one typed section per stage.

``MTPCRConfig(backbone, coarse, keypoints, fine, inference)``; each option has one name and one default, and
the module that owns it takes it under that name:

| section | class | used by |
|---|---|---|
| ``backbone`` | :class:`~pcreg.nn.backbone.BackboneConfig` | :class:`~pcreg.nn.backbone.KPConvFPN`, :func:`~pcreg.nn.backbone.build_pyramid`, :meth:`MTPCR.preprocess` |
| ``coarse`` | :class:`CoarseConfig` | :class:`~pcreg.nn.coarse.SpotGuidedCoarseMatching` (plus the overlap head and output projection) |
| ``keypoints`` | :class:`KeypointConfig` | :class:`~pcreg.nn.keypoints.KeypointDetector`, :class:`~pcreg.nn.matching.KeypointMatching`, :class:`~pcreg.nn.compatibility.CompatibilityGraphFilter` |
| ``fine`` | :class:`FineConfig` | :class:`~pcreg.nn.matching.FineMatching` and the final weighted SVD |
| ``inference`` | :class:`InferenceConfig` | how the initial pose is chosen in eval mode (never used by a training step) |

Training and loss settings are not here: they are the :class:`~pcreg.training.TrainingRecipe`.

Presets (:data:`PRESETS`, :meth:`MTPCRConfig.preset`): ``"3dmatch"`` and ``"kitti"`` are MT-PCR with the
authors' configuration files; ``"cast-3dmatch"`` and ``"cast-kitti"`` are CAST's; ``"cpu-small"`` is the
small network pcreg ships trained weights for. Lengths are in the data's unit (metres for the presets).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar

from ..config import ConfigSection
from ..nn.backbone import PRESETS as BACKBONES
from ..nn.backbone import BackboneConfig
from ..validation import check_bool, check_option, check_scalar

__all__ = [
    "CoarseConfig",
    "FineConfig",
    "InferenceConfig",
    "KeypointConfig",
    "MTPCRConfig",
    "PRESETS",
    "POSE_METHODS",
    "KEYPOINT_NODE_RADIUS_3DMATCH",
    "KEYPOINT_NODE_RADIUS_KITTI",
]

KEYPOINT_NODE_RADIUS_3DMATCH = math.sqrt(0.1)
"""CAST's 3DMatch ``keypoint_node_threshold`` of 0.1 m², compared there with squared distances: 0.316 m."""

KEYPOINT_NODE_RADIUS_KITTI = math.sqrt(1.8)
"""CAST's KITTI ``keypoint_node_threshold`` of 1.8 m², compared there with squared distances: 1.342 m."""

POSE_METHODS = ("svd", "hypotheses", "ransac")
"""Values of :attr:`InferenceConfig.pose`."""


def _positive_ints(section: Any, names: tuple[str, ...], low: int = 1) -> None:
    for name in names:
        check_scalar(getattr(section, name), f"{type(section).__name__}.{name}", kind=int, min=low)


def _positive_floats(section: Any, names: tuple[str, ...]) -> None:
    for name in names:
        v = getattr(section, name)
        check_scalar(v, f"{type(section).__name__}.{name}", min=0.0, include_min=False)
        if not math.isfinite(v):
            raise ValueError(f"{type(section).__name__}.{name} must be finite, got {v!r}")


def _bools(section: Any, names: tuple[str, ...]) -> None:
    for name in names:
        object.__setattr__(section, name, check_bool(getattr(section, name), f"{type(section).__name__}.{name}"))


@dataclass(frozen=True)
class CoarseConfig(ConfigSection):
    """The superpoint / node matching stage (:class:`~pcreg.nn.coarse.SpotGuidedCoarseMatching`) and its heads.

    Every field but the last two is a keyword argument of
    :class:`~pcreg.nn.coarse.SpotGuidedCoarseMatching` with the same name and default (see there).

    Attributes:
        d_model: width of the coarse module (CAST: 128).
        num_heads: attention heads (4).
        num_blocks: coarse blocks (3).
        block: superpoint self stage: ``"hybrid"`` (MT-PCR), ``"mamba"``, ``"transformer"``, ``"geometric"`` (CAST).
        cross_attention: ``"full"`` or ``"linear"`` superpoint cross-attention.
        orders: serialization order per block (MT-PCR: ``("z", "z", "z")``).
        grid_size: serialization cell (MT-PCR: 0.02 m); None fits each cloud into ``2**depth`` cells.
        depth: Z-order depth of the serialization.
        order_indicator: PointMamba's per-order affine (off in MT-PCR).
        sigma_c: coarse compatibility scale on squared distances (0.15 m² / 1.8 m²).
        num_seeds: seeds of the consistency-aware attention (48).
        seed_threshold: compatibility fraction of the seed criterion (0.3).
        seed_criterion: ``"below"`` (the authors' code) or ``"above"``.
        spot_neighbors: candidate neighbours of the spot selection (12).
        spots: confident neighbours per node (4).
        spot_k: nodes per spot (12).
        sigma_d: geometric embedding distance scale (``block="geometric"``).
        sigma_a: geometric embedding angle scale, degrees.
        angle_k: geometric embedding angle neighbours.
        group_norm: GroupNorm groups of the coarse module and the overlap head.
        dropout: dropout of the attention layers.
        backend: selective-scan backend (``"auto"``, ``"numba"``, ``"reference"``, ``"cuda"``).
        mamba_layer: ``"pre-norm"`` (``x + Mamba(LN(x))``, pre-norm FFN) or ``"post-norm"`` (the authors':
            ``LN(x + Linear(Mamba(x)))``, post-norm FFN).
        mamba_init: ``"rescaled"`` (depth-rescaled output projections) or ``"default"`` (mamba-ssm's).
        cell_alignment: Z-order cells ``floor((p - min) / g)`` (``"cloud"``) or ``floor(p / g) - min``
            (``"world"``, the authors').
        down_fusion: the downsampling fusion reads the node features ``"after-up"`` or ``"before-up"`` (the
            authors') the block's upsampling fusion.
        linear_eps: eps of the nodes' linear cross-attention (1e-6; the authors': 1e-4).
        fusion_bias: Linear biases in the fusion unary blocks (the authors': True).
        down_weights: inverse squared distance weights of the downsampling fusion, ``"clamp"`` or ``"eps"``
            (the authors').
        empty_seeds: the consistency-aware message when no node qualifies as a seed: ``"zero"`` or
            ``"bias"`` (the authors').
        use_overlap_head: predict node overlap and multiply it into the coarse scores (3DMatch).
        overlap_head_bias: Linear biases in the overlap head's unary blocks (the authors': True).
        coarse_dim: width of the output projection before the coarse dual softmax (256).

    :data:`pcreg.nn.coarse.UPSTREAM_OPTIONS` lists the authors' value of every option where pcreg differs.
    """

    d_model: int = 128
    num_heads: int = 4
    num_blocks: int = 3
    block: str = "hybrid"
    cross_attention: str = "full"
    orders: tuple[str, ...] = ("z", "z", "z")
    grid_size: float | None = 0.02
    depth: int | None = 16
    order_indicator: bool = False
    sigma_c: float = 0.15
    num_seeds: int = 48
    seed_threshold: float = 0.3
    seed_criterion: str = "above"
    spot_neighbors: int = 12
    spots: int = 4
    spot_k: int = 12
    sigma_d: float = 0.2
    sigma_a: float = 15.0
    angle_k: int = 3
    group_norm: int = 32
    dropout: float = 0.0
    backend: str = "auto"
    mamba_layer: str = "pre-norm"
    mamba_init: str = "rescaled"
    cell_alignment: str = "cloud"
    down_fusion: str = "after-up"
    linear_eps: float = 1e-6
    fusion_bias: bool = False
    down_weights: str = "clamp"
    empty_seeds: str = "zero"
    use_overlap_head: bool = True
    overlap_head_bias: bool = False
    coarse_dim: int = 256

    #: fields that are not arguments of SpotGuidedCoarseMatching (the heads around it)
    HEAD_FIELDS: ClassVar[tuple[str, ...]] = ("use_overlap_head", "overlap_head_bias", "coarse_dim")

    def __post_init__(self) -> None:
        if isinstance(self.orders, str):
            object.__setattr__(self, "orders", (self.orders,))
        super().__post_init__()

    def validate(self) -> None:
        from ..nn.hybrid import BLOCKS, CROSS_ATTENTIONS
        from ..serialization import ORDERS

        check_option(self.block, "CoarseConfig.block", BLOCKS)
        check_option(self.cross_attention, "CoarseConfig.cross_attention", CROSS_ATTENTIONS)
        bad = [o for o in self.orders if o not in ORDERS]
        if not self.orders or bad:
            raise ValueError(f"CoarseConfig.orders must be a non-empty list of {sorted(ORDERS)}, got "
                             f"{list(self.orders)}")
        _bools(self, ("order_indicator", "use_overlap_head", "overlap_head_bias", "fusion_bias"))
        check_option(self.seed_criterion, "CoarseConfig.seed_criterion", ("above", "below"))
        _positive_ints(self, ("d_model", "num_heads", "num_blocks", "num_seeds", "spot_neighbors", "spots",
                              "spot_k", "angle_k", "group_norm", "coarse_dim"))
        check_scalar(self.depth, "CoarseConfig.depth", kind=int, min=1, allow_none=True)
        _positive_floats(self, ("sigma_c", "sigma_d", "sigma_a", "seed_threshold", "linear_eps"))
        from ..nn.coarse import DOWN_FUSIONS, DOWN_WEIGHTS

        check_option(self.mamba_layer, "CoarseConfig.mamba_layer", ("pre-norm", "post-norm"))
        check_option(self.mamba_init, "CoarseConfig.mamba_init", ("rescaled", "default"))
        check_option(self.cell_alignment, "CoarseConfig.cell_alignment", ("cloud", "world"))
        check_option(self.down_fusion, "CoarseConfig.down_fusion", DOWN_FUSIONS)
        check_option(self.down_weights, "CoarseConfig.down_weights", DOWN_WEIGHTS)
        check_option(self.empty_seeds, "CoarseConfig.empty_seeds", ("zero", "bias"))
        check_scalar(self.grid_size, "CoarseConfig.grid_size", min=0.0, include_min=False, allow_none=True)
        if self.d_model % self.num_heads:
            raise ValueError(f"CoarseConfig.num_heads ({self.num_heads}) must divide d_model ({self.d_model})")
        if self.d_model % self.group_norm:
            raise ValueError(f"CoarseConfig.group_norm ({self.group_norm}) must divide d_model ({self.d_model})")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"CoarseConfig.dropout must be in [0, 1), got {self.dropout!r}")

    def module_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :class:`~pcreg.nn.coarse.SpotGuidedCoarseMatching`."""
        return {k: getattr(self, k) for k in self.field_names() if k not in self.HEAD_FIELDS}


@dataclass(frozen=True)
class KeypointConfig(ConfigSection):
    """Keypoints, their correspondences and the compatibility-graph outlier filter.

    Attributes:
        detector_k: dense points grouped per keypoint (32).
        embed_dim: detector embedding width (64).
        descriptor_dim: keypoint descriptor width (64).
        node_radius: a target keypoint is kept if a matched node lies within this distance (CAST compares
            the squared distance with ``keypoint_node_threshold``: this is its square root).
        patch_k: source keypoint candidates per kept target keypoint (16 / 24).
        filter_layers: layers of the outlier filter (3).
        filter_sigma: distance scale of the outlier filter (0.1 m / 1.0 m).
        detach_filter_inputs: the filter sees the correspondence coordinates without gradient (the authors'
            code) or with it (False).
        sigma_bias: a Linear bias in the detector's sigma head (the authors': True).
        top_k: each kept keypoint's virtual point aggregates its ``top_k`` best candidates (None: all).
        top_k_scope: ``"row"`` (each keypoint its own best) or ``"union"`` (the authors': every keypoint keeps
            the union over all keypoints' best candidate columns).
        learnable: learned descriptor projections and bilinear matrix (False: identity and ``0.5 I``).
        feature_bias: a Linear bias in the correspondence embedding (the authors': True).
        filter_bias: Linear biases in the filter's unary blocks (the authors': True).
        filter_sigma_parameter: the filter's distance scale is a frozen parameter in the state dict (the
            authors': True, float32).
        distances: keypoint-to-node distances as ``|a|² + |b|² - 2 a.b`` (``"expanded"``) or from the
            differences (``"direct"``, the authors' pytorch3d ``knn_points``); they round differently.
    """

    detector_k: int = 32
    embed_dim: int = 64
    descriptor_dim: int = 64
    node_radius: float = KEYPOINT_NODE_RADIUS_3DMATCH
    patch_k: int = 16
    filter_layers: int = 3
    filter_sigma: float = 0.1
    detach_filter_inputs: bool = False
    sigma_bias: bool = False
    top_k: int | None = None
    top_k_scope: str = "row"
    learnable: bool = True
    feature_bias: bool = False
    filter_bias: bool = False
    filter_sigma_parameter: bool = False
    distances: str = "expanded"

    def validate(self) -> None:
        _positive_ints(self, ("detector_k", "embed_dim", "descriptor_dim", "patch_k", "filter_layers"))
        check_scalar(self.top_k, "KeypointConfig.top_k", kind=int, min=1, allow_none=True)
        _positive_floats(self, ("node_radius", "filter_sigma"))
        _bools(self, ("detach_filter_inputs", "sigma_bias", "learnable", "feature_bias", "filter_bias",
                      "filter_sigma_parameter"))
        check_option(self.top_k_scope, "KeypointConfig.top_k_scope", ("row", "union"))
        check_option(self.distances, "KeypointConfig.distances", ("expanded", "direct"))


@dataclass(frozen=True)
class FineConfig(ConfigSection):
    """Dense matching and the final weighted SVD.

    Attributes:
        descriptor_dim: width of the dense descriptors (32).
        k: target neighbours of each dense source point (6).
        local_matching_radius: radius of the fine stage (0.15 m / 0.75 m); keypoint correspondences farther
            than this under the initial pose leave the final SVD. Also the inlier bound of the pose hypotheses.
        prior_radius_sq: the fine matching prior ``relu(1 - d² / prior_radius_sq)`` takes this squared scale
            (the authors': ``local_matching_radius`` itself); None: ``local_matching_radius ** 2``.
        svd_eps: the weights of each SVD are divided by ``sum + svd_eps`` (the authors' code: 1e-5; 0: exact
            normalisation).
        orthogonalize: at inference, re-orthonormalise each SVD's rotation by Gram-Schmidt (the authors' code).
        compose: ``"direct"`` solves the final pose on the original points; ``"refine"`` (the authors' code)
            solves a correction on the points moved by the initial pose and composes it with that pose (the two
            differ only through ``svd_eps``, which is not equivariant).
    """

    descriptor_dim: int = 32
    k: int = 6
    local_matching_radius: float = 0.15
    prior_radius_sq: float | None = None
    svd_eps: float = 0.0
    orthogonalize: bool = False
    compose: str = "direct"

    def validate(self) -> None:
        _positive_ints(self, ("descriptor_dim", "k"))
        _positive_floats(self, ("local_matching_radius",))
        check_scalar(self.prior_radius_sq, "FineConfig.prior_radius_sq", min=0.0, include_min=False, allow_none=True)
        check_scalar(self.svd_eps, "FineConfig.svd_eps", min=0.0)
        check_option(self.compose, "FineConfig.compose", ("direct", "refine"))
        _bools(self, ("orthogonalize",))


@dataclass(frozen=True)
class InferenceConfig(ConfigSection):
    """How the initial pose is chosen in eval mode (a training step always uses the one weighted SVD).

    Attributes:
        pose: ``"svd"`` (one weighted SVD over the keypoint correspondences, as trained), ``"hypotheses"``
            (the candidate of :func:`pcreg.solvers.local_hypotheses` under which most dense points overlap),
            or ``"ransac"`` (pcreg's seeded :func:`pcreg.solvers.ransac` over ``ransac_correspondences``, its
            pose used as ``ransac_mode`` says; the authors' 3DMatch option is ``"coarse"`` with ``"filter"``).
            When RANSAC finds no pose, the weighted SVD of ``"svd"`` is used.
        num_hypotheses: candidates of ``pose="hypotheses"`` (24).
        hypothesis_neighbors: keypoint correspondences per local hypothesis (16).
        ransac_iterations: RANSAC iterations (the authors: 50000).
        ransac_threshold: RANSAC inlier distance, in backbone voxels (``backbone.voxel_size``; the authors'
            3DMatch: 2, i.e. 0.05 m).
        ransac_top_k: RANSAC uses the ``ransac_top_k`` correspondences of highest score (250): the coarse score
            of a node pair, the inlier weight of a keypoint correspondence.
        ransac_filter: keypoint-correspondence filter distance under the RANSAC pose, in backbone voxels (the
            authors' 3DMatch: 4, i.e. 0.1 m; ``"filter"`` only).
        ransac_correspondences: what RANSAC samples: ``"coarse"`` (the authors': the mutual-nearest node pairs
            of the coarse scores) or ``"keypoints"`` (the keypoint correspondences, virtual point to anchor,
            those of positive inlier weight, the best ``ransac_top_k`` by weight).
        ransac_mode: what RANSAC's pose does: ``"filter"`` (the authors': the keypoint correspondences farther
            than ``ransac_filter`` under it get weight 0, then the weighted SVD gives the initial pose) or
            ``"pose"`` (it is the initial pose itself, refitted by Kabsch on its inliers; the keypoint weights
            stay as predicted).
    """

    pose: str = "hypotheses"
    num_hypotheses: int = 24
    hypothesis_neighbors: int = 16
    ransac_iterations: int = 50000
    ransac_threshold: float = 2.0
    ransac_top_k: int = 250
    ransac_filter: float = 4.0
    ransac_correspondences: str = "coarse"
    ransac_mode: str = "filter"

    #: values of ``ransac_correspondences`` and ``ransac_mode`` (the authors' first)
    RANSAC_CORRESPONDENCES: ClassVar[tuple[str, ...]] = ("coarse", "keypoints")
    RANSAC_MODES: ClassVar[tuple[str, ...]] = ("filter", "pose")

    def validate(self) -> None:
        check_option(self.pose, "InferenceConfig.pose", POSE_METHODS)
        _positive_ints(self, ("num_hypotheses", "ransac_iterations", "ransac_top_k"))
        _positive_ints(self, ("hypothesis_neighbors",), low=3)
        _positive_floats(self, ("ransac_threshold", "ransac_filter"))
        check_option(self.ransac_correspondences, "InferenceConfig.ransac_correspondences",
                     self.RANSAC_CORRESPONDENCES)
        check_option(self.ransac_mode, "InferenceConfig.ransac_mode", self.RANSAC_MODES)


@dataclass(frozen=True)
class MTPCRConfig(ConfigSection):
    """Every hyperparameter of :class:`~pcreg.models.MTPCR`, as a tree of sections (see the module docstring).

    Build one from a preset and change single options by their path (a new, validated tree each time)::

        cfg = MTPCRConfig.preset("3dmatch", coarse__num_seeds=32)
        cfg = cfg.replace(inference__pose="svd")

    Attributes:
        backbone: :class:`~pcreg.nn.backbone.BackboneConfig` (its ``voxel_size`` drives the whole geometry;
            a preset name is accepted).
        coarse: :class:`CoarseConfig`.
        keypoints: :class:`KeypointConfig`.
        fine: :class:`FineConfig`.
        inference: :class:`InferenceConfig`.

    Examples:
        >>> cfg = MTPCRConfig.preset("cpu-small")
        >>> cfg.coarse.block, cfg.coarse.orders, cfg.coarse.order_indicator
        ('hybrid', ('z', 'z', 'z'), False)
        >>> cfg.replace(coarse__block="transformer").coarse.block
        'transformer'
        >>> sorted(MTPCRConfig.preset("3dmatch").get_params())[:3]
        ['backbone', 'backbone__bias', 'backbone__decoder_norm']
    """

    backbone: BackboneConfig
    coarse: CoarseConfig = CoarseConfig()
    keypoints: KeypointConfig = KeypointConfig()
    fine: FineConfig = FineConfig()
    inference: InferenceConfig = InferenceConfig()

    SECTIONS: ClassVar[dict[str, type]] = {"backbone": BackboneConfig, "coarse": CoarseConfig,
                                           "keypoints": KeypointConfig, "fine": FineConfig,
                                           "inference": InferenceConfig}

    def __post_init__(self) -> None:
        if isinstance(self.backbone, str):
            if self.backbone not in BACKBONES:
                raise ValueError(f"unknown backbone preset {self.backbone!r}; choose one of {sorted(BACKBONES)}")
            object.__setattr__(self, "backbone", BACKBONES[self.backbone])
        super().__post_init__()

    def validate(self) -> None:
        if self.backbone.num_stages < 4:
            raise ValueError(f"backbone.num_stages must be >= 4 (dense level 1, nodes level 2, superpoints above), "
                             f"got {self.backbone.num_stages}")

    @property
    def voxel_size(self) -> float:
        """The input voxel (the data voxel of level 0: ``backbone.level0_voxel_size``)."""
        return self.backbone.level0_voxel_size

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> MTPCRConfig:
        """The configuration named ``name`` (a key of :data:`PRESETS`) with ``overrides`` (``section__field=``).

        Examples:
            >>> MTPCRConfig.preset("kitti").backbone.voxel_size
            0.3
        """
        if not isinstance(name, str) or name not in PRESETS:
            raise ValueError(f"unknown MT-PCR preset {name!r}; choose one of {sorted(PRESETS)}")
        return PRESETS[name].replace(**overrides)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MTPCRConfig:
        """Rebuild a tree from :meth:`to_dict` output, or from the flat dict of pcreg's earlier releases.

        A ``"preset"`` key names the base tree; the other keys override it (sections as dicts, or
        ``section__field`` keys).

        Raises:
            ValueError: unknown keys, named.
        """
        if not isinstance(d, dict):
            raise TypeError(f"MTPCRConfig.from_dict needs a dict, got {type(d).__name__}")
        d = dict(d)
        if is_legacy_config(d):
            return legacy_config(d)[0]
        base = d.pop("preset", None)
        if base is None:
            if "backbone" not in d:
                raise ValueError("an MTPCRConfig dict needs a 'backbone' section or a 'preset' to start from")
            return super().from_dict(_nest(d))
        tree = cls.preset(base)
        flat = {}
        for key, value in d.items():
            if isinstance(value, dict) and key in cls.field_names():
                flat.update((f"{key}__{k}", v) for k, v in value.items())
            else:
                flat[key] = value
        return tree.replace(**flat)

    #: sections that change only inference (eval mode), never a training step: a run may resume across them
    INFERENCE_SECTIONS: ClassVar[tuple[str, ...]] = ("inference",)

    def training_fields(self) -> dict[str, Any]:
        """:meth:`to_dict` without :attr:`INFERENCE_SECTIONS`: what must match for a training run to resume."""
        d = self.to_dict()
        for name in self.INFERENCE_SECTIONS:
            d.pop(name)
        return d


def _nest(d: dict[str, Any]) -> dict[str, Any]:
    """``{"coarse__k": v}`` -> ``{"coarse": {"k": v}}`` (one level; deeper paths stay keys of the section)."""
    out: dict[str, Any] = {}
    for key, value in d.items():
        head, sep, rest = key.partition("__")
        if sep:
            out.setdefault(head, {})[rest] = value
        else:
            out[key] = value
    return out


# ---------------------------------------------------------------------------------------------------------
# the flat configuration of earlier releases

_LEGACY_FIELDS: dict[str, str] = {
    # coarse
    "hidden_dim": "coarse.d_model", "num_heads": "coarse.num_heads", "num_blocks": "coarse.num_blocks",
    "block": "coarse.block", "cross_attention": "coarse.cross_attention", "orders": "coarse.orders",
    "serialization_grid": "coarse.grid_size", "depth": "coarse.depth", "order_indicator": "coarse.order_indicator",
    "sigma_c": "coarse.sigma_c", "num_seeds": "coarse.num_seeds", "seed_threshold": "coarse.seed_threshold",
    "seed_criterion": "coarse.seed_criterion", "spot_neighbors": "coarse.spot_neighbors", "spots": "coarse.spots",
    "spot_k": "coarse.spot_k", "sigma_d": "coarse.sigma_d", "sigma_a": "coarse.sigma_a",
    "angle_k": "coarse.angle_k", "group_norm": "coarse.group_norm", "dropout": "coarse.dropout",
    "backend": "coarse.backend", "use_overlap_head": "coarse.use_overlap_head", "coarse_dim": "coarse.coarse_dim",
    # keypoints
    "detector_k": "keypoints.detector_k", "keypoint_embed_dim": "keypoints.embed_dim",
    "descriptor_dim": "keypoints.descriptor_dim", "keypoint_node_radius": "keypoints.node_radius",
    "patch_k": "keypoints.patch_k", "filter_sigma": "keypoints.filter_sigma",
    "filter_layers": "keypoints.filter_layers",
    # fine
    "local_matching_radius": "fine.local_matching_radius", "fine_descriptor_dim": "fine.descriptor_dim",
    "fine_k": "fine.k",
    # inference
    "pose_hypotheses": "inference.num_hypotheses", "hypothesis_neighbors": "inference.hypothesis_neighbors",
    # input
    "max_points": "backbone.max_points",
}
"""Where each field of the flat configuration of earlier releases lives in the tree."""

LEGACY_RECIPE_FIELDS: dict[str, str] = {"pretrain_feat_epochs": "pretrain_epochs",
                                        "overlap_threshold": "overlap_threshold", "loss": "loss"}
"""Training fields of the flat configuration of earlier releases, and their name in the training recipe."""


def is_legacy_config(d: dict[str, Any]) -> bool:
    """Whether ``d`` is a flat configuration dict of an earlier release (it has a field no section has)."""
    return isinstance(d, dict) and bool(set(d) & (set(_LEGACY_FIELDS) | set(LEGACY_RECIPE_FIELDS)))


def legacy_config(d: dict[str, Any]) -> tuple[MTPCRConfig, dict[str, Any]]:
    """Convert a flat configuration of an earlier release: the tree it computes, and its training fields.

    The tree computes exactly what the flat configuration computed (pcreg's own variants of every option);
    the training fields (``pretrain_feat_epochs``, ``overlap_threshold``, ``loss``) come back by their
    :class:`~pcreg.training.TrainingRecipe` names.

    Raises:
        ValueError: a key that the flat configuration never had.
    """
    d = dict(d)
    unknown = sorted(set(d) - set(_LEGACY_FIELDS) - set(LEGACY_RECIPE_FIELDS) - {"backbone"})
    if unknown:
        raise ValueError(f"unknown MTPCRConfig field(s) {unknown}")
    recipe = {LEGACY_RECIPE_FIELDS[k]: d.pop(k) for k in list(d) if k in LEGACY_RECIPE_FIELDS}
    backbone = d.pop("backbone", "3dmatch")
    if isinstance(backbone, str):
        backbone = BACKBONES[backbone]
    sections: dict[str, dict[str, Any]] = {"backbone": {}, "coarse": {}, "keypoints": {}, "fine": {},
                                           "inference": {}}
    sections["coarse"]["seed_criterion"] = "above"  # the flat configuration's defaults, where they differ
    sections["inference"]["pose"] = "hypotheses"
    sections["backbone"]["max_points"] = 30000
    for key, value in d.items():
        section, name = _LEGACY_FIELDS[key].split(".")
        sections[section][name] = value
    if sections["inference"].get("num_hypotheses", 24) == 0:
        sections["inference"]["pose"] = "svd"
        sections["inference"]["num_hypotheses"] = 24
    bb = sections.pop("backbone")
    backbone = BackboneConfig.from_dict({**dict(backbone), **bb}) if isinstance(backbone, dict) else \
        backbone.replace(**bb)
    return MTPCRConfig(backbone, **{k: MTPCRConfig.SECTIONS[k](**v) for k, v in sections.items()}), recipe


# ---------------------------------------------------------------------------------------------------------
# presets


def _upstream(dataset: str, network: str) -> MTPCRConfig:
    """The authors' configuration: MT-PCR (``network="mtpcr"``) or CAST (``"cast"``) on 3DMatch or KITTI.

    Every option takes the value of the authors' code (:data:`pcreg.nn.backbone.UPSTREAM_OPTIONS`,
    :data:`pcreg.nn.coarse.UPSTREAM_OPTIONS` and the keypoint / fine / SVD forms of CAST's model file); the
    numbers are those of their ``config/3dmatch.json`` and ``config/kitti.json``.
    """
    from ..nn.coarse import UPSTREAM_OPTIONS as COARSE_UPSTREAM

    kitti = dataset == "kitti"
    coarse = CoarseConfig(
        **COARSE_UPSTREAM, block="hybrid" if network == "mtpcr" else "geometric", depth=None,
        sigma_c=1.8 if kitti else 0.15, sigma_d=4.8 if kitti else 0.2, use_overlap_head=not kitti,
        overlap_head_bias=True,
    )
    keypoints = KeypointConfig(
        node_radius=KEYPOINT_NODE_RADIUS_KITTI if kitti else KEYPOINT_NODE_RADIUS_3DMATCH, patch_k=24 if kitti else 16,
        filter_sigma=1.0 if kitti else 0.1, detach_filter_inputs=True, sigma_bias=True, top_k=4, top_k_scope="union",
        learnable=True, feature_bias=True, filter_bias=True, filter_sigma_parameter=True, distances="direct",
    )
    radius = 0.75 if kitti else 0.15
    fine = FineConfig(local_matching_radius=radius, prior_radius_sq=radius, svd_eps=1e-5, orthogonalize=True,
                      compose="refine")
    inference = InferenceConfig(pose="svd" if kitti else "ransac")
    return MTPCRConfig(BACKBONES[f"{network}-{dataset}"], coarse, keypoints, fine, inference)


def _presets() -> dict[str, MTPCRConfig]:
    pcreg_3dmatch = MTPCRConfig(BACKBONES["3dmatch"])
    pcreg_kitti = MTPCRConfig(
        BACKBONES["kitti"],
        coarse=CoarseConfig(sigma_c=1.8, sigma_d=4.8, use_overlap_head=False),
        keypoints=KeypointConfig(node_radius=KEYPOINT_NODE_RADIUS_KITTI, patch_k=24, filter_sigma=1.0),
        fine=FineConfig(local_matching_radius=0.75),
    )
    cpu_small = MTPCRConfig(
        BACKBONES["cpu-small"],
        coarse=CoarseConfig(d_model=64, group_norm=8, coarse_dim=64, sigma_c=1.8, sigma_d=4.8, use_overlap_head=True),
        keypoints=KeypointConfig(detector_k=16, embed_dim=32, descriptor_dim=32, node_radius=KEYPOINT_NODE_RADIUS_KITTI,
                                 patch_k=16, filter_sigma=1.0, filter_layers=2),
        fine=FineConfig(descriptor_dim=16, local_matching_radius=0.75),
    )
    return {
        "3dmatch": _upstream("3dmatch", "mtpcr"),
        "kitti": _upstream("kitti", "mtpcr"),
        "cast-3dmatch": _upstream("3dmatch", "cast"),
        "cast-kitti": _upstream("kitti", "cast"),
        "pcreg-3dmatch": pcreg_3dmatch,
        "pcreg-kitti": pcreg_kitti,
        "cpu-small": cpu_small,
    }


PRESETS: dict[str, MTPCRConfig] = _presets()
"""Configurations by name.

- ``"3dmatch"``, ``"kitti"``: MT-PCR exactly as the authors' code computes it (an1iu/MT-PCR with its
  ``config/3dmatch.json`` / ``config/kitti.json``): every option at the authors' value, RANSAC over the coarse
  correspondences at inference on 3DMatch (their ``"ransac": true``), one weighted SVD on KITTI.
- ``"cast-3dmatch"``, ``"cast-kitti"``: CAST (RenlangHuang/CAST), the same network with geometric
  self-attention in place of the Mamba stage; its data voxel is the model voxel (0.025 / 0.3).
- ``"pcreg-3dmatch"``, ``"pcreg-kitti"``: the same numbers with pcreg's own variant of every option (K nearest
  neighbours, no biases, pre-norm Mamba, seeds among consistent nodes, pose hypotheses, ...).
- ``"cpu-small"``: the small network of the shipped weights (pcreg's variants, KITTI's 0.3 m geometry).

The table of every difference and the option that selects it is in the guide ("Using the authors'
checkpoints").
"""
