"""Tests of pcreg.nn.matching: dual softmax, mutual nearest, confidences, keypoint and fine matching."""

from __future__ import annotations

import math

import pytest
import torch
from torch.autograd import gradcheck

from pcreg.nn.matching import (
    FINE_PRIOR_RADIUS_3DMATCH,
    FineMatching,
    KeypointMatches,
    KeypointMatching,
    dual_softmax,
    matching_confidence,
    mutual_nearest,
)
from pcreg.ops import knn

D64 = torch.float64


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _randn(*shape, seed=0, dtype=D64):
    return torch.randn(*shape, generator=_gen(seed), dtype=dtype)


# ---------------------------------------------------------------------------------------------------------------
# dual_softmax


def test_dual_softmax_matches_its_definition_and_sums():
    ft, fs = _randn(5, 4, seed=1), _randn(7, 4, seed=2)
    s = dual_softmax(ft, fs)
    logits = ft @ fs.T
    torch.testing.assert_close(s, torch.softmax(logits, 1) * torch.softmax(logits, 0))
    assert s.shape == (5, 7)
    assert bool((s >= 0).all()) and bool((s.sum(1) <= 1 + 1e-12).all()) and bool((s.sum(0) <= 1 + 1e-12).all())


def test_dual_softmax_hand_case():
    # logits [[1, 0], [0, 0]]: row softmax of row 0 = (e, 1)/(e+1); column softmax of column 0 = (e, 1)/(e+1)
    s = dual_softmax(torch.tensor([[1.0], [0.0]], dtype=D64), torch.tensor([[1.0], [0.0]], dtype=D64))
    e = math.e
    assert s[0, 0].item() == pytest.approx((e / (e + 1)) ** 2)
    assert s[1, 1].item() == pytest.approx(0.25)
    assert s[0, 1].item() == pytest.approx(1 / (e + 1) * 0.5)


def test_dual_softmax_empty_and_errors():
    assert dual_softmax(torch.zeros(0, 3), torch.zeros(4, 3)).shape == (0, 4)
    with pytest.raises(ValueError, match="source_feats"):
        dual_softmax(torch.zeros(2, 3), torch.zeros(4, 5))
    with pytest.raises(ValueError, match="target_feats"):
        dual_softmax(torch.zeros(3), torch.zeros(4, 3))
    with pytest.raises(TypeError, match="floating-point"):
        dual_softmax(torch.zeros(2, 3, dtype=torch.long), torch.zeros(4, 3))
    with pytest.raises(TypeError, match="torch.Tensor"):
        dual_softmax([[1.0]], torch.zeros(1, 1))


# ---------------------------------------------------------------------------------------------------------------
# mutual_nearest


def test_mutual_nearest_crafted_matrix():
    s = torch.tensor([[0.9, 0.1, 0.0, 0.0],
                      [0.8, 0.2, 0.1, 0.0],   # row max at column 0, but column 0's max is row 0
                      [0.0, 0.1, 0.7, 0.3],
                      [0.0, 0.0, 0.6, 0.5]])  # column 3's max is row 3 but row 3's max is column 2
    out = mutual_nearest(s)
    assert out.dtype == torch.int64
    assert out.tolist() == [[0, 0], [2, 2]]


def test_mutual_nearest_ties_are_deterministic_and_unique():
    s = torch.ones(3, 3)
    assert mutual_nearest(s).tolist() == [[0, 0]]
    s = torch.tensor([[1.0, 1.0], [0.0, 0.5]])  # column 1's max is row 0, whose first max is column 0
    assert mutual_nearest(s).tolist() == [[0, 0]]
    s = torch.tensor([[1.0, 1.0], [0.0, 2.0]])
    assert mutual_nearest(s).tolist() == [[0, 0], [1, 1]]


def test_mutual_nearest_mask_restricts():
    s = torch.tensor([[0.9, 0.5], [0.1, 0.2]])
    mask = torch.tensor([[False, True], [True, True]])
    # with (0, 0) excluded: row 0 -> col 1 (0.5), col 1's max is row 0 -> pair (0, 1); row 1 -> col 1 (taken) no;
    # col 0's only entry left is row 1 (0.1) but row 1's max is col 1.
    assert mutual_nearest(s, mask=mask).tolist() == [[0, 1]]
    assert mutual_nearest(s, mask=torch.zeros(2, 2, dtype=torch.bool)).shape == (0, 2)


def test_mutual_nearest_identity_permutation_and_empty():
    perm = torch.randperm(6, generator=_gen(3))
    s = torch.eye(6)[:, perm]  # row i matches column perm^-1 ... entry (i, j) = 1 iff perm[j] == i
    out = mutual_nearest(s)
    assert out.shape == (6, 2)
    assert bool((perm[out[:, 1]] == out[:, 0]).all())
    assert mutual_nearest(torch.zeros(0, 5)).shape == (0, 2)
    assert mutual_nearest(torch.zeros(3, 0)).shape == (0, 2)


