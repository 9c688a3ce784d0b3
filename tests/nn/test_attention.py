"""Tests of pcreg.nn.attention."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch.autograd import gradcheck

from pcreg.nn.attention import (
    ConsistencyAwareSelfAttention,
    GeometricSelfAttention,
    GeometricStructureEmbedding,
    LinearAttention,
    LinearTransformerLayer,
    MultiHeadAttention,
    RPETransformerLayer,
    SpotGuidedCrossAttention,
    TransformerLayer,
    gather_tokens,
    geometric_structure_indices,
    linear_attention,
    masked_attention,
    select_seeds,
    select_spots,
    sinusoidal_embedding,
    spot_attention,
    spot_neighborhoods,
)

D64 = torch.float64


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _randn(*shape, seed=0, dtype=torch.float32, requires_grad=False):
    return torch.randn(*shape, generator=_gen(seed), dtype=dtype).requires_grad_(requires_grad)


def _random_rotation(seed=0):
    q, r = torch.linalg.qr(_randn(3, 3, seed=seed, dtype=D64))
    q = q * torch.sign(torch.diagonal(r))
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


# ---------------------------------------------------------------------------------------------- dense attention


def test_mha_shapes_and_weights_sum_to_one():
    torch.manual_seed(0)
    mha = MultiHeadAttention(16, 4)
    x, y = _randn(2, 5, 16), _randn(2, 7, 16, seed=1)
    out, w = mha(x, y, return_weights=True)
    assert out.shape == (2, 5, 16) and w.shape == (2, 4, 5, 7)
    torch.testing.assert_close(w.sum(-1), torch.ones(2, 4, 5))
    assert mha(x).shape == (2, 5, 16)


def test_masked_attention_matches_sdpa():
    q, k, v = _randn(2, 3, 5, 8), _randn(2, 3, 7, 8, seed=1), _randn(2, 3, 7, 6, seed=2)
    out, _ = masked_attention(q, k, v)
    torch.testing.assert_close(out, F.scaled_dot_product_attention(q, k, v))
    # with a (not fully) blocking mask and a float bias
    mask = torch.rand(2, 5, 7, generator=_gen(3)) < 0.3
    mask[..., 0] = False
    bias = _randn(2, 3, 5, 7, seed=4)
    out, _ = masked_attention(q, k, v, attn_mask=mask, bias=bias)
    ref = F.scaled_dot_product_attention(q, k, v, attn_mask=bias.masked_fill(mask[:, None], float("-inf")))
    torch.testing.assert_close(out, ref)


def test_mha_module_matches_sdpa_with_its_projections():
    torch.manual_seed(0)
    mha = MultiHeadAttention(12, 3)
    x, y = _randn(2, 4, 12), _randn(2, 6, 12, seed=1)
    split = lambda t: t.view(2, -1, 3, 4).transpose(1, 2)  # noqa: E731
    ref = F.scaled_dot_product_attention(split(mha.proj_q(x)), split(mha.proj_k(y)), split(mha.proj_v(y)))
    ref = mha.proj_out(ref.transpose(1, 2).reshape(2, 4, 12))
    torch.testing.assert_close(mha(x, y), ref)


def test_padding_masks():
    torch.manual_seed(0)
    mha = MultiHeadAttention(8, 2)
    x, y = _randn(2, 4, 8), _randn(2, 6, 8, seed=1)
    pad = torch.tensor([[False] * 4 + [True] * 2, [True] * 6])
    out, w = mha(x, y, key_padding_mask=pad, return_weights=True)
    assert torch.isfinite(out).all() and torch.isfinite(w).all()
    assert (w[0, :, :, 4:] == 0).all()
    assert (w[1] == 0).all() and (out[1] == 0).all()  # fully masked rows: zero weights and zero output
    # padded keys do not matter: changing them leaves the output unchanged
    y2 = y.clone()
    y2[0, 4:] = 100.0
    torch.testing.assert_close(mha(x, y2, key_padding_mask=pad)[0], out[0])
    # same as dropping the padded keys
    torch.testing.assert_close(mha(x[:1], y[:1, :4]), out[:1])
    # padded queries do not affect valid ones
    x2 = x.clone()
    x2[:, 2:] = -50.0
    torch.testing.assert_close(mha(x2, y, key_padding_mask=pad)[:, :2], out[:, :2])


def test_attn_mask_bool_and_float_and_fully_masked_gradient_is_finite():
    q = _randn(1, 2, 3, 4, dtype=D64, requires_grad=True)
    k, v = _randn(1, 2, 5, 4, seed=1, dtype=D64), _randn(1, 2, 5, 4, seed=2, dtype=D64)
    mask = torch.zeros(1, 3, 5, dtype=torch.bool)
    mask[0, 1] = True
    out, w = masked_attention(q, k, v, attn_mask=mask)
    assert (out[:, :, 1] == 0).all() and (w[:, :, 1] == 0).all()
    fmask = torch.zeros(1, 3, 5, dtype=D64).masked_fill(mask, float("-inf"))
    out2, _ = masked_attention(q, k, v, attn_mask=fmask)
    torch.testing.assert_close(out2, out)
    out2.sum().backward()
    assert torch.isfinite(q.grad).all()
    # a 2-d mask broadcasts over the batch
    out3, _ = masked_attention(q, k, v, attn_mask=mask[0])
    torch.testing.assert_close(out3, out)


def test_self_attention_permutation_equivariance():
    torch.manual_seed(0)
    layer = TransformerLayer(16, 4).eval()
    x = _randn(1, 9, 16)
    perm = torch.randperm(9, generator=_gen(1))
    torch.testing.assert_close(layer(x)[:, perm], layer(x[:, perm]))
    # RPE layer, with the embedding permuted accordingly
    pts = _randn(1, 9, 3, seed=2)
    emb = GeometricStructureEmbedding(16, 0.5, 15.0, 3)
    rpe = RPETransformerLayer(16, 4).eval()
    e = emb(pts)
    torch.testing.assert_close(rpe(x, e)[:, perm], rpe(x[:, perm], emb(pts[:, perm])), atol=1e-5, rtol=1e-5)


def test_gradcheck_multi_head_attention():
    torch.manual_seed(0)
    mha = MultiHeadAttention(4, 2).double()
    x = _randn(2, 3, 4, dtype=D64, requires_grad=True)
    y = _randn(2, 4, 4, seed=1, dtype=D64, requires_grad=True)
    bias = _randn(2, 2, 3, 4, seed=2, dtype=D64, requires_grad=True)
    pad = torch.tensor([[False, False, True, False], [True, True, True, True]])
    mask = torch.zeros(1, 3, 4, dtype=torch.bool)
    mask[0, 0, 1] = True
    assert gradcheck(lambda a, b, c: mha(a, b, key_padding_mask=pad, attn_mask=mask, bias=c), (x, y, bias))


# ------------------------------------------------------------------------------------------ geometric embedding


def test_sinusoidal_embedding_values():
    x = torch.tensor([0.5, 2.0], dtype=D64)
    e = sinusoidal_embedding(x, 6)
    w = 10000.0 ** (-torch.arange(0, 6, 2, dtype=D64) / 6)
    torch.testing.assert_close(e[:, 0::2], torch.sin(x[:, None] * w))
    torch.testing.assert_close(e[:, 1::2], torch.cos(x[:, None] * w))
    with pytest.raises(ValueError, match="dim"):
        sinusoidal_embedding(x, 5)


def test_geometric_indices_by_hand():
    pts = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3]]], dtype=D64)
    d, a = geometric_structure_indices(pts, sigma_d=0.5, sigma_a=15.0, angle_k=1)
    torch.testing.assert_close(d[0, 0], torch.tensor([0, 2, 4, 6], dtype=D64))
    # node 0's nearest neighbour is node 1; angle to node 2 is 90 deg -> 6, to node 1 is 0, to itself 0
    torch.testing.assert_close(a[0, 0, :, 0], torch.tensor([0, 0, 6, 6], dtype=D64))
    assert torch.isfinite(a).all()


def test_geometric_embedding_rigid_invariance():
    torch.manual_seed(0)
    emb = GeometricStructureEmbedding(16, 0.3, 15.0, 3).double()
    pts = _randn(2, 12, 3, dtype=D64)
    R, t = _random_rotation(1), _randn(3, seed=2, dtype=D64) * 5
    torch.testing.assert_close(emb(pts @ R.T + t), emb(pts), atol=1e-8, rtol=1e-8)
    assert emb(pts).shape == (2, 12, 12, 16)
    assert GeometricStructureEmbedding(16, 0.3, 15.0, 3, reduction_a="mean")(pts.float()).shape == (2, 12, 12, 16)


def test_geometric_embedding_padding_and_small_n():
    pts = _randn(1, 6, 3)
    pad = torch.tensor([[False, False, False, False, True, True]])
    far = pts.clone()
    far[0, 4:] = 1e3
    d1, a1 = geometric_structure_indices(pts, 0.2, 15.0, 3, padding_mask=pad)
    d2, a2 = geometric_structure_indices(far, 0.2, 15.0, 3, padding_mask=pad)
    torch.testing.assert_close(a1[0, :4, :4], a2[0, :4, :4])
    # N <= angle_k: k is clipped
    assert geometric_structure_indices(pts[:, :2], 0.2, 15.0, 3)[1].shape == (1, 2, 2, 1)
    assert GeometricStructureEmbedding(8, 0.2, 15.0, 3)(pts[:, :1]).shape == (1, 1, 1, 8)


def test_gradcheck_geometric_embedding():
    torch.manual_seed(0)
    emb = GeometricStructureEmbedding(4, 0.5, 15.0, 2).double()
    pts = _randn(1, 5, 3, dtype=D64, requires_grad=True)
    assert gradcheck(emb, (pts,))
    out = emb(pts)
    out.sum().backward()
    assert torch.isfinite(pts.grad).all()


def test_gradcheck_geometric_self_attention():
    torch.manual_seed(0)
    att = GeometricSelfAttention(4, 2).double()
    x = _randn(1, 4, 4, dtype=D64, requires_grad=True)
    r = _randn(1, 4, 4, 4, seed=1, dtype=D64, requires_grad=True)
    assert gradcheck(att, (x, r))


def test_geometric_self_attention_formula():
    torch.manual_seed(0)
    att = GeometricSelfAttention(8, 2).double()
    x, r = _randn(1, 5, 8, dtype=D64), _randn(1, 5, 5, 8, seed=1, dtype=D64)
    _, w = att(x, r, return_weights=True)
    q = att.proj_q(x).view(1, 5, 2, 4)
    k = att.proj_k(x).view(1, 5, 2, 4)
    p = att.proj_p(r).view(1, 5, 5, 2, 4)
    logits = (torch.einsum("bnhd,bmhd->bhnm", q, k) + torch.einsum("bnhd,bnmhd->bhnm", q, p)) / 2.0
    torch.testing.assert_close(w, logits.softmax(-1))


# ---------------------------------------------------------------------------------------------- linear attention


def test_linear_attention_matches_quadratic_formula():
    q, k, v = _randn(2, 2, 5, 4, dtype=D64), _randn(2, 2, 7, 4, seed=1, dtype=D64), _randn(2, 2, 7, 3, seed=2, dtype=D64)
    pad = torch.tensor([[False] * 5 + [True] * 2, [False] * 7])
    out = linear_attention(q, k, v, key_padding_mask=pad, eps=1e-6)
    a = torch.einsum("bhnd,bhmd->bhnm", F.elu(q) + 1, F.elu(k) + 1).masked_fill(pad[:, None, None], 0.0)
    ref = a @ v / (a.sum(-1, keepdim=True) + 1e-6)
    torch.testing.assert_close(out, ref)
    allpad = torch.ones(2, 7, dtype=torch.bool)
    assert (linear_attention(q, k, v, key_padding_mask=allpad) == 0).all()
    la = LinearAttention(4, 2).double()
    assert (la(q[:, 0], k[:, 0], key_padding_mask=allpad) == 0).all()


def test_linear_attention_module_and_gradcheck():
    torch.manual_seed(0)
    la = LinearAttention(4, 2).double()
    x = _randn(1, 3, 4, dtype=D64, requires_grad=True)
    y = _randn(1, 5, 4, seed=1, dtype=D64, requires_grad=True)
    pad = torch.tensor([[False, False, False, True, True]])
    assert la(x, y).shape == (1, 3, 4)
    assert gradcheck(lambda a, b: la(a, b, key_padding_mask=pad), (x, y))
    torch.testing.assert_close(la(x, y, key_padding_mask=pad), la(x, y[:, :3]))
    assert LinearTransformerLayer(4, 2).double()(x, y).shape == (1, 3, 4)


# ------------------------------------------------------------------------------------------------ CAST attention


def test_spot_attention_equals_dense_masked_attention():
    torch.manual_seed(0)
    b, h, n, m, s, d = 2, 2, 4, 6, 3, 3
    q = _randn(b, h, n, d)
    k, v = _randn(b, m, h * d, seed=1), _randn(b, m, h * d, seed=2)
    idx = torch.stack([torch.randperm(m, generator=_gen(i))[:s] for i in range(b * n)]).view(b, n, s)
    pad = torch.zeros(b, n, s, dtype=torch.bool)
    pad[0, 1, 2] = True
    pad[1, 3] = True  # a fully padded query
    out, w = spot_attention(q, k, v, idx, padding_mask=pad)
    blocked = torch.ones(b, n, m, dtype=torch.bool)
    for bi in range(b):
        for ni in range(n):
            for si in range(s):
                if not pad[bi, ni, si]:
                    blocked[bi, ni, idx[bi, ni, si]] = False
    split = lambda t: t.view(b, m, h, d).transpose(1, 2)  # noqa: E731
    ref, _ = masked_attention(q, split(k), split(v), attn_mask=blocked)
    torch.testing.assert_close(out, ref)
    assert (out[1, :, 3] == 0).all() and (w[1, :, 3] == 0).all() and torch.isfinite(out).all()


def test_spot_guided_cross_attention_and_gradcheck():
    torch.manual_seed(0)
    layer = SpotGuidedCrossAttention(4, 2).double()
    x = _randn(1, 3, 4, dtype=D64, requires_grad=True)
    y = _randn(1, 5, 4, seed=1, dtype=D64, requires_grad=True)
    idx = torch.tensor([[[0, 1, -1], [2, 3, 4], [4, 0, 0]]])
    pad = torch.tensor([[[False, False, True], [False, False, False], [False, True, True]]])
    out, w = layer(x, y, idx, pad, return_weights=True)
    assert out.shape == (1, 3, 4) and w.shape == (1, 2, 3, 3) and (w[0, :, 0, 2] == 0).all()
    assert gradcheck(lambda a, c: layer(a, c, idx, pad), (x, y))
    # nodes outside the spots do not matter
    y2 = y.detach().clone()
    y2[0, 1] = 7.0
    torch.testing.assert_close(layer(x, y2, idx, pad)[0, 2], out[0, 2])


def test_consistency_aware_self_attention_and_gradcheck():
    torch.manual_seed(0)
    layer = ConsistencyAwareSelfAttention(4, 2).double()
    x = _randn(2, 5, 4, dtype=D64, requires_grad=True)
    seeds = torch.tensor([[0, 2, 4], [1, 3, 0]])
    pad = torch.tensor([[False, False, False], [False, True, True]])
    out, w = layer(x, seeds, pad, return_weights=True)
    assert out.shape == (2, 5, 4) and w.shape == (2, 2, 5, 3)
    assert (w[1, :, :, 1:] == 0).all()
    assert gradcheck(lambda a: layer(a, seeds, pad), (x,))
    # equals a TransformerLayer-style attention to the gathered seeds
    mha = layer.attention
    seeds_x = gather_tokens(x, seeds)
    msg = mha(x, seeds_x, key_padding_mask=pad)
    torch.testing.assert_close(out, layer.ffn(layer.norm(x + msg)))
    # no seeds at all: finite
    allpad = torch.ones(2, 3, dtype=torch.bool)
    xd = x.detach()
    torch.testing.assert_close(layer(xd, seeds, allpad), layer.ffn(layer.norm(xd)))


def test_select_seeds():
    conf = torch.tensor([[0.9, 0.8, 0.7, 0.1, 0.5], [0.2, 0.3, 0.4, 0.5, 0.6]])
    comp = torch.tensor([[1.0, 0.1, 0.9, 0.2, 0.05], [1.0, 1.0, 1.0, 1.0, 1.0]])
    idx, pad = select_seeds(conf, comp, num_seeds=2, criterion="above")
    assert idx[0][~pad[0]].tolist() == [0, 2] and idx[1].tolist() == [4, 3] and not pad.any()
    idx, pad = select_seeds(conf, comp, num_seeds=3, criterion="below")  # CAST code: c < 0.3 * max(c)
    assert idx[0][~pad[0]].tolist() == [1, 4, 3] and pad[1].all()
    npad = torch.tensor([[True, False, False, False, False], [False] * 5])
    idx, pad = select_seeds(conf, comp, num_seeds=5, criterion="above", padding_mask=npad)
    assert 0 not in idx[0][~pad[0]].tolist()


def test_select_spots():
    torch.manual_seed(0)
    ref, src = _randn(1, 15, 3), _randn(1, 20, 3, seed=1)
    conf, matches = torch.rand(1, 15, generator=_gen(2)), torch.randint(0, 20, (1, 15), generator=_gen(3))
    dr, ds = torch.cdist(ref, ref) ** 2, torch.cdist(src, src) ** 2
    idx, pad = select_spots(conf, matches, dr, ds, k=4, spots=2, spot_k=3)
    assert idx.shape == pad.shape == (1, 15, 9)
    i = 5
    nbr = dr[0, i].clone()
    nbr[i] = float("inf")
    nbr = nbr.argsort()[:4]
    anchors = [i] + nbr[conf[0, nbr].argsort(descending=True)[:2]].tolist()
    expect = set()
    for a in anchors:
        expect |= set(ds[0, matches[0, a]].argsort()[:3].tolist())
    assert set(idx[0, i][~pad[0, i]].tolist()) == expect
    # the spots feed the layer
    layer = SpotGuidedCrossAttention(8, 2)
    assert layer(_randn(1, 15, 8), _randn(1, 20, 8, seed=4), idx, pad).shape == (1, 15, 8)


# ----------------------------------------------------------------------------------------------------- bad inputs


def test_bad_inputs():
    with pytest.raises(ValueError, match="divisible by num_heads"):
        MultiHeadAttention(10, 3)
    mha = MultiHeadAttention(8, 2)
    with pytest.raises(ValueError, match="query"):
        mha(torch.randn(2, 5, 7))
    with pytest.raises(ValueError, match="query"):
        mha(torch.randn(5, 8))
    with pytest.raises(ValueError, match="key"):
        mha(torch.randn(2, 5, 8), torch.randn(3, 5, 8))
    with pytest.raises(ValueError, match="key_padding_mask"):
        mha(torch.randn(2, 5, 8), key_padding_mask=torch.zeros(2, 4, dtype=torch.bool))
    with pytest.raises(TypeError, match="key_padding_mask"):
        mha(torch.randn(2, 5, 8), key_padding_mask=torch.zeros(2, 5))
    with pytest.raises(ValueError, match="attn_mask"):
        mha(torch.randn(2, 5, 8), attn_mask=torch.zeros(2, 5, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="bias"):
        mha(torch.randn(2, 5, 8), bias=torch.zeros(2, 3, 5, 5))
    with pytest.raises(ValueError, match="transposed"):
        GeometricStructureEmbedding(8, 0.2, 15.0, 3)(torch.randn(1, 3, 10))
    with pytest.raises(ValueError, match="hidden_dim"):
        GeometricStructureEmbedding(7, 0.2, 15.0, 3)
    with pytest.raises(ValueError, match="sigma_d"):
        GeometricStructureEmbedding(8, -1.0, 15.0, 3)
    with pytest.raises(ValueError, match="reduction_a"):
        GeometricStructureEmbedding(8, 0.2, 15.0, 3, reduction_a="sum")
    with pytest.raises(ValueError, match="embedding"):
        GeometricSelfAttention(8, 2)(torch.randn(1, 4, 8), torch.randn(1, 4, 5, 8))
    layer = SpotGuidedCrossAttention(8, 2)
    x, y = torch.randn(1, 3, 8), torch.randn(1, 4, 8)
    with pytest.raises(ValueError, match="spot_indices|indices"):
        layer(x, y, torch.tensor([[[0, 9]] * 3]))
    with pytest.raises(TypeError, match="indices"):
        layer(x, y, torch.zeros(1, 3, 2))
    with pytest.raises(ValueError, match="padding_mask"):
        layer(x, y, torch.zeros(1, 3, 2, dtype=torch.long), torch.zeros(1, 3, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="seed_indices"):
        ConsistencyAwareSelfAttention(8, 2)(x, torch.tensor([[5]]))
    with pytest.raises(ValueError, match="criterion"):
        select_seeds(torch.rand(1, 4), torch.rand(1, 4), criterion="middle")
    with pytest.raises(ValueError, match="linear|k"):
        linear_attention(torch.randn(1, 2, 3, 4), torch.randn(1, 2, 3, 5), torch.randn(1, 2, 3, 4))


def test_follows_dtype():
    torch.manual_seed(0)
    layer = TransformerLayer(8, 2).double()
    assert layer(torch.randn(1, 3, 8, dtype=D64)).dtype == D64
    assert GeometricStructureEmbedding(8, 0.2, 15.0, 3).double()(torch.randn(1, 4, 3, dtype=D64)).dtype == D64
    assert math.isfinite(float(layer(torch.randn(1, 3, 8, dtype=D64)).detach().sum()))


# ------------------------------------------------------------------------------- the authors' code (CAST / MT-PCR)
# Plain references written from the semantics of CAST's layers; pcreg's options that reproduce them.


def _ln(x, layer):
    return F.layer_norm(x, x.shape[-1:], layer.weight, layer.bias, layer.eps)


def _lin(x, layer):
    return F.linear(x, layer.weight, layer.bias)


def _ffn_ref(x, ffn):
    """CAST's AttentionOutput: LN(x + squeeze(relu(expand(x))))."""
    return _ln(x + _lin(F.relu(_lin(x, ffn.expand)), ffn.squeeze), ffn.norm)


