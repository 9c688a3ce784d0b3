"""MT-PCR: the coarse-to-fine registration network (CAST pipeline, Mamba superpoint self-attention).

A pair flows through four stages (reference: ``cast-pipeline.md`` sections 1 and 8b):

1. **Features.** Both clouds, voxelized at ``voxel_size`` and packed ``[target; source]``, go through the
   KPConv-FPN (:class:`~pcreg.nn.backbone.KPConvFPN`): level 1 gives the *dense* points, level 2 the
   *semi-dense nodes*, the coarsest level the *superpoints*.
2. **Coarse matching.** :class:`~pcreg.nn.coarse.SpotGuidedCoarseMatching`: Mamba over the Z-order
   serialized superpoints then Transformer cross-attention (no order indicator), fused with the nodes;
   dual-softmax scores, compatibility-weighted confidence, seeds and spots, consistency-aware and
   spot-guided attention. An overlap head, an output projection and a last dual softmax give the coarse
   scores; their mutual nearest neighbours are the coarse correspondences.
3. **Keypoints.** :class:`~pcreg.nn.keypoints.KeypointDetector` gives one keypoint (with uncertainty
   ``sigma`` and a descriptor) per node. Each target keypoint near a matched target node gets the
   ``patch_k`` source keypoints nearest to the matched source node as candidates;
   :class:`~pcreg.nn.matching.KeypointMatching` turns them into a virtual correspondence,
   :class:`~pcreg.nn.compatibility.CompatibilityGraphFilter` weighs it, and a weighted SVD
   (:func:`~pcreg.solvers.kabsch`) gives the initial pose.
4. **Fine registration.** :class:`~pcreg.nn.matching.FineMatching` matches the dense source points moved by
   the initial pose to their dense target neighbours; one weighted SVD over the keypoint correspondences
   within ``local_matching_radius`` and the dense ones gives the final ``T_target_source``.

Inference needs no ground truth. Training labels are built outside ``forward`` from the pair's pose
(:mod:`pcreg.losses`); the only training-time input of ``forward`` is the optional ``coarse_mask`` used for
teacher forcing (:meth:`MTPCR.teacher_mask`).

CAST compares two thresholds with **squared** distances; here they are plain distances, converted by the
named constants :data:`KEYPOINT_NODE_RADIUS_3DMATCH` and :data:`KEYPOINT_NODE_RADIUS_KITTI`. The coarse
compatibility scale ``sigma_c`` stays in squared units, as in CAST (it scales a difference of squared
distances, not a threshold).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from ..exceptions import DegenerateInputError
from ..nn.backbone import PRESETS as BACKBONE_PRESETS
from ..nn.backbone import BackbonePreset, KPConvFPN, Pyramid, UnaryBlock, build_pyramid
from ..nn.coarse import SpotGuidedCoarseMatching, squared_distances
from ..nn.compatibility import CompatibilityGraphFilter
from ..nn.hybrid import BLOCKS, CROSS_ATTENTIONS
from ..nn.keypoints import KeypointDetector
from ..nn.matching import FineMatching, KeypointMatching, dual_softmax, mutual_nearest
from ..validation import check_bool, check_points, check_random_state

__all__ = [
    "MTPCR",
    "MTPCRConfig",
    "MTPCRInputs",
    "MTPCROutput",
    "CONFIG_PRESETS",
    "KEYPOINT_NODE_RADIUS_3DMATCH",
    "KEYPOINT_NODE_RADIUS_KITTI",
]

KEYPOINT_NODE_RADIUS_3DMATCH = math.sqrt(0.1)
"""CAST's 3DMatch ``keypoint_node_threshold`` of 0.1 m², compared there with squared distances: 0.316 m."""

KEYPOINT_NODE_RADIUS_KITTI = math.sqrt(1.8)
"""CAST's KITTI ``keypoint_node_threshold`` of 1.8 m², compared there with squared distances: 1.342 m."""


