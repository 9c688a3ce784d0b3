"""Tests of pcreg.nn.mamba: mixer, block, init, encoder (serialization, packing, equivariance)."""

from __future__ import annotations

import math

import pytest
import torch

from pcreg.nn.mamba import MambaBlock, MambaEncoder, MambaMixer, init_mamba_weights


def test_mixer_and_block_shapes():
    torch.manual_seed(0)
    for cls in (MambaMixer, MambaBlock):
        m = cls(8, d_state=4, d_conv=3)
        for shape in ((2, 5, 8), (1, 1, 8)):
            y = m(torch.randn(*shape))
            assert y.shape == shape and y.dtype == torch.float32
    y = MambaBlock(8, d_state=4).double()(torch.randn(2, 3, 8, dtype=torch.float64))
    assert y.dtype == torch.float64


def test_init_matches_mamba_ssm():
    torch.manual_seed(0)
    block = MambaBlock(384)
    m = block.mixer
    assert m.dt_rank == 24 == math.ceil(384 / 16) and m.d_inner == 768
    assert sum(p.numel() for p in block.parameters()) == 964_608
    assert sum(p.numel() for p in m.parameters()) == 963_840
    dt = torch.nn.functional.softplus(m.dt_proj.bias.double())
    dt = dt.detach()
    assert float(dt.min()) >= 1e-3 * (1 - 1e-6) and float(dt.max()) <= 0.1 * (1 + 1e-6)
    assert float(dt.max()) > 0.05 and float(dt.min()) < 2e-3  # log-uniform spread over the range
    A = -torch.exp(m.A_log)
    assert torch.allclose(A, -torch.arange(1, 17, dtype=torch.float32).expand(768, 16))
    assert m.A_log.dtype == torch.float32 and m.D.dtype == torch.float32 and bool((m.D == 1).all())
    assert m.A_log._no_weight_decay and m.D._no_weight_decay and m.dt_proj.bias._no_reinit
    s = 24**-0.5
    assert bool(m.dt_proj.weight.abs().max() <= s)
    assert m.in_proj.bias is None and m.out_proj.bias is None and m.conv1d.bias is not None
    assert m.conv1d.padding == (3,) and m.conv1d.groups == 768
    c = MambaMixer(32, dt_init="constant", dt_scale=2.0)
    assert torch.allclose(c.dt_proj.weight, torch.full_like(c.dt_proj.weight, 2.0 * 2**-0.5))
    assert sum(p.numel() for p in MambaBlock(384, norm="rmsnorm").parameters()) == 963_840 + 384


def test_init_mamba_weights():
    torch.manual_seed(0)
    block = MambaBlock(32, d_state=4, bias=True)
    bias_dt = block.mixer.dt_proj.bias.detach().clone()
    with torch.no_grad():
        block.mixer.in_proj.bias.fill_(1.0)
    torch.manual_seed(1)
    init_mamba_weights(block, n_layer=4)
    assert bool((block.mixer.in_proj.bias == 0).all()) and bool((block.mixer.out_proj.bias == 0).all())
    assert torch.equal(block.mixer.dt_proj.bias, bias_dt)
    torch.manual_seed(1)
    w = torch.empty(32, 64)
    torch.nn.init.kaiming_uniform_(w, a=math.sqrt(5))
    assert torch.allclose(block.mixer.out_proj.weight, w / 2.0)
    with pytest.raises(ValueError, match="n_layer"):
        init_mamba_weights(block, n_layer=0)


def test_mixer_is_causal():
    torch.manual_seed(0)
    m = MambaMixer(6, d_state=3).double()
    x = torch.randn(2, 9, 6, dtype=torch.float64)
    y = m(x)
    for t in (0, 4, 7):
        x2 = x.clone()
        x2[:, t + 1 :] = torch.randn_like(x2[:, t + 1 :])
        y2 = m(x2)
        assert torch.equal(y[:, : t + 1], y2[:, : t + 1])
        assert not torch.allclose(y[:, t + 1 :], y2[:, t + 1 :])


