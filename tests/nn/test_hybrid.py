"""Coarse-matching blocks: every variant, equivariances, gradients, bad inputs."""

import pytest
import torch
import torch.nn.functional as F

from pcreg.geometry import random_rotation
from pcreg.nn.hybrid import BLOCKS, CoarseMatchingBlock, CoarseMatchingStack


def _clouds(n=40, m=30, c=16, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(n, c, generator=g, dtype=dtype), torch.randn(m, c, generator=g, dtype=dtype),
            torch.rand(n, 3, generator=g, dtype=dtype), torch.rand(m, 3, generator=g, dtype=dtype))


@pytest.mark.parametrize("block", BLOCKS)
@pytest.mark.parametrize("cross", ["full", "linear"])
def test_shapes_and_gradients(block, cross):
    torch.manual_seed(0)
    stack = CoarseMatchingStack(16, 4, num_blocks=2, block=block, cross_attention=cross, orders=["z", "hilbert"]).double()
    rf, sf, rp, sp = _clouds()
    rf.requires_grad_(True)
    ref, src = stack(rf, sf, rp, sp)
    assert ref.shape == rf.shape and src.shape == sf.shape
    (ref.sum() + src.sum()).backward()
    assert rf.grad is not None and torch.isfinite(rf.grad).all()
    unused = [n for n, p in stack.named_parameters() if p.grad is None]
    assert not unused, unused


@pytest.mark.parametrize("block", ["hybrid", "transformer", "geometric"])
def test_permuting_the_points_permutes_the_output(block):
    torch.manual_seed(0)
    stack = CoarseMatchingStack(16, 4, num_blocks=2, block=block).double().eval()
    rf, sf, rp, sp = _clouds()
    perm = torch.randperm(len(rf))
    ref, src = stack(rf, sf, rp, sp)
    ref_p, src_p = stack(rf[perm], sf, rp[perm], sp)
    torch.testing.assert_close(ref_p, ref[perm], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(src_p, src, rtol=1e-9, atol=1e-9)


def test_geometric_block_is_invariant_to_rigid_motion():
    torch.manual_seed(0)
    stack = CoarseMatchingStack(16, 4, num_blocks=1, block="geometric").double().eval()
    rf, sf, rp, sp = _clouds()
    R = torch.from_numpy(random_rotation(0))
    ref, src = stack(rf, sf, rp, sp)
    ref2, src2 = stack(rf, sf, rp @ R.T + 3.0, sp)
    torch.testing.assert_close(ref2, ref, rtol=1e-8, atol=1e-8)


def test_gradcheck_hybrid_block_wrt_features():
    torch.manual_seed(0)
    blk = CoarseMatchingBlock(8, 2, block="hybrid", backend="reference").double()
    rf, sf, rp, sp = _clouds(n=7, m=5, c=8)
    rf.requires_grad_(True)
    sf.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: blk(a, b, rp, sp), (rf, sf), fast_mode=True)


def test_bad_inputs():
    with pytest.raises(ValueError, match="block must be one of 'hybrid', 'geometric', 'transformer', 'mamba'"):
        CoarseMatchingBlock(16, 4, block="lstm")
    with pytest.raises(ValueError, match="cross_attention must be one of 'full', 'linear'"):
        CoarseMatchingStack(16, 4, cross_attention="sparse")
    blk = CoarseMatchingBlock(16, 4)
    rf, sf, rp, sp = _clouds(dtype=torch.float32)
    with pytest.raises(ValueError, match=r"ref_feats must be a tensor of shape \(N, 16\)"):
        blk(rf[:, :8], sf, rp, sp)
    with pytest.raises(ValueError, match=r"src_points must be a tensor of shape \(30, 3\)"):
        blk(rf, sf, rp, sp[:5])
    with pytest.raises(ValueError, match="needs ref_embedding"):
        CoarseMatchingBlock(16, 4, block="geometric")(rf, sf, rp, sp)


# ------------------------------------------------------------------------ frozen defaults and upstream options

# (state-dict size and name/shape hash, parameter sum, (ramp checksum, L1) of the ref and src outputs), computed
# with the code as it was before the upstream options existed
FROZEN_STACKS = {
    "hybrid": ((66, "e020f4d50e53cee4"), 1868.2303514424857,
               [(1.4944201861283932, 258.45765313505194), (0.7674557297535345, 194.07728651535635)]),
    "geometric": ((72, "6c083ce009d791de"), 131.54105013531807,
                  [(1.4951296394778268, 261.77230999919044), (0.23294695292604195, 194.5334413393059)]),
}


