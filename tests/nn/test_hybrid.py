"""Coarse-matching blocks: every variant, equivariances, gradients, bad inputs."""

import pytest
import torch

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
