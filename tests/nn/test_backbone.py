"""KPConv-FPN backbone: group norm, blocks, pyramid, presets, shapes on real LiDAR, packed batches, bad inputs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from pcreg.nn.backbone import (
    PRESETS,
    UPSTREAM_OPTIONS,
    BackboneConfig,
    BackbonePreset,
    KPConvBlock,
    KPConvFPN,
    PackedGroupNorm,
    Pyramid,
    ResidualBlock,
    UnaryBlock,
    build_pyramid,
    max_pool,
    nearest_upsample,
)
from pcreg.nn.kpconv import KPConv
from pcreg.ops import grid_subsample, radius_neighbors

F = torch.nn.functional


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


# ---------------------------------------------------------------------------------------------- authors' options
#
# A plain-torch reference of the backbone written from the semantics of the authors' code (CAST models/kpconv:
# ConvBlock, ResidualBlock, NearestUpsampleBlock, KPConvFPN.forward), with a switch for each place where pcreg's
# default differs. The network must compute it with the defaults (a frozen copy of today's formula) and with
# every upstream option, alone or all together.

_DEFAULTS = dict(neighbor_order="nearest", subsample_origin="cloud_min", bias=False, kpconv_normalization="valid",
                 pool_padding="ignore", decoder_norm=False, kernel_disposition="fixed", kpconv_init="fan_in",
                 kpconv_distance="expanded")


def _ref_norm(x, lengths, norm):
    """nn.GroupNorm on the (1, C, n) view of each cloud alone (the authors run each cloud separately)."""
    out, s = [], 0
    for n in lengths.tolist():
        out.append(F.group_norm(x[s:s + n].T[None], norm.num_groups, norm.weight, norm.bias, 1e-5)[0].T)
        s += n
    return torch.cat(out)


def _ref_unary(x, lengths, blk, relu=True):
    y = x @ blk.linear.weight.T
    if blk.linear.bias is not None:
        y = y + blk.linear.bias
    if blk.norm is not None:
        y = _ref_norm(y, lengths, blk.norm)
    return F.leaky_relu(y, 0.1) if relu else y


def _ref_kpconv(f, q, s, nb, conv, normalization):
    sp = torch.cat([s, s.new_full((1, 3), 1e8)])  # the padding point far away: zero influence
    fp = torch.cat([f, f.new_zeros((1, f.shape[1]))])
    off = sp[nb] - q[:, None]
    h = (1 - ((off[:, :, None, :] - conv.kernel_points.to(f.dtype)) ** 2).sum(-1).sqrt() / conv.sigma).clamp(min=0)
    nf = fp[nb]
    out = torch.einsum("mhp,mhc,pcd->md", h, nf, conv.weights)
    count = (nb < s.shape[0]).sum(1) if normalization == "valid" else (nf.sum(-1) > 0).sum(1)
    out = out / count.clamp(min=1)[:, None]
    return out if conv.bias is None else out + conv.bias


def _ref_pool(f, nb, padding):
    if padding == "zero":
        return torch.cat([f, f.new_zeros((1, f.shape[1]))])[nb].max(1).values
    rows = []
    for r in nb.tolist():
        valid = [j for j in r if j < f.shape[0]]
        rows.append(f[valid].max(0).values if valid else f.new_zeros(f.shape[1]))
    return torch.stack(rows)


def _ref_residual(blk, f, q, s, nb, ql, sl, o):
    x = _ref_unary(f, sl, blk.unary1) if blk.unary1 is not None else f
    x = F.leaky_relu(_ref_norm(_ref_kpconv(x, q, s, nb, blk.conv.conv, o["kpconv_normalization"]), ql,
                               blk.conv.norm), 0.1)
    x = _ref_unary(x, ql, blk.unary2, relu=False)
    short = _ref_pool(f, nb, o["pool_padding"]) if blk.strided else f
    if blk.shortcut is not None:
        short = _ref_unary(short, ql, blk.shortcut, relu=False)
    return F.leaky_relu(x + short, 0.1)


def _ref_forward(net, feats, pyr, o):
    p, n, ln = pyr.points, pyr.neighbors, pyr.lengths
    p = [x.to(feats.dtype) for x in p]
    x = _ref_kpconv(feats, p[0], p[0], n[0], net.stem_conv.conv, o["kpconv_normalization"])
    x = F.leaky_relu(_ref_norm(x, ln[0], net.stem_conv.norm), 0.1)
    x = _ref_residual(net.stem_res, x, p[0], p[0], n[0], ln[0], ln[0], o)
    enc = [x]
    for i, blocks in enumerate(net.encoders, start=1):
        x = _ref_residual(blocks[0], x, p[i], p[i - 1], pyr.subsampling[i - 1], ln[i], ln[i - 1], o)
        for blk in blocks[1:]:
            x = _ref_residual(blk, x, p[i], p[i], n[i], ln[i], ln[i], o)
        enc.append(x)
    outs = [enc[-1]]
    for lvl in range(len(p) - 2, 0, -1):
        up = torch.cat([outs[-1], outs[-1].new_zeros((1, outs[-1].shape[1]))])[pyr.upsampling[lvl][:, 0]]
        cat = torch.cat([up, enc[lvl]], dim=1)
        dec = net.decoders[lvl - 1]
        outs.append(_ref_unary(cat, ln[lvl], dec, relu=dec.has_relu))
    return outs[::-1]


def _option_cases():
    yield "defaults", {}
    for name, value in UPSTREAM_OPTIONS.items():
        yield name, {name: value}
    yield "all", dict(UPSTREAM_OPTIONS)


def _parity_net(options, seed=0):
    # level-0 rows with padding and rows cut at K (about 64 points in a radius), cut rows above
    preset = _small_preset(voxel_size=0.5, neighbor_limits=(60, 12, 8, 8), **options)
    torch.manual_seed(seed)
    net = KPConvFPN.from_preset(preset).double().eval()
    with torch.no_grad():  # move norms and biases away from their init so every path is exercised
        g = torch.Generator().manual_seed(seed + 1)
        for name, t in net.named_parameters():
            if name.endswith("bias") or name.endswith("norm.weight"):
                t.add_(0.3 * torch.randn(t.shape, generator=g, dtype=t.dtype))
            if name.endswith("unary1.norm.bias"):
                t.sub_(1.0)  # many KPConv input rows with a negative sum: "positive" counting matters
    return preset, net


@pytest.mark.parametrize(("case", "options"), list(_option_cases()), ids=[c for c, _ in _option_cases()])
def test_network_computes_the_reference(case, options):
    preset, net = _parity_net(options)
    a, b = _blob(500, 20, scale=4.0), _blob(350, 21, scale=4.0) + 30.0
    pyr = build_pyramid(np.concatenate([a, b]), [500, 350], **preset.pyramid_kwargs())
    feats = torch.ones(850, 1, dtype=torch.float64)
    with torch.no_grad():
        got = net(feats, pyr)
        expect = _ref_forward(net, feats, pyr, {**_DEFAULTS, **options})
    for g, e in zip(got, expect):
        torch.testing.assert_close(g, e, rtol=1e-9, atol=1e-9)


def test_each_network_option_changes_the_function():
    """Non-vacuous parity: with the same weights, the authors' value of each option gives other features."""
    a = _blob(500, 22, scale=4.0)
    for name in ("kpconv_normalization", "pool_padding", "decoder_norm"):
        preset, net = _parity_net({name: UPSTREAM_OPTIONS[name]})
        ours = KPConvFPN.from_preset(preset.replace(**{name: _DEFAULTS[name]})).double().eval()
        ours.load_state_dict(net.state_dict(), strict=False)
        pyr = build_pyramid(a, None, **preset.pyramid_kwargs())
        ones = torch.ones(500, 1, dtype=torch.float64)
        with torch.no_grad():
            f1, f2 = net(ones, pyr), ours(ones, pyr)
        assert not torch.allclose(f1[0], f2[0]), name


