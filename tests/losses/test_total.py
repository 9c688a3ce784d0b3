"""LossConfig, presets and MTPCRLoss on fake (but consistent) model outputs."""

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from pcreg.losses import (LOSS_PRESETS, LOSS_TERMS, LossConfig, MTPCRLoss, descriptor_loss, inlier_loss,
                          matching_weights, node_overlap, probabilistic_chamfer_loss)


def _gt(dtype):
    c, s = math.cos(0.6), math.sin(0.6)
    T = torch.tensor([[c, -s, 0.0, 0.4], [s, c, 0.0, -0.2], [0.0, 0.0, 1.0, 0.1], [0.0, 0.0, 0.0, 1.0]],
                     dtype=dtype)
    return T


def _dual_softmax(logits):
    return torch.softmax(logits, dim=1) * torch.softmax(logits, dim=0)


def fake_output(*, n=12, m=10, k=6, p=5, scale=1.0, dtype=torch.float32, overlap_head=True, seed=0):
    """An MTPCROutput-like namespace: random network outputs, geometry consistent with _gt."""
    g = torch.Generator().manual_seed(seed)

    def rand(*shape):
        return torch.rand(*shape, generator=g, dtype=dtype)

    def randn(*shape):
        return torch.randn(*shape, generator=g, dtype=dtype)

    T = _gt(dtype)
    R, t = T[:3, :3], T[:3, 3]
    to_source = lambda x: (x - t) @ R                                                     # noqa: E731
    target_nodes = rand(n, 3) * scale
    source_nodes = to_source(target_nodes[:m] + 0.01 * scale * randn(m, 3))
    leaves = {
        "spot_logits": randn(3, n, m).requires_grad_(True),
        "coarse_logits": randn(n, m).requires_grad_(True),
        "overlap_logits": randn(n + m).requires_grad_(True),
        "target_kp_offset": (0.01 * scale * randn(n, 3)).requires_grad_(True),
        "source_kp_offset": (0.01 * scale * randn(m, 3)).requires_grad_(True),
        "sigma_logits": randn(n + m).requires_grad_(True),
        "matching_logits": randn(k, p).requires_grad_(True),
        "inlier_logits": randn(k).requires_grad_(True),
        "pose_noise": (0.01 * randn(2, 4, 4)).requires_grad_(True),
    }
    target_overlap = torch.sigmoid(leaves["overlap_logits"][:n]) if overlap_head else None
    source_overlap = torch.sigmoid(leaves["overlap_logits"][n:]) if overlap_head else None
    coarse = _dual_softmax(leaves["coarse_logits"])
    if overlap_head:
        coarse = coarse * target_overlap[:, None] * source_overlap[None, :]
    target_keypoints = target_nodes + leaves["target_kp_offset"]
    source_keypoints = source_nodes + leaves["source_kp_offset"]
    sigma = torch.nn.functional.softplus(leaves["sigma_logits"]) + 0.01
    idx = torch.randperm(n, generator=g)[:k]
    anchors = target_keypoints[idx]
    # candidates around the anchor's true position, at growing distances (the first ones are positives)
    spread = scale * torch.linspace(0.005, 0.5, p, dtype=dtype)
    cand_target = anchors.detach()[:, None, :] + spread[None, :, None] * torch.nn.functional.normalize(
        randn(k, p, 3), dim=-1)
    candidates = to_source(cand_target)
    mask = rand(k, p) > 0.2
    weights = torch.softmax(leaves["matching_logits"].masked_fill(~mask, -1e9), dim=1)
    virtual = (weights[..., None] * candidates).sum(1)
    base = torch.stack([T, T]) + leaves["pose_noise"]
    out = SimpleNamespace(
        transform=base[1], initial_transform=base[0],
        target_superpoints=target_nodes[:4], source_superpoints=source_nodes[:4],
        target_nodes=target_nodes, source_nodes=source_nodes,
        target_dense=target_nodes, source_dense=source_nodes,
        spot_scores=tuple(_dual_softmax(x) for x in leaves["spot_logits"]),
        coarse_scores=coarse, target_overlap=target_overlap, source_overlap=source_overlap,
        coarse_correspondences=torch.zeros(0, 2, dtype=torch.long),
        target_keypoints=target_keypoints, target_sigma=sigma[:n], target_descriptors=randn(n, 8),
        source_keypoints=source_keypoints, source_sigma=sigma[n:], source_descriptors=randn(m, 8),
        keypoint_indices=idx, anchor_points=anchors, candidate_points=candidates, candidate_mask=mask,
        matching_logits=leaves["matching_logits"], virtual_points=virtual,
        inlier_logits=leaves["inlier_logits"], inlier_weights=torch.sigmoid(leaves["inlier_logits"]),
        dense_source=source_nodes, dense_target=target_nodes, dense_weights=torch.ones(m, dtype=dtype),
    )
    return out, T, leaves


