"""Loss terms: hand-computed values, gradchecks (float64), empty inputs and bad inputs."""

import math

import pytest
import torch
import torch.nn.functional as F
from torch.autograd import gradcheck

from pcreg.losses import (EXCLUDED_LOGIT, CoarseMatchingLoss, CorrespondenceLoss, DescriptorLoss, InlierLoss,
                          MatchingNLLLoss, PoseLoss, ProbabilisticChamferLoss, SpotMatchingLoss, candidate_labels,
                          coarse_matching_loss, correspondence_loss, descriptor_loss, inlier_loss,
                          matching_nll_loss, overlap_head_loss, pose_loss, probabilistic_chamfer_loss,
                          spot_matching_loss)

D = torch.float64


def _T(x=0.0, y=0.0, z=0.0, angle_z=0.0, dtype=D):
    T = torch.eye(4, dtype=dtype)
    c, s = math.cos(angle_z), math.sin(angle_z)
    T[:3, :3] = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=dtype)
    T[:3, 3] = torch.tensor([x, y, z], dtype=dtype)
    return T


def _rand(*shape, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(*shape, generator=g, dtype=D)


# ---------------------------------------------------------------------------------------------------------------
# detection


def test_chamfer_by_hand():
    p = torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]], dtype=D)
    q = torch.tensor([[-1.0, 0.0, 0.5], [2.0, 0.0, 0.0]], dtype=D)       # T q = (0, 0, .5), (3, 0, 0)
    st = torch.tensor([1.0, 2.0], dtype=D)
    ss = torch.tensor([3.0, 0.5], dtype=D)
    T = _T(1.0)
    # target side: p1 -> Tq1 (d .5, sigma (1+3)/2), p2 -> Tq2 (d 1, sigma (2+.5)/2); the source side pairs the same
    one_side = ((math.log(2.0) + 0.5 / 2.0) + (math.log(1.25) + 1.0 / 1.25)) / 2
    loss = probabilistic_chamfer_loss(p, st, q, ss, T)
    assert loss.item() == pytest.approx(2 * one_side, abs=1e-12)
    assert ProbabilisticChamferLoss()(p, st, q, ss, T).item() == pytest.approx(loss.item())


def test_chamfer_is_asymmetric_in_pairing():
    # Two target points share one nearest source point; the source side has a single term.
    p = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], dtype=D)
    q = torch.tensor([[0.5, 0.0, 0.0]], dtype=D)
    s1 = torch.ones(2, dtype=D)
    s2 = torch.ones(1, dtype=D)
    loss = probabilistic_chamfer_loss(p, s1, q, s2, torch.eye(4, dtype=D))
    assert loss.item() == pytest.approx(0.5 + 0.5)


def test_chamfer_gradcheck_and_empty():
    p, q = _rand(5, 3, seed=1), _rand(4, 3, seed=2)
    st, ss = _rand(5, seed=3) + 0.2, _rand(4, seed=4) + 0.2
    T = _T(0.1, -0.2, 0.05, angle_z=0.3)
    args = [t.clone().requires_grad_(True) for t in (p, st, q, ss)]
    assert gradcheck(lambda a, b, c, d: probabilistic_chamfer_loss(a, b, c, d, T), args)
    empty = torch.zeros(0, 3, dtype=D, requires_grad=True)
    loss = probabilistic_chamfer_loss(empty, torch.zeros(0, dtype=D), args[2], args[3], T)
    loss.backward()
    assert loss.item() == 0.0


# ---------------------------------------------------------------------------------------------------------------
# node matching


def test_matching_nll_values_and_zero_weights():
    S = torch.tensor([[0.5, 0.1], [0.2, 0.25]], dtype=D, requires_grad=True)
    W = torch.tensor([[2.0, 0.0], [0.0, 1.0]], dtype=D)
    loss = matching_nll_loss(S, W, eps=0.0)
    assert loss.item() == pytest.approx((2 * math.log(2) + math.log(4)) / 3)
    assert MatchingNLLLoss(eps=0.0)(S, W).item() == pytest.approx(loss.item())
    zero = matching_nll_loss(S, torch.zeros(2, 2, dtype=D))
    zero.backward()
    assert zero.item() == 0.0 and torch.equal(S.grad, torch.zeros(2, 2, dtype=D))


def test_matching_nll_gradcheck():
    S = (_rand(4, 5) * 0.9 + 0.05).requires_grad_(True)
    W = (_rand(4, 5, seed=7) > 0.6).to(D) * 0.7
    assert gradcheck(lambda s: matching_nll_loss(s, W), [S])