def test_mutual_nearest_errors():
    with pytest.raises(ValueError, match="scores"):
        mutual_nearest(torch.zeros(3))
    with pytest.raises(TypeError, match="mask"):
        mutual_nearest(torch.zeros(2, 2), mask=torch.zeros(2, 2))
    with pytest.raises(ValueError, match="mask"):
        mutual_nearest(torch.zeros(2, 2), mask=torch.zeros(2, 3, dtype=torch.bool))


# ---------------------------------------------------------------------------------------------------------------
# matching_confidence


def _sq(p):
    return torch.cdist(p, p) ** 2


def test_matching_confidence_perfect_match_has_compat_one():
    pts = torch.rand(6, 3, generator=_gen(0), dtype=D64)
    perm = torch.randperm(6, generator=_gen(1))
    src = pts[perm]  # source j is target perm[j]
    scores = torch.zeros(6, 6, dtype=D64)
    scores[perm, torch.arange(6)] = 0.5
    tc, tk, tm, sc, sk, sm = matching_confidence(scores, _sq(pts), _sq(src), 0.15)
    assert tm.dtype == torch.int64 and sm.dtype == torch.int64
    assert bool((perm[tm] == torch.arange(6)).all()) and bool((sm == perm).all())
    torch.testing.assert_close(tk, torch.ones(6, dtype=D64))
    torch.testing.assert_close(sk, torch.ones(6, dtype=D64))
    torch.testing.assert_close(tc, torch.full((6,), 0.5, dtype=D64))
    torch.testing.assert_close(sc, torch.full((6,), 0.5, dtype=D64))


def test_matching_confidence_hand_checked_compat():
    # target nodes on a line at 0, 1, 2; source at 0, 1, 2.5; identity matches
    t = torch.tensor([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]], dtype=D64)
    s = torch.tensor([[0.0, 0, 0], [1, 0, 0], [2.5, 0, 0]], dtype=D64)
    scores = torch.eye(3, dtype=D64) * 0.8
    sigma = 2.0
    tc, tk, tm, sc, sk, sm = matching_confidence(scores, _sq(t), _sq(s), sigma)
    # squared distance differences: |4 - 6.25| = 2.25 (0-2), |1 - 2.25| = 1.25 (1-2)
    c0 = (1 + 1 + max(0.0, 1 - 2.25 / sigma)) / 3
    c1 = (1 + 1 + max(0.0, 1 - 1.25 / sigma)) / 3
    c2 = (max(0.0, 1 - 2.25 / sigma) + max(0.0, 1 - 1.25 / sigma) + 1) / 3
    torch.testing.assert_close(tk, torch.tensor([c0, c1, c2], dtype=D64))
    torch.testing.assert_close(sk, tk)
    torch.testing.assert_close(tc, 0.8 * tk)


def test_matching_confidence_gradient_flows_through_max_only():
    pts = torch.rand(5, 3, generator=_gen(2), dtype=D64)
    scores = torch.rand(5, 4, generator=_gen(3), dtype=D64).requires_grad_(True)
    tc, tk, tm, sc, sk, sm = matching_confidence(scores, _sq(pts), _sq(pts[:4]), 0.5)
    assert not tk.requires_grad and not sk.requires_grad and tc.requires_grad
    tc.sum().backward()
    expect = torch.zeros(5, 4, dtype=D64)
    expect[torch.arange(5), tm] = tk  # d conf_i / d S_{i, m_i} = c_i (the compatibility is detached)
    torch.testing.assert_close(scores.grad, expect)


def test_matching_confidence_empty_and_errors():
    out = matching_confidence(torch.zeros(0, 0), torch.zeros(0, 0), torch.zeros(0, 0), 0.1)
    assert all(o.shape == (0,) for o in out)
    with pytest.raises(ValueError, match="at least one"):
        matching_confidence(torch.zeros(2, 0), torch.zeros(2, 2), torch.zeros(0, 0), 0.1)
    with pytest.raises(ValueError, match="target_dist_sq"):
        matching_confidence(torch.zeros(2, 3), torch.zeros(3, 3), torch.zeros(3, 3), 0.1)
    with pytest.raises(ValueError, match="source_dist_sq"):
        matching_confidence(torch.zeros(2, 3), torch.zeros(2, 2), torch.zeros(2, 2), 0.1)
    with pytest.raises(ValueError, match="sigma"):
        matching_confidence(torch.zeros(2, 3), torch.zeros(2, 2), torch.zeros(3, 3), 0.0)


# ---------------------------------------------------------------------------------------------------------------
# KeypointMatching


def _km_inputs(k=4, p=5, d=8, seed=0, dtype=D64):
    g = _gen(seed)
    return (torch.randn(k, d, generator=g, dtype=dtype), torch.rand(k, generator=g, dtype=dtype) + 0.01,
            torch.randn(k, p, 3, generator=g, dtype=dtype), torch.randn(k, p, d, generator=g, dtype=dtype),
            torch.rand(k, p, generator=g, dtype=dtype) + 0.01, torch.rand(k, p, generator=g) > 0.3)