@dataclass(frozen=True)
class MTPCRConfig:
    """Every hyperparameter of :class:`MTPCR` (presets in :data:`CONFIG_PRESETS`; see :meth:`preset`).

    Lengths are in the data's unit (metres for the presets); ``sigma_c`` is in squared units.

    Attributes:
        backbone: the KPConv-FPN and pyramid settings (its ``voxel_size`` is the input voxelization).
        max_points: at most this many points per cloud after voxelization (a seeded random subset; None: all).
        hidden_dim: width of the coarse matching module (CAST: 128).
        num_heads: attention heads.
        num_blocks: coarse matching blocks.
        block: superpoint self stage: ``"hybrid"`` (MT-PCR), ``"mamba"``, ``"transformer"``, ``"geometric"`` (CAST).
        cross_attention: ``"full"`` or ``"linear"`` superpoint cross-attention.
        orders: serialization order per block (MT-PCR: ``("z", "z", "z")``; any of
            :data:`pcreg.serialization.ORDERS`, mixed lists allowed).
        serialization_grid: serialization cell (MT-PCR: 0.02 m); None fits each cloud into ``2**depth`` cells.
        depth: Z-order depth of the serialization.
        order_indicator: PointMamba's per-order affine (off in MT-PCR).
        sigma_c: coarse compatibility scale, squared units (0.15 m² / 1.8 m²).
        num_seeds: seeds of the consistency-aware attention (48).
        seed_threshold: compatibility fraction of the seed criterion (0.3).
        seed_criterion: ``"above"`` (seeds among nodes with compatibility >= 0.3 of the maximum, the stated
            intent) or ``"below"`` (CAST's code).
        spot_neighbors: candidate neighbours of the spot selection (12).
        spots: confident neighbours per node (4).
        spot_k: nodes per spot (12).
        sigma_d: geometric embedding distance scale (``block="geometric"``).
        sigma_a: geometric embedding angle scale, degrees.
        angle_k: geometric embedding angle neighbours.
        group_norm: GroupNorm groups of the coarse module and the heads.
        use_overlap_head: predict node overlap and multiply it into the coarse scores (3DMatch).
        coarse_dim: width of the output projection before the coarse dual softmax (256).
        detector_k: dense points grouped per keypoint (32).
        keypoint_embed_dim: detector embedding width (64).
        descriptor_dim: keypoint descriptor width (64).
        keypoint_node_radius: a target keypoint is kept if a matched node lies within this distance.
        patch_k: source keypoint candidates per kept target keypoint (16 / 24).
        filter_sigma: distance scale of the compatibility-graph outlier filter (0.1 m / 1.0 m).
        filter_layers: layers of the outlier filter (3).
        local_matching_radius: radius of the fine stage (0.15 m / 0.75 m); also the inlier bound of the pose
            hypotheses.
        pose_hypotheses: at inference, the initial pose is chosen among this many candidates from
            :func:`pcreg.solvers.local_hypotheses` (local solves over ``hypothesis_neighbors`` keypoint
            correspondences, plus the global one) by the overlap of the dense points under each; 0 keeps
            CAST's single weighted SVD, which training always uses.
        hypothesis_neighbors: keypoint correspondences per local hypothesis (16).
        fine_descriptor_dim: width of the dense descriptors (32).
        fine_k: target neighbours of each dense source point (6).
        pretrain_feat_epochs: teacher-forced first epochs without pose loss (1 / 10).
        overlap_threshold: node overlap above which a coarse pair is allowed while teacher forcing (0.1 / 0.2).
        loss: name of the :data:`pcreg.losses.LOSS_PRESETS` entry that goes with this model.
        dropout: dropout of the attention layers.
        backend: selective-scan backend (``"auto"``, ``"numba"``, ``"reference"``, ``"cuda"``).

    Examples:
        >>> cfg = MTPCRConfig.preset("cpu-small")
        >>> cfg.block, cfg.orders, cfg.order_indicator
        ('hybrid', ('z', 'z', 'z'), False)
        >>> cfg.replace(block="transformer").block
        'transformer'
    """

    backbone: BackbonePreset
    max_points: int | None = 30000
    hidden_dim: int = 128
    num_heads: int = 4
    num_blocks: int = 3
    block: str = "hybrid"
    cross_attention: str = "full"
    orders: tuple[str, ...] = ("z", "z", "z")
    serialization_grid: float | None = 0.02
    depth: int = 16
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
    use_overlap_head: bool = True
    coarse_dim: int = 256
    detector_k: int = 32
    keypoint_embed_dim: int = 64
    descriptor_dim: int = 64
    keypoint_node_radius: float = KEYPOINT_NODE_RADIUS_3DMATCH
    patch_k: int = 16
    filter_sigma: float = 0.1
    filter_layers: int = 3
    local_matching_radius: float = 0.15
    pose_hypotheses: int = 24
    hypothesis_neighbors: int = 16
    fine_descriptor_dim: int = 32
    fine_k: int = 6
    pretrain_feat_epochs: int = 1
    overlap_threshold: float = 0.1
    loss: str = "3dmatch"
    dropout: float = 0.0
    backend: str = "auto"

    def __post_init__(self) -> None:
        if isinstance(self.orders, str):
            object.__setattr__(self, "orders", (self.orders,))
        else:
            object.__setattr__(self, "orders", tuple(self.orders))
        if isinstance(self.backbone, dict):
            backbone = dict(self.backbone)
            backbone["neighbor_limits"] = tuple(backbone["neighbor_limits"])
            object.__setattr__(self, "backbone", BackbonePreset(**backbone))
        elif isinstance(self.backbone, str):
            object.__setattr__(self, "backbone", _backbone_preset(self.backbone))
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first inconsistent field."""
        if not isinstance(self.backbone, BackbonePreset):
            raise TypeError(f"backbone must be a BackbonePreset or a preset name, got {type(self.backbone).__name__}")
        if self.backbone.num_stages < 4:
            raise ValueError(f"backbone.num_stages must be >= 4 (dense level 1, nodes level 2, superpoints "
                             f"above), got {self.backbone.num_stages}")
        if self.block not in BLOCKS:
            raise ValueError(f"block must be one of {BLOCKS}, got {self.block!r}")
        if self.cross_attention not in CROSS_ATTENTIONS:
            raise ValueError(f"cross_attention must be one of {CROSS_ATTENTIONS}, got {self.cross_attention!r}")
        from ..serialization import ORDERS

        bad = [o for o in self.orders if o not in ORDERS]
        if not self.orders or bad:
            raise ValueError(f"orders must be a non-empty list of {sorted(ORDERS)}, got {list(self.orders)}")
        for name in ("order_indicator", "use_overlap_head"):
            object.__setattr__(self, name, check_bool(getattr(self, name), name))
        if self.seed_criterion not in ("above", "below"):
            raise ValueError(f"seed_criterion must be 'above' or 'below', got {self.seed_criterion!r}")
        positive = ("hidden_dim", "num_heads", "num_blocks", "depth", "num_seeds", "spot_neighbors", "spot_k",
                    "angle_k", "group_norm", "coarse_dim", "detector_k", "keypoint_embed_dim", "descriptor_dim",
                    "patch_k", "filter_layers", "fine_descriptor_dim", "fine_k")
        for name, low in (*((n, 1) for n in positive), ("pose_hypotheses", 0), ("hypothesis_neighbors", 3)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                what = "a positive int" if low == 1 else f"an int >= {low}"
                raise ValueError(f"{name} must be {what}, got {v!r}")
        for name in ("sigma_c", "sigma_d", "sigma_a", "keypoint_node_radius", "filter_sigma",
                     "local_matching_radius"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0 or not math.isfinite(v):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if self.max_points is not None and (not isinstance(self.max_points, int) or self.max_points < 16):
            raise ValueError(f"max_points must be None or an int >= 16, got {self.max_points!r}")
        if self.hidden_dim % self.num_heads:
            raise ValueError(f"num_heads ({self.num_heads}) must divide hidden_dim ({self.hidden_dim})")
        if self.hidden_dim % self.group_norm:
            raise ValueError(f"group_norm ({self.group_norm}) must divide hidden_dim ({self.hidden_dim})")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout!r}")

    @property
    def voxel_size(self) -> float:
        """Input voxel size (the backbone's level-0 voxel)."""
        return self.backbone.voxel_size

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> MTPCRConfig:
        """The configuration named ``name`` (``"3dmatch"``, ``"kitti"``, ``"cpu-small"``) with ``overrides``.

        Examples:
            >>> MTPCRConfig.preset("kitti").backbone.voxel_size
            0.3
        """
        if name not in CONFIG_PRESETS:
            raise ValueError(f"unknown MT-PCR preset {name!r}; choose one of {sorted(CONFIG_PRESETS)}")
        return CONFIG_PRESETS[name].replace(**overrides)

    def replace(self, **changes: Any) -> MTPCRConfig:
        """A copy with some fields changed (validated)."""
        unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(self)})
        if unknown:
            raise ValueError(f"unknown MTPCRConfig field(s) {unknown}")
        return dataclasses.replace(self, **changes)

    #: fields that change only inference (eval mode), never a training step: a run may resume across them
    INFERENCE_FIELDS: ClassVar[tuple[str, ...]] = ("pose_hypotheses", "hypothesis_neighbors")

    def training_fields(self) -> dict[str, Any]:
        """:meth:`to_dict` without :attr:`INFERENCE_FIELDS`: what must match for a training run to resume."""
        d = self.to_dict()
        for name in self.INFERENCE_FIELDS:
            d.pop(name)
        return d

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (:meth:`from_dict` inverts it)."""
        d = dataclasses.asdict(self)
        d["orders"] = list(self.orders)
        d["backbone"]["neighbor_limits"] = list(self.backbone.neighbor_limits)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MTPCRConfig:
        """Rebuild a configuration from :meth:`to_dict` output; unknown keys are an error."""
        unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"unknown MTPCRConfig field(s) {unknown}")
        return cls(**d)


def _backbone_preset(name: str) -> BackbonePreset:
    if name not in BACKBONE_PRESETS:
        raise ValueError(f"unknown backbone preset {name!r}; choose one of {sorted(BACKBONE_PRESETS)}")
    return BACKBONE_PRESETS[name]


CONFIG_PRESETS: dict[str, MTPCRConfig] = {
    # CAST config/3dmatch.json with MT-PCR's Mamba blocks
    "3dmatch": MTPCRConfig(BACKBONE_PRESETS["3dmatch"]),
    # CAST config/kitti.json with MT-PCR's Mamba blocks
    "kitti": MTPCRConfig(
        BACKBONE_PRESETS["kitti"], sigma_c=1.8, sigma_d=4.8, use_overlap_head=False,
        keypoint_node_radius=KEYPOINT_NODE_RADIUS_KITTI, patch_k=24, filter_sigma=1.0, local_matching_radius=0.75,
        pretrain_feat_epochs=10, overlap_threshold=0.2, loss="kitti",
    ),
    # a small network for 2 CPU cores, on KITTI's geometry (0.3 voxels); rescale inputs to use it elsewhere
    "cpu-small": MTPCRConfig(
        BACKBONE_PRESETS["cpu-small"], max_points=4000, hidden_dim=64, group_norm=8, coarse_dim=64, sigma_c=1.8,
        sigma_d=4.8, use_overlap_head=True, detector_k=16, keypoint_embed_dim=32, descriptor_dim=32,
        keypoint_node_radius=KEYPOINT_NODE_RADIUS_KITTI, patch_k=16, filter_sigma=1.0, filter_layers=2,
        local_matching_radius=0.75, fine_descriptor_dim=16, pretrain_feat_epochs=1, overlap_threshold=0.2,
        loss="cpu-small",
    ),
}
"""MT-PCR configurations by name: CAST's 3DMatch and KITTI settings, and ``"cpu-small"`` for CPU training."""