@pytest.mark.parametrize("backend", ["reference", "numba"])
def test_block_gradcheck_input(backend):
    torch.manual_seed(0)
    block = MambaBlock(4, d_state=2, d_conv=2, expand=1, backend=backend).double()
    x = torch.randn(2, 5, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(block, (x,), fast_mode=True)


@pytest.mark.parametrize("backend", ["numba", "auto"])
def test_block_backend_matches_reference(backend):
    torch.manual_seed(0)
    ref = MambaBlock(8, d_state=4, backend="reference").double()
    fast = MambaBlock(8, d_state=4, backend=backend).double()
    fast.load_state_dict(ref.state_dict())
    x = torch.randn(2, 11, 8, dtype=torch.float64)
    xs = [x.clone().requires_grad_(True) for _ in range(2)]
    outs = [m(xi) for m, xi in zip((ref, fast), xs)]
    torch.testing.assert_close(outs[1], outs[0], rtol=0, atol=1e-10)
    g = torch.randn_like(outs[0])
    for o in outs:
        o.backward(g)
    torch.testing.assert_close(xs[1].grad, xs[0].grad, rtol=0, atol=1e-10)
    for (name, p), q in zip(ref.named_parameters(), fast.parameters()):
        torch.testing.assert_close(q.grad, p.grad, rtol=0, atol=1e-10, msg=name)


def test_mixer_float32_backends_agree():
    torch.manual_seed(0)
    m = MambaMixer(8, d_state=4, backend="numba")
    x = torch.randn(2, 13, 8)
    y = m(x)
    m.backend = "reference"
    torch.testing.assert_close(y, m(x), rtol=1e-5, atol=1e-6)
    assert y.dtype == torch.float32


def test_drop_path_train_and_eval():
    torch.manual_seed(0)
    block = MambaBlock(8, d_state=2, drop_path=0.5)
    x = torch.randn(64, 3, 8)
    block.train()
    y = block(x)
    same = (y == x).flatten(1).all(1)
    assert 0 < int(same.sum()) < 64  # some samples skip the branch entirely
    block.eval()
    assert torch.equal(block(x), x + block.mixer(block.norm(x)))
    with pytest.raises(ValueError, match="drop_path"):
        MambaBlock(8, drop_path=1.0)


def _cloud(n, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, generator=g, dtype=torch.float64)


def _encoder(**kw):
    torch.manual_seed(0)
    kw.setdefault("num_layers", 3)
    kw.setdefault("orders", ["z", "hilbert-trans", "z-trans"])
    return MambaEncoder(8, d_state=2, **kw).double().eval()


def test_encoder_shapes_dtype():
    enc = _encoder()
    pts, f = _cloud(20, 0), torch.randn(20, 8, dtype=torch.float64)
    y = enc(f, pts)
    assert y.shape == (20, 8) and y.dtype == torch.float64 and y.device == f.device
    assert enc.orders == ("z", "hilbert-trans", "z-trans")
    assert MambaEncoder(8, num_layers=5, orders=["z", "hilbert"]).orders == ("z", "hilbert", "z", "hilbert", "z")
    y1 = enc(f[:1], pts[:1])
    assert y1.shape == (1, 8)
    # numpy points are accepted too
    torch.testing.assert_close(enc(f, pts.numpy()), y, rtol=0, atol=0)


def test_encoder_permutation_equivariant():
    enc = _encoder(order_indicator=True)
    pts, f = _cloud(40, 1), torch.randn(40, 8, dtype=torch.float64)
    y = enc(f, pts)
    p = torch.randperm(40, generator=torch.Generator().manual_seed(3))
    assert torch.equal(enc(f[p], pts[p]), y[p])


def test_encoder_uses_curve_order():
    """The output equals running the blocks by hand on the serialized sequence."""
    from pcreg.serialization import serialize

    enc = _encoder(num_layers=1, orders="hilbert", ffn_ratio=0)
    pts, f = _cloud(25, 2), torch.randn(25, 8, dtype=torch.float64)
    s = serialize(pts, order="hilbert")
    expect = enc.blocks[0](f[s.order[0]][None])[0][s.inverse[0]]
    torch.testing.assert_close(enc(f, pts), expect, rtol=0, atol=1e-12)
    assert not torch.allclose(enc(f, pts), enc.blocks[0](f[None])[0])


@pytest.mark.parametrize("sizes", [(13, 21), (9, 9)])
def test_encoder_packed_batch_equals_separate(sizes):
    enc = _encoder(order_indicator=True)
    a, b = _cloud(sizes[0], 4), _cloud(sizes[1], 5) * 3 + 10  # different scales and offsets
    fa, fb = torch.randn(sizes[0], 8, dtype=torch.float64), torch.randn(sizes[1], 8, dtype=torch.float64)
    packed = enc(torch.cat([fa, fb]), torch.cat([a, b]), lengths=torch.tensor(sizes))
    torch.testing.assert_close(packed, torch.cat([enc(fa, a), enc(fb, b)]), rtol=0, atol=1e-12)


def test_encoder_gradients_flow():
    enc = _encoder(order_indicator=True)
    enc.train()
    pts = _cloud(15, 6).requires_grad_(True)
    f = torch.randn(15, 8, dtype=torch.float64, requires_grad=True)
    enc(f, pts, lengths=[7, 8]).square().sum().backward()
    assert f.grad is not None and bool(f.grad.abs().sum() > 0)
    assert pts.grad is None  # serialization is not differentiable: points are detached
    for name, p in enc.named_parameters():
        assert p.grad is not None, name


def test_order_indicator_parameters():
    def count(m):
        return sum(p.numel() for p in m.parameters())

    kw = dict(num_layers=4, orders=["z", "hilbert", "z", "hilbert"], d_state=2)
    off, on = MambaEncoder(8, **kw), MambaEncoder(8, order_indicator=True, **kw)
    assert count(on) - count(off) == 2 * 2 * 8  # (γ, β) per distinct order
    assert not off.order_indicator and on.order_indicator
    scale, shift = on.order_scale.detach(), on.order_shift.detach()
    assert scale.shape == (2, 8) and abs(float(scale.mean()) - 1) < 0.05 and float(shift.abs().max()) < 0.2
    no_ffn = MambaEncoder(8, ffn_ratio=0, **kw)
    assert count(off) - count(no_ffn) == 4 * (2 * 8 + (8 * 16 + 16) + (16 * 8 + 8))


def test_encoder_bad_inputs():
    enc = _encoder()
    pts, f = _cloud(10, 0), torch.randn(10, 8, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"orders\[1\] must be one of 'z', 'z-trans', 'hilbert'"):
        MambaEncoder(8, orders=["z", "peano"])
    with pytest.raises(TypeError, match="orders"):
        MambaEncoder(8, orders=[])
    # a truthy string must not silently switch a flag on
    with pytest.raises(TypeError, match="order_indicator must be True or False"):
        MambaEncoder(8, order_indicator="no")
    with pytest.raises(TypeError, match="final_norm must be True or False"):
        MambaEncoder(8, final_norm=1)
    with pytest.raises(ValueError, match=r"features must have shape \(N, 8\)"):
        enc(f[:, :4], pts)
    with pytest.raises(ValueError, match="looks transposed"):
        enc(torch.randn(8, 10, dtype=torch.float64), pts)
    with pytest.raises(TypeError, match="features must be a torch.Tensor"):
        enc(f.numpy(), pts)
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
        enc(f, pts[:, :2])
    with pytest.raises(ValueError, match="same N"):
        enc(f, pts[:9])
    with pytest.raises(ValueError, match="sum to N=10"):
        enc(f, pts, lengths=[4, 5])
    with pytest.raises(ValueError, match="at least one superpoint"):
        enc(f, pts, lengths=[10, 0])
    with pytest.raises(TypeError, match="lengths"):
        enc(f, pts, lengths=["a"])
    with pytest.raises(ValueError, match="N=0"):
        enc(f[:0], pts[:0])
    with pytest.raises(ValueError, match=r"x must have shape \(B, L, 8\)"):
        enc.blocks[0].mixer(torch.randn(3, 8))
    with pytest.raises(ValueError, match="norm must be one of"):
        MambaBlock(8, norm="batchnorm")
    with pytest.raises(ValueError, match="dt_init"):
        MambaMixer(8, dt_init="zeros")
    with pytest.raises(ValueError, match="d_model"):
        MambaMixer(0)
    with pytest.raises(ValueError, match="backend must be one of"):
        MambaMixer(8, backend="cuda-fast")


def test_encoder_options_final_norm_rmsnorm_dropout():
    pts, f = _cloud(12, 7), torch.randn(12, 8, dtype=torch.float64)
    enc = _encoder(final_norm=True, norm="rmsnorm", dropout=0.3, drop_path=0.2)
    y = enc(f, pts)
    torch.testing.assert_close(y.pow(2).mean(-1), torch.ones(12, dtype=torch.float64), rtol=0, atol=1e-4)
    assert torch.equal(enc(f, pts), y)  # eval: deterministic
    enc.train()
    assert not torch.equal(enc(f, pts), y)  # train: dropout / drop path active
    with pytest.raises(ValueError, match="dropout"):
        MambaEncoder(8, dropout=1.5)