def _km(d=8, **kw):
    torch.manual_seed(0)
    return KeypointMatching(d, feature_dim=8, group_norm=2, **kw).double()


def test_keypoint_matching_shapes_and_convex_combination():
    km = _km()
    inputs = _km_inputs()
    inputs[5][:, 0] = True  # every row has a valid candidate
    out = km(*inputs)
    assert isinstance(out, KeypointMatches)
    assert out.virtual_points.shape == (4, 3) and out.virtual_sigma.shape == (4,)
    assert out.matching_logits.shape == (4, 5) and out.features.shape == (4, 8)
    # the virtual point is a convex combination of the valid candidates: recompute it from the logits
    _, _, pts, desc, sig, mask = inputs
    a = torch.einsum("kd,kpd->kp", km.proj_q(inputs[0]), km.proj_k(desc)).masked_fill(~mask, -math.inf)
    w = torch.softmax(a, dim=1)
    torch.testing.assert_close(out.virtual_points, torch.einsum("kp,kpc->kc", w, pts))
    torch.testing.assert_close(out.virtual_sigma, (w * sig).sum(1))
    lo = pts.masked_fill(~mask[..., None], math.inf).amin(1)
    hi = pts.masked_fill(~mask[..., None], -math.inf).amax(1)
    assert bool((out.virtual_points >= lo - 1e-12).all()) and bool((out.virtual_points <= hi + 1e-12).all())


def test_keypoint_matching_logits_use_symmetric_w():
    km = _km()
    d, sa, pts, desc, sig, mask = _km_inputs()
    out = km(d, sa, pts, desc, sig, mask)
    w_sym = torch.triu(km.W) + torch.triu(km.W).T
    assert torch.equal(w_sym, w_sym.T)
    expect = torch.einsum("kc,cd,kpd->kp", d, w_sym, desc).masked_fill(~mask, 0.0)
    torch.testing.assert_close(out.matching_logits, expect)


def test_keypoint_matching_invalid_slots_are_ignored():
    km = _km()
    d, sa, pts, desc, sig, mask = _km_inputs()
    mask[:, 0] = True
    out = km(d, sa, pts, desc, sig, mask)
    pts2, desc2, sig2 = pts.clone(), desc.clone(), sig.clone()
    pts2[~mask] = 1e3
    desc2[~mask] = -7.0
    sig2[~mask] = 9.0
    out2 = km(d, sa, pts2, desc2, sig2, mask)
    for a, b in zip(out, out2):
        torch.testing.assert_close(a, b)


def test_keypoint_matching_top_k():
    d, sa, pts, desc, sig, mask = _km_inputs(p=6)
    mask[:] = True
    out_none = _km()(d, sa, pts, desc, sig, mask)
    out_all = _km(top_k=6)(d, sa, pts, desc, sig, mask)
    for a, b in zip(out_none, out_all):
        torch.testing.assert_close(a, b)
    km1 = _km(top_k=1)
    out1 = km1(d, sa, pts, desc, sig, mask)
    best = torch.einsum("kd,kpd->kp", km1.proj_q(d), km1.proj_k(desc)).argmax(1)
    torch.testing.assert_close(out1.virtual_points, pts[torch.arange(4), best])


def test_keypoint_matching_row_without_candidates_and_empty():
    km = _km()
    d, sa, pts, desc, sig, mask = _km_inputs()
    mask[1] = False
    d.requires_grad_(True)
    desc.requires_grad_(True)
    out = km(d, sa, pts, desc, sig, mask)
    assert torch.equal(out.virtual_points[1], torch.zeros(3, dtype=D64))
    assert out.virtual_sigma[1].item() == 0.0
    assert all(torch.isfinite(t).all() for t in out)
    sum(t.sum() for t in out).backward()
    assert torch.isfinite(d.grad).all() and torch.isfinite(desc.grad).all()
    empty = km(*_km_inputs(k=0))
    assert [tuple(t.shape) for t in empty] == [(0, 3), (0,), (0, 5), (0, 8)]


def test_keypoint_matching_default_dims():
    km = KeypointMatching()
    out = km(torch.randn(3, 64), torch.rand(3), torch.randn(3, 4, 3), torch.randn(3, 4, 64), torch.rand(3, 4),
             torch.ones(3, 4, dtype=torch.bool))
    assert out.features.shape == (3, 64)
    assert km.W.shape == (64, 64) and 0.05 < km.W.std().item() < 0.15


def test_keypoint_matching_gradcheck():
    km = _km(d=4)
    d, sa, pts, desc, sig, mask = _km_inputs(k=3, p=4, d=4)
    mask[:, 0] = True
    args = [t.clone().requires_grad_(True) for t in (d, sa, pts, desc, sig)]

    def f(*a):
        out = km(*a, mask)
        return out.virtual_points, out.virtual_sigma, out.matching_logits, out.features

    assert gradcheck(f, args, fast_mode=True)