# ---------------------------------------------------------------------------------------------------------
# inputs and outputs


@dataclass(frozen=True)
class MTPCRInputs:
    """A pair prepared for :meth:`MTPCR.forward` by :meth:`MTPCR.preprocess` (no ground truth inside).

    Attributes:
        pyramid: the packed ``[target; source]`` KPConv pyramid.
        detector_neighbors: per cloud (target, source), (N_2, detector_k) local indices of each node's
            nearest level-1 points, padded with the cloud's level-1 size.
        source_index: (Ns,) int64 indices into the caller's source points of the level-0 source points.
        target_index: (Nt,) int64, the same for the target.

    Shape:
        see :class:`~pcreg.nn.backbone.Pyramid`; level i of cloud c is ``level(i, c)``.
    """

    pyramid: Pyramid
    detector_neighbors: tuple[Tensor, Tensor]
    target_index: np.ndarray
    source_index: np.ndarray

    def level(self, i: int, cloud: str) -> Tensor:
        """Points (n, 3) of level ``i`` of ``cloud`` (``"target"`` or ``"source"``)."""
        pts, lens = self.pyramid.points[i], self.pyramid.lengths[i]
        nt = int(lens[0])
        return pts[:nt] if cloud == "target" else pts[nt:]

    @property
    def target_nodes(self) -> Tensor:
        """(N, 3) semi-dense target nodes (level 2)."""
        return self.level(2, "target")

    @property
    def source_nodes(self) -> Tensor:
        """(M, 3) semi-dense source nodes (level 2)."""
        return self.level(2, "source")


