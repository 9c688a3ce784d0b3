"""Tests of pcreg.nn.mamba: mixer, block, init, encoder (serialization, packing, equivariance)."""

from __future__ import annotations

import hashlib
import math

import pytest
import torch
import torch.nn.functional as F

from pcreg.nn.mamba import MAMBA_INITS, MAMBA_LAYERS, MambaBlock, MambaEncoder, MambaMixer, init_mamba_weights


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


@pytest.mark.parametrize("layout", ["pre-norm", "post-norm"])
def test_block_dropout_train_and_eval(layout):
    torch.manual_seed(0)
    block = MambaBlock(8, d_state=2, dropout=0.5, layout=layout).double()
    x = torch.randn(4, 6, 8, dtype=torch.float64)
    block.eval()
    plain = block.norm(x + block.proj(block.mixer(x))) if layout == "post-norm" else x + block.mixer(block.norm(x))
    assert torch.equal(block(x), plain)
    block.train()
    assert not torch.equal(block(x), plain)
    with pytest.raises(ValueError, match="dropout"):
        MambaBlock(8, dropout=1.0)


def test_encoder_runs_the_blocks_forward():
    pts, f = _cloud(20, 3), torch.randn(20, 8, dtype=torch.float64)
    enc = _encoder(dropout=0.25)
    called = []
    for block in enc.blocks:
        block.register_forward_hook(lambda module, args, out: called.append(module))
    enc(f, pts)
    assert called == list(enc.blocks) and all(b.dropout.p == 0.25 for b in enc.blocks)


def _cloud(n, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, generator=g, dtype=torch.float64)


def _encoder(**kw):
    torch.manual_seed(0)
    kw.setdefault("grid_size", None)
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


# ---------------------------------------------------------------------------------------------------------
# defaults frozen before the upstream options were added; the upstream options against plain references


def key_hash(module):
    """(number of state-dict entries, short hash of their names and shapes, in order)."""
    text = "\n".join(f"{k}:{tuple(v.shape)}" for k, v in module.state_dict().items())
    return len(module.state_dict()), hashlib.sha256(text.encode()).hexdigest()[:16]


def checksum(t):
    """Two numbers that move with any entry of ``t``: a ramp-weighted sum and the L1 norm."""
    w = torch.linspace(-1, 1, t.numel(), dtype=torch.float64).view_as(t)
    return float((t.double() * w).sum()), float(t.double().abs().sum())


def param_sum(module):
    return float(sum(p.detach().double().sum() for p in module.parameters()))


# computed with the code as it was before mamba_layer / mamba_init / cell_alignment existed
FROZEN_ENCODERS = {
    "grid-none": ((34, "c7de07ac76230424"), 45.6025575944077, (-8.422997706232428, 384.58501229962144)),
    "grid-0.02": ((17, "052408c593c97989"), 12.35275278770132, (-8.29021460074807, 387.44180383846935)),
}


@pytest.mark.parametrize("case", sorted(FROZEN_ENCODERS))
def test_encoder_defaults_unchanged(case):
    torch.manual_seed(0)
    if case == "grid-none":
        enc = MambaEncoder(16, num_layers=2, orders=["z", "hilbert"], d_state=4, grid_size=None)
    else:
        enc = MambaEncoder(16, num_layers=1, d_state=4)  # the default grid is 0.02 (MT-PCR's)
    enc = enc.double().eval()
    g = torch.Generator().manual_seed(2)
    pts, f = torch.rand(30, 3, generator=g, dtype=torch.float64), torch.randn(30, 16, generator=g, dtype=torch.float64)
    keys, psum, out = FROZEN_ENCODERS[case]
    assert key_hash(enc) == keys
    assert param_sum(enc) == pytest.approx(psum, rel=1e-12)
    with torch.no_grad():
        got = checksum(enc(f, pts))
    # rtol, not equality: numba's fast-math scan may round differently with the memory layout
    assert got == pytest.approx(out, rel=1e-10, abs=1e-10)
    assert (enc.mamba_layer, enc.mamba_init, enc.cell_alignment) == ("pre-norm", "rescaled", "cloud")


