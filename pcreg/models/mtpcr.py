"""MT-PCR: the coarse-to-fine registration network (CAST pipeline, Mamba superpoint self-attention).

A pair flows through four stages (CAST, Huang et al., NeurIPS 2024; ``docs/guide/mtpcr.md``):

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
named constants :data:`~pcreg.models.config.KEYPOINT_NODE_RADIUS_3DMATCH` and
:data:`~pcreg.models.config.KEYPOINT_NODE_RADIUS_KITTI`. The coarse
compatibility scale ``sigma_c`` stays in squared units, as in CAST (it scales a difference of squared
distances, not a threshold).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ..exceptions import DegenerateInputError
from ..nn.backbone import KPConvFPN, Pyramid, UnaryBlock, build_pyramid
from ..nn.coarse import SpotGuidedCoarseMatching, squared_distances
from ..nn.compatibility import CompatibilityGraphFilter
from ..nn.keypoints import KeypointDetector
from ..nn.matching import FineMatching, KeypointMatching, dual_softmax, mutual_nearest
from ..validation import check_points, check_random_state
from .config import MTPCRConfig

__all__ = ["MTPCR", "MTPCRInputs", "MTPCROutput"]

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
        initial_transform: (4, 4) initial pose (from the keypoint correspondences, as ``inference.pose`` chooses it).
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


def _direct_squared_distances(x: Tensor, y: Tensor) -> Tensor:
    """Pairwise squared distances (N, M) from the coordinate differences (as pytorch3d's ``knn_points``)."""
    return ((x[:, None, :] - y[None, :, :]) ** 2).sum(-1)


def _weighted_svd(source: Tensor, target: Tensor, weights: Tensor, eps: float = 0.0,
                  orthogonalize: bool = False) -> Tensor | None:
    """Differentiable Kabsch with clamped weights (see :func:`pcreg.solvers.kabsch` for ``eps``/``orthogonalize``).

    ``eps`` 0: the weights are normalised exactly; otherwise divided by ``sum + eps`` (the authors' form).
    None when it cannot be solved (fewer than 3 positive weights, degenerate geometry).
    """
    from ..solvers import kabsch

    w = weights.clamp_min(0.0)
    if int((w.detach() > 0).sum()) < 3:
        return None
    if eps == 0:
        w = w / w.sum().clamp_min(1e-12)
    try:
        return kabsch(source, target, w, weight_eps=eps, orthogonalize=orthogonalize)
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
        bb, co, kp, fi = cfg.backbone, cfg.coarse, cfg.keypoints, cfg.fine
        self.backbone = KPConvFPN(**bb.model_kwargs())
        widths = self.backbone.widths
        dense_dim, node_dim, superpoint_dim = bb.output_dim, widths[2], widths[-1]
        self.coarse = SpotGuidedCoarseMatching(superpoint_dim, node_dim, **co.module_kwargs())
        if co.use_overlap_head:
            self.overlap_head = nn.ModuleList([
                UnaryBlock(co.d_model + co.num_blocks, co.d_model, co.group_norm, bias=co.overlap_head_bias),
                UnaryBlock(co.d_model, co.d_model, co.group_norm, bias=co.overlap_head_bias),
                nn.Linear(co.d_model, 1),
            ])
        else:
            self.overlap_head = None
        self.coarse_proj = nn.Linear(co.d_model, co.coarse_dim)
        gn = math.gcd(co.group_norm, kp.embed_dim, kp.descriptor_dim)
        self.detector = KeypointDetector(dense_dim, embed_dim=kp.embed_dim, descriptor_dim=kp.descriptor_dim,
                                         group_norm=gn, sigma_bias=kp.sigma_bias)
        self.keypoint_matching = KeypointMatching(kp.descriptor_dim, top_k=kp.top_k, top_k_scope=kp.top_k_scope,
                                                  feature_dim=kp.descriptor_dim, group_norm=gn,
                                                  learnable=kp.learnable, feature_bias=kp.feature_bias)
        self.inlier_filter = CompatibilityGraphFilter(kp.descriptor_dim, kp.descriptor_dim, num_layers=kp.filter_layers,
                                                      sigma=kp.filter_sigma, group_norm=gn, unary_bias=kp.filter_bias,
                                                      detach_points=kp.detach_filter_inputs,
                                                      sigma_as_parameter=kp.filter_sigma_parameter)
        self.fine_matching = FineMatching(dense_dim, fi.descriptor_dim, k=fi.k, radius=fi.local_matching_radius,
                                          prior_radius_sq=fi.prior_radius_sq)

    @classmethod
    def from_upstream(cls, path: Any, preset: str = "3dmatch", *, device: Any = "cpu") -> MTPCR:
        """The network of an authors' checkpoint (MT-PCR or CAST ``.pth`` / ``.pth.tar``), in eval mode.

        The file is read with ``torch.load(weights_only=True)`` (nothing is unpickled); every tensor of its
        ``model`` entry is mapped or is one of :data:`pcreg.models.upstream.UNUSED_BY_DESIGN`, and the model
        is loaded strictly (see :func:`pcreg.models.upstream.load_upstream`).

        Args:
            path: the checkpoint file.
            preset: ``"3dmatch"``, ``"kitti"`` (MT-PCR) or ``"cast-3dmatch"``, ``"cast-kitti"`` (CAST), or an
                upstream-exact :class:`MTPCRConfig`.
            device: where the network goes.

        Raises:
            FileNotFoundError: no such file.
            ValueError: an unreadable or truncated file, one that needs unpickling, another network's file,
                a preset that does not fit it (each message names the file and the keys).
        """
        from .upstream import load_upstream

        return load_upstream(path, preset, device=device)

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
        from ..ops import downsample, knn

        cfg = self.config
        rng = check_random_state(random_state)
        clouds, indices = [], []
        for name, pts in (("target", target), ("source", source)):
            p = check_points(pts.detach().cpu().numpy() if isinstance(pts, Tensor) else pts, name, min_points=16)
            p = np.asarray(p, dtype=np.float64)
            sub_points, first = downsample(p, cfg.backbone.level0_voxel_size)
            keep = np.arange(len(sub_points))
            limit = cfg.backbone.max_points
            if limit is not None and len(keep) > limit:
                keep = np.sort(rng.choice(len(keep), limit, replace=False))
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
        idx = knn(nodes, dense, cfg.keypoints.detector_k, query_lengths=nodes_len, support_lengths=dense_len).indices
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
    def teacher_mask(self, inputs: MTPCRInputs, T_target_source: Any, *, sigma_r: float,
                     threshold: float) -> Tensor:
        """Coarse pairs allowed while teacher forcing: node overlap above ``threshold`` (CAST).

        Args:
            inputs: the prepared pair.
            T_target_source: (4, 4) ground-truth pose.
            sigma_r: node-overlap kernel scale (:attr:`pcreg.losses.LossConfig.sigma_r`).
            threshold: overlap above which a pair is allowed (:attr:`pcreg.training.TrainingRecipe.overlap_threshold`).

        Shape:
            -> (N, M) bool
        """
        from ..losses import node_overlap

        T = torch.as_tensor(np.asarray(T_target_source, dtype=np.float64) if not isinstance(T_target_source, Tensor)
                            else T_target_source, device=inputs.target_nodes.device)
        return node_overlap(inputs.target_nodes.double(), inputs.source_nodes.double(), T.double(),
                            sigma_r) > threshold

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
        kp, fi, inf = cfg.keypoints, cfg.fine, cfg.inference
        inlier_logits = self.inlier_filter(matches.features, anchors, virtual)
        inlier_w = torch.sigmoid(inlier_logits)
        eye = torch.eye(4, dtype=dtype, device=t_nd.device)
        converged = True
        T_r = None  # the RANSAC pose (eval mode, pose="ransac"), None when not asked for or not found
        if not self.training and inf.pose == "ransac" and len(kidx) >= 3:
            if inf.ransac_correspondences == "coarse":
                T_r = self._coarse_ransac(corr, scores.detach(), t_nd.detach(), s_nd.detach())
            else:
                T_r = self._keypoint_ransac(virtual.detach(), anchors.detach(), inlier_w.detach())
            if T_r is not None and inf.ransac_mode == "filter":
                with torch.no_grad():
                    keep = (anchors - _apply(T_r, virtual)).norm(dim=1) < inf.ransac_filter * cfg.backbone.voxel_size
                inlier_w = inlier_w * keep.to(inlier_w.dtype)
        svd = dict(eps=fi.svd_eps, orthogonalize=fi.orthogonalize and not self.training)
        if T_r is not None and inf.ransac_mode == "pose":
            T0 = T_r.to(dtype)
        else:
            T0 = _weighted_svd(virtual, anchors, inlier_w, **svd) if len(kidx) >= 3 else None
            if T0 is None:
                converged, T0 = False, eye
            elif not self.training and inf.pose == "hypotheses":
                chosen = self._verified_hypothesis(virtual.detach(), anchors.detach(), inlier_w.detach(),
                                                   s_de.detach(), t_de.detach())
                T0 = T0 if chosen is None else chosen.to(dtype)

        # fine registration
        with torch.no_grad():
            near = (anchors - _apply(T0, virtual)).norm(dim=1) < fi.local_matching_radius
        moved = _apply(T0, s_de)
        nbr = self._fine_neighbors(moved.detach(), t_de)
        dense_tgt, dense_w = self.fine_matching(moved, fs_de, t_de, ft_de, nbr)
        weights = torch.cat([inlier_w[near], dense_w])
        targets = torch.cat([anchors[near], dense_tgt])
        if fi.compose == "refine":  # a correction solved on the moved points, composed with the initial pose
            dT = _weighted_svd(torch.cat([_apply(T0, virtual[near]), moved]), targets, weights, **svd)
            T = None if dT is None else dT @ T0
        else:
            T = _weighted_svd(torch.cat([virtual[near], s_de]), targets, weights, **svd)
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
            hyp = local_hypotheses(virtual, anchors, weights, inlier_threshold=cfg.fine.local_matching_radius,
                                   neighbors=cfg.inference.hypothesis_neighbors,
                                   num_hypotheses=cfg.inference.num_hypotheses)
        except ValueError:  # no group determines a rotation: keep the one weighted SVD
            return None
        T = hyp.transformations  # (H, 4, 4) float64, best score first
        moved = apply_transform(s_de.to(T.dtype), T).reshape(-1, 3)  # (H * S, 3)
        radius = 2.0 * cfg.voxel_size  # farther points only need to be known as farther: the bound prunes the search
        dist = KDTree(t_de).knn(moved, 1, max_distance=radius).distances.reshape(T.shape[0], -1)
        overlap = (dist < radius).sum(1)
        return T[int(torch.argmax(overlap))]  # argmax: the first maximum

    @torch.no_grad()
    def _coarse_ransac(self, corr: Tensor, scores: Tensor, t_nd: Tensor, s_nd: Tensor) -> Tensor | None:
        """RANSAC over the best-scored coarse node pairs (``ransac_correspondences="coarse"``, the authors').

        The ``ransac_top_k`` coarse correspondences (C, 2) ``[target node, source node]`` of highest score in
        ``scores`` (N, M), source nodes ``s_nd`` (M, 3) to target nodes ``t_nd`` (N, 3); see
        :meth:`_ransac_pose`. Returns the (4, 4) pose, or None.
        """
        if corr.shape[0] < 3:
            return None
        return self._ransac_pose(s_nd[corr[:, 1]], t_nd[corr[:, 0]], scores[corr[:, 0], corr[:, 1]])

    @torch.no_grad()
    def _keypoint_ransac(self, virtual: Tensor, anchors: Tensor, weights: Tensor) -> Tensor | None:
        """RANSAC over the keypoint correspondences (``ransac_correspondences="keypoints"``).

        Virtual points (K, 3) to their anchors (K, 3); those of positive inlier weight (K,) take part, the
        ``ransac_top_k`` of highest weight (see :meth:`_ransac_pose`). Returns the (4, 4) pose, or None.
        """
        positive = weights > 0
        return self._ransac_pose(virtual[positive], anchors[positive], weights[positive])

    @torch.no_grad()
    def _ransac_pose(self, source: Tensor, target: Tensor, scores: Tensor) -> Tensor | None:
        """RANSAC (4-point samples, edge-length and distance checks) over the best-scored pairs (C, 3) -> (C, 3).

        The ``ransac_top_k`` pairs of highest ``scores`` (C,) (ties to the first), inlier distance
        ``ransac_threshold``, ``ransac_iterations`` hypotheses (pcreg's seeded :func:`~pcreg.solvers.ransac`,
        seed 0, so the same inputs give the same pose). With ``ransac_mode="pose"`` the best hypothesis is
        refitted on its inliers (it is the initial pose); with ``"filter"`` it is used as drawn (it only filters).
        Returns the (4, 4) pose in ``source``'s dtype, or None when fewer than 3 pairs or no hypothesis converges.
        """
        import warnings

        from ..exceptions import ConvergenceWarning
        from ..solvers import ransac

        inf = self.config.inference
        if source.shape[0] < 3:
            return None
        order = torch.argsort(scores, descending=True, stable=True)[: inf.ransac_top_k]
        src = source[order].double().cpu().numpy()
        tgt = target[order].double().cpu().numpy()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            result = ransac(src, tgt, distance_threshold=inf.ransac_threshold * self.config.backbone.voxel_size,
                            max_iterations=inf.ransac_iterations,
                            sample_size=min(4, len(src)), random_state=0, refine=inf.ransac_mode == "pose")
        if not result.converged:
            return None
        return torch.as_tensor(result.transformation, dtype=source.dtype, device=source.device)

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
        p = min(cfg.keypoints.patch_k, kp_s.shape[0])
        if corr.shape[0] == 0:
            empty = torch.zeros(0, dtype=torch.long, device=device)
            return empty, torch.zeros(0, p, dtype=torch.long, device=device), torch.zeros(0, p, dtype=torch.bool,
                                                                                           device=device)
        dist2 = squared_distances if cfg.keypoints.distances == "expanded" else _direct_squared_distances
        d2 = dist2(kp_t, t_nd[corr[:, 0]])
        best, which = d2.min(dim=1)
        keep = best < cfg.keypoints.node_radius**2
        kidx = torch.nonzero(keep).flatten()
        patches = dist2(s_nd[corr[:, 1]], kp_s).topk(p, dim=1, largest=False).indices  # (C, P), nearest first
        cand = patches[which[kidx]]
        return kidx, cand, torch.ones_like(cand, dtype=torch.bool)

    def _fine_neighbors(self, moved: Tensor, t_de: Tensor) -> Tensor:
        from ..ops import knn

        idx = knn(moved.double(), t_de.detach().double(), self.config.fine.k).indices
        return idx.to(moved.device)