def _todays_keys(num_stages):
    """The state-dict keys of pcreg's backbone before the authors' options existed (a frozen copy)."""
    def unary(p, norm=True, bias=False):
        return [f"{p}.linear.weight"] + ([f"{p}.linear.bias"] if bias else []) + \
            ([f"{p}.norm.weight", f"{p}.norm.bias"] if norm else [])

    def res(p, cin, cout):  # widths in units of init_dim / 2
        keys = unary(f"{p}.unary1") if cin != cout // 4 else []
        keys += [f"{p}.conv.conv.weights", f"{p}.conv.conv.kernel_points", f"{p}.conv.norm.weight",
                 f"{p}.conv.norm.bias"] + unary(f"{p}.unary2")
        return keys + (unary(f"{p}.shortcut") if cin != cout else [])

    keys = ["stem_conv.conv.weights", "stem_conv.conv.kernel_points", "stem_conv.norm.weight", "stem_conv.norm.bias"]
    keys += res("stem_res", 1, 2)  # init_dim -> 2 init_dim: a first unary and a shortcut
    for i in range(num_stages - 1):
        keys += res(f"encoders.{i}.0", 4, 4) + res(f"encoders.{i}.1", 4, 8) + res(f"encoders.{i}.2", 8, 8)
    keys += unary("decoders.0", norm=False, bias=True)
    for j in range(1, num_stages - 2):
        keys += unary(f"decoders.{j}")
    return keys