def test_keypoint_matching_errors():
    km = _km()
    d, sa, pts, desc, sig, mask = _km_inputs()
    with pytest.raises(ValueError, match="anchor_descriptors"):
        km(d[:, :4], sa, pts, desc, sig, mask)
    with pytest.raises(ValueError, match="anchor_sigma"):
        km(d, sa[:2], pts, desc, sig, mask)
    with pytest.raises(ValueError, match="candidate_points"):
        km(d, sa, pts[..., :2], desc, sig, mask)
    with pytest.raises(ValueError, match="candidate_descriptors"):
        km(d, sa, pts, desc[:, :3], sig, mask)
    with pytest.raises(ValueError, match="candidate_sigma"):
        km(d, sa, pts, desc, sig[:, :2], mask)
    with pytest.raises(TypeError, match="candidate_mask"):
        km(d, sa, pts, desc, sig, mask.double())
    with pytest.raises(ValueError, match="candidate_mask"):
        km(d, sa, pts, desc, sig, mask[:, :2])
    with pytest.raises(ValueError, match="top_k"):
        KeypointMatching(8, top_k=0)
    with pytest.raises(ValueError, match="group_norm"):
        KeypointMatching(8, feature_dim=10, group_norm=4)


# ---------------------------------------------------------------------------------------------------------------
# FineMatching


def _exact_fine(n=8, k=3):
    fm = FineMatching(n, n, k=k, radius=0.15).double()
    with torch.no_grad():
        fm.proj.weight.copy_(torch.eye(n, dtype=D64))
        fm.proj.bias.zero_()
        fm.W.copy_(torch.eye(n, dtype=D64) * 25.0)  # W_sym = 50 I
    return fm


def test_fine_matching_recovers_exact_correspondences():
    n = 8
    fm = _exact_fine(n)
    target = torch.rand(n, 3, generator=_gen(4), dtype=D64) * 0.2
    feats = torch.eye(n, dtype=D64)
    perm = torch.randperm(n, generator=_gen(5))
    source = target[perm]  # already in the target frame (exact pose)
    idx = knn(source, target, 3).indices
    corr, w = fm(source, feats[perm], target, feats, idx)
    torch.testing.assert_close(corr, source, atol=1e-12, rtol=0)
    torch.testing.assert_close(w, torch.ones(n, dtype=D64))


def test_fine_matching_prior_multiplies_the_logits_and_padding_is_excluded():
    fm = _exact_fine(2, k=3)
    assert fm.prior_radius == pytest.approx(math.sqrt(0.15)) == pytest.approx(FINE_PRIOR_RADIUS_3DMATCH)
    source = torch.zeros(1, 3, dtype=D64)
    target = torch.tensor([[0.0, 0, 0], [1.0, 0, 0]], dtype=D64)  # the second is beyond the prior radius
    feats_t = torch.tensor([[0.0, 0.0], [1.0, 0.0]], dtype=D64)
    feats_s = torch.tensor([[1.0, 0.0]], dtype=D64)
    # logits: neighbour 0: (f_s . 50 f_0) * 1 = 0; neighbour 1: 50 * omega(1 m) = 50 * 0 = 0 -> equal weights
    idx = torch.tensor([[0, 1, 2]])  # slot 2 is padding
    corr, w = fm(source, feats_s, target, feats_t, idx)
    torch.testing.assert_close(corr, torch.tensor([[0.5, 0.0, 0.0]], dtype=D64))
    assert w.item() == 0.0  # 0.5 m > radius 0.15 m
    # a nearer second neighbour: omega = 1 - 0.1^2 / 0.15, logit 50 * omega
    target[1, 0] = 0.1
    corr, w = fm(source, feats_s, target, feats_t, idx)
    omega = 1 - 0.01 / 0.15
    a = torch.softmax(torch.tensor([0.0, 50 * omega], dtype=D64), 0)
    torch.testing.assert_close(corr[0, 0], a[1] * 0.1)
    assert w.item() == pytest.approx(max(0.0, 1 - (a[1] * 0.1).item() / 0.15))


def test_fine_matching_source_without_neighbours():
    fm = _exact_fine(2, k=2)
    source = torch.tensor([[0.01, 0.0, 0.0], [5.0, 5, 5]], dtype=D64)
    target = torch.zeros(1, 3, dtype=D64)
    corr, w = fm(source, torch.ones(2, 2, dtype=D64), target, torch.ones(1, 2, dtype=D64),
                 torch.tensor([[0, 1], [1, 1]]))
    torch.testing.assert_close(corr[1], source[1])
    assert w[1].item() == 0.0
    assert w[0].item() == pytest.approx(1 - 0.01 / 0.15)
    corr0, w0 = fm(torch.zeros(0, 3, dtype=D64), torch.zeros(0, 2, dtype=D64), target, torch.ones(1, 2, dtype=D64),
                   torch.zeros(0, 2, dtype=torch.long))
    assert corr0.shape == (0, 3) and w0.shape == (0,)