@dataclass(frozen=True)
class MTPCROutput:
    """Everything :meth:`MTPCR.forward` computes for one pair (rows: target, columns: source).

    N / M: target / source semi-dense nodes (one keypoint each); K: kept keypoint correspondences with P
    candidates each; D: dense correspondences. Points are in their own cloud's frame.

    Attributes:
        transform: (4, 4) final ``T_target_source``.
        initial_transform: (4, 4) pose from the keypoint correspondences.
        converged: False when a stage had too few or degenerate correspondences (the transform is then the
            last pose that could be solved, the identity at worst).
        target_superpoints: (Nc, 3). source_superpoints: (Mc, 3).
        target_nodes: (N, 3). source_nodes: (M, 3).
        target_dense: (Nd, 3) level-1 points. source_dense: (Md, 3).
        spot_scores: per coarse block, an (N, M) dual-softmax score matrix.
        target_compatibility: (N, blocks). source_compatibility: (M, blocks).
        coarse_scores: (N, M) final coarse scores.
        target_overlap: (N,) overlap probabilities, or None without the overlap head. source_overlap: (M,).
        coarse_correspondences: (C, 2) int64 ``[target node, source node]``, mutual nearest in coarse_scores.
        target_keypoints: (N, 3). target_sigma: (N,). target_descriptors: (N, descriptor_dim). Same for source.
        keypoint_indices: (K,) int64 kept target keypoints.
        anchor_points: (K, 3) ``target_keypoints[keypoint_indices]``.
        candidate_points: (K, P, 3) source keypoint candidates. candidate_mask: (K, P) bool, True = valid.
        matching_logits: (K, P) bilinear descriptor logits (for the descriptor loss).
        virtual_points: (K, 3) virtual source correspondences of the anchors.
        inlier_logits: (K,). inlier_weights: (K,) sigmoid of the logits.
        dense_source: (D, 3) source points. dense_target: (D, 3) their correspondences. dense_weights: (D,).
    """

    transform: Tensor
    initial_transform: Tensor
    converged: bool
    target_superpoints: Tensor
    source_superpoints: Tensor
    target_nodes: Tensor
    source_nodes: Tensor
    target_dense: Tensor
    source_dense: Tensor
    spot_scores: tuple[Tensor, ...]
    target_compatibility: Tensor
    source_compatibility: Tensor
    coarse_scores: Tensor
    target_overlap: Tensor | None
    source_overlap: Tensor | None
    coarse_correspondences: Tensor
    target_keypoints: Tensor
    target_sigma: Tensor
    target_descriptors: Tensor
    source_keypoints: Tensor
    source_sigma: Tensor
    source_descriptors: Tensor
    keypoint_indices: Tensor
    anchor_points: Tensor
    candidate_points: Tensor
    candidate_mask: Tensor
    matching_logits: Tensor
    virtual_points: Tensor
    inlier_logits: Tensor
    inlier_weights: Tensor
    dense_source: Tensor
    dense_target: Tensor
    dense_weights: Tensor
    info: dict[str, Any] = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------------------
