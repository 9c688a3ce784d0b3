"""Tests of pcreg.nn.keypoints.KeypointDetector."""

from __future__ import annotations

import math

import pytest
import torch
from torch.autograd import gradcheck

from pcreg.nn.keypoints import SIGMA_FLOOR, KeypointDetector
from pcreg.ops import knn

D64 = torch.float64


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _cloud(nd=40, m=8, c=4, k=6, seed=0, dtype=D64):
    g = _gen(seed)
    points = torch.rand(nd, 3, generator=g, dtype=dtype)
    nodes = points[torch.randperm(nd, generator=g)[:m]] + 0.01 * torch.randn(m, 3, generator=g, dtype=dtype)
    feats = torch.randn(nd, c, generator=g, dtype=dtype)
    return nodes, points, feats, knn(nodes, points, k).indices


def _det(c=4, **kw):
    torch.manual_seed(0)
    kw = {"embed_dim": 8, "descriptor_dim": 6, "group_norm": 2, **kw}
    return KeypointDetector(c, **kw).double()


def test_shapes_sigma_and_convex_keypoints():
    det = _det()
    nodes, points, feats, idx = _cloud()
    kp, sigma, desc = det(nodes, points, feats, idx)
    assert kp.shape == (8, 3) and sigma.shape == (8,) and desc.shape == (8, 6)
    assert bool((sigma > SIGMA_FLOOR).all()) and bool((desc >= 0).all())
    nbr = points[idx]  # (M, k, 3): the keypoint lies in the neighbours' bounding box
    assert bool((kp >= nbr.amin(1) - 1e-12).all()) and bool((kp <= nbr.amax(1) + 1e-12).all())


def test_single_neighbour_gives_that_point():
    det = _det()
    nodes, points, feats, idx = _cloud(k=1)
    kp, _, _ = det(nodes, points, feats, idx)
    torch.testing.assert_close(kp, points[idx[:, 0]])


def test_padded_slots_change_nothing():
    det = _det()
    nodes, points, feats, idx = _cloud(k=5)
    out = det(nodes, points, feats, idx)
    pad = torch.full((idx.shape[0], 3), points.shape[0], dtype=torch.long)
    padded = torch.cat([idx[:, :2], pad[:, :1], idx[:, 2:], pad[:, 1:]], dim=1)
    out2 = det(nodes, points, feats, padded)
    for a, b in zip(out, out2):
        torch.testing.assert_close(a, b)


def test_node_without_neighbours():
    det = _det()
    nodes, points, feats, idx = _cloud()
    idx[3] = points.shape[0]
    feats = feats.clone().requires_grad_(True)
    kp, sigma, desc = det(nodes, points, feats, idx)
    (kp.sum() + sigma.sum() + desc.sum()).backward()
    assert torch.isfinite(feats.grad).all()
    assert torch.equal(kp[3], nodes[3])
    assert torch.isfinite(sigma).all() and sigma[3].item() >= SIGMA_FLOOR
    assert torch.equal(desc[3], torch.zeros(6, dtype=D64))
    assert torch.isfinite(kp).all() and torch.isfinite(desc).all()


def test_translation_equivariance():
    det = _det()
    nodes, points, feats, idx = _cloud()
    kp, sigma, desc = det(nodes, points, feats, idx)
    shift = torch.tensor([3.0, -2.0, 0.5], dtype=D64)
    kp2, sigma2, desc2 = det(nodes + shift, points + shift, feats, idx)
    torch.testing.assert_close(kp2, kp + shift)
    torch.testing.assert_close(sigma2, sigma)
    torch.testing.assert_close(desc2, desc)


def test_node_permutation_permutes_the_output():
    det = _det()
    nodes, points, feats, idx = _cloud()
    kp, sigma, desc = det(nodes, points, feats, idx)
    perm = torch.randperm(len(nodes), generator=_gen(9))
    kp2, sigma2, desc2 = det(nodes[perm], points, feats, idx[perm])
    torch.testing.assert_close(kp2, kp[perm])
    torch.testing.assert_close(sigma2, sigma[perm])
    torch.testing.assert_close(desc2, desc[perm])


def test_node_on_a_point_has_finite_gradients():
    det = _det()
    nodes, points, feats, idx = _cloud()
    nodes = points[idx[:, 0]].clone().requires_grad_(True)  # zero offset to the first neighbour
    pts = points.clone().requires_grad_(True)
    kp, sigma, desc = det(nodes, pts, feats, idx)
    (kp.sum() + sigma.sum() + desc.sum()).backward()
    assert torch.isfinite(nodes.grad).all() and torch.isfinite(pts.grad).all()