def test_encoder_defaults_shared_with_the_coarse_chain():
    import inspect

    sig = inspect.signature(MambaEncoder)
    expect = dict(d_model=128, orders=("z", "z", "z"), grid_size=0.02, depth=16, order_indicator=False, dropout=0.0,
                  backend="auto", mamba_layer="pre-norm", mamba_init="rescaled", cell_alignment="cloud")
    assert {k: sig.parameters[k].default for k in expect} == expect


def morton_ref(cell):
    code = 0
    for level in range(20, -1, -1):
        for c in cell:
            code = (code << 1) | ((int(c) >> level) & 1)
    return code


def world_zorder_ref(points, grid_size):
    """MT-PCR's serialization: cells floor(p / g) - min, Z-order codes, sorted (ties kept in input order)."""
    cells = torch.floor(points / grid_size).long()
    cells = cells - cells.min(0).values
    codes = [morton_ref(c.tolist()) for c in cells]
    return torch.tensor(sorted(range(len(codes)), key=lambda i: codes[i]))


def mamba_ref(x, P, prefix):
    """mamba-ssm's Mamba forward on one sequence (L, C), written out: causal depthwise conv, SiLU, Δ, B, C
    from x_proj, softplus(Δ + bias), the selective recurrence, D skip, SiLU(z) gate, out_proj."""
    w_in = P[prefix + "in_proj.weight"]
    d_inner = w_in.shape[0] // 2
    xz = x @ w_in.T
    u, z = xz[:, :d_inner], xz[:, d_inner:]
    w = P[prefix + "conv1d.weight"][:, 0, :]  # (D, K)
    k = w.shape[1]
    padded = torch.cat([u.new_zeros(k - 1, d_inner), u])
    u = F.silu(torch.stack([(padded[t : t + k] * w.T).sum(0) for t in range(x.shape[0])]) + P[prefix + "conv1d.bias"])
    dt_w = P[prefix + "dt_proj.weight"]
    r, n = dt_w.shape[1], P[prefix + "A_log"].shape[1]
    dbl = u @ P[prefix + "x_proj.weight"].T
    dt, bm, cm = dbl[:, :r], dbl[:, r : r + n], dbl[:, r + n :]
    delta = F.softplus(dt @ dt_w.T + P[prefix + "dt_proj.bias"])
    a = -torch.exp(P[prefix + "A_log"].to(x.dtype))
    h = x.new_zeros(d_inner, n)
    ys = []
    for t in range(x.shape[0]):
        h = torch.exp(delta[t, :, None] * a) * h + delta[t, :, None] * bm[t][None, :] * u[t, :, None]
        ys.append(h @ cm[t] + P[prefix + "D"].to(x.dtype) * u[t])
    y = torch.stack(ys) * F.silu(z)
    return y @ P[prefix + "out_proj.weight"].T


def lin_ref(x, P, name):
    out = x @ P[name + ".weight"].T
    return out + P[name + ".bias"] if name + ".bias" in P else out


def ln_ref(x, P, name):
    return F.layer_norm(x, x.shape[-1:], P[name + ".weight"], P[name + ".bias"], 1e-5)


def ffn_post_ref(x, P, expand, squeeze, norm):
    """MT-PCR's AttentionOutput: LN(x + squeeze(relu(expand(x))))."""
    return ln_ref(x + lin_ref(F.relu(lin_ref(x, P, expand)), P, squeeze), P, norm)


def mtpcr_mamba_layer_ref(x, P, prefix=""):
    """The first half of MT-PCR's RPEMambaLayer on one sequence: LN(x + Linear(Mamba(x))) (then comes the
    feed-forward, :func:`ffn_post_ref`)."""
    return ln_ref(x + lin_ref(mamba_ref(x, P, prefix + "mixer."), P, prefix + "proj"), P, prefix + "norm")