def test_fine_matching_gradcheck():
    torch.manual_seed(0)
    fm = FineMatching(4, 3, k=3, radius=0.5).double()
    g = _gen(6)
    target = torch.rand(6, 3, generator=g, dtype=D64) * 0.3
    source = (target[:4] + 0.02 * torch.randn(4, 3, generator=g, dtype=D64)).requires_grad_(True)
    idx = knn(source.detach(), target, 3).indices
    fs = torch.randn(4, 4, generator=g, dtype=D64).requires_grad_(True)
    ft = torch.randn(6, 4, generator=g, dtype=D64).requires_grad_(True)
    tp = target.clone().requires_grad_(True)
    assert gradcheck(lambda a, b, c, d: fm(a, b, c, d, idx), (source, fs, tp, ft), fast_mode=True)


def test_fine_matching_errors():
    fm = FineMatching(4, k=2, radius=0.15)
    s, t = torch.rand(3, 3), torch.rand(5, 3)
    fs, ft = torch.randn(3, 4), torch.randn(5, 4)
    idx = torch.zeros(3, 2, dtype=torch.long)
    with pytest.raises(ValueError, match="neighbor_indices"):
        fm(s, fs, t, ft, torch.zeros(3, 3, dtype=torch.long))
    with pytest.raises(ValueError, match="neighbor_indices"):
        fm(s, fs, t, ft, idx + 6)
    with pytest.raises(TypeError, match="neighbor_indices"):
        fm(s, fs, t, ft, idx.float())
    with pytest.raises(ValueError, match="source_feats"):
        fm(s, fs[:2], t, ft, idx)
    with pytest.raises(ValueError, match="target_feats"):
        fm(s, fs, t, ft[:, :3], idx)
    with pytest.raises(ValueError, match="source_points"):
        fm(torch.rand(3, 4), fs, t, ft, idx)
    with pytest.raises(ValueError, match="radius"):
        FineMatching(4, radius=0.0)
    with pytest.raises(TypeError, match="radius"):
        FineMatching(4)  # radius is required


# ---------------------------------------------------------------------------------------------------------------
# defaults frozen; CAST's code (the options top_k_scope, learnable, feature_bias, prior_radius_sq)

# Outputs of the modules as they were before the CAST options were added (float64, 17 digits): a seeded
# KeypointMatching(4, top_k=None / 2, feature_dim=4, group_norm=2) on _km_inputs(k=3, p=4, d=4), and a seeded
# FineMatching(3, 2, k=3, radius=0.15) on _fine_case().
_FROZEN_KM_KEYS = ["W", "feature.linear.weight", "feature.norm.bias", "feature.norm.weight", "proj_k.weight",
                   "proj_q.weight"]
_FROZEN_KM = {
    None: {
        "vp": [[-0.1448529313792729, -0.4890748106746249, -0.3898643183686951],
               [-0.587222598359879, 2.832104167511146, 0.9039973689601122],
               [0.2510972508799335, 0.14046652225780049, 0.1992495484539515]],
        "vs": [0.6540943265958774, 0.06929433371211201, 0.5131305724154159],
        "feat": [[-0.12818638753698894, -0.10362457822079792, -0.030142347020249795, 0.9702415430061611],
                 [1.6672419687237332, 0.3860282639975839, 1.4631021971403728, -0.1511057790853554],
                 [0.5317456575686068, -0.026690623271205506, 0.10848515258099847, -0.07293476316714802]],
    },
    2: {
        "vp": [[-0.1448529313792729, -0.4890748106746249, -0.3898643183686951],
               [-0.587222598359879, 2.832104167511146, 0.9039973689601122],
               [0.4072716909416973, -0.6948266291923118, 0.3133330234197369]],
        "vs": [0.6540943265958774, 0.06929433371211201, 0.4594302340657169],
        "feat": [[-0.12494578087095704, -0.09984402670338657, -0.0306544038475558, 0.9845301853136662],
                 [1.7644785409951187, 0.4550997799216101, 1.4849132892468457, -0.15346408056130167],
                 [0.25986624533104186, -0.023154649050433483, -0.0014805686937908351, -0.061345294353402836]],
    },
}
_FROZEN_KM_LOGITS = [[0.0, -0.11329795461671904, 0.0, -0.2077225187483229],
                     [0.0, 0.0, 0.0, 0.4394132525766028],
                     [0.1965130784975055, 0.030079093099805297, 0.2525915722427237, 0.25472894684205516]]
_FROZEN_FM_CORR = [[0.1828699421479349, 0.1940962130256404, 0.22612123785976243],
                   [0.10583412063704291, 0.21046115097974258, 0.24605579375660866],
                   [0.1054635916788487, 0.21047391990527356, 0.24617351205253657]]