@pytest.mark.parametrize("name", ["3dmatch", "kitti", "cpu-small"])
def test_default_state_dict_keys_are_todays(name):
    net = KPConvFPN.from_preset(name)
    assert sorted(net.state_dict()) == sorted(_todays_keys(PRESETS[name].num_stages))
    assert len(net.state_dict()) == {"3dmatch": 121, "kitti": 157, "cpu-small": 121}[name]


def test_upstream_options_state_dict_has_the_authors_tensors():
    net = KPConvFPN.from_preset("cast-3dmatch")
    keys = set(net.state_dict())
    assert len(keys) == 159  # the authors' backbone minus its keypoint detector and descriptor
    added = keys - set(KPConvFPN.from_preset("3dmatch").state_dict())
    added -= {"decoders.0.norm.weight", "decoders.0.norm.bias"}
    assert all(k.endswith(".bias") for k in added)
    assert "stem_conv.conv.bias" in added and "stem_res.unary1.linear.bias" in added
    assert {"decoders.0.norm.weight", "decoders.0.norm.bias"} <= keys
    assert net.decoders[0].has_relu and net.decoders[0].norm is not None


def test_random_kernels_reproducible_per_layer_and_not_shared():
    torch.manual_seed(4)
    a = KPConvFPN.from_preset(_small_preset(kernel_disposition="random"))
    torch.manual_seed(4)
    b = KPConvFPN.from_preset(_small_preset(kernel_disposition="random"))
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == KPConvFPN.from_preset("cpu-small").state_dict().keys()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    kps = [m.kernel_points for m in a.modules() if isinstance(m, KPConv)]
    assert len(kps) == 1 + 1 + 3 * 3 and len({tuple(k.flatten().tolist()) for k in kps}) == len(kps)
    # the default: one shared disposition, so the two convolutions of a level share one influence
    d = KPConvFPN.from_preset("cpu-small")
    assert d.stem_conv.conv.same_influence(d.stem_res.conv.conv)
    assert not a.stem_conv.conv.same_influence(a.stem_res.conv.conv)


def test_default_random_state_consumption_unchanged():
    """Building the default network draws exactly what it drew before (shipped seeds rebuild the same weights)."""
    torch.manual_seed(9)
    KPConvFPN.from_preset("cpu-small")
    after = torch.rand(3)
    torch.manual_seed(9)
    explicit = KPConvFPN(**{**PRESETS["cpu-small"].model_kwargs(), **{k: v for k, v in _DEFAULTS.items()
                                                                      if k in PRESETS["cpu-small"].model_kwargs()}})
    assert torch.equal(torch.rand(3), after)
    torch.manual_seed(9)
    assert all(torch.equal(x, y) for x, y in zip(KPConvFPN.from_preset("cpu-small").state_dict().values(),
                                                  explicit.state_dict().values()))


def test_max_pool_zero_padding():
    f = torch.tensor([[1.0, -5.0], [-2.0, -1.0], [3.0, -7.0]])
    nb = torch.tensor([[0, 1, 3], [2, 3, 3], [3, 3, 3], [1, 2, 0]])
    torch.testing.assert_close(max_pool(f, nb, "zero"), torch.tensor([[1.0, 0.0], [3.0, 0.0], [0.0, 0.0],
                                                                       [3.0, -1.0]]))
    torch.testing.assert_close(max_pool(f, nb), torch.tensor([[1.0, -1.0], [3.0, -7.0], [0.0, 0.0], [3.0, -1.0]]))
    with pytest.raises(ValueError, match="padding must be one of"):
        max_pool(f, nb, "neg_inf")