@pytest.mark.parametrize("block", sorted(FROZEN_STACKS))
def test_stack_defaults_unchanged(block):
    from .test_mamba import checksum, key_hash, param_sum

    torch.manual_seed(0)
    stack = CoarseMatchingStack(16, 4, num_blocks=2, block=block).double().eval()  # grid 0.02 is the default
    g = torch.Generator().manual_seed(3)
    args = (torch.randn(20, 16, generator=g, dtype=torch.float64), torch.randn(15, 16, generator=g, dtype=torch.float64),
            torch.rand(20, 3, generator=g, dtype=torch.float64), torch.rand(15, 3, generator=g, dtype=torch.float64))
    keys, psum, outs = FROZEN_STACKS[block]
    assert key_hash(stack) == keys
    assert param_sum(stack) == pytest.approx(psum, rel=1e-12)
    with torch.no_grad():
        got = [checksum(t) for t in stack(*args)]
    for g_, o in zip(got, outs):
        assert g_ == pytest.approx(o, rel=1e-10, abs=1e-10)


def test_one_name_one_default_along_the_chain():
    import inspect

    from pcreg.nn.coarse import SpotGuidedCoarseMatching
    from pcreg.nn.mamba import MambaEncoder

    sigs = {cls.__name__: inspect.signature(cls).parameters
            for cls in (SpotGuidedCoarseMatching, CoarseMatchingStack, CoarseMatchingBlock, MambaEncoder)}
    shared = {}
    for name, params in sigs.items():
        for arg, p in params.items():
            if p.default is not inspect.Parameter.empty:
                shared.setdefault(arg, {})[name] = p.default
    for arg, where in shared.items():
        assert len(set(map(repr, where.values()))) == 1, (arg, where)
    coarse = sigs["SpotGuidedCoarseMatching"]
    for arg in ("mamba_layer", "mamba_init", "cell_alignment", "linear_eps", "grid_size", "depth", "orders",
                "d_model", "num_heads", "dropout", "backend", "order_indicator"):
        assert arg in coarse and (arg in sigs["CoarseMatchingStack"] or arg in ("num_heads",)), arg


def test_upstream_options_reach_the_layers():
    blk = CoarseMatchingBlock(16, 4, mamba_layer="post-norm", mamba_init="default", cell_alignment="world")
    enc = blk.self_stage
    assert (enc.mamba_layer, enc.mamba_init, enc.cell_alignment, enc.grid_size) == ("post-norm", "default", "world", 0.02)
    assert blk.self_stage.blocks[0].proj.bias is not None
    lin = CoarseMatchingStack(16, 4, num_blocks=2, cross_attention="linear", linear_eps=1e-4)
    assert all(b.cross_stage.attention.eps == 1e-4 for b in lin.blocks)
    assert CoarseMatchingStack(16, 4, cross_attention="linear").blocks[0].cross_stage.attention.eps == 1e-6
    with pytest.raises(ValueError, match="mamba_layer must be one of"):
        CoarseMatchingBlock(16, 4, block="geometric", mamba_layer="post")
    with pytest.raises(ValueError, match="cell_alignment must be one of"):
        CoarseMatchingStack(16, 4, block="transformer", cell_alignment="grid")
    with pytest.raises(TypeError, match="order must be one serialization order"):
        CoarseMatchingBlock(16, 4, order=["z", "z"])


def test_hybrid_block_with_upstream_layer_matches_reference():
    """Serialize (world cells) -> MT-PCR's Mamba layer -> unserialize -> post-norm cross-attention, by hand."""
    from .test_mamba import ffn_post_ref, mtpcr_mamba_layer_ref, world_zorder_ref

    torch.manual_seed(0)
    blk = CoarseMatchingBlock(16, 4, mamba_layer="post-norm", mamba_init="default", cell_alignment="world",
                              backend="reference").double().eval()
    rf, sf, rp, sp = _clouds(n=19, m=14)
    P = blk.self_stage.state_dict()

    def mamba_stage(f, p):
        order = world_zorder_ref(p, 0.02)
        h = ffn_post_ref(mtpcr_mamba_layer_ref(f[order], P, "blocks.0."), P, "ffns.0.fc1", "ffns.0.fc2", "ffns.0.norm")
        out = torch.empty_like(h)
        out[order] = h
        return out

    def cross(x, mem):
        att = blk.cross_stage.attention
        q, k, v = (F.linear(t, p.weight, p.bias).view(t.shape[0], 4, 4).transpose(0, 1)
                   for t, p in ((x, att.proj_q), (mem, att.proj_k), (mem, att.proj_v)))
        w = torch.softmax(q @ k.transpose(1, 2) / 2.0, dim=-1)
        msg = F.linear((w @ v).transpose(0, 1).reshape(x.shape[0], 16), att.proj_out.weight, att.proj_out.bias)
        n1, ffn = blk.cross_stage.norm, blk.cross_stage.ffn
        h = F.layer_norm(x + msg, (16,), n1.weight, n1.bias, 1e-5)
        return F.layer_norm(h + ffn.squeeze(F.relu(ffn.expand(h))), (16,), ffn.norm.weight, ffn.norm.bias, 1e-5)

    r, s = mamba_stage(rf, rp), mamba_stage(sf, sp)
    with torch.no_grad():
        got_r, got_s = blk(rf, sf, rp, sp)
        torch.testing.assert_close(got_r, cross(r, s), rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(got_s, cross(s, r), rtol=1e-10, atol=1e-10)