def test_spot_is_the_block_mean():
    W = torch.eye(3, dtype=D)
    blocks = [_rand(3, 3, seed=s) + 0.1 for s in range(3)]
    expected = sum(matching_nll_loss(b, W) for b in blocks) / 3
    assert spot_matching_loss(blocks, W).item() == pytest.approx(expected.item())
    assert spot_matching_loss(torch.stack(blocks), W).item() == pytest.approx(expected.item())
    assert SpotMatchingLoss()(tuple(blocks), W).item() == pytest.approx(expected.item())
    with pytest.raises(ValueError, match="at least one"):
        spot_matching_loss([], W)
    with pytest.raises(ValueError, match="weights must have the shape"):
        spot_matching_loss([torch.rand(3, 4)], torch.eye(3))


def test_overlap_head_and_coarse():
    W = torch.tensor([[0.9, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=D)      # target 1, sources 1 and 2: no positive
    ot = torch.tensor([0.3, 0.6], dtype=D)
    os_ = torch.tensor([0.2, 0.5, 0.9], dtype=D)
    expected = -math.log(0.4) + (-math.log(0.5) - math.log(0.1)) / 2
    assert overlap_head_loss(ot, os_, W, eps=0.0).item() == pytest.approx(expected)
    S = torch.full((2, 3), 0.25, dtype=D)
    nll = -math.log(0.25)
    assert coarse_matching_loss(S, W, eps=0.0).item() == pytest.approx(nll)
    assert coarse_matching_loss(S, W, ot, os_, eps=0.0).item() == pytest.approx(nll + expected)
    assert CoarseMatchingLoss(eps=0.0)(S, W, ot, os_).item() == pytest.approx(nll + expected)
    with pytest.raises(ValueError, match="both target_overlap and source_overlap"):
        coarse_matching_loss(S, W, ot, None)
    with pytest.raises(ValueError, match="source_overlap must have 3"):
        overlap_head_loss(ot, ot, W)
    # every node has a positive: the head term vanishes
    assert overlap_head_loss(ot, ot, torch.eye(2, dtype=D)).item() == 0.0
    args = [t.clone().requires_grad_(True) for t in (S, ot, os_)]
    assert gradcheck(lambda s, a, b: coarse_matching_loss(s, W, a, b), args)


# ---------------------------------------------------------------------------------------------------------------
# keypoint matching


def _keypoint_case(dtype=D):
    """3 anchors, 4 candidates each, under a rotation + translation."""
    T = _T(0.3, -0.1, 0.2, angle_z=0.7, dtype=dtype)
    R, t = T[:3, :3], T[:3, 3]
    anchors = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]], dtype=dtype)
    offsets = torch.tensor([
        [[0.01, 0.0, 0.0], [0.055, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.3, 0.0]],   # pos 0, slot 1 ambiguous
        [[0.4, 0.0, 0.0], [0.0, 0.0, 0.02], [0.0, 0.0, 0.58], [0.0, 0.5, 0.0]],    # pos 1, none ambiguous
        [[0.2, 0.0, 0.0], [0.3, 0.0, 0.0], [0.4, 0.0, 0.0], [0.5, 0.0, 0.0]],      # unused row (0.2 > r_p)
    ], dtype=dtype)
    target_frame = anchors[:, None, :] + offsets
    cands = (target_frame - t) @ R                     # source frame: T c = target_frame
    mask = torch.ones(3, 4, dtype=torch.bool)
    mask[1, 3] = False
    return T, anchors, cands, mask


def test_descriptor_loss_is_minus_log_softmax_of_the_positive():
    T, anchors, cands, mask = _keypoint_case()
    logits = _rand(3, 4, seed=5) * 4
    loss = descriptor_loss(logits, cands, mask, anchors, T, 0.05, 0.06)
    row0 = -torch.log_softmax(logits[0, [0, 2, 3]], 0)[0]        # slot 1 ambiguous
    row1 = -torch.log_softmax(logits[1, [0, 1, 2]], 0)[1]        # slot 3 invalid
    assert loss.item() == pytest.approx(((row0 + row1) / 2).item(), abs=1e-10)
    assert DescriptorLoss(0.05, 0.06)(logits, cands, mask, anchors, T).item() == pytest.approx(loss.item())
    # excluded candidates and unused rows do not change the loss
    changed = logits.clone()
    changed[0, 1] = 50.0
    changed[1, 3] = 80.0
    changed[2] = -3.0
    assert descriptor_loss(changed, cands, mask, anchors, T, 0.05, 0.06).item() == pytest.approx(loss.item())
    # with a larger negative radius more candidates are ambiguous
    wide = descriptor_loss(logits, cands, mask, anchors, T, 0.05, 0.45)
    row0 = -torch.log_softmax(logits[0, [0, 2]], 0)[0]         # slots 1 (0.055) and 3 (0.3) ambiguous
    row1 = -torch.log_softmax(logits[1, [1, 2]], 0)[0]         # slot 0 (0.4) ambiguous, slot 3 invalid
    assert wide.item() == pytest.approx(((row0 + row1) / 2).item(), abs=1e-10)
    assert EXCLUDED_LOGIT == -1e4