@pytest.mark.parametrize("padding", ["ignore", "zero"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_max_pool_numba_equals_torch(padding, dtype):
    """The numba backend: the torch path's values exactly, and its gradient where the maxima are unique."""
    g = torch.Generator().manual_seed(0)
    f = torch.randn(300, 12, dtype=dtype, generator=g)
    f[7] = -torch.inf  # a valid -inf row pools like the padding
    nb = torch.randint(0, 301, (120, 9), generator=g)  # 300: padding
    nb[0] = 300  # no valid neighbour
    nb[1, :4] = 7
    f_numba, f_torch = f.clone().requires_grad_(), f.clone().requires_grad_()
    out = max_pool(f_numba, nb, padding, backend="numba")
    ref = max_pool(f_torch, nb, padding, backend="torch")
    assert out.dtype == dtype and torch.equal(out, ref)
    weights = torch.randn(out.shape, dtype=dtype, generator=g)
    (out * weights).sum().backward()
    (ref * weights).sum().backward()
    torch.testing.assert_close(f_numba.grad, f_torch.grad, rtol=0, atol=0)
    with torch.no_grad():  # no gradient wanted: the same values without the rows pass
        assert torch.equal(max_pool(f, nb, padding), ref)


def test_max_pool_numba_ties_and_nan():
    f = torch.tensor([[2.0], [2.0], [1.0]], requires_grad=True)
    max_pool(f, torch.tensor([[1, 0, 2]]), backend="numba").sum().backward()
    assert f.grad.flatten().tolist() == [0.0, 1.0, 0.0]  # a tie: the first in neighbour order
    nan = torch.tensor([[1.0, float("nan")], [3.0, 0.0]])
    out = max_pool(nan, torch.tensor([[0, 1], [1, 2]]))  # NaN features take the torch path, which propagates it
    assert torch.isnan(out[0, 1]) and out[0, 0] == 3.0 and out[1].tolist() == [3.0, 0.0]


def test_max_pool_backend_errors():
    f, nb = torch.ones(3, 2), torch.tensor([[0, 1]])
    with pytest.raises(ValueError, match="backend must be one of"):
        max_pool(f, nb, backend="cuda")
    with pytest.raises(ValueError, match="backend='numba' of max_pool needs float32/float64 CPU features"):
        max_pool(f.half(), nb, backend="numba")
    assert max_pool(f.half(), nb).dtype == torch.float16  # "auto": the torch path


def test_unary_block_bias_option():
    assert UnaryBlock(4, 8, 2).linear.bias is None
    assert UnaryBlock(4, 8, 2, bias=True).linear.bias is not None
    assert UnaryBlock(4, 8, 2, has_norm=False, has_relu=False).linear.bias is not None  # a plain Linear keeps it
    blk = KPConvBlock(2, 8, radius=0.3, sigma=0.2, group_norm=4, bias=True, kpconv_normalization="positive")
    assert blk.conv.bias is not None and blk.conv.neighbor_count == "positive"


# ---------------------------------------------------------------------------------------------- pyramid options


def _zero_origin_ref(points, voxel, lengths):
    """np.unique reference: barycentres of floor(p / voxel) cells per cloud, first-occurrence order."""
    out, lens, s = [], [], 0
    for n in lengths:
        p = points[s:s + n]
        s += n
        keys = np.floor(p / voxel).astype(np.int64)
        _, first, inv = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        inv = inv.reshape(-1)
        rank = np.empty(len(first), np.int64)
        rank[np.argsort(first, kind="stable")] = np.arange(len(first))
        inv = rank[inv]
        sums = np.zeros((len(first), 3))
        np.add.at(sums, inv, p)
        out.append(sums / np.bincount(inv)[:, None])
        lens.append(len(first))
    return np.concatenate(out), lens


def _ball_query_ref(q, s, r, k, ql, sl):
    """For each query, the first k supports of its cloud (index order) with squared distance < r**2; padded."""
    out = np.full((len(q), k), len(s), dtype=np.int64)
    qo, so = np.r_[0, np.cumsum(ql)], np.r_[0, np.cumsum(sl)]
    for b in range(len(ql)):
        for i in range(qo[b], qo[b + 1]):
            d2 = ((s[so[b]:so[b + 1]] - q[i]) ** 2).sum(1)
            hits = so[b] + np.flatnonzero(d2 < r * r)[:k]
            out[i, :len(hits)] = hits
    return out


def test_pyramid_authors_options_match_references():
    a, b = _blob(700, 23, scale=3.0) - 1.3, _blob(400, 24, scale=3.0) + 0.7  # both sides of the origin
    pts = np.concatenate([a, b])
    kw = dict(num_stages=3, voxel_size=0.4, radius_multiplier=2.5, neighbor_limits=[12, 10, 9])
    pyr = build_pyramid(pts, [700, 400], neighbor_order="index", subsample_origin="zero", **kw)
    level, lens = pts, [700, 400]
    for i in range(3):
        if i:
            level, lens = _zero_origin_ref(level, 0.4 * 2**i, lens)
        np.testing.assert_allclose(pyr.points[i].numpy(), level, rtol=0, atol=1e-12)
        assert pyr.lengths[i].tolist() == list(lens)
    for i in range(3):
        p, ln = pyr.points[i].numpy(), pyr.lengths[i].numpy()
        r = 0.4 * 2.5 * 2**i
        k = kw["neighbor_limits"][i]
        np.testing.assert_array_equal(pyr.neighbors[i].numpy(), _ball_query_ref(p, p, r, k, ln, ln))
        if i < 2:
            q, qn = pyr.points[i + 1].numpy(), pyr.lengths[i + 1].numpy()
            np.testing.assert_array_equal(pyr.subsampling[i].numpy(),
                                          _ball_query_ref(q, p, r, k, qn, ln))
    # the defaults are unchanged: explicit defaults give the same pyramid as no options
    d1 = build_pyramid(pts, [700, 400], **kw)
    d2 = build_pyramid(pts, [700, 400], neighbor_order="nearest", subsample_origin="cloud_min", **kw)
    for x, y in zip(d1.points + d1.neighbors + d1.subsampling + d1.upsampling,
                    d2.points + d2.neighbors + d2.subsampling + d2.upsampling):
        assert torch.equal(x, y)
    with pytest.raises(ValueError, match="neighbor_order must be one of"):
        build_pyramid(pts, None, neighbor_order="first", **kw)
    with pytest.raises(ValueError, match="subsample_origin must be one of"):
        build_pyramid(pts, None, subsample_origin="min", **kw)


def test_zero_origin_grid_is_not_translation_invariant():
    pts = _blob(400, 25)
    kw = dict(num_stages=2, voxel_size=0.5, radius_multiplier=2.5, neighbor_limits=[8, 8], subsample_origin="zero")
    shift = np.array([0.3, 0.1, -0.2])  # not a multiple of the voxel
    moved = build_pyramid(pts + shift, **kw).points[1]
    assert not (moved.shape == build_pyramid(pts, **kw).points[1].shape and
                torch.allclose(moved, build_pyramid(pts, **kw).points[1] + torch.from_numpy(shift)))
    whole = build_pyramid(pts + 2.0, **kw).points[1]  # 4 voxels of level 1: the same cells
    torch.testing.assert_close(whole, build_pyramid(pts, **kw).points[1] + 2.0)


# ---------------------------------------------------------------------------------------------- configuration


def test_config_defaults_reproduce_today_and_pass_options_on():
    cfg = PRESETS["cpu-small"]
    assert BackbonePreset is BackboneConfig
    for name, value in _DEFAULTS.items():
        assert getattr(cfg, name) == value
    assert cfg.input_voxel_size is None and cfg.level0_voxel_size == cfg.voxel_size == 0.3
    mk, pk = cfg.model_kwargs(), cfg.pyramid_kwargs()
    assert {k: mk[k] for k in mk if k in _DEFAULTS} == {k: v for k, v in _DEFAULTS.items() if k not in pk}
    assert (pk["neighbor_order"], pk["subsample_origin"]) == ("nearest", "cloud_min")
    net = KPConvFPN(**BackboneConfig(**{**dataclasses.asdict(cfg), **UPSTREAM_OPTIONS}).model_kwargs())
    assert all(blocks[0].strided and blocks[0].pool_padding == "zero" for blocks in net.encoders)
    convs = [m for m in net.modules() if isinstance(m, KPConv)]
    assert all(c.neighbor_count == "positive" and c.distance == "direct" and c.init == "torch" and c.bias is not None
               and c.kernel_disposition == "random" for c in convs)


def test_config_level_structure_and_presets():
    m = PRESETS["mtpcr-3dmatch"]
    assert m.voxel_sizes == (0.02, 0.05, 0.1, 0.2)
    assert m.radii == pytest.approx((0.0625, 0.125, 0.25, 0.5))
    assert PRESETS["cast-3dmatch"].voxel_sizes == (0.025, 0.05, 0.1, 0.2)
    assert PRESETS["mtpcr-kitti"].level0_voxel_size == 0.2 and PRESETS["cast-kitti"].level0_voxel_size == 0.3
    for name in ("cast-3dmatch", "cast-kitti", "mtpcr-3dmatch", "mtpcr-kitti"):
        assert all(getattr(PRESETS[name], k) == v for k, v in UPSTREAM_OPTIONS.items())
    # a dict written before the options existed reads back as today's network
    old = {k: v for k, v in PRESETS["cpu-small"].to_dict().items() if k not in _DEFAULTS and k != "input_voxel_size"}
    assert BackboneConfig.from_dict(old) == PRESETS["cpu-small"]
    assert BackboneConfig.from_dict(m.to_dict()) == m


@pytest.mark.parametrize(
    ("field", "value", "error", "match"),
    [
        ("input_voxel_size", 0.0, ValueError, "input_voxel_size"),
        ("input_voxel_size", float("nan"), ValueError, "input_voxel_size"),
        ("neighbor_order", "first", ValueError, "neighbor_order must be one of"),
        ("subsample_origin", "min", ValueError, "subsample_origin must be one of"),
        ("bias", 1, TypeError, "bias must be True or False"),
        ("kpconv_normalization", "nonzero", ValueError, "kpconv_normalization must be one of"),
        ("pool_padding", "-inf", ValueError, "pool_padding must be one of"),
        ("decoder_norm", "yes", TypeError, "decoder_norm must be True or False"),
        ("kernel_disposition", "jitter", ValueError, "kernel_disposition must be one of"),
        ("kpconv_init", "kaiming", ValueError, "kpconv_init must be one of"),
        ("kpconv_distance", "cdist", ValueError, "kpconv_distance must be one of"),
    ],
)
def test_config_bad_options(field, value, error, match):
    with pytest.raises(error, match=match):
        PRESETS["cpu-small"].replace(**{field: value})


def test_network_bad_options():
    base = PRESETS["cpu-small"].model_kwargs()
    with pytest.raises(ValueError, match="pool_padding must be one of"):
        KPConvFPN(**{**base, "pool_padding": "min"})
    with pytest.raises(ValueError, match="kpconv_normalization must be one of"):
        KPConvFPN(**{**base, "kpconv_normalization": "all"})
    with pytest.raises(ValueError, match="output_dim"):
        KPConvFPN(**{**base, "decoder_norm": True, "output_dim": 20})
    with pytest.raises(TypeError, match="bias must be True or False"):
        ResidualBlock(8, 16, radius=0.3, sigma=0.2, group_norm=4, bias="no")


@pytest.mark.parametrize("sizes", [[37], [20, 20, 20], [9, 0, 14], [3, 5] * 6])
def test_packed_group_norm_paths_equal_group_norm_per_cloud(sizes):
    """One size, a few clouds and many clouds take different paths; each equals nn.GroupNorm per cloud."""
    g = torch.Generator().manual_seed(0)
    norm = PackedGroupNorm(4, 8)
    with torch.no_grad():
        norm.weight.uniform_(0.5, 1.5, generator=g)
        norm.bias.uniform_(-1, 1, generator=g)
    x = torch.randn(sum(sizes), 8, generator=g, dtype=torch.float64, requires_grad=True)
    norm = norm.double()
    y = norm(x, torch.tensor(sizes))
    ref = torch.cat([torch.nn.functional.group_norm(part.T[None], 4, norm.weight, norm.bias, 1e-5)[0].T
                     for part in x.split(sizes)])
    torch.testing.assert_close(y, ref)
    gy, gr = (torch.autograd.grad((t * torch.arange(8.0, dtype=t.dtype)).sum(), x)[0] for t in (y, ref))
    torch.testing.assert_close(gy, gr)
