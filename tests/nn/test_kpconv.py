"""Rigid KPConv: kernel-point data, a plain-loop reference, gradients, invariances, bad inputs."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from pcreg.nn.kpconv import KPConv, kernel_point_conv, load_kernel_points, random_kernel_points
from pcreg.ops import radius_neighbors

ROOT = Path(__file__).resolve().parents[2]


def _script():
    spec = importlib.util.spec_from_file_location("make_kernel_points", ROOT / "scripts" / "make_kernel_points.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _cloud(n=60, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, generator=g, dtype=dtype)


def _reference(features, queries, supports, neighbors, kp, weights, sigma):
    """Plain loops over queries, neighbours and kernel points."""
    ns = supports.shape[0]
    out = torch.zeros(queries.shape[0], weights.shape[2], dtype=features.dtype)
    for q in range(queries.shape[0]):
        count = 0
        for j in neighbors[q].tolist():
            if j == ns:
                continue
            count += 1
            off = supports[j] - queries[q]
            for k in range(kp.shape[0]):
                h = max(0.0, 1.0 - float(torch.linalg.norm(off - kp[k])) / sigma)
                out[q] += h * (features[j] @ weights[k])
        out[q] /= max(count, 1)
    return out


# ---------------------------------------------------------------------------------------------- kernel points


def test_kernel_points_shipped_match_script():
    gen = _script().kernel_points()
    shipped = load_kernel_points(15)
    np.testing.assert_allclose(shipped, gen, atol=1e-9)
    np.testing.assert_array_equal(_script().kernel_points(), gen)  # deterministic


def test_kernel_points_well_spread():
    kp = load_kernel_points(15)
    assert kp.shape == (15, 3)
    np.testing.assert_array_equal(kp[0], 0.0)
    norms = np.linalg.norm(kp, axis=1)
    assert norms.max() <= 1.0
    d = np.linalg.norm(kp[:, None] - kp[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    assert d.min() > 0.55  # 14 Thomson points on a 2/3 shell: min chord ~0.58
    # centred shell: the outer points balance out
    assert np.linalg.norm(kp[1:].mean(0)) < 0.05


def test_kernel_points_scaled_and_readonly_cache():
    a = load_kernel_points(15, 2.0)
    a[:] = 0  # a copy: the cache is not corrupted
    np.testing.assert_allclose(load_kernel_points(15, 2.0), 2.0 * load_kernel_points(15))


# ---------------------------------------------------------------------------------------------- values


def test_matches_loop_reference():
    pts = _cloud(30)
    q = pts[:8]
    nbrs = radius_neighbors(q, pts, 0.35, 10)
    assert bool((nbrs == 30).any())  # some padding is exercised
    kp = torch.from_numpy(load_kernel_points(15, 0.35))
    g = torch.Generator().manual_seed(1)
    f = torch.randn(30, 3, generator=g, dtype=torch.float64)
    w = torch.randn(15, 3, 4, generator=g, dtype=torch.float64)
    out = kernel_point_conv(f, q, pts, nbrs, kp, w, 0.25)
    torch.testing.assert_close(out, _reference(f, q, pts, nbrs, kp, w, 0.25))


def test_empty_neighbourhood_gives_zero():
    pts = _cloud(10)
    nbrs = torch.full((2, 4), 10, dtype=torch.long)
    conv = KPConv(2, 3, radius=0.3, sigma=0.2).double()
    out = conv(torch.randn(10, 2, dtype=torch.float64), pts[:2], pts, nbrs)
    torch.testing.assert_close(out, torch.zeros(2, 3, dtype=torch.float64))


def test_positive_count_mode_matches_valid_for_positive_features():
    pts = _cloud(40)
    nbrs = radius_neighbors(pts, pts, 0.3, 12)
    kp = torch.from_numpy(load_kernel_points(15, 0.3))
    w = torch.randn(15, 2, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    f = torch.rand(40, 2, dtype=torch.float64) + 0.1
    a = kernel_point_conv(f, pts, pts, nbrs, kp, w, 0.2)
    b = kernel_point_conv(f, pts, pts, nbrs, kp, w, 0.2, neighbor_count="positive")
    torch.testing.assert_close(a, b)
    c = kernel_point_conv(-f, pts, pts, nbrs, kp, w, 0.2, neighbor_count="positive")  # no positive neighbour: clamp to 1
    assert torch.isfinite(c).all()


def test_gradcheck_features_and_weights():
    pts = _cloud(12, seed=3)
    q = pts[:5]
    nbrs = radius_neighbors(q, pts, 0.5, 6)
    kp = torch.from_numpy(load_kernel_points(15, 0.5))
    g = torch.Generator().manual_seed(4)
    f = torch.randn(12, 2, generator=g, dtype=torch.float64, requires_grad=True)
    w = torch.randn(15, 2, 3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f, w: kernel_point_conv(f, q, pts, nbrs, kp, w, 0.4), (f, w))


def test_gradient_wrt_points_is_finite_with_coincident_points():
    pts = _cloud(12, seed=5).requires_grad_(True)
    nbrs = radius_neighbors(pts.detach(), pts.detach(), 0.5, 6)  # each point is its own neighbour (d = 0)
    conv = KPConv(2, 3, radius=0.5, sigma=0.4).double()
    conv(torch.ones(12, 2, dtype=torch.float64), pts, pts, nbrs).sum().backward()
    assert torch.isfinite(pts.grad).all()


def test_permutation_invariance():
    pts = _cloud(80, seed=6)
    g = torch.Generator().manual_seed(7)
    f = torch.randn(80, 3, generator=g, dtype=torch.float64)
    conv = KPConv(3, 5, radius=0.3, sigma=0.2).double()
    out = conv(f, pts, pts, radius_neighbors(pts, pts, 0.3, None))
    perm = torch.randperm(80, generator=g)
    pp = pts[perm]
    out_p = conv(f[perm], pp, pp, radius_neighbors(pp, pp, 0.3, None))
    torch.testing.assert_close(out_p, out[perm])


def test_translation_invariance():
    pts = _cloud(50, seed=8)
    f = torch.randn(50, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(9))
    nbrs = radius_neighbors(pts, pts, 0.3, 16)
    conv = KPConv(2, 4, radius=0.3, sigma=0.2).double()
    shift = torch.tensor([100.0, -250.0, 3.0], dtype=torch.float64)
    torch.testing.assert_close(conv(f, pts + shift, pts + shift, nbrs), conv(f, pts, pts, nbrs))


def test_module_dtypes_and_repr():
    conv = KPConv(4, 8, radius=0.3, sigma=0.2, bias=True)
    assert conv.weights.shape == (15, 4, 8) and conv.kernel_points.dtype == torch.float32
    pts = _cloud(20, dtype=torch.float32)
    out = conv(torch.rand(20, 4), pts, pts, radius_neighbors(pts, pts, 0.3, 8))
    assert out.dtype == torch.float32 and out.shape == (20, 8)
    assert "radius=0.3" in repr(conv)
    assert math.isclose(float(conv.kernel_points.norm(dim=1).max()), 0.2, rel_tol=1e-5)


# ---------------------------------------------------------------------------------------------- bad inputs


def _args(**over):
    pts = _cloud(10)
    a = dict(features=torch.ones(10, 2, dtype=torch.float64), query_points=pts[:3], support_points=pts,
             neighbors=torch.zeros(3, 4, dtype=torch.long), kernel_points=torch.from_numpy(load_kernel_points()),
             weights=torch.ones(15, 2, 3, dtype=torch.float64), sigma=0.2)
    a.update(over)
    return a


@pytest.mark.parametrize(
    ("over", "exc", "match"),
    [
        (dict(features=torch.ones(9, 2, dtype=torch.float64)), ValueError, "features must have shape"),
        (dict(query_points=torch.zeros(3, 2, dtype=torch.float64)), ValueError, "query_points must have shape"),
        (dict(support_points=torch.zeros(3, 10, dtype=torch.float64)), ValueError, "looks transposed"),
        (dict(neighbors=torch.zeros(3, 4)), TypeError, "int64"),
        (dict(neighbors=torch.full((3, 4), 11)), ValueError, r"\[0, 10\]"),
        (dict(neighbors=torch.full((3, 4), -1)), ValueError, r"\[0, 10\]"),
        (dict(neighbors=torch.zeros(2, 4, dtype=torch.long)), ValueError, "neighbors must have shape"),
        (dict(weights=torch.ones(15, 3, 3, dtype=torch.float64)), ValueError, "weights must have shape"),
        (dict(sigma=0.0), ValueError, "sigma"),
        (dict(sigma=float("nan")), ValueError, "sigma"),
        (dict(features=np.ones((10, 2))), TypeError, "features must be a torch.Tensor"),
        (dict(neighbor_count="nonzero"), ValueError, "neighbor_count"),
    ],
)
def test_bad_inputs(over, exc, match):
    a = _args(**over)
    with pytest.raises(exc, match=match):
        kernel_point_conv(**a)


def test_bad_module_params():
    with pytest.raises(ValueError, match="kernel_size must be one of"):
        KPConv(2, 3, kernel_size=7, radius=0.3, sigma=0.2)
    with pytest.raises(ValueError, match="radius"):
        KPConv(2, 3, radius=-1.0, sigma=0.2)
    with pytest.raises(ValueError, match="in_channels"):
        KPConv(0, 3, radius=0.3, sigma=0.2)
    with pytest.raises(TypeError, match="kernel_size must be an int"):
        load_kernel_points(15.0)


def test_script_check_mode(tmp_path, capsys):
    mod = _script()
    assert mod.main(["--check"]) == 0
    out = tmp_path / "kp.txt"
    assert mod.main(["--output", str(out)]) == 0
    np.testing.assert_allclose(np.loadtxt(out), load_kernel_points(15), atol=1e-12)
    out.write_text("0 0 0\n")
    assert mod.main(["--check", "--output", str(out)]) == 1


def test_kernel_influence_matches_direct_distances_and_is_reusable():
    from pcreg.nn.kpconv import kernel_influence
    from pcreg.ops import radius_neighbors

    g = torch.Generator().manual_seed(3)
    pts = torch.rand(200, 3, generator=g)
    nbrs = radius_neighbors(pts, pts, 0.25, 24)
    kp = torch.from_numpy(load_kernel_points(15, 0.25)).float()
    inf = kernel_influence(pts, pts, nbrs, kp, 0.2)
    valid = nbrs < len(pts)
    off = pts[torch.where(valid, nbrs, 0)] - pts[:, None]
    direct = (1 - (off[:, :, None] - kp).norm(dim=-1) / 0.2).clamp(min=0) * valid[..., None]
    assert inf.shape == (200, nbrs.shape[1], 15)
    torch.testing.assert_close(inf, direct, atol=1e-5, rtol=0)
    f, w = torch.randn(200, 5, generator=g), torch.randn(15, 5, 7, generator=g)
    torch.testing.assert_close(kernel_point_conv(f, pts, pts, nbrs, kp, w, 0.2, influence=inf),
                               kernel_point_conv(f, pts, pts, nbrs, kp, w, 0.2))
    with pytest.raises(ValueError, match=r"influence must have shape \(Nq, K, P\)"):
        kernel_point_conv(f, pts, pts, nbrs, kp, w, 0.2, influence=inf[:, :, :3])
    with pytest.raises(ValueError, match="neighbors must hold indices"):
        kernel_influence(pts, pts, nbrs + 1000, kp, 0.2)


def test_backbone_convolutions_that_share_an_influence_have_the_same_kernel():
    from pcreg.nn.backbone import KPConvFPN

    net = KPConvFPN.from_preset("cpu-small")
    pairs = [(net.stem_conv.conv, net.stem_res.conv.conv)]
    pairs += [(res1.conv.conv, res2.conv.conv) for _, res1, res2 in net.encoders]
    for a, b in pairs:
        assert a.sigma == b.sigma and torch.equal(a.kernel_points, b.kernel_points)


# ---------------------------------------------------------------------------------------------- authors' options


def _upstream_conv(features, queries, supports, neighbors, kp, weights, sigma, bias=None):
    """The authors' KPConv written out in plain torch: a far shadow point for the padding, influences from the
    differences, division by the neighbours whose feature row sums to > 0 (at least 1), then the bias."""
    sp = torch.cat([supports, supports.new_full((1, 3), 1e8)])
    fp = torch.cat([features, features.new_zeros((1, features.shape[1]))])
    off = sp[neighbors] - queries[:, None]
    h = torch.clamp(1 - torch.sqrt(((off[:, :, None, :] - kp) ** 2).sum(-1)) / sigma, min=0.0)  # (M, H, P)
    nf = fp[neighbors]
    out = torch.einsum("mhp,mhc,pcd->md", h, nf, weights)
    count = torch.clamp((nf.sum(-1) > 0).sum(-1), min=1)
    out = out / count[:, None]
    return out if bias is None else out + bias


def _mixed_sign_features(n, c, seed):
    """Random features whose row sums are at least 0.2 away from 0 (some rows negative)."""
    g = torch.Generator().manual_seed(seed)
    f = torch.randn(n, c, generator=g, dtype=torch.float64)
    s = f.sum(1)
    f[:, 0] += torch.where(s >= 0, 0.2, -0.2)  # moves every sum 0.2 away from 0
    assert bool((f.sum(1).abs() >= 0.2).all()) and bool((f.sum(1) < 0).any())
    return f


def test_positive_count_matches_upstream_formula_and_differs_from_valid():
    pts = _cloud(50, seed=10)
    q = pts[:20]
    nbrs = radius_neighbors(q, pts, 0.3, 12)
    kp = torch.from_numpy(load_kernel_points(15, 0.3))
    w = torch.randn(15, 3, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(11))
    f = _mixed_sign_features(50, 3, 12)
    got = kernel_point_conv(f, q, pts, nbrs, kp, w, 0.25, neighbor_count="positive", distance="direct")
    torch.testing.assert_close(got, _upstream_conv(f, q, pts, nbrs, kp, w, 0.25), rtol=1e-12, atol=1e-12)
    valid = kernel_point_conv(f, q, pts, nbrs, kp, w, 0.25)
    assert not torch.allclose(got, valid)  # rows with non-positive feature sums change the count
    torch.testing.assert_close(valid, _reference(f, q, pts, nbrs, kp, w, 0.25))  # the default is unchanged


def test_gradcheck_positive_count():
    pts = _cloud(14, seed=13)
    q = pts[:6]
    nbrs = radius_neighbors(q, pts, 0.5, 8)
    kp = torch.from_numpy(load_kernel_points(15, 0.5))
    f = _mixed_sign_features(14, 3, 14).requires_grad_(True)
    w = torch.randn(15, 3, 2, generator=torch.Generator().manual_seed(15), dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda f, w: kernel_point_conv(f, q, pts, nbrs, kp, w, 0.4, neighbor_count="positive"), (f, w))


def test_gradcheck_direct_distance_wrt_points():
    g = torch.Generator().manual_seed(16)
    sup = torch.rand(12, 3, generator=g, dtype=torch.float64, requires_grad=True)
    qry = (torch.rand(5, 3, generator=g, dtype=torch.float64) * 0.8 + 0.1).requires_grad_(True)
    nbrs = radius_neighbors(qry.detach(), sup.detach(), 0.6, 8)
    kp = random_kernel_points(15, 0.6, generator=g).double()  # no kernel point on a neighbour: differentiable
    f = torch.randn(12, 2, generator=g, dtype=torch.float64)
    w = torch.randn(15, 2, 3, generator=g, dtype=torch.float64)
    assert torch.autograd.gradcheck(
        lambda s, q: kernel_point_conv(f, q, s, nbrs, kp, w, 0.5, neighbor_count="positive", distance="direct"),
        (sup, qry))


def test_direct_distance_is_the_authors_expression_bit_for_bit():
    from pcreg.nn.kpconv import kernel_influence

    g = torch.Generator().manual_seed(17)
    pts = torch.rand(300, 3, generator=g)
    nbrs = radius_neighbors(pts, pts, 0.2, 20)
    kp = random_kernel_points(15, 0.2, generator=g)
    sp = torch.cat([pts, pts.new_full((1, 3), 1e8)])
    diff = (sp[nbrs] - pts[:, None]).unsqueeze(2) - kp
    expect = torch.clamp(1 - torch.sqrt(torch.sum(diff ** 2, dim=3)) / 0.15, min=0.0)
    assert torch.equal(kernel_influence(pts, pts, nbrs, kp, 0.15, distance="direct"), expect)
    expanded = kernel_influence(pts, pts, nbrs, kp, 0.15)
    torch.testing.assert_close(expanded, expect, atol=1e-3, rtol=0)  # the same function, other rounding


def test_module_options_state_dict_and_init():
    base = KPConv(4, 8, radius=0.3, sigma=0.2)
    assert list(base.state_dict()) == ["weights", "kernel_points"]  # unchanged by the new options' defaults
    assert list(KPConv(4, 8, radius=0.3, sigma=0.2, bias=True).state_dict()) == ["weights", "bias", "kernel_points"]
    # default init: uniform in +-sqrt(3 / C_in), a frozen copy of the rule
    torch.manual_seed(5)
    conv = KPConv(4, 8, radius=0.3, sigma=0.2)
    torch.manual_seed(5)
    expect = torch.empty(15, 4, 8).uniform_(-math.sqrt(3.0 / 4), math.sqrt(3.0 / 4))
    assert torch.equal(conv.weights.data, expect)
    # the authors' init: kaiming_uniform_(a=sqrt(5)) on (P, C_in, C_out), then the bias, bound 1/sqrt(C_in C_out)
    torch.manual_seed(6)
    conv = KPConv(4, 8, radius=0.3, sigma=0.2, bias=True, init="torch")
    torch.manual_seed(6)
    w = torch.empty(15, 4, 8)
    torch.nn.init.kaiming_uniform_(w, a=math.sqrt(5))
    b = torch.empty(8).uniform_(-1 / math.sqrt(32), 1 / math.sqrt(32))
    assert torch.equal(conv.weights.data, w) and torch.equal(conv.bias.data, b)
    assert float(conv.weights.data.abs().max()) <= 1 / math.sqrt(32)
    assert "init='torch'" in repr(conv) and "init" not in repr(base)


def test_random_kernel_points_law_and_reproducibility():
    g = torch.Generator().manual_seed(18)
    kp = random_kernel_points(15, 0.5, generator=g)
    # a plain re-draw: angle first, then the N(0, 0.01) noise on the unit disposition, scaled, turned about z
    g = torch.Generator().manual_seed(18)
    theta = float(torch.rand((), dtype=torch.float64, generator=g)) * 2 * math.pi
    noise = torch.randn(15, 3, dtype=torch.float64, generator=g).numpy()
    unit = (load_kernel_points(15) + 0.01 * noise) * 0.5
    rz = np.array([[math.cos(theta), -math.sin(theta), 0], [math.sin(theta), math.cos(theta), 0], [0, 0, 1]])
    np.testing.assert_allclose(kp.numpy(), (unit @ rz.T).astype(np.float32), rtol=0, atol=1e-7)
    assert kp.dtype == torch.float32
    # the module draws from the global generator, after its weights; each layer its own kernel
    torch.manual_seed(3)
    a, b = (KPConv(2, 2, radius=0.5, sigma=0.4, kernel_disposition="random") for _ in range(2))
    torch.manual_seed(3)
    a2 = KPConv(2, 2, radius=0.5, sigma=0.4, kernel_disposition="random")
    assert torch.equal(a.kernel_points, a2.kernel_points) and torch.equal(a.weights, a2.weights)
    assert not torch.equal(a.kernel_points, b.kernel_points) and not a.same_influence(b)
    assert list(a.state_dict()) == ["weights", "kernel_points"]
    fixed = KPConv(2, 2, radius=0.5, sigma=0.4)
    norms = a.kernel_points.norm(dim=1)
    assert float(norms[0]) < 0.05 and float((norms[1:] - 0.5 * 2 / 3).abs().max()) < 0.05
    torch.testing.assert_close(a.kernel_points[:, 2], fixed.kernel_points[:, 2], atol=0.05, rtol=0)  # z kept
    # a loaded checkpoint carries the kernel points
    fixed.load_state_dict(a.state_dict())
    assert torch.equal(fixed.kernel_points, a.kernel_points) and fixed.same_influence(a)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(neighbor_count="nonzero"), "neighbor_count must be one of"),
        (dict(init="kaiming"), "init must be one of"),
        (dict(distance="exact"), "distance must be one of"),
        (dict(kernel_disposition="jitter"), "kernel_disposition must be one of"),
    ],
)
def test_bad_module_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        KPConv(2, 3, radius=0.3, sigma=0.2, **kwargs)


def test_bad_functional_options():
    with pytest.raises(ValueError, match="distance must be one of"):
        kernel_point_conv(**_args(distance="cdist"))
    from pcreg.nn.kpconv import kernel_influence

    a = _args()
    with pytest.raises(ValueError, match="distance must be one of"):
        kernel_influence(a["query_points"], a["support_points"], a["neighbors"], a["kernel_points"], 0.2,
                         distance=None)
    with pytest.raises(TypeError, match="bias must be True or False"):
        KPConv(2, 3, radius=0.3, sigma=0.2, bias=1)