def test_descriptor_loss_gradcheck_and_empty():
    T, anchors, cands, mask = _keypoint_case()
    logits = (_rand(3, 4, seed=6) * 2).requires_grad_(True)
    assert gradcheck(lambda x: descriptor_loss(x, cands, mask, anchors, T, 0.05, 0.06), [logits])
    empty = torch.zeros(0, 4, dtype=D, requires_grad=True)
    loss = descriptor_loss(empty, torch.zeros(0, 4, 3, dtype=D), torch.zeros(0, 4, dtype=torch.bool),
                           torch.zeros(0, 3, dtype=D), T, 0.05, 0.06)
    loss.backward()
    assert loss.item() == 0.0 and empty.grad.shape == (0, 4)
    # no used row: 0 and zero gradient
    far = descriptor_loss(logits, cands + 5.0, mask, anchors, T, 0.05, 0.06)
    assert far.item() == 0.0
    with pytest.raises(ValueError, match="matching_logits must have shape"):
        descriptor_loss(logits[:, :3], cands, mask, anchors, T, 0.05, 0.06)


def test_correspondence_loss():
    T, anchors, cands, mask = _keypoint_case()
    rows = candidate_labels(cands, mask, anchors, T, 0.05, 0.06).row_mask
    assert rows.tolist() == [True, True, False]
    virtual = cands[:, 2]                                   # offsets 0.5, 0.58, 0.4 from the anchors
    loss = correspondence_loss(anchors, virtual, T, rows)
    assert loss.item() == pytest.approx((0.5 + 0.58) / 2, abs=1e-10)
    assert CorrespondenceLoss()(anchors, virtual, T, rows).item() == pytest.approx(loss.item())
    assert correspondence_loss(anchors, virtual, T).item() == pytest.approx((0.5 + 0.58 + 0.4) / 3, abs=1e-10)
    none = correspondence_loss(anchors, virtual, T, torch.zeros(3, dtype=torch.bool))
    assert none.item() == 0.0
    v = virtual.clone().requires_grad_(True)
    assert gradcheck(lambda x: correspondence_loss(anchors, x, T, rows), [v])
    with pytest.raises(TypeError, match="row_mask"):
        correspondence_loss(anchors, virtual, T, rows.to(D))
    with pytest.raises(ValueError, match="virtual_points must have 3 rows"):
        correspondence_loss(anchors, virtual[:2], T)


def test_inlier_loss_labels_and_weights():
    T = _T(0.1, 0.2, 0.3, angle_z=-0.4)
    R, t = T[:3, :3], T[:3, 3]
    anchors = _rand(4, 3, seed=8)
    residual = torch.tensor([0.01, 0.055, 0.2, 0.049], dtype=D)
    target_frame = anchors + residual[:, None] * torch.tensor([0.0, 0.6, 0.8], dtype=D)
    virtual = (target_frame - t) @ R
    logits = torch.tensor([1.5, -0.3, 0.7, -2.0], dtype=D)
    labels = torch.tensor([1.0, 0.0, 0.0, 1.0], dtype=D)
    weights = torch.tensor([1.0, 0.0, 1.0, 1.0], dtype=D)
    manual = (weights * F.binary_cross_entropy(torch.sigmoid(logits), labels, reduction="none")).sum() / 4
    loss = inlier_loss(logits, anchors, virtual, T, 0.05, 0.06)
    assert loss.item() == pytest.approx(manual.item(), abs=1e-10)
    assert InlierLoss(0.05, 0.06)(logits, anchors, virtual, T).item() == pytest.approx(loss.item())
    x = logits.clone().requires_grad_(True)
    assert gradcheck(lambda z: inlier_loss(z, anchors, virtual, T, 0.05, 0.06), [x])
    empty = torch.zeros(0, dtype=D, requires_grad=True)
    e = inlier_loss(empty, torch.zeros(0, 3, dtype=D), torch.zeros(0, 3, dtype=D), T, 0.05, 0.06)
    e.backward()
    assert e.item() == 0.0
    with pytest.raises(ValueError, match="inlier_logits must have 4 rows"):
        inlier_loss(logits[:3], anchors, virtual, T, 0.05, 0.06)


