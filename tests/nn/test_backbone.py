"""KPConv-FPN backbone: group norm, blocks, pyramid, presets, shapes on real LiDAR, packed batches, bad inputs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from pcreg.nn.backbone import (
    PRESETS,
    KPConvFPN,
    PackedGroupNorm,
    Pyramid,
    ResidualBlock,
    UnaryBlock,
    build_pyramid,
    max_pool,
    nearest_upsample,
)
from pcreg.ops import grid_subsample, radius_neighbors


@pytest.fixture(scope="module")
def lidar():
    from pcreg.data import load_lidar_pair

    pair = load_lidar_pair()
    v = PRESETS["cpu-small"].voxel_size
    return grid_subsample(pair.source, v).points, grid_subsample(pair.target, v).points


def _small_preset(**over):
    return dataclasses.replace(PRESETS["cpu-small"], **over)


def _blob(n, seed, scale=6.0):
    return np.random.default_rng(seed).uniform(0, scale, (n, 3))


# ---------------------------------------------------------------------------------------------- pieces


def test_group_norm_matches_torch_single_cloud():
    x = torch.randn(37, 8, dtype=torch.float64)
    ours = PackedGroupNorm(4, 8).double()
    ref = torch.nn.GroupNorm(4, 8).double()
    with torch.no_grad():
        ours.weight.normal_(), ours.bias.normal_()
        ref.weight.copy_(ours.weight), ref.bias.copy_(ours.bias)
    expect = ref(x.T.unsqueeze(0)).squeeze(0).T
    torch.testing.assert_close(ours(x), expect)
    torch.testing.assert_close(ours(x, torch.tensor([37])), expect)


def test_group_norm_per_cloud():
    x = torch.randn(30, 8, dtype=torch.float64)
    norm = PackedGroupNorm(2, 8).double()
    out = norm(x, torch.tensor([10, 0, 20]))
    torch.testing.assert_close(out[:10], norm(x[:10]))
    torch.testing.assert_close(out[10:], norm(x[10:]))


def test_max_pool_and_upsample():
    f = torch.tensor([[1.0, -5.0], [-2.0, -1.0], [3.0, -7.0]])
    nb = torch.tensor([[0, 1, 3], [2, 3, 3], [3, 3, 3]])
    torch.testing.assert_close(max_pool(f, nb), torch.tensor([[1.0, -1.0], [3.0, -7.0], [0.0, 0.0]]))
    torch.testing.assert_close(nearest_upsample(f, torch.tensor([2, 0])), f[[2, 0]])


def test_residual_block_identity_shortcut_and_grad():
    pts = torch.rand(40, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    nb = radius_neighbors(pts, pts, 0.3, 12)
    block = ResidualBlock(16, 16, radius=0.3, sigma=0.2, group_norm=4).double()
    assert block.shortcut is None and block.unary1 is not None
    f = torch.randn(40, 16, dtype=torch.float64, requires_grad=True)
    block(f, pts, pts, nb).sum().backward()
    assert torch.isfinite(f.grad).all() and all(p.grad is not None for p in block.parameters())


def test_unary_block_plain_linear():
    b = UnaryBlock(4, 6, 2, has_norm=False, has_relu=False)
    assert b.norm is None and b.linear.bias is not None
    x = torch.randn(5, 4)
    torch.testing.assert_close(b(x), b.linear(x))


# ---------------------------------------------------------------------------------------------- pyramid


def test_pyramid_structure():
    a, b = _blob(800, 1), _blob(500, 2)
    pyr = build_pyramid(np.concatenate([a, b]), [800, 500], num_stages=3, voxel_size=0.3, radius_multiplier=2.5,
                        neighbor_limits=[12, 14, 16])
    assert isinstance(pyr, Pyramid) and pyr.num_stages == 3
    assert pyr.radii == pytest.approx([0.75, 1.5, 3.0])
    for i in range(3):
        n = pyr.points[i].shape[0]
        assert int(pyr.lengths[i].sum()) == n and pyr.lengths[i].shape == (2,)
        assert pyr.neighbors[i].shape == (n, [12, 14, 16][i]) and pyr.neighbors[i].dtype == torch.int64
        assert int(pyr.neighbors[i].max()) <= n
        if i < 2:
            m = pyr.points[i + 1].shape[0]
            assert m < n
            assert pyr.subsampling[i].shape == (m, [12, 14, 16][i]) and int(pyr.subsampling[i].max()) <= n
            assert pyr.upsampling[i].shape == (n, 1) and int(pyr.upsampling[i].max()) < m
    # no neighbourhood crosses clouds (cloud 0 = the first lengths[i][0] points)
    for i in range(3):
        n0 = int(pyr.lengths[i][0])
        n = pyr.points[i].shape[0]
        nb = pyr.neighbors[i]
        assert not bool(((nb[:n0] >= n0) & (nb[:n0] < n)).any()) and not bool((nb[n0:] < n0).any())
    up, n1 = pyr.upsampling[0][:, 0], int(pyr.lengths[1][0])
    assert bool((up[:800] < n1).all()) and bool((up[800:] >= n1).all())


def test_pyramid_torch_input_keeps_dtype():
    pts = torch.from_numpy(_blob(300, 3)).float()
    pyr = build_pyramid(pts, None, num_stages=2, voxel_size=0.5, radius_multiplier=2.5, neighbor_limits=[8, 8])
    assert pyr.points[1].dtype == torch.float32 and pyr.lengths[0].tolist() == [300]
    assert pyr.to("cpu").points[0].shape == (300, 3)


# ---------------------------------------------------------------------------------------------- network


def test_presets_match_reference_configs():
    m3 = PRESETS["3dmatch"]
    assert (m3.num_stages, m3.voxel_size, m3.neighbor_limits) == (4, 0.025, (26, 21, 22, 25))
    assert m3.init_radius == pytest.approx(0.0625) and m3.init_sigma == pytest.approx(0.05)
    k = PRESETS["kitti"]
    assert (k.num_stages, k.neighbor_limits) == (5, (35, 35, 36, 37, 41))
    assert k.init_radius == pytest.approx(0.9) and k.init_sigma == pytest.approx(0.6)
    net3 = KPConvFPN.from_preset("3dmatch")
    assert net3.widths == [128, 256, 512, 1024]
    assert [d.linear.out_features for d in net3.decoders] == [256, 512]
    netk = KPConvFPN.from_preset("kitti")
    assert netk.widths == [128, 256, 512, 1024, 2048]
    assert [d.linear.out_features for d in netk.decoders] == [256, 512, 1024]
    radii = [blk[1].conv.conv.radius for blk in netk.encoders]
    assert radii == pytest.approx([1.8, 3.6, 7.2, 14.4])
    assert netk.encoders[0][0].conv.conv.radius == pytest.approx(0.9)  # strided block: previous level


def test_shapes_on_lidar_pair(lidar):
    src, tgt = lidar
    preset = PRESETS["cpu-small"]
    pyr = build_pyramid(np.concatenate([src, tgt]), [len(src), len(tgt)], **preset.pyramid_kwargs())
    net = KPConvFPN.from_preset("cpu-small")
    with torch.no_grad():
        feats = net(torch.ones(pyr.points[0].shape[0], 1), pyr)
    assert len(feats) == preset.num_stages - 1
    widths = [preset.output_dim] + net.widths[2:]
    for j, f in enumerate(feats):
        assert f.shape == (pyr.points[j + 1].shape[0], widths[j])
        assert torch.isfinite(f).all()
    assert feats[-1].shape[0] < feats[0].shape[0] / 4  # superpoints are coarse


def test_packed_batch_equals_separate_runs():
    preset = _small_preset(voxel_size=0.5, neighbor_limits=(12, 12, 12, 12))
    a, b = _blob(400, 4), _blob(300, 5) + 100.0  # far apart too: a radius search alone would not mix them
    b[:50] = a[:50]  # and overlapping points: it is the lengths that keep them apart
    torch.manual_seed(0)
    net = KPConvFPN.from_preset(preset).double().eval()
    with torch.no_grad():
        joint = net(torch.ones(700, 1, dtype=torch.float64),
                    build_pyramid(np.concatenate([a, b]), [400, 300], **preset.pyramid_kwargs()))
        pa = build_pyramid(a, None, **preset.pyramid_kwargs())
        pb = build_pyramid(b, None, **preset.pyramid_kwargs())
        fa = net(torch.ones(400, 1, dtype=torch.float64), pa)
        fb = net(torch.ones(300, 1, dtype=torch.float64), pb)
    for j in range(len(joint)):
        torch.testing.assert_close(joint[j], torch.cat([fa[j], fb[j]]))


def test_translation_and_backward():
    preset = _small_preset(voxel_size=0.5, neighbor_limits=(10, 10, 10, 10))
    pts = _blob(300, 6)
    torch.manual_seed(1)
    net = KPConvFPN.from_preset(preset).double()
    feats = net(torch.ones(300, 1, dtype=torch.float64), build_pyramid(pts, **preset.pyramid_kwargs()))
    # the voxel grid is anchored at each cloud's minimum corner, so a translation keeps the pyramid
    moved = net(torch.ones(300, 1, dtype=torch.float64),
                build_pyramid(pts + np.array([50.0, -20.0, 7.0]), **preset.pyramid_kwargs()))
    for f, g in zip(feats, moved):
        torch.testing.assert_close(f, g)
    sum(f.sum() for f in feats).backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None]
    assert not missing


# ---------------------------------------------------------------------------------------------- bad inputs


def test_bad_pyramid_args():
    pts = _blob(100, 7)
    kw = dict(num_stages=2, voxel_size=0.5, radius_multiplier=2.5, neighbor_limits=[8, 8])
    with pytest.raises(ValueError, match="neighbor_limits must be 2"):
        build_pyramid(pts, **{**kw, "neighbor_limits": [8]})
    with pytest.raises(ValueError, match="num_stages"):
        build_pyramid(pts, **{**kw, "num_stages": 0})
    with pytest.raises(ValueError, match="voxel_size"):
        build_pyramid(pts, **{**kw, "voxel_size": -1.0})
    with pytest.raises(ValueError, match="lengths"):
        build_pyramid(pts, [50, 40], **kw)
    with pytest.raises(ValueError):
        build_pyramid(pts.T, **kw)


def test_bad_network_args():
    with pytest.raises(ValueError, match="unknown preset"):
        KPConvFPN.from_preset("nuscenes")
    with pytest.raises(TypeError, match="BackbonePreset"):
        KPConvFPN.from_preset(3)
    with pytest.raises(ValueError, match="num_stages"):
        KPConvFPN(1, 8, 16, 15, 0.3, 0.2, 8, num_stages=2)
    with pytest.raises(ValueError, match="group_norm"):
        KPConvFPN(1, 8, 16, 15, 0.3, 0.2, 32, num_stages=3)
    with pytest.raises(ValueError, match="num_groups"):
        PackedGroupNorm(3, 8)
    with pytest.raises(ValueError, match="lengths"):
        PackedGroupNorm(2, 8)(torch.randn(5, 8), torch.tensor([2, 2]))


def test_bad_forward_inputs():
    preset = _small_preset(voxel_size=0.5, neighbor_limits=(8, 8, 8, 8))
    pyr = build_pyramid(_blob(200, 8), **preset.pyramid_kwargs())
    net = KPConvFPN.from_preset(preset)
    with pytest.raises(ValueError, match=r"\(200, 1\)"):
        net(torch.ones(199, 1), pyr)
    with pytest.raises(TypeError, match="Pyramid"):
        net(torch.ones(200, 1), {"points": []})
    short = build_pyramid(_blob(200, 8), num_stages=3, voxel_size=0.5, radius_multiplier=3.0,
                          neighbor_limits=[8, 8, 8])
    with pytest.raises(ValueError, match="3 levels"):
        net(torch.ones(200, 1), short)