def _heads(x, h):
    return x.view(*x.shape[:-1], h, x.shape[-1] // h)


def test_linear_transformer_layer_matches_cast_linear_layer():
    """CAST's LinearTransformerLayer: phi = elu + 1, phi(q) (phi(K)^T V) / (phi(q) . sum phi(k) + 1e-4), then
    its Linear, LN(x + .), then the post-norm FFN."""
    torch.manual_seed(0)
    x, mem = _randn(1, 6, 8, dtype=D64), _randn(1, 9, 8, seed=1, dtype=D64)
    for eps in (1e-4, 1e-6):
        layer = LinearTransformerLayer(8, 2, eps=eps).double()
        att = layer.attention
        q, k, v = (_heads(_lin(t, p), 2) for t, p in ((x, att.proj_q), (mem, att.proj_k), (mem, att.proj_v)))
        q, k = F.elu(q) + 1.0, F.elu(k) + 1.0  # (1, N, H, D)
        num = torch.einsum("bnhd,bmhd,bmhe->bnhe", q, k, v)
        den = torch.einsum("bnhd,bmhd->bnh", q, k)[..., None] + eps
        h = _ln(_lin((num / den).flatten(2), att.proj_out) + x, layer.norm)
        torch.testing.assert_close(layer(x, mem), _ffn_ref(h, layer.ffn), rtol=1e-12, atol=1e-12)
    assert LinearTransformerLayer(8, 2).attention.eps == 1e-6  # pcreg's default is unchanged
    # the eps matters for small features
    tiny_x, tiny_m = 1e-3 * x, 1e-3 * mem
    a, b = LinearAttention(8, 2, eps=1e-4).double(), LinearAttention(8, 2, eps=1e-6).double()
    b.load_state_dict(a.state_dict())
    assert not torch.allclose(a(tiny_x, tiny_m), b(tiny_x, tiny_m), rtol=0, atol=1e-14)
    with pytest.raises(ValueError, match="eps must be a finite number >= 0"):
        LinearTransformerLayer(8, 2, eps=-1.0)


def _sparse_layer_ref(layer, x, mem, idx, mask):
    """CAST's SparseTransformerLayer: per-query keys mem[idx], logits - 1e6 * (1 - mask), softmax, its Linear,
    LN(x + .), post-norm FFN. ``mask`` is 1 for a used slot (None: all used)."""
    att = layer.attention
    h = att.num_heads
    q = _heads(_lin(x, att.proj_q), h)  # (B, N, H, D)
    k = _heads(gather_tokens(_lin(mem, att.proj_k), idx), h)  # (B, N, S, H, D)
    v = _heads(gather_tokens(_lin(mem, att.proj_v), idx), h)
    logits = torch.einsum("bnhd,bnshd->bhns", q, k) / math.sqrt(q.shape[-1])
    if mask is not None:
        logits = logits - 1e6 * (1.0 - mask[:, None])
    w = torch.softmax(logits, dim=-1)
    out = torch.einsum("bhns,bnshd->bnhd", w, v).flatten(2)
    return _ffn_ref(_ln(_lin(out, att.proj_out) + x, layer.norm), layer.ffn)


def test_spot_guided_attention_matches_cast_sparse_layer():
    torch.manual_seed(0)
    layer = SpotGuidedCrossAttention(8, 2).double()
    x, mem = _randn(1, 7, 8, dtype=D64), _randn(1, 11, 8, seed=1, dtype=D64)
    idx = torch.randint(0, 11, (1, 7, 5), generator=_gen(2))
    pad = torch.rand(1, 7, 5, generator=_gen(3)) < 0.4
    pad[..., 0] = False  # CAST's spots always hold the node's own match neighbourhood
    torch.testing.assert_close(layer(x, mem, idx, pad), _sparse_layer_ref(layer, x, mem, idx, (~pad).double()),
                               rtol=1e-12, atol=1e-12)


def test_consistency_aware_attention_empty_seeds_option():
    """CAST attends to the top-K seeds with K = the number of candidates, which can be 0: its message is then its
    Linear of an empty sum, the bias (empty_seeds="bias"); pcreg's default gives a zero message."""
    torch.manual_seed(0)
    zero = ConsistencyAwareSelfAttention(8, 2).double()
    bias = ConsistencyAwareSelfAttention(8, 2, empty_seeds="bias").double()
    bias.load_state_dict(zero.state_dict())
    assert zero.empty_seeds == "zero"
    x = _randn(2, 6, 8, dtype=D64)
    seeds = torch.tensor([[0, 3, 5], [1, 2, 0]])
    pad = torch.tensor([[False, False, True], [True, True, True]])  # cloud 1: no seed
    out_zero, out_bias = zero(x, seeds, pad), bias(x, seeds, pad)
    torch.testing.assert_close(out_bias[0], out_zero[0], rtol=1e-12, atol=1e-12)  # with seeds: the same
    # CAST, cloud 0: the two seeds; cloud 1: no key at all
    ref0 = _sparse_layer_ref(zero, x[:1], x[:1], seeds[:1, None, :2].expand(1, 6, 2), None)
    torch.testing.assert_close(out_bias[:1], ref0, rtol=1e-12, atol=1e-12)
    ref1 = _ffn_ref(_ln(zero.attention.proj_out.bias + x[1], zero.norm), zero.ffn)
    torch.testing.assert_close(out_bias[1], ref1, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out_zero[1], _ffn_ref(_ln(x[1], zero.norm), zero.ffn), rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="empty_seeds must be one of 'zero', 'bias'"):
        ConsistencyAwareSelfAttention(8, 2, empty_seeds="none")


def _cast_seeding(compat, conf, num_seeds, threshold):
    """CAST's seeding: candidates c < threshold * max(c); K = min(#candidates over the batch, num_seeds);
    top-K of candidate * confidence."""
    sel = compat < compat.max(-1, keepdim=True).values * threshold
    k = int(min(int(sel.int().sum(-1).min()), num_seeds))
    return (sel.float().to(conf.dtype) * conf).topk(k, dim=-1).indices


@pytest.mark.parametrize("n, threshold", [(200, 0.3), (60, 0.3), (30, 0.5), (30, 1e-9)])
def test_select_seeds_below_matches_cast_seeding(n, threshold):
    g = _gen(n)
    compat = (torch.rand(1, n, generator=g, dtype=D64) + 1.0 / n).clamp(max=1.0)  # >= 1/N, as CAST's
    conf = torch.rand(1, n, generator=g, dtype=D64) * compat + 1e-9
    ref = _cast_seeding(compat, conf, 48, threshold)
    idx, pad = select_seeds(conf, compat, num_seeds=48, threshold=threshold, criterion="below")
    assert idx.shape == (1, min(48, n))
    assert idx[~pad].tolist() == ref[0].tolist()  # same seeds, same order (by decreasing confidence)
    assert int((~pad).sum()) == ref.shape[1]  # fewer candidates: exactly those; none: no seed


# ---------------------------------------------------------------------------------------------------------
# the fused spot-attention kernels and the spot neighbourhoods


def _spot_case(dtype=torch.float32, n=40, m=30, s=9, h=2, d=4, e=3, seed=0):
    q = _randn(2, h, n, d, seed=seed, dtype=dtype, requires_grad=True)
    k = _randn(2, m, h * d, seed=seed + 1, dtype=dtype, requires_grad=True)
    v = _randn(2, m, h * e, seed=seed + 2, dtype=dtype, requires_grad=True)
    idx = torch.randint(0, m, (2, n, s), generator=_gen(seed + 3))
    pad = torch.rand(2, n, s, generator=_gen(seed + 4)) < 0.3
    pad[0, 3] = True  # a query with no key at all
    return q, k, v, idx, pad


@pytest.mark.parametrize("dtype", [torch.float32, D64])
def test_spot_attention_numba_equals_torch_with_gradients(dtype):
    q, k, v, idx, pad = _spot_case(dtype)
    weights = torch.arange(idx.shape[2], dtype=dtype)
    res = {}
    for backend in ("torch", "numba"):
        out, w = spot_attention(q, k, v, idx, padding_mask=pad, backend=backend)
        grads = torch.autograd.grad(out.square().sum() + (w * weights).sum(), (q, k, v))
        res[backend] = (out, w, *grads)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    for a, b in zip(res["torch"], res["numba"]):
        torch.testing.assert_close(a, b, rtol=tol, atol=tol)
    assert res["numba"][0][0, :, 3].abs().max() == 0 and res["numba"][1][0, :, 3].abs().max() == 0
    assert res["numba"][0].dtype == dtype


def test_spot_attention_numba_gradcheck():
    q, k, v, idx, pad = _spot_case(D64, n=6, m=7, s=4)
    assert gradcheck(lambda a, b, c: spot_attention(a, b, c, idx, padding_mask=pad, backend="numba"), (q, k, v))


def test_spot_attention_numba_does_not_depend_on_the_thread_count():
    import numba

    q, k, v, idx, pad = _spot_case(n=200, m=150, s=20, h=4)
    results = []
    for threads in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
        old = numba.get_num_threads()
        numba.set_num_threads(threads)
        try:
            out, w = spot_attention(q, k, v, idx, padding_mask=pad, backend="numba")
            results.append((out, w, *torch.autograd.grad(out.sum(), (q, k, v))))
        finally:
            numba.set_num_threads(old)
    for a, b in zip(*results):
        assert torch.equal(a, b)


def test_spot_attention_backends_choice_and_errors():
    q, k, v, idx, pad = _spot_case()
    with pytest.raises(ValueError, match="backend must be one of"):
        spot_attention(q, k, v, idx, backend="cuda")
    with pytest.raises(ValueError, match="backend='numba' needs .* no active dropout"):
        spot_attention(q, k, v, idx, dropout_p=0.1, training=True, backend="numba")
    with pytest.raises(ValueError, match="backend='numba' needs float32/float64"):
        spot_attention(q.half(), k.half(), v.half(), idx, backend="numba")
    # auto with active dropout takes the torch path (dropout applied, seeded)
    torch.manual_seed(0)
    a, _ = spot_attention(q, k, v, idx, dropout_p=0.5, training=True)
    torch.manual_seed(0)
    b, _ = spot_attention(q, k, v, idx, dropout_p=0.5, training=True, backend="torch")
    assert torch.equal(a, b)


def test_spot_neighborhoods_and_select_spots_reuse():
    ref, src = _randn(1, 30, 3), _randn(1, 70, 3, seed=1)
    dr, ds = torch.cdist(ref, ref) ** 2, torch.cdist(src, src) ** 2
    conf, matches = torch.rand(1, 30, generator=_gen(2)), torch.randint(0, 70, (1, 30), generator=_gen(3))
    near_r, near_s = spot_neighborhoods(dr, k=5, spot_k=4), spot_neighborhoods(ds, k=5, spot_k=4)
    assert near_r[0].shape == (1, 30, 5) and near_s[1].shape == (1, 70, 4)
    assert not (near_r[0] == torch.arange(30).view(1, 30, 1)).any()  # self excluded on the ref side
    assert torch.equal(near_s[1][..., 0], torch.arange(70)[None])  # self first on the src side
    a = select_spots(conf, matches, dr, ds, k=5, spots=2, spot_k=4)
    b = select_spots(conf, matches, dr, ds, k=5, spots=2, spot_k=4, neighbors=(near_r[0], near_s[1]))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    # spots in increasing index order, distinct, then padding
    for i in range(30):
        kept = a[0][0, i][~a[1][0, i]]
        assert torch.equal(kept, kept.unique()) and not a[1][0, i, : len(kept)].any()
    with pytest.raises(ValueError, match="neighbors must be spot_neighborhoods"):
        select_spots(conf, matches, dr, ds, k=5, spots=2, spot_k=4, neighbors=(near_s[1], near_r[0]))
    with pytest.raises(ValueError, match="dist must have shape"):
        spot_neighborhoods(dr[:, :5])


def test_select_spots_fewer_src_nodes_than_slots():
    """With M below (spots + 1) * spot_k every src node may be a spot: S = M slots, by index, then padding."""
    ref, src = _randn(1, 12, 3), _randn(1, 8, 3, seed=1)
    dr, ds = torch.cdist(ref, ref), torch.cdist(src, src)
    conf, matches = torch.rand(1, 12, generator=_gen(2)), torch.randint(0, 8, (1, 12), generator=_gen(3))
    idx, pad = select_spots(conf, matches, dr, ds, k=4, spots=2, spot_k=3)
    assert idx.shape == (1, 12, 8)
    for i in range(12):
        kept = idx[0, i][~pad[0, i]]
        assert torch.equal(kept, kept.unique()) and not pad[0, i, : len(kept)].any() and pad[0, i, len(kept):].all()