_FROZEN_FM_W = [0.4640650064832331, 0.40903722256761343, 0.0]


def _close(a, b):  # float64 values printed with 17 digits; the tolerance absorbs BLAS summation orders only
    torch.testing.assert_close(a, torch.as_tensor(b, dtype=D64), rtol=0, atol=1e-12)


@pytest.mark.parametrize("top_k", [None, 2])
@pytest.mark.parametrize("explicit", [False, True])
def test_keypoint_matching_default_matches_the_frozen_reference(top_k, explicit):
    kw = {"top_k_scope": "row", "learnable": True, "feature_bias": False} if explicit else {}
    torch.manual_seed(0)
    km = KeypointMatching(4, top_k=top_k, feature_dim=4, group_norm=2, **kw).double()
    assert sorted(km.state_dict()) == _FROZEN_KM_KEYS
    out = km(*_km_inputs(k=3, p=4, d=4))
    _close(out.virtual_points, _FROZEN_KM[top_k]["vp"])
    _close(out.virtual_sigma, _FROZEN_KM[top_k]["vs"])
    _close(out.matching_logits, _FROZEN_KM_LOGITS)
    _close(out.features, _FROZEN_KM[top_k]["feat"])


def _cast_unary(block, x, bias):
    """CAST's UnaryBlock on (N, C): Linear (bias or not), GroupNorm over all rows ((1, C, N) view), LeakyReLU."""
    y = torch.nn.functional.linear(x, block.linear.weight, block.linear.bias if bias else None)
    y = torch.nn.functional.group_norm(y.T[None], block.norm.num_groups, block.norm.weight, block.norm.bias,
                                       eps=1e-5)[0].T
    return torch.nn.functional.leaky_relu(y, 0.1)


def _cast_keypoint_matching(km, feat, knn_xyz, knn_feat, weights, knn_weights, num_neighbors, bias):
    """CAST's KeypointMatching (no mask, as its model calls it) then corres_embedding, from their semantics."""
    q = km.proj_q(feat)[:, None, :]  # (N, 1, C)
    k = km.proj_k(knn_feat).transpose(1, 2)  # (N, C, K)
    scores = (q @ k)[:, 0, :]
    if 0 < num_neighbors < k.shape[-1]:
        neighbor_mask = torch.full_like(scores, -math.inf)
        neighbor_mask[:, torch.topk(scores, k=num_neighbors, dim=-1)[1]] = 0.0  # CAST's indexing: a union
        scores = scores + neighbor_mask
    a = torch.softmax(scores, dim=-1)
    xyz = (a[..., None] * knn_xyz).sum(1)
    corres_feat = (a[..., None] * knn_feat).sum(1)
    w_sym = torch.triu(km.W) + torch.triu(km.W).T
    match_logits = torch.einsum("nc,cd,nkd->nk", feat, w_sym, knn_feat)
    logit = torch.einsum("nc,cd,nd->n", feat, w_sym, corres_feat)[:, None]
    corres_weight = (a * knn_weights).sum(-1, keepdim=True)
    attentive = torch.cat([feat, corres_feat, weights[:, None], corres_weight, logit], dim=-1)
    return xyz, corres_weight[:, 0], match_logits, _cast_unary(km.feature, attentive, bias)


def _cast_km(d=4, **kw):
    torch.manual_seed(0)
    kw = {"top_k": 2, "top_k_scope": "union", "feature_bias": True, **kw}
    return KeypointMatching(d, feature_dim=4, group_norm=2, **kw).double()


def test_keypoint_matching_union_top_k_is_casts():
    d, sa, pts, desc, sig, _ = _km_inputs(k=2, p=6, d=4, seed=3)
    mask = torch.ones(2, 6, dtype=torch.bool)
    km = _cast_km()
    assert sorted(km.state_dict()) == sorted([*_FROZEN_KM_KEYS, "feature.linear.bias"])
    assert "top_k_scope='union'" in repr(km) and "feature_bias=True" in repr(km)
    # the case is one where the union is not every column and the rows' own top-2 sets differ
    top = torch.einsum("kd,kpd->kp", km.proj_q(d), km.proj_k(desc)).topk(2, dim=1).indices
    assert len(set(top.flatten().tolist())) in (3, 4) and set(top[0].tolist()) != set(top[1].tolist())
    out = km(d, sa, pts, desc, sig, mask)
    ref = _cast_keypoint_matching(km, d, pts, desc, sa, sig, 2, True)
    for a, b in zip(out, ref):
        torch.testing.assert_close(a, b)
    # "row" keeps each row's own two: a different function here
    row = KeypointMatching(4, top_k=2, feature_dim=4, group_norm=2, feature_bias=True).double()
    row.load_state_dict(km.state_dict())
    assert not torch.allclose(row(d, sa, pts, desc, sig, mask).virtual_points, out.virtual_points)