# the network


def _apply(T: Tensor, pts: Tensor) -> Tensor:
    return pts @ T[:3, :3].T + T[:3, 3]


def _weighted_svd(source: Tensor, target: Tensor, weights: Tensor) -> Tensor | None:
    """Differentiable Kabsch with clamped, normalised weights; None when it cannot be solved."""
    from ..solvers import kabsch

    w = weights.clamp_min(0.0)
    if int((w.detach() > 0).sum()) < 3:
        return None
    w = w / w.sum().clamp_min(1e-12)
    try:
        return kabsch(source, target, w)
    except (DegenerateInputError, ValueError):
        return None


class MTPCR(nn.Module):
    """The MT-PCR network for one pair (see the module docstring for the four stages).

    Args:
        config: an :class:`MTPCRConfig` or a preset name.

    Shape:
        - :meth:`preprocess`: source (Ns, 3), target (Nt, 3) -> :class:`MTPCRInputs`
        - :meth:`forward`: :class:`MTPCRInputs` -> :class:`MTPCROutput` (shapes there)

    Examples:
        >>> import torch
        >>> from pcreg.data import load_lidar_pair
        >>> from pcreg.models import MTPCR
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> pair = load_lidar_pair()
        >>> model = MTPCR("cpu-small").eval()
        >>> with torch.no_grad():
        ...     out = model(model.preprocess(pair.source, pair.target))
        >>> out.transform.shape, out.coarse_scores.shape == (len(out.target_nodes), len(out.source_nodes))
        (torch.Size([4, 4]), True)
    """

    def __init__(self, config: MTPCRConfig | str = "3dmatch") -> None:
        super().__init__()
        if isinstance(config, str):
            config = MTPCRConfig.preset(config)
        if not isinstance(config, MTPCRConfig):
            raise TypeError(f"config must be an MTPCRConfig or a preset name, got {type(config).__name__}")
        self.config = cfg = config
        bb = cfg.backbone
        self.backbone = KPConvFPN(**bb.model_kwargs())
        widths = self.backbone.widths
        dense_dim, node_dim, superpoint_dim = bb.output_dim, widths[2], widths[-1]
        self.coarse = SpotGuidedCoarseMatching(
            superpoint_dim, node_dim, d_model=cfg.hidden_dim, num_heads=cfg.num_heads, num_blocks=cfg.num_blocks,
            block=cfg.block, cross_attention=cfg.cross_attention, orders=cfg.orders,
            grid_size=cfg.serialization_grid, depth=cfg.depth, order_indicator=cfg.order_indicator,
            sigma_c=cfg.sigma_c, num_seeds=cfg.num_seeds, seed_threshold=cfg.seed_threshold,
            seed_criterion=cfg.seed_criterion, k=cfg.spot_neighbors, spots=cfg.spots, spot_k=cfg.spot_k,
            sigma_d=cfg.sigma_d, sigma_a=cfg.sigma_a, angle_k=cfg.angle_k, group_norm=cfg.group_norm,
            dropout=cfg.dropout, backend=cfg.backend,
        )
        if cfg.use_overlap_head:
            self.overlap_head = nn.ModuleList([
                UnaryBlock(cfg.hidden_dim + cfg.num_blocks, cfg.hidden_dim, cfg.group_norm),
                UnaryBlock(cfg.hidden_dim, cfg.hidden_dim, cfg.group_norm),
                nn.Linear(cfg.hidden_dim, 1),
            ])
        else:
            self.overlap_head = None
        self.coarse_proj = nn.Linear(cfg.hidden_dim, cfg.coarse_dim)
        gn = math.gcd(cfg.group_norm, cfg.keypoint_embed_dim, cfg.descriptor_dim)
        self.detector = KeypointDetector(dense_dim, embed_dim=cfg.keypoint_embed_dim,
                                         descriptor_dim=cfg.descriptor_dim, group_norm=gn)
        self.keypoint_matching = KeypointMatching(cfg.descriptor_dim, feature_dim=cfg.descriptor_dim, group_norm=gn)
        self.inlier_filter = CompatibilityGraphFilter(cfg.descriptor_dim, cfg.descriptor_dim,
                                                      num_layers=cfg.filter_layers, sigma=cfg.filter_sigma,
                                                      group_norm=gn)
        self.fine_matching = FineMatching(dense_dim, cfg.fine_descriptor_dim, k=cfg.fine_k,
                                          radius=cfg.local_matching_radius)

    # -- inputs ----------------------------------------------------------------------------------------------

    def preprocess(self, source: Any, target: Any, *, random_state: Any = 0) -> MTPCRInputs:
        """Voxelize, subsample to ``max_points``, build the pyramid and the detector neighbourhoods.

        Args:
            source: (Ns, 3) source points (numpy or torch).
            target: (Nt, 3) target points.
            random_state: seed of the ``max_points`` subsets.

        Returns:
            :class:`MTPCRInputs` on the model's device.
        """
        from ..ops import knn
        from ..registration.classical import downsample

        cfg = self.config
        rng = check_random_state(random_state)
        clouds, indices = [], []
        for name, pts in (("target", target), ("source", source)):
            p = check_points(pts.detach().cpu().numpy() if isinstance(pts, Tensor) else pts, name, min_points=16)
            p = np.asarray(p, dtype=np.float64)
            sub_points, first = downsample(p, cfg.voxel_size)
            keep = np.arange(len(sub_points))
            if cfg.max_points is not None and len(keep) > cfg.max_points:
                keep = np.sort(rng.choice(len(keep), cfg.max_points, replace=False))
            clouds.append(sub_points[keep])
            indices.append(first[keep])
        lens = [len(c) for c in clouds]
        pyramid = build_pyramid(np.concatenate(clouds), lens, **cfg.backbone.pyramid_kwargs())
        nodes, nodes_len = pyramid.points[2], pyramid.lengths[2]
        dense, dense_len = pyramid.points[1], pyramid.lengths[1]
        for lvl, ln in enumerate(pyramid.lengths):
            if int(ln.min()) < 3 and lvl <= 2:
                raise ValueError(
                    f"a cloud has {int(ln.min())} points at pyramid level {lvl}; the clouds are too small for "
                    f"voxel_size={cfg.voxel_size} (rescale the input or use a smaller voxel)"
                )
        idx = knn(nodes, dense, cfg.detector_k, query_lengths=nodes_len, support_lengths=dense_len).indices
        nt1, n1 = int(dense_len[0]), dense.shape[0]
        ntn = int(nodes_len[0])
        t_idx = idx[:ntn].clone()
        t_idx[t_idx == n1] = nt1
        s_idx = idx[ntn:] - nt1
        device = self._device()
        return MTPCRInputs(pyramid.to(device), (t_idx.to(device), s_idx.to(device)), indices[0], indices[1])

    def _device(self) -> torch.device:
        return next(self.parameters()).device

    @torch.no_grad()
    def teacher_mask(self, inputs: MTPCRInputs, T_target_source: Any) -> Tensor:
        """Coarse pairs allowed while teacher forcing: node overlap above ``overlap_threshold`` (CAST).

        Shape:
            -> (N, M) bool
        """
        from ..losses import node_overlap

        T = torch.as_tensor(np.asarray(T_target_source, dtype=np.float64) if not isinstance(T_target_source, Tensor)
                            else T_target_source, device=inputs.target_nodes.device)
        sigma = _loss_config(self.config.loss).sigma_r
        return node_overlap(inputs.target_nodes.double(), inputs.source_nodes.double(), T.double(),
                            sigma) > self.config.overlap_threshold

    # -- forward ---------------------------------------------------------------------------------------------

    def forward(self, inputs: MTPCRInputs, *, coarse_mask: Tensor | None = None) -> MTPCROutput:
        """Register a prepared pair; ``coarse_mask`` (N, M) bool restricts the coarse correspondences."""
        if not isinstance(inputs, MTPCRInputs):
            raise TypeError(f"inputs must be MTPCRInputs (use model.preprocess(source, target)), "
                            f"got {type(inputs).__name__}")
        cfg = self.config
        pyr = inputs.pyramid
        dtype = next(self.parameters()).dtype
        feats = self.backbone(torch.ones(pyr.points[0].shape[0], 1, dtype=dtype, device=pyr.points[0].device), pyr)

        def split(level: int, f: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
            nt = int(pyr.lengths[level][0])
            p = pyr.points[level].to(dtype)
            return p[:nt], p[nt:], f[:nt], f[nt:]

        t_sp, s_sp, ft_sp, fs_sp = split(pyr.num_stages - 1, feats[-1])
        t_nd, s_nd, ft_nd, fs_nd = split(2, feats[1])
        t_de, s_de, ft_de, fs_de = split(1, feats[0])

        # keypoints (one per node)
        kp_t, sig_t, desc_t = self.detector(t_nd, t_de, ft_de, inputs.detector_neighbors[0])
        kp_s, sig_s, desc_s = self.detector(s_nd, s_de, fs_de, inputs.detector_neighbors[1])

        # coarse matching
        coarse = self.coarse(t_sp, ft_sp, s_sp, fs_sp, t_nd, ft_nd, s_nd, fs_nd)
        o_t = o_s = None
        if self.overlap_head is not None:
            o_t = self._overlap(coarse.target_feats, coarse.target_compatibility)
            o_s = self._overlap(coarse.source_feats, coarse.source_compatibility)
        scores = dual_softmax(self.coarse_proj(coarse.target_feats), self.coarse_proj(coarse.source_feats))
        if o_t is not None:
            scores = scores * o_t[:, None] * o_s[None, :]
        if coarse_mask is not None and tuple(coarse_mask.shape) != tuple(scores.shape):
            raise ValueError(f"coarse_mask must have shape (N, M) = {tuple(scores.shape)}, got "
                             f"{tuple(coarse_mask.shape)}")
        corr = mutual_nearest(scores.detach(), mask=coarse_mask)

        # keypoint correspondences
        kidx, cand_idx, cand_mask = self._assign_keypoints(corr, t_nd, kp_t.detach(), s_nd, kp_s.detach())
        anchors = kp_t[kidx]
        cand_pts = kp_s[cand_idx]
        matches = self.keypoint_matching(desc_t[kidx], sig_t[kidx], cand_pts, desc_s[cand_idx], sig_s[cand_idx],
                                         cand_mask)
        virtual = matches.virtual_points
        inlier_logits = self.inlier_filter(matches.features, anchors, virtual)
        inlier_w = torch.sigmoid(inlier_logits)
        eye = torch.eye(4, dtype=dtype, device=t_nd.device)
        converged = True
        T0 = _weighted_svd(virtual, anchors, inlier_w) if len(kidx) >= 3 else None
        if T0 is None:
            converged, T0 = False, eye
        elif not self.training and cfg.pose_hypotheses > 0:
            chosen = self._verified_hypothesis(virtual.detach(), anchors.detach(), inlier_w.detach(),
                                               s_de.detach(), t_de.detach())
            T0 = T0 if chosen is None else chosen.to(dtype)

        # fine registration
        with torch.no_grad():
            near = (anchors - _apply(T0, virtual)).norm(dim=1) < cfg.local_matching_radius
        moved = _apply(T0, s_de)
        nbr = self._fine_neighbors(moved.detach(), t_de)
        dense_tgt, dense_w = self.fine_matching(moved, fs_de, t_de, ft_de, nbr)
        T = _weighted_svd(torch.cat([virtual[near], s_de]), torch.cat([anchors[near], dense_tgt]),
                          torch.cat([inlier_w[near], dense_w]))
        if T is None:
            converged, T = False, T0
        info = {"num_coarse": int(corr.shape[0]), "num_keypoint_correspondences": int(len(kidx)),
                "num_local_keypoints": int(near.sum()), "num_dense": int((dense_w > 0).sum())}
        return MTPCROutput(
            transform=T, initial_transform=T0, converged=converged,
            target_superpoints=t_sp, source_superpoints=s_sp, target_nodes=t_nd, source_nodes=s_nd,
            target_dense=t_de, source_dense=s_de, spot_scores=coarse.spot_scores,
            target_compatibility=coarse.target_compatibility, source_compatibility=coarse.source_compatibility,
            coarse_scores=scores, target_overlap=o_t, source_overlap=o_s, coarse_correspondences=corr,
            target_keypoints=kp_t, target_sigma=sig_t, target_descriptors=desc_t,
            source_keypoints=kp_s, source_sigma=sig_s, source_descriptors=desc_s,
            keypoint_indices=kidx, anchor_points=anchors, candidate_points=cand_pts, candidate_mask=cand_mask,
            matching_logits=matches.matching_logits, virtual_points=virtual, inlier_logits=inlier_logits,
            inlier_weights=inlier_w, dense_source=s_de, dense_target=dense_tgt, dense_weights=dense_w, info=info,
        )

    @torch.no_grad()
    def _verified_hypothesis(self, virtual: Tensor, anchors: Tensor, weights: Tensor, s_de: Tensor,
                             t_de: Tensor) -> Tensor | None:
        """The candidate pose (4, 4) under which most dense source points (S, 3) land near dense target points.

        None when no local group nor the global one determines a rotation (the caller keeps its SVD).

        Candidates: :func:`pcreg.solvers.local_hypotheses` over the weighted keypoint correspondences (K, 3),
        inlier bound ``local_matching_radius``. Overlap: the fraction of source points with a target point
        within twice the input voxel (the dense level's spacing); ties go to the better correspondence score.
        """
        from ..geometry import apply_transform
        from ..ops import KDTree
        from ..solvers import local_hypotheses

        cfg = self.config
        try:
            hyp = local_hypotheses(virtual, anchors, weights, inlier_threshold=cfg.local_matching_radius,
                                   neighbors=cfg.hypothesis_neighbors, num_hypotheses=cfg.pose_hypotheses)
        except ValueError:  # no group determines a rotation: keep the one weighted SVD
            return None
        T = hyp.transformations  # (H, 4, 4) float64, best score first
        moved = apply_transform(s_de.to(T.dtype), T).reshape(-1, 3)  # (H * S, 3)
        dist = KDTree(t_de).knn(moved, 1).distances.reshape(T.shape[0], -1)
        overlap = (dist < 2.0 * cfg.voxel_size).sum(1)
        return T[int(torch.argmax(overlap))]  # argmax: the first maximum

    def _overlap(self, feats: Tensor, compat: Tensor) -> Tensor:
        x = torch.cat([feats, compat.to(feats.dtype)], dim=1)
        for layer in self.overlap_head:
            x = layer(x)
        return torch.sigmoid(x[:, 0])

    @torch.no_grad()
    def _assign_keypoints(self, corr: Tensor, t_nd: Tensor, kp_t: Tensor, s_nd: Tensor,
                          kp_s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Kept target keypoints (K,) and their source candidates (K, P) with validity (K, P)."""
        cfg = self.config
        device = t_nd.device
        p = min(cfg.patch_k, kp_s.shape[0])
        if corr.shape[0] == 0:
            empty = torch.zeros(0, dtype=torch.long, device=device)
            return empty, torch.zeros(0, p, dtype=torch.long, device=device), torch.zeros(0, p, dtype=torch.bool,
                                                                                           device=device)
        d2 = squared_distances(kp_t, t_nd[corr[:, 0]])
        best, which = d2.min(dim=1)
        keep = best < cfg.keypoint_node_radius**2
        kidx = torch.nonzero(keep).flatten()
        patches = squared_distances(s_nd[corr[:, 1]], kp_s).topk(p, dim=1, largest=False).indices  # (C, P)
        cand = patches[which[kidx]]
        return kidx, cand, torch.ones_like(cand, dtype=torch.bool)

    def _fine_neighbors(self, moved: Tensor, t_de: Tensor) -> Tensor:
        from ..ops import knn

        idx = knn(moved.double(), t_de.detach().double(), self.config.fine_k).indices
        return idx.to(moved.device)


def _loss_config(name: str):
    from ..losses import LOSS_PRESETS

    if name not in LOSS_PRESETS:
        raise ValueError(f"unknown loss preset {name!r}; choose one of {sorted(LOSS_PRESETS)}")
    return LOSS_PRESETS[name]