def test_post_norm_layer_matches_mtpcr_reference():
    torch.manual_seed(0)
    enc = MambaEncoder(16, num_layers=1, d_state=4, mamba_layer="post-norm", cell_alignment="world",
                       backend="reference").double().eval()
    P = enc.state_dict()
    assert {k for k in P if not k.startswith("blocks.0.mixer.")} == {
        "blocks.0.proj.weight", "blocks.0.proj.bias", "blocks.0.norm.weight", "blocks.0.norm.bias",
        "ffns.0.norm.weight", "ffns.0.norm.bias", "ffns.0.fc1.weight", "ffns.0.fc1.bias", "ffns.0.fc2.weight",
        "ffns.0.fc2.bias"}
    assert P["ffns.0.fc1.weight"].shape == (32, 16)  # hidden 2C, as AttentionOutput
    with torch.no_grad():  # make the biases and norms matter
        for k, v in enc.named_parameters():
            if k.endswith("bias") or "norm" in k:
                v.add_(0.1 * torch.randn_like(v))
    P = enc.state_dict()
    g = torch.Generator().manual_seed(4)
    pts = torch.rand(23, 3, generator=g, dtype=torch.float64) * 2 - 0.5
    f = torch.randn(23, 16, generator=g, dtype=torch.float64)
    order = world_zorder_ref(pts, 0.02)
    h = mtpcr_mamba_layer_ref(f[order], P, "blocks.0.")
    h = ffn_post_ref(h, P, "ffns.0.fc1", "ffns.0.fc2", "ffns.0.norm")
    expect = torch.empty_like(h)
    expect[order] = h
    with torch.no_grad():
        torch.testing.assert_close(enc(f, pts), expect, rtol=1e-10, atol=1e-10)
        for backend in ("numba", "auto"):
            enc.blocks[0].mixer.backend = backend
            torch.testing.assert_close(enc(f, pts), expect, rtol=1e-10, atol=1e-10)
    # the block alone is LN(x + proj(mixer(x)))
    blk = enc.blocks[0]
    x = f[None, :7]
    torch.testing.assert_close(blk(x)[0], mtpcr_mamba_layer_ref(f[:7], P, "blocks.0."), rtol=1e-10, atol=1e-10)


def test_post_norm_packed_batch_and_dropout():
    torch.manual_seed(0)
    enc = MambaEncoder(8, num_layers=2, d_state=2, mamba_layer="post-norm", grid_size=None).double().eval()
    a, b = _cloud(11, 4), _cloud(6, 5) * 3 + 10
    fa, fb = torch.randn(11, 8, dtype=torch.float64), torch.randn(6, 8, dtype=torch.float64)
    packed = enc(torch.cat([fa, fb]), torch.cat([a, b]), lengths=[11, 6])
    torch.testing.assert_close(packed, torch.cat([enc(fa, a), enc(fb, b)]), rtol=0, atol=1e-12)
    drop = MambaEncoder(8, num_layers=1, d_state=2, mamba_layer="post-norm", dropout=0.5, grid_size=None).double()
    drop.train()
    assert not torch.equal(drop(fa, a), drop(fa, a))