def test_keypoint_matching_union_covering_every_column_equals_none():
    d, sa, pts, desc, sig, _ = _km_inputs(k=40, p=5, d=4, seed=4)
    mask = torch.ones(40, 5, dtype=torch.bool)
    km = _cast_km(top_k=4)
    every = KeypointMatching(4, feature_dim=4, group_norm=2, feature_bias=True).double()
    every.load_state_dict(km.state_dict())
    top = torch.einsum("kd,kpd->kp", km.proj_q(d), km.proj_k(desc)).topk(4, dim=1).indices
    assert len(set(top.flatten().tolist())) == 5
    for a, b, c in zip(km(d, sa, pts, desc, sig, mask), every(d, sa, pts, desc, sig, mask),
                       _cast_keypoint_matching(km, d, pts, desc, sa, sig, 4, True)):
        torch.testing.assert_close(a, b)
        torch.testing.assert_close(a, c)


def test_keypoint_matching_union_respects_the_candidate_mask():
    d, sa, pts, desc, sig, mask = _km_inputs(k=5, p=6, d=4, seed=5)
    mask[:, 0] = True
    out = _cast_km(top_k=2)(d, sa, pts, desc, sig, mask)
    pts2 = pts.clone()
    pts2[~mask] = 1e3  # invalid candidates never contribute, whatever the union
    out2 = _cast_km(top_k=2)(d, sa, pts2, desc, sig, mask)
    torch.testing.assert_close(out.virtual_points, out2.virtual_points)
    assert bool((out.virtual_points.abs() < 1e2).all())


def test_keypoint_matching_not_learnable_is_casts():
    km = _cast_km(top_k=None, learnable=False, feature_bias=False)
    assert sorted(km.state_dict()) == ["W", "feature.linear.weight", "feature.norm.bias", "feature.norm.weight"]
    assert not km.W.requires_grad and torch.equal(km.W, 0.5 * torch.eye(4, dtype=D64))
    assert isinstance(km.proj_q, torch.nn.Identity) and "learnable=False" in repr(km)
    d, sa, pts, desc, sig, _ = _km_inputs(k=4, p=5, d=4, seed=6)
    mask = torch.ones(4, 5, dtype=torch.bool)
    out = km(d, sa, pts, desc, sig, mask)
    for a, b in zip(out, _cast_keypoint_matching(km, d, pts, desc, sa, sig, 0, False)):
        torch.testing.assert_close(a, b)
    # W_sym = I: the matching logits are plain dot products; the attention too
    torch.testing.assert_close(out.matching_logits, torch.einsum("kd,kpd->kp", d, desc))


def test_keypoint_matching_cast_options_gradcheck():
    km = _cast_km(top_k=2)
    d, sa, pts, desc, sig, _ = _km_inputs(k=3, p=4, d=4, seed=7)
    mask = torch.ones(3, 4, dtype=torch.bool)
    params = dict(km.named_parameters())

    def f(bias, *a):
        out = torch.func.functional_call(km, {**params, "feature.linear.bias": bias}, (*a, mask))
        return out.virtual_points, out.virtual_sigma, out.matching_logits, out.features

    args = [t.detach().clone().requires_grad_(True) for t in (params["feature.linear.bias"], d, sa, pts, desc, sig)]
    assert gradcheck(f, args, fast_mode=True)


def test_keypoint_matching_option_errors():
    with pytest.raises(ValueError, match="top_k_scope"):
        KeypointMatching(8, top_k=2, top_k_scope="all", feature_dim=8, group_norm=2)
    with pytest.raises(TypeError, match="learnable"):
        KeypointMatching(8, feature_dim=8, group_norm=2, learnable=1)
    with pytest.raises(TypeError, match="feature_bias"):
        KeypointMatching(8, feature_dim=8, group_norm=2, feature_bias="yes")


def _fine_case():
    g = _gen(6)
    target = torch.rand(6, 3, generator=g, dtype=D64) * 0.3
    source = target[:3] + 0.05 * torch.randn(3, 3, generator=g, dtype=D64)
    fs, ft = torch.randn(3, 3, generator=g, dtype=D64), torch.randn(6, 3, generator=g, dtype=D64)
    return source, fs, target, ft, knn(source, target, 3).indices


@pytest.mark.parametrize("explicit", [False, True])
def test_fine_matching_default_matches_the_frozen_reference(explicit):
    torch.manual_seed(0)
    kw = {"prior_radius": math.sqrt(0.15)} if explicit else {}
    fm = FineMatching(3, 2, k=3, radius=0.15, **kw).double()
    assert sorted(fm.state_dict()) == ["W", "proj.bias", "proj.weight"]
    corr, w = fm(*_fine_case())
    _close(corr, _FROZEN_FM_CORR)
    _close(w, _FROZEN_FM_W)