def test_empty_and_default_dims():
    det = _det()
    _, points, feats, _ = _cloud()
    kp, sigma, desc = det(torch.zeros(0, 3, dtype=D64), points, feats, torch.zeros(0, 6, dtype=torch.long))
    assert kp.shape == (0, 3) and sigma.shape == (0,) and desc.shape == (0, 6)
    big = KeypointDetector(16)
    nodes, points, feats, idx = _cloud(c=16, dtype=torch.float32)
    kp, sigma, desc = big(nodes, points, feats, idx)
    assert desc.shape == (8, 64) and kp.dtype == torch.float32


def test_gradcheck():
    det = _det(c=2, embed_dim=4, descriptor_dim=4)
    nodes, points, feats, idx = _cloud(nd=10, m=3, c=2, k=4)
    idx[1, 2] = 10  # one padded slot
    args = [t.clone().requires_grad_(True) for t in (nodes, points, feats)]
    assert gradcheck(lambda a, b, c: det(a, b, c, idx), args, fast_mode=True)


def test_errors():
    det = _det()
    nodes, points, feats, idx = _cloud()
    with pytest.raises(ValueError, match="nodes"):
        det(nodes[:, :2], points, feats, idx)
    with pytest.raises(ValueError, match="feats"):
        det(nodes, points, feats[:, :3], idx)
    with pytest.raises(ValueError, match="feats"):
        det(nodes, points, feats[:5], idx)
    with pytest.raises(ValueError, match="neighbor_indices"):
        det(nodes, points, feats, idx[:3])
    with pytest.raises(ValueError, match="neighbor_indices"):
        det(nodes, points, feats, idx + 100)
    with pytest.raises(TypeError, match="neighbor_indices"):
        det(nodes, points, feats, idx.double())
    with pytest.raises(TypeError, match="points"):
        det(nodes, points.long(), feats, idx)
    with pytest.raises(ValueError, match="group_norm"):
        KeypointDetector(4, embed_dim=10, group_norm=4)


# ---------------------------------------------------------------------------------------------------------------
# defaults frozen; CAST's code (the ``sigma_bias`` option)

# Outputs of ``_det(c=3, embed_dim=4, descriptor_dim=4)`` on ``_cloud(nd=12, m=3, c=3, k=4)`` with slot (1, 3)
# padded, computed by the module as it was before the CAST options were added (float64).
_FROZEN_KEYS = [
    "desc1.linear.weight", "desc1.norm.bias", "desc1.norm.weight", "desc2.linear.weight", "desc2.norm.bias",
    "desc2.norm.weight", "embed1.linear.weight", "embed1.norm.bias", "embed1.norm.weight", "embed2.linear.weight",
    "embed2.norm.bias", "embed2.norm.weight", "sigma_linear.bias", "sigma_linear.weight", "sigma_unary.linear.weight",
    "sigma_unary.norm.bias", "sigma_unary.norm.weight",
]
_FROZEN_KP = [[0.7448988830480121, 0.7311343149890075, 0.2553482870781869],
              [0.41154721717918175, 0.327358594011172, 0.38630685471046017],
              [0.7417995273384854, 0.7341378625104121, 0.25712772360945124]]
_FROZEN_SIGMA = [0.7381800802289572, 0.7265841267871982, 0.8244583208044722]
_FROZEN_DESC = [[0.0013677417366396807, 2.263864298782638, 1.981677221119527, 0.4678765459541358],
                [0.8533983841658019, 1.1877806066082521, 1.4923272024051675, 0.5618963444321557],
                [0.0, 2.238055247240486, 1.963167111097008, 0.4150969489998321]]


def _frozen_case(**kw):
    det = _det(c=3, embed_dim=4, descriptor_dim=4, **kw)
    nodes, points, feats, idx = _cloud(nd=12, m=3, c=3, k=4)
    idx[1, 3] = 12
    return det, (nodes, points, feats, idx)


@pytest.mark.parametrize("explicit", [False, True])
def test_default_matches_the_frozen_reference(explicit):
    det, args = _frozen_case(**({"sigma_bias": False} if explicit else {}))
    assert sorted(det.state_dict()) == _FROZEN_KEYS
    kp, sigma, desc = det(*args)
    # float64 values printed with 17 digits; the tolerance only absorbs summation-order differences of BLAS builds
    torch.testing.assert_close(kp, torch.tensor(_FROZEN_KP, dtype=D64), rtol=0, atol=1e-12)
    torch.testing.assert_close(sigma, torch.tensor(_FROZEN_SIGMA, dtype=D64), rtol=0, atol=1e-12)
    torch.testing.assert_close(desc, torch.tensor(_FROZEN_DESC, dtype=D64), rtol=0, atol=1e-12)