def test_default_init_draws_like_mamba_ssm():
    """mamba_init='default': the parameters of MT-PCR's layer built from the same random state, and the same
    number of draws (the generator ends in the same state)."""
    torch.manual_seed(5)
    enc = MambaEncoder(16, num_layers=1, d_state=4, mamba_layer="post-norm", mamba_init="default")
    after = torch.rand(3)
    torch.manual_seed(5)
    d_inner, rank = 32, 1
    in_proj = torch.nn.Linear(16, 2 * d_inner, bias=False)
    conv = torch.nn.Conv1d(d_inner, d_inner, 4, groups=d_inner, padding=3)
    x_proj = torch.nn.Linear(d_inner, rank + 8, bias=False)
    dt_proj = torch.nn.Linear(rank, d_inner)
    torch.nn.init.uniform_(dt_proj.weight, -(rank**-0.5), rank**-0.5)
    dt = torch.exp(torch.rand(d_inner) * (math.log(0.1) - math.log(1e-3)) + math.log(1e-3)).clamp(min=1e-4)
    dt_bias = dt + torch.log(-torch.expm1(-dt))
    out_proj = torch.nn.Linear(d_inner, 16, bias=False)
    linear = torch.nn.Linear(16, 16)
    expand, squeeze = torch.nn.Linear(16, 32), torch.nn.Linear(32, 16)
    assert torch.equal(torch.rand(3), after)
    m, blk, ffn = enc.blocks[0].mixer, enc.blocks[0], enc.ffns[0]
    pairs = [(m.in_proj.weight, in_proj.weight), (m.conv1d.weight, conv.weight), (m.conv1d.bias, conv.bias),
             (m.x_proj.weight, x_proj.weight), (m.dt_proj.weight, dt_proj.weight), (m.dt_proj.bias, dt_bias),
             (m.out_proj.weight, out_proj.weight), (blk.proj.weight, linear.weight), (blk.proj.bias, linear.bias),
             (ffn.fc1.weight, expand.weight), (ffn.fc1.bias, expand.bias), (ffn.fc2.weight, squeeze.weight),
             (ffn.fc2.bias, squeeze.bias)]
    for got, want in pairs:
        assert torch.equal(got, want)
    assert torch.equal(m.A_log, torch.log(torch.arange(1.0, 5.0)).repeat(d_inner, 1)) and bool((m.D == 1).all())
    assert bool((blk.norm.weight == 1).all()) and bool((ffn.norm.bias == 0).all())
    # the rescaled default zeroes the Linear biases, "default" keeps torch's
    torch.manual_seed(5)
    resc = MambaEncoder(16, num_layers=1, d_state=4, mamba_layer="post-norm")
    assert bool((resc.ffns[0].fc1.bias == 0).all()) and not bool((ffn.fc1.bias == 0).all())


def test_default_init_pre_norm_and_order_indicator():
    torch.manual_seed(1)
    enc = MambaEncoder(8, num_layers=2, d_state=2, mamba_init="default", order_indicator=True)
    assert enc.order_scale.shape == (1, 8)
    assert not bool((enc.ffns[1].fc1.bias == 0).all())
    mixer = MambaMixer(8, d_state=2)
    before = mixer.dt_proj.bias.detach().clone()
    mixer.reset_parameters()
    dt = F.softplus(mixer.dt_proj.bias.detach().double())
    assert not torch.equal(before, mixer.dt_proj.bias) and float(dt.min()) >= 1e-4 * (1 - 1e-6)
    assert mixer.dt_proj.bias._no_reinit


def test_world_cell_alignment_in_the_encoder():
    torch.manual_seed(0)
    enc = MambaEncoder(8, num_layers=1, d_state=2, ffn_ratio=0, cell_alignment="world").double().eval()
    g = torch.Generator().manual_seed(9)
    pts = torch.rand(40, 3, generator=g, dtype=torch.float64) * 0.3 + 0.011  # offset: the grids differ
    f = torch.randn(40, 8, generator=g, dtype=torch.float64)
    order = world_zorder_ref(pts, 0.02)
    perm, inv = enc._permutations(pts, [40])
    assert torch.equal(perm[0], order)
    cloud = MambaEncoder(8, num_layers=1, d_state=2, ffn_ratio=0).double().eval()
    assert not torch.equal(cloud._permutations(pts, [40])[0][0], order)
    blk = enc.blocks[0]
    expect = torch.empty_like(f)
    expect[order] = blk(f[order][None])[0]
    torch.testing.assert_close(enc(f, pts), expect, rtol=0, atol=1e-12)


def test_upstream_option_errors():
    with pytest.raises(ValueError, match="mamba_layer must be one of 'pre-norm', 'post-norm'"):
        MambaEncoder(8, mamba_layer="postnorm")
    with pytest.raises(ValueError, match="mamba_init must be one of 'rescaled', 'default'"):
        MambaEncoder(8, mamba_init="xavier")
    with pytest.raises(ValueError, match="cell_alignment must be one of 'cloud', 'world'"):
        MambaEncoder(8, cell_alignment="origin")
    with pytest.raises(ValueError, match="cell_alignment='world' needs a grid_size"):
        MambaEncoder(8, cell_alignment="world", grid_size=None)
    with pytest.raises(ValueError, match="layout must be one of"):
        MambaBlock(8, layout="sandwich")
    assert MAMBA_LAYERS == ("pre-norm", "post-norm") and MAMBA_INITS == ("rescaled", "default")