def _cast_fine(W, radius, k, ref_points, src_points, ref_desc, src_desc):
    """CAST's FineMatching (k > 1) from its semantics: squared-distance knn and prior, descriptors given."""
    sq = ((src_points[:, None, :] - ref_points[None, :, :]) ** 2).sum(-1)
    dist, idx = sq.topk(k, dim=1, largest=False)
    weight = torch.relu(1.0 - dist / radius)
    w_sym = torch.triu(W) + torch.triu(W).T
    scores = torch.einsum("nc,cd,nkd->nk", src_desc, w_sym, ref_desc[idx])
    a = torch.softmax(scores * weight, dim=-1)
    corres = torch.einsum("nk,nkc->nc", a, ref_points[idx])
    return corres, torch.relu(1.0 - torch.linalg.vector_norm(src_points - corres, dim=-1) / radius)


def test_fine_matching_prior_radius_sq_is_casts_and_the_descriptor_linear_is_proj():
    torch.manual_seed(0)
    fm = FineMatching(5, 4, k=4, radius=0.15, prior_radius_sq=0.15).double()
    assert fm.prior_radius_sq == 0.15 and fm.prior_radius == pytest.approx(math.sqrt(0.15))
    assert sorted(fm.state_dict()) == ["W", "proj.bias", "proj.weight"]
    default = FineMatching(5, 4, k=4, radius=0.15).double()
    assert default.prior_radius_sq == math.sqrt(0.15) ** 2 != 0.15  # one float64 rounding apart
    # CAST applies its ``descriptor`` Linear at model level: the same Linear as ``proj``
    descriptor = torch.nn.Linear(5, 4).double()
    fm.proj.load_state_dict(descriptor.state_dict())
    default.load_state_dict(fm.state_dict())
    g = _gen(8)
    target = torch.rand(30, 3, generator=g, dtype=D64) * 0.5
    source = target[:12] + 0.04 * torch.randn(12, 3, generator=g, dtype=D64)
    fs, ft = torch.randn(12, 5, generator=g, dtype=D64), torch.randn(30, 5, generator=g, dtype=D64)
    idx = knn(source, target, 4).indices
    corr, w = fm(source, fs, target, ft, idx)
    ref_corr, ref_w = _cast_fine(fm.W, 0.15, 4, target, source, descriptor(ft), descriptor(fs))
    torch.testing.assert_close(corr, ref_corr)
    torch.testing.assert_close(w, ref_w)
    assert bool((w > 0).any())
    corr_d, w_d = default(source, fs, target, ft, idx)  # the default differs by rounding only
    torch.testing.assert_close(corr_d, corr, rtol=0, atol=1e-12)
    torch.testing.assert_close(w_d, w, rtol=0, atol=1e-12)


def test_fine_matching_prior_radius_sq_gradcheck_and_errors():
    torch.manual_seed(0)
    fm = FineMatching(4, 3, k=3, radius=0.5, prior_radius_sq=0.2).double()
    g = _gen(9)
    target = torch.rand(6, 3, generator=g, dtype=D64) * 0.3
    source = (target[:4] + 0.02 * torch.randn(4, 3, generator=g, dtype=D64)).requires_grad_(True)
    idx = knn(source.detach(), target, 3).indices
    fs = torch.randn(4, 4, generator=g, dtype=D64).requires_grad_(True)
    ft = torch.randn(6, 4, generator=g, dtype=D64).requires_grad_(True)
    assert gradcheck(lambda a, b, c: fm(a, b, target, c, idx), (source, fs, ft), fast_mode=True)
    with pytest.raises(ValueError, match="prior_radius_sq"):
        FineMatching(4, radius=0.15, prior_radius=0.3, prior_radius_sq=0.09)
    with pytest.raises(ValueError, match="prior_radius_sq"):
        FineMatching(4, radius=0.15, prior_radius_sq=0.0)


def test_compatibility_kernel_equals_the_torch_formula():
    """The fused CPU kernel behind matching_confidence against the formula of its docstring, NaN included."""
    from pcreg.nn.matching import _compat

    g = torch.Generator().manual_seed(0)
    for dtype in (torch.float32, torch.float64):
        a = torch.cdist(torch.rand(50, 3, generator=g), torch.rand(50, 3, generator=g)).to(dtype) ** 2
        b = torch.cdist(torch.rand(40, 3, generator=g), torch.rand(40, 3, generator=g)).to(dtype) ** 2
        match = torch.randint(0, 40, (50,), generator=g)
        a[7, 3] = float("nan")
        expected = torch.relu(1.0 - (a - b[match][:, match]).abs() / 0.15).mean(dim=1)
        got = _compat(a, b, match, 0.15)
        assert got.dtype == dtype and bool(torch.isnan(got[7])) and bool(torch.isnan(expected[7]))
        torch.testing.assert_close(got, expected, equal_nan=True,
                                   rtol=1e-6 if dtype == torch.float32 else 1e-12, atol=1e-7)
