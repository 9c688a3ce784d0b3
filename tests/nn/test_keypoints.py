"""Tests of pcreg.nn.keypoints.KeypointDetector."""

from __future__ import annotations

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