# ---------------------------------------------------------------------------------------------------------------
# config


def test_presets():
    a, b = LOSS_PRESETS["3dmatch"], LOSS_PRESETS["kitti"]
    assert (a.sigma_r, a.positive_overlap, a.positive_radius, a.negative_radius, a.use_overlap_head) == \
        (0.075, 0.1, 0.05, 0.06, True)
    assert (b.sigma_r, b.positive_overlap, b.positive_radius, b.negative_radius, b.use_overlap_head) == \
        (1.2, 0.2, 0.45, 0.6, False)
    weights = lambda c: (c.detection_weight, c.spot_weight, c.coarse_weight, c.descriptor_weight,  # noqa: E731
                         c.correspondence_weight, c.inlier_weight, c.translation_weight, c.rotation_weight)
    assert weights(a) == (1, 0.1, 0.5, 1, 10, 1, 5, 20)
    assert weights(b) == (1, 0.2, 0.2, 1, 1, 1, 5, 20)
    assert (a.pose_weight, b.pose_weight) == (1.0, 1.0)
    assert LOSS_PRESETS["cpu-small"] == dataclasses.replace(b, use_overlap_head=True, pose_weight=0.01)
    assert LossConfig.preset("3dmatch") is a
    assert LossConfig() == a
    assert LossConfig(**a.to_dict()) == a


def test_config_errors():
    with pytest.raises(ValueError, match="unknown loss preset 'nope'; choose one of '3dmatch'"):
        LossConfig.preset("nope")
    with pytest.raises(ValueError, match="unknown loss preset"):
        MTPCRLoss("nope")
    with pytest.raises(TypeError, match="config must be a LossConfig"):
        MTPCRLoss(3)
    with pytest.raises(dataclasses.FrozenInstanceError):
        LOSS_PRESETS["kitti"].sigma_r = 1.0
    with pytest.raises(ValueError, match="LossConfig.sigma_r"):
        LossConfig(sigma_r=0)
    with pytest.raises(ValueError, match="LossConfig.spot_weight"):
        LossConfig(spot_weight=-0.1)
    with pytest.raises(ValueError, match="negative_radius"):
        LossConfig(positive_radius=0.1, negative_radius=0.05)
    with pytest.raises(TypeError, match="LossConfig.use_overlap_head must be True or False"):
        LossConfig(use_overlap_head=1)
    flag = LossConfig(use_overlap_head=np.bool_(True)).use_overlap_head
    assert flag is True


# ---------------------------------------------------------------------------------------------------------------
# MTPCRLoss


@pytest.mark.parametrize("preset, scale, head", [("3dmatch", 1.0, True), ("kitti", 15.0, False),
                                                 ("cpu-small", 15.0, True)])
def test_mtpcr_loss_finite_and_backward(preset, scale, head):
    out, T, leaves = fake_output(scale=scale, overlap_head=head)
    loss = MTPCRLoss(preset)
    terms = loss(out, T)
    assert set(terms) == set(LOSS_TERMS) | {"total"}
    assert all(v.ndim == 0 and torch.isfinite(v) for v in terms.values())
    cfg = loss.config
    w = dict(detection=cfg.detection_weight, spot=cfg.spot_weight, coarse=cfg.coarse_weight,
             descriptor=cfg.descriptor_weight, correspondence=cfg.correspondence_weight,
             inlier=cfg.inlier_weight, pose=cfg.pose_weight)
    assert terms["total"].item() == pytest.approx(sum(w[k] * terms[k].item() for k in LOSS_TERMS), rel=1e-6)
    # the fake geometry has positives everywhere the losses need them
    W = matching_weights(node_overlap(out.target_nodes, out.source_nodes, T, cfg.sigma_r), cfg.positive_overlap)
    assert W.sum() > 0
    assert terms["spot"] > 0 and terms["coarse"] > 0 and terms["descriptor"] > 0 and terms["correspondence"] > 0
    terms["total"].backward()
    for name, leaf in leaves.items():
        if name == "overlap_logits" and not head:
            continue
        assert leaf.grad is not None and torch.isfinite(leaf.grad).all(), name
        assert leaf.grad.abs().sum() > 0, name


