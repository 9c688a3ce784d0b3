"""The weighted total loss of MT-PCR (CAST's ``OverallLoss``), its configuration and presets.

:class:`MTPCRLoss` takes a model output (any object with the attributes of
``pcreg.models.mtpcr.MTPCROutput``) and the ground-truth ``T_target_source``, builds every label itself
(:func:`~pcreg.losses.node_overlap`, :func:`~pcreg.losses.matching_weights`,
:func:`~pcreg.losses.candidate_labels`) and returns one entry per term plus their weighted ``"total"``.

Examples:
    >>> from pcreg.losses import LossConfig
    >>> LossConfig.preset("kitti").sigma_r
    1.2
    >>> LossConfig.preset("modelnet")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: unknown loss preset 'modelnet'; choose one of '3dmatch', 'kitti', 'cpu-small', ...
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

import torch
from torch import Tensor, nn

from ..validation import check_bool, check_scalar
from ._common import check_tensor, gt_transform
from .labels import _check_radii, candidate_labels, matching_weights, node_overlap
from .terms import (_descriptor_loss_from_labels, correspondence_loss, inlier_loss, matching_nll_loss,
                    overlap_head_loss, pose_loss, probabilistic_chamfer_loss, spot_matching_loss)

__all__ = ["LossConfig", "LOSS_PRESETS", "MTPCRLoss", "LOSS_TERMS", "OUTPUT_ATTRIBUTES"]

LOSS_TERMS = ("detection", "spot", "coarse", "descriptor", "correspondence", "inlier", "pose")
"""Names of the entries :meth:`MTPCRLoss.forward` returns (besides ``"total"``), in order."""

OUTPUT_ATTRIBUTES = (
    "transform", "initial_transform", "target_nodes", "source_nodes", "spot_scores", "coarse_scores",
    "target_overlap", "source_overlap", "target_keypoints", "target_sigma", "source_keypoints", "source_sigma",
    "anchor_points", "candidate_points", "candidate_mask", "matching_logits", "virtual_points", "inlier_logits",
)
"""The ``MTPCROutput`` attributes :class:`MTPCRLoss` reads (``transform``/``initial_transform`` only with ``pose``)."""


@dataclass(frozen=True)
class LossConfig:
    """Hyperparameters of :class:`MTPCRLoss` (CAST's loss configuration).

    Get CAST's values with :meth:`preset` (``"3dmatch"``, ``"kitti"``, ``"cpu-small"``) and change single
    fields with ``dataclasses.replace(config, ...)``.

    Args:
        sigma_r: Node-overlap kernel scale in metres (:func:`~pcreg.losses.node_overlap`).
        positive_overlap: Overlap threshold of the positive node pairs (:func:`~pcreg.losses.matching_weights`).
        positive_radius: ``r_p``: keypoint match radius of the descriptor, correspondence and inlier losses.
        negative_radius: ``r_n >= r_p``: candidates (or residuals) between ``r_p`` and ``r_n`` are ignored.
        use_overlap_head: Add the overlap-head term to the coarse loss (needs ``target_overlap`` and
            ``source_overlap`` in the output).
        detection_weight: Weight of ``L_det``.
        spot_weight: Weight of ``L_spot``.
        coarse_weight: Weight of the coarse loss.
        descriptor_weight: Weight of ``L_desc``.
        correspondence_weight: Weight of ``L_corr``.
        inlier_weight: Weight of the inlier BCE.
        translation_weight: ``w_t`` of :func:`~pcreg.losses.pose_loss`.
        rotation_weight: ``w_R`` of the pose loss.
        translation_cap: Translation error cap in metres.
        rotation_cap: Rotation (Frobenius) error cap.
        pose_weight: Weight of the whole pose term in the total (CAST: 1). Its gradient, back through the
            weighted SVDs, is about 100x the matching terms' on a young model (median gradient norm 317 vs
            2-4 measured on the cpu-small model after 4608 steps), so under gradient clipping it sets the
            direction of every step; ``"cpu-small"`` uses 0.01 to let the matching heads learn.
        eps: Stabiliser inside the logs.

    Raises:
        TypeError, ValueError: a field of the wrong type or out of range.

    Examples:
        >>> import dataclasses
        >>> LossConfig.preset("3dmatch").correspondence_weight
        10.0
        >>> dataclasses.replace(LossConfig.preset("3dmatch"), spot_weight=0.0).spot_weight
        0.0
    """

    sigma_r: float = 0.075
    positive_overlap: float = 0.1
    positive_radius: float = 0.05
    negative_radius: float = 0.06
    use_overlap_head: bool = True
    detection_weight: float = 1.0
    spot_weight: float = 0.1
    coarse_weight: float = 0.5
    descriptor_weight: float = 1.0
    correspondence_weight: float = 10.0
    inlier_weight: float = 1.0
    translation_weight: float = 5.0
    rotation_weight: float = 20.0
    translation_cap: float = 2.0
    rotation_cap: float = 1.0
    pose_weight: float = 1.0
    eps: float = 1e-8

    def __post_init__(self) -> None:
        pos = dict(min=0.0, include_min=False)
        nonneg = dict(min=0.0)
        spec = {"sigma_r": pos, "positive_overlap": dict(min=0.0, max=1.0, include_max=False),
                "positive_radius": pos, "negative_radius": pos, "detection_weight": nonneg, "spot_weight": nonneg,
                "coarse_weight": nonneg, "descriptor_weight": nonneg, "correspondence_weight": nonneg,
                "inlier_weight": nonneg, "translation_weight": nonneg, "rotation_weight": nonneg,
                "translation_cap": pos, "rotation_cap": pos, "pose_weight": nonneg, "eps": nonneg}
        for name, rng in spec.items():
            object.__setattr__(self, name, check_scalar(getattr(self, name), f"LossConfig.{name}", **rng))
        _check_radii(self.positive_radius, self.negative_radius)
        object.__setattr__(self, "use_overlap_head", check_bool(self.use_overlap_head, "LossConfig.use_overlap_head"))

    @classmethod
    def preset(cls, name: str) -> "LossConfig":
        """The configuration of a named preset (a key of :data:`LOSS_PRESETS`).

        Args:
            name: ``"3dmatch"``, ``"kitti"`` or ``"cpu-small"`` (KITTI's numbers, overlap head on).

        Returns:
            The (frozen, shared) :class:`LossConfig`.

        Raises:
            ValueError: an unknown name, listing the known ones.

        Examples:
            >>> LossConfig.preset("3dmatch").use_overlap_head
            True
        """
        if not isinstance(name, str) or name not in LOSS_PRESETS:
            raise ValueError(f"unknown loss preset {name!r}; choose one of "
                             f"{', '.join(map(repr, LOSS_PRESETS))}, or build a LossConfig(...)")
        return LOSS_PRESETS[name]

    def term_weights(self) -> dict[str, float]:
        """The weight of each term of :data:`LOSS_TERMS` in the total, in that order.

        Examples:
            >>> LossConfig.preset("cpu-small").term_weights()["pose"]
            0.01
        """
        return {"detection": self.detection_weight, "spot": self.spot_weight, "coarse": self.coarse_weight,
                "descriptor": self.descriptor_weight, "correspondence": self.correspondence_weight,
                "inlier": self.inlier_weight, "pose": self.pose_weight}

    def to_dict(self) -> dict[str, Any]:
        """The fields as a plain dict (JSON-serialisable), e.g. for a checkpoint's ``config.json``.

        Examples:
            >>> LossConfig(**LossConfig.preset("kitti").to_dict()) == LossConfig.preset("kitti")
            True
        """
        return dataclasses.asdict(self)


_KITTI = LossConfig(sigma_r=1.2, positive_overlap=0.2, positive_radius=0.45, negative_radius=0.6,
                    use_overlap_head=False, detection_weight=1.0, spot_weight=0.2, coarse_weight=0.2,
                    descriptor_weight=1.0, correspondence_weight=1.0, inlier_weight=1.0)

LOSS_PRESETS: Mapping[str, LossConfig] = {
    "3dmatch": LossConfig(),
    "kitti": _KITTI,
    "cpu-small": dataclasses.replace(_KITTI, use_overlap_head=True, pose_weight=0.01),
}
"""CAST's loss settings: ``"3dmatch"`` (indoor) and ``"kitti"`` (outdoor); ``"cpu-small"`` uses KITTI's numbers
with the overlap-head term on (the ``"cpu-small"`` network has the head) and the pose term weighted 0.01 (see
``LossConfig.pose_weight``)."""


def _config(config: LossConfig | str) -> LossConfig:
    if isinstance(config, str):
        return LossConfig.preset(config)
    if not isinstance(config, LossConfig):
        raise TypeError(f"config must be a LossConfig or a preset name ({', '.join(map(repr, LOSS_PRESETS))}), "
                        f"got {type(config).__name__}")
    return config


class MTPCRLoss(nn.Module):
    """CAST's overall training loss for one MT-PCR output (batch size 1).

    Terms (see each function for the definition): ``"detection"`` (:func:`~pcreg.losses.probabilistic_chamfer_loss`),
    ``"spot"`` (:func:`~pcreg.losses.spot_matching_loss`), ``"coarse"`` (:func:`~pcreg.losses.matching_nll_loss`
    on ``coarse_scores`` plus :func:`~pcreg.losses.overlap_head_loss` when ``use_overlap_head``),
    ``"descriptor"``, ``"correspondence"`` (the same rows, from :func:`~pcreg.losses.candidate_labels`),
    ``"inlier"`` and ``"pose"`` (:func:`~pcreg.losses.pose_loss` of ``initial_transform`` plus that of
    ``transform``). ``"total"`` is the weighted sum (the pose term weighted by ``pose_weight``).

    Args:
        config: A :class:`LossConfig` or a preset name.

    Examples:
        >>> import torch
        >>> from types import SimpleNamespace
        >>> n, m, k, p = 6, 5, 0, 4
        >>> pts = torch.rand(n, 3)
        >>> out = SimpleNamespace(
        ...     transform=torch.eye(4), initial_transform=torch.eye(4), target_nodes=pts, source_nodes=pts[:m],
        ...     spot_scores=(torch.full((n, m), 0.2),), coarse_scores=torch.full((n, m), 0.2),
        ...     target_overlap=None, source_overlap=None, target_keypoints=pts, target_sigma=torch.ones(n),
        ...     source_keypoints=pts[:m], source_sigma=torch.ones(m), anchor_points=torch.zeros(k, 3),
        ...     candidate_points=torch.zeros(k, p, 3), candidate_mask=torch.ones(k, p, dtype=torch.bool),
        ...     matching_logits=torch.zeros(k, p), virtual_points=torch.zeros(k, 3), inlier_logits=torch.zeros(k))
        >>> losses = MTPCRLoss("kitti")(out, torch.eye(4))
        >>> sorted(losses)
        ['coarse', 'correspondence', 'descriptor', 'detection', 'inlier', 'pose', 'spot', 'total']
        >>> bool(torch.isfinite(losses["total"]))
        True
    """

    def __init__(self, config: LossConfig | str = "3dmatch") -> None:
        super().__init__()
        self.config = _config(config)

    def extra_repr(self) -> str:
        return repr(self.config)

    def forward(self, output: Any, T_target_source: Any, *, pose: bool = True) -> dict[str, Tensor]:
        """Every loss term and the weighted total.

        Args:
            output: An ``MTPCROutput`` or any object with the attributes of :data:`OUTPUT_ATTRIBUTES`.
            T_target_source: Ground-truth rigid (4, 4) transform (torch or numpy).
            pose: Include the pose loss (CAST adds it only after the ``pretrain_feat_epochs`` first epochs);
                when False, ``"pose"`` is a constant 0.

        Returns:
            ``{"detection", "spot", "coarse", "descriptor", "correspondence", "inlier", "pose", "total"}``,
            scalar tensors; ``"total"`` is differentiable.

        Raises:
            TypeError: ``output`` lacks attributes (all missing names are listed).
            ValueError: inconsistent shapes, a non-rigid transform, ``use_overlap_head`` without overlaps.
        """
        cfg = self.config
        needed = [a for a in OUTPUT_ATTRIBUTES if pose or a not in ("transform", "initial_transform")]
        missing = [a for a in needed if not hasattr(output, a)]
        if missing:
            raise TypeError(f"output must have the MTPCROutput attributes; {type(output).__name__} lacks "
                            f"{', '.join(missing)}")
        pose = check_bool(pose, "pose")
        target_nodes = check_tensor(output.target_nodes, "output.target_nodes", "(N, 3)", 2, last=3)
        T = gt_transform(T_target_source, target_nodes)

        overlap = node_overlap(target_nodes, output.source_nodes, T, cfg.sigma_r)
        weights = matching_weights(overlap, cfg.positive_overlap)
        terms: dict[str, Tensor] = {}
        terms["detection"] = probabilistic_chamfer_loss(output.target_keypoints, output.target_sigma,
                                                        output.source_keypoints, output.source_sigma, T)
        spot_scores = output.spot_scores
        if isinstance(spot_scores, Tensor) or len(spot_scores) > 0:
            terms["spot"] = spot_matching_loss(spot_scores, weights, cfg.eps)
        else:
            terms["spot"] = output.coarse_scores.sum() * 0
        coarse = matching_nll_loss(output.coarse_scores, weights, cfg.eps)
        if cfg.use_overlap_head:
            if output.target_overlap is None or output.source_overlap is None:
                raise ValueError("LossConfig.use_overlap_head is True but output.target_overlap / source_overlap "
                                 "is None (the model has no overlap head); use a config with "
                                 "use_overlap_head=False (e.g. the 'kitti' preset) or turn the head on")
            coarse = coarse + overlap_head_loss(output.target_overlap, output.source_overlap, weights, cfg.eps)
        terms["coarse"] = coarse

        labels = candidate_labels(output.candidate_points, output.candidate_mask, output.anchor_points, T,
                                  cfg.positive_radius, cfg.negative_radius)
        logits = check_tensor(output.matching_logits, "output.matching_logits", "(K, P)", 2)
        if logits.shape != output.candidate_mask.shape:
            raise ValueError(f"output.matching_logits must have the shape of candidate_mask "
                             f"{tuple(output.candidate_mask.shape)}, got {tuple(logits.shape)}")
        terms["descriptor"] = _descriptor_loss_from_labels(logits, labels.positive_index, labels.row_mask,
                                                           labels.excluded)
        terms["correspondence"] = correspondence_loss(output.anchor_points, output.virtual_points, T,
                                                      labels.row_mask)
        terms["inlier"] = inlier_loss(output.inlier_logits, output.anchor_points, output.virtual_points, T,
                                      cfg.positive_radius, cfg.negative_radius)
        if pose:
            kw = dict(translation_weight=cfg.translation_weight, rotation_weight=cfg.rotation_weight,
                      translation_cap=cfg.translation_cap, rotation_cap=cfg.rotation_cap)
            terms["pose"] = pose_loss(output.initial_transform, T, **kw) + pose_loss(output.transform, T, **kw)
        else:
            terms["pose"] = torch.zeros((), dtype=target_nodes.dtype, device=target_nodes.device)

        w = cfg.term_weights()
        terms["total"] = sum(w[name] * terms[name] for name in LOSS_TERMS)
        return terms