def _cast_unary(block, x, bias):
    """CAST's UnaryBlock: Linear (with or without bias), GroupNorm on the channels-first view, LeakyReLU(0.1).

    (N, C) inputs are normalised over all rows (a (1, C, N) view); (M, k, C) inputs per row m (an (M, C, k) view).
    """
    y = torch.nn.functional.linear(x, block.linear.weight, block.linear.bias if bias else None)
    flat = y.ndim == 2
    y = (y[None] if flat else y).transpose(1, 2)
    y = torch.nn.functional.group_norm(y, block.norm.num_groups, block.norm.weight, block.norm.bias, eps=1e-5)
    y = y.transpose(1, 2)
    return torch.nn.functional.leaky_relu(y[0] if flat else y, 0.1)


def _cast_detector(det, nodes, points, feats, k):
    """CAST's ``KeypointDetector`` + ``DescExtractor`` written from its semantics, with ``det``'s weights."""
    knn_idx = torch.cdist(nodes, points).topk(k, dim=1, largest=False).indices
    knn_xyz = points[knn_idx]  # (M, k, 3)
    rel = knn_xyz - nodes[:, None]
    x1 = feats[knn_idx]
    grouped = torch.cat([rel, rel.norm(dim=-1, keepdim=True), x1], dim=-1)
    emb = _cast_unary(det.embed2, _cast_unary(det.embed1, grouped, False), False)
    w = torch.softmax(emb.max(dim=-1).values, dim=-1)[..., None]
    keypoints = (w * knn_xyz).sum(dim=-2)
    att_map = emb * w
    hidden = _cast_unary(det.sigma_unary, att_map.sum(dim=-2), True)
    sigma = torch.nn.functional.softplus(det.sigma_linear(hidden)).squeeze(-1) + 0.001
    x2 = x1.max(dim=1, keepdim=True).values.expand(-1, k, -1)
    d = _cast_unary(det.desc2, _cast_unary(det.desc1, torch.cat([x2, x1, att_map], dim=-1), False), False)
    return keypoints, sigma, torch.relu(d.max(dim=1).values)


def test_sigma_bias_adds_one_parameter_and_matches_cast():
    det = _det(sigma_bias=True)
    assert sorted(det.state_dict()) == sorted([*_FROZEN_KEYS, "sigma_unary.linear.bias"])
    bias = det.sigma_unary.linear.bias
    assert bias.shape == (8,) and bias.requires_grad and bool((bias.abs() <= 1 / math.sqrt(8)).all())
    assert "sigma_bias=True" in repr(det)
    nodes, points, feats, idx = _cloud(k=6)
    ours = det(nodes, points, feats, idx)
    ref = _cast_detector(det, nodes, points, feats, 6)
    for a, b in zip(ours, ref):
        torch.testing.assert_close(a, b)
    # the bias matters: GroupNorm removes a bias only up to its per-group mean (here 4 channels per group)
    with torch.no_grad():
        bias.copy_(torch.linspace(-1.0, 1.0, 8, dtype=D64))
    sigma_biased = det(nodes, points, feats, idx)[1]
    plain = _det()
    plain.load_state_dict({k: v for k, v in det.state_dict().items() if k != "sigma_unary.linear.bias"})
    with torch.no_grad():
        bias.zero_()
    torch.testing.assert_close(det(nodes, points, feats, idx)[1], plain(nodes, points, feats, idx)[1])
    assert not torch.allclose(sigma_biased, plain(nodes, points, feats, idx)[1])


def test_default_matches_cast_without_the_sigma_bias():
    det = _det()
    nodes, points, feats, idx = _cloud(k=6)
    for a, b in zip(det(nodes, points, feats, idx), _cast_detector(det, nodes, points, feats, 6)):
        torch.testing.assert_close(a, b)


def test_sigma_bias_gradcheck():
    det = _det(c=2, embed_dim=4, descriptor_dim=4, sigma_bias=True)
    nodes, points, feats, idx = _cloud(nd=10, m=3, c=2, k=4)
    params = dict(det.named_parameters())

    def f(bias, nodes, feats):
        out = torch.func.functional_call(det, {**params, "sigma_unary.linear.bias": bias}, (nodes, points, feats, idx))
        return out[1]

    args = [t.detach().clone().requires_grad_(True) for t in (params["sigma_unary.linear.bias"], nodes, feats)]
    assert gradcheck(f, args, fast_mode=True)


def test_sigma_bias_must_be_a_bool():
    with pytest.raises(TypeError, match="sigma_bias"):
        KeypointDetector(4, embed_dim=8, descriptor_dim=8, group_norm=2, sigma_bias=1)