def test_mtpcr_terms_match_the_functions():
    out, T, _ = fake_output()
    cfg = LOSS_PRESETS["3dmatch"]
    terms = MTPCRLoss(cfg)(out, T.numpy())                       # a numpy ground truth works too
    det = probabilistic_chamfer_loss(out.target_keypoints, out.target_sigma, out.source_keypoints, out.source_sigma,
                                     T)
    desc = descriptor_loss(out.matching_logits, out.candidate_points, out.candidate_mask, out.anchor_points, T,
                           cfg.positive_radius, cfg.negative_radius)
    inl = inlier_loss(out.inlier_logits, out.anchor_points, out.virtual_points, T, cfg.positive_radius,
                      cfg.negative_radius)
    assert terms["detection"].item() == pytest.approx(det.item())
    assert terms["descriptor"].item() == pytest.approx(desc.item())
    assert terms["inlier"].item() == pytest.approx(inl.item())


def test_mtpcr_loss_empty_keypoints():
    out, T, leaves = fake_output(k=0)
    terms = MTPCRLoss("3dmatch")(out, T)
    assert all(torch.isfinite(v) for v in terms.values())
    assert terms["descriptor"].item() == 0 and terms["correspondence"].item() == 0 and terms["inlier"].item() == 0
    terms["total"].backward()
    assert torch.isfinite(leaves["coarse_logits"].grad).all()


def test_mtpcr_loss_without_positives_and_spots():
    out, T, leaves = fake_output()
    out.source_nodes = out.source_nodes + 100.0                 # no node pair overlaps
    out.spot_scores = ()
    terms = MTPCRLoss("3dmatch")(out, T)
    assert terms["spot"].item() == 0
    assert torch.isfinite(terms["total"])
    terms["total"].backward()
    assert torch.isfinite(leaves["overlap_logits"].grad).all() and leaves["overlap_logits"].grad.abs().sum() > 0


def test_mtpcr_loss_without_pose():
    out, T, _ = fake_output()
    del out.transform, out.initial_transform
    terms = MTPCRLoss("3dmatch")(out, T, pose=False)
    assert terms["pose"].item() == 0
    with pytest.raises(TypeError, match="lacks transform, initial_transform"):
        MTPCRLoss("3dmatch")(out, T)


def test_mtpcr_loss_float64():
    out, T, _ = fake_output(dtype=torch.float64)
    terms = MTPCRLoss("3dmatch")(out, T)
    assert terms["total"].dtype == torch.float64


def test_mtpcr_loss_errors():
    out, T, _ = fake_output(overlap_head=False)
    with pytest.raises(ValueError, match="use_overlap_head is True"):
        MTPCRLoss("3dmatch")(out, T)
    assert torch.isfinite(MTPCRLoss(dataclasses.replace(LOSS_PRESETS["3dmatch"], use_overlap_head=False))(
        out, T)["total"])
    with pytest.raises(TypeError, match="lacks"):
        MTPCRLoss()(SimpleNamespace(target_nodes=torch.zeros(3, 3)), T)
    with pytest.raises(ValueError, match="T_target_source must have shape"):
        MTPCRLoss("kitti")(out, T[:3])
    bad = T.clone()
    bad[:3, :3] *= 2
    with pytest.raises(ValueError, match="rigid"):
        MTPCRLoss("kitti")(out, bad)
    with pytest.raises(TypeError, match="pose must be True or False"):
        MTPCRLoss("kitti")(out, T, pose=1)
    assert MTPCRLoss("kitti")(out, T, pose=np.bool_(False))["pose"].item() == 0
    out.matching_logits = out.matching_logits[:, :2]
    with pytest.raises(ValueError, match="matching_logits"):
        MTPCRLoss("kitti")(out, T)


def test_repr_lists_config():
    assert "sigma_r=1.2" in repr(MTPCRLoss("kitti"))
    assert np.isclose(MTPCRLoss("kitti").config.negative_radius, 0.6)


def test_pose_weight_scales_only_the_pose_term():
    out, T, _ = fake_output(seed=3)
    full = MTPCRLoss(LossConfig())(out, T, pose=True)
    light = MTPCRLoss(dataclasses.replace(LossConfig(), pose_weight=0.01))(out, T, pose=True)
    assert torch.equal(full["pose"], light["pose"])
    torch.testing.assert_close(full["total"] - light["total"], 0.99 * full["pose"])
    with pytest.raises(ValueError, match="LossConfig.pose_weight"):
        LossConfig(pose_weight=-1.0)


def test_term_weights_follow_the_fields_in_term_order():
    cfg = dataclasses.replace(LossConfig.preset("kitti"), spot_weight=0.3, pose_weight=0.5)
    w = cfg.term_weights()
    assert tuple(w) == LOSS_TERMS
    assert w == dict(detection=1.0, spot=0.3, coarse=0.2, descriptor=1.0, correspondence=1.0, inlier=1.0, pose=0.5)