# ---------------------------------------------------------------------------------------------------------------
# pose


def test_pose_loss_values_and_caps():
    gt = _T(1.0, 2.0, 3.0, angle_z=0.2)
    assert pose_loss(gt.clone(), gt).item() == pytest.approx(0.0, abs=1e-12)
    est = gt.clone()
    est[:3, 3] += torch.tensor([0.3, 0.4, 0.0], dtype=D)
    assert pose_loss(est, gt).item() == pytest.approx(5 * 0.5)
    est = _T(1.0, 2.0, 3.0, angle_z=0.2 + math.radians(10))
    frob = 2 * math.sqrt(2) * math.sin(math.radians(5))
    assert pose_loss(est, gt).item() == pytest.approx(20 * frob, rel=1e-9)
    far = _T(11.0, 2.0, 3.0, angle_z=0.2 + math.pi / 2).requires_grad_(True)
    loss = pose_loss(far, gt)
    assert loss.item() == pytest.approx(5 * 2 + 20 * 1)            # both errors capped
    loss.backward()
    assert torch.count_nonzero(far.grad) == 0                       # zero gradient beyond the caps
    assert PoseLoss(1.0, 2.0)(far, gt).item() == pytest.approx(1 * 2 + 2 * 1)
    assert PoseLoss(translation_cap=100.0)(far.detach(), gt).item() == pytest.approx(5 * 10 + 20)
    batch = torch.stack([gt, far.detach()])
    assert pose_loss(batch, gt).item() == pytest.approx(15.0)
    assert pose_loss(batch, torch.stack([gt, gt])).item() == pytest.approx(15.0)


def test_pose_loss_gradcheck():
    gt = _T(0.1, 0.2, 0.3, angle_z=0.4)
    est = _T(0.2, 0.1, 0.35, angle_z=0.5) + 0.01 * _rand(4, 4, seed=9)
    est.requires_grad_(True)
    assert gradcheck(lambda x: pose_loss(x, gt), [est])


@pytest.mark.parametrize("call, exc, match", [
    (lambda: pose_loss(torch.eye(3), torch.eye(4)), ValueError, "T_est must have shape"),
    (lambda: pose_loss(torch.eye(4)[:3], torch.eye(4)), ValueError, "3x4"),
    (lambda: pose_loss(torch.eye(4).numpy(), torch.eye(4)), TypeError, "T_est"),
    (lambda: pose_loss(torch.eye(4), 3 * torch.eye(4)), ValueError, "T_gt"),
    (lambda: pose_loss(torch.eye(4), torch.eye(4), translation_weight=-1), ValueError, "translation_weight"),
    (lambda: pose_loss(torch.eye(4), torch.eye(4).expand(2, 4, 4)), ValueError, "T_gt must have shape"),
    (lambda: PoseLoss(rotation_cap=0), ValueError, "rotation_cap"),
    (lambda: MatchingNLLLoss(eps=-1), ValueError, "eps"),
    (lambda: DescriptorLoss(0.1, 0.05), ValueError, "negative_radius"),
    (lambda: InlierLoss("a", 0.05), TypeError, "positive_radius"),
    (lambda: matching_nll_loss(torch.rand(3, 3), torch.rand(3, 2)), ValueError, "weights"),
    (lambda: probabilistic_chamfer_loss(torch.rand(3, 3), torch.rand(2), torch.rand(2, 3), torch.rand(2),
                                        torch.eye(4)), ValueError, "target_sigma must have 3 rows"),
    (lambda: probabilistic_chamfer_loss(torch.rand(3, 3), torch.rand(3, 1), torch.rand(2, 3), torch.rand(2),
                                        torch.eye(4)), ValueError, "target_sigma"),
])
def test_bad_inputs(call, exc, match):
    with pytest.raises(exc, match=match):
        call()


def test_float32_follows_dtype():
    T, anchors, cands, mask = _keypoint_case(torch.float32)
    logits = torch.zeros(3, 4)
    loss = descriptor_loss(logits, cands, mask, anchors, T.double(), 0.05, 0.06)   # float64 T is converted
    assert loss.dtype == torch.float32
