"""Rigid KPConv: kernel-point data, a plain-loop reference, gradients, invariances, bad inputs, and the numba
backend against the torch one (values, gradients, gradcheck, thread-count independence, errors)."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from pcreg.nn.kpconv import KPConv, kernel_influence, kernel_point_conv, load_kernel_points, random_kernel_points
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


# ---------------------------------------------------------------------------------------------- numba backend

# numba vs torch: float32 sums in another order, so within a few float32 ulps of the magnitude
F32_TOL = dict(rtol=1e-5, atol=1e-5)
F64_TOL = dict(rtol=1e-10, atol=1e-12)


def _numba_case(nq=60, ns=80, k=14, c_in=5, c_out=4, seed=30, dtype=torch.float64, radius=0.3):
    """Queries among the supports' region, padded neighbourhoods (a few rows fully padded, one slot with padding
    before a valid index), mixed-sign features."""
    g = torch.Generator().manual_seed(seed)
    sup = torch.rand(ns, 3, generator=g, dtype=dtype)
    qry = torch.rand(nq, 3, generator=g, dtype=dtype)
    nbrs = radius_neighbors(qry, sup, radius, k)
    nbrs[:3] = ns  # empty neighbourhoods
    if nbrs.shape[1] > 1:
        row = int((nbrs[3:] < ns).sum(1).argmax()) + 3
        nbrs[row, 0], nbrs[row, -1] = ns, nbrs[row, 0].clone()  # padding not only at the end
    kp = torch.from_numpy(load_kernel_points(15, radius)).to(dtype)
    f = _mixed_sign_features(ns, c_in, seed + 1).to(dtype)
    w = torch.randn(15, c_in, c_out, generator=g, dtype=dtype)
    return f, qry, sup, nbrs, kp, w, 0.8 * radius


def _conv_and_grads(case, backend, influence_grad=False, **kw):
    f, q, s, nbrs, kp, w, sigma = case
    f = f.clone().requires_grad_(True)
    w = w.clone().requires_grad_(True)
    leaves = [f, w]
    if influence_grad:
        inf = kernel_influence(q, s, nbrs, kp, sigma).clone().requires_grad_(True)
        kw["influence"] = inf
        leaves.append(inf)
    out = kernel_point_conv(f, q, s, nbrs, kp, w, sigma, backend=backend, **kw)
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(99), dtype=out.dtype)
    return (out, *torch.autograd.grad(out, leaves, g))



@pytest.mark.parametrize("neighbor_count", ["valid", "positive"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("c_in", [1, 5, 37])
def test_numba_matches_torch_forward_and_gradients(neighbor_count, dtype, c_in):
    case = _numba_case(c_in=c_in, dtype=dtype)
    tol = F64_TOL if dtype == torch.float64 else F32_TOL
    ref = _conv_and_grads(case, "torch", neighbor_count=neighbor_count)
    got = _conv_and_grads(case, "numba", neighbor_count=neighbor_count)
    for a, b in zip(got, ref):
        assert a.dtype == dtype
        scale = float(b.detach().abs().max())
        torch.testing.assert_close(a / scale, b / scale, **tol)
    assert torch.equal(got[0][:3], torch.zeros_like(got[0][:3]))  # empty neighbourhoods give 0


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_numba_with_influence_passed_in_and_its_gradient(dtype):
    case = _numba_case(dtype=dtype, c_out=6)
    tol = F64_TOL if dtype == torch.float64 else F32_TOL
    ref = _conv_and_grads(case, "torch", influence_grad=True, neighbor_count="positive")
    got = _conv_and_grads(case, "numba", influence_grad=True, neighbor_count="positive")
    for a, b in zip(got, ref):
        scale = float(b.detach().abs().max())
        torch.testing.assert_close(a / scale, b / scale, **tol)
    nbrs = case[3]
    assert torch.equal(got[3][nbrs == case[2].shape[0]], torch.zeros_like(got[3][nbrs == case[2].shape[0]]))


def test_numba_matches_loop_reference_and_auto_uses_it():
    f, q, s, nbrs, kp, w, sigma = _numba_case(nq=10, ns=30, c_in=3, c_out=2)
    ref = _reference(f, q, s, nbrs, kp, w, sigma)
    torch.testing.assert_close(kernel_point_conv(f, q, s, nbrs, kp, w, sigma, backend="numba"), ref)
    auto = kernel_point_conv(f, q, s, nbrs, kp, w, sigma)
    assert torch.equal(auto, kernel_point_conv(f, q, s, nbrs, kp, w, sigma, backend="numba"))
    conv = KPConv(3, 2, radius=0.3, sigma=sigma, backend="numba").double()
    with torch.no_grad():
        conv.weights.copy_(w)
    assert torch.equal(conv(f, q, s, nbrs), kernel_point_conv(f, q, s, nbrs, conv.kernel_points, w, sigma,
                                                              backend="numba"))
    assert "backend='numba'" in repr(conv) and "backend" not in repr(KPConv(3, 2, radius=0.3, sigma=0.2))
    assert list(conv.state_dict()) == ["weights", "kernel_points"]


@pytest.mark.parametrize("distance", ["expanded", "direct"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_numba_influence_matches_torch(distance, dtype):
    f, q, s, nbrs, kp, w, sigma = _numba_case(nq=300, ns=400, k=24, dtype=dtype)
    ref = kernel_influence(q, s, nbrs, kp, sigma, distance=distance, backend="torch")
    got = kernel_influence(q, s, nbrs, kp, sigma, distance=distance, backend="numba")
    assert got.dtype == ref.dtype and got.shape == ref.shape
    # the numba square root is correctly rounded, torch's float32 one is not: a few ulps of 1
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-12 if dtype == torch.float64 else 2e-6)
    assert torch.equal(got[nbrs == s.shape[0]], torch.zeros_like(got[nbrs == s.shape[0]]))
    # the conv computing its own influence with numba agrees too, in both distance modes
    a = kernel_point_conv(f, q, s, nbrs, kp, w, sigma, distance=distance, backend="numba")
    b = kernel_point_conv(f, q, s, nbrs, kp, w, sigma, distance=distance, backend="torch")
    torch.testing.assert_close(a / b.abs().max(), b / b.abs().max(), **(F64_TOL if dtype == torch.float64 else F32_TOL))
    # auto keeps "direct" (the authors' rounding) on torch
    if distance == "direct":
        assert torch.equal(kernel_influence(q, s, nbrs, kp, sigma, distance=distance), ref)
    # NaN propagates as in torch; empty sizes work
    bad = s.clone()
    bad[int(nbrs[5, 0])] = float("nan")
    nan_t = kernel_influence(q, bad, nbrs, kp, sigma, distance=distance, backend="torch").isnan()
    assert nan_t.any() and torch.equal(kernel_influence(q, bad, nbrs, kp, sigma, distance=distance,
                                                        backend="numba").isnan(), nan_t)
    assert kernel_influence(q[:0], s, nbrs[:0], kp, sigma, backend="numba").shape == (0, nbrs.shape[1], 15)


def test_numba_mixed_dtypes_and_int32_neighbours():
    f, q, s, nbrs, kp, w, sigma = _numba_case(dtype=torch.float32)
    ref = kernel_point_conv(f, q.double(), s.double(), nbrs, kp, w.double(), sigma, backend="torch")
    got = kernel_point_conv(f, q.double(), s.double(), nbrs.int(), kp, w.double(), sigma, backend="numba")
    assert got.dtype == torch.float32
    torch.testing.assert_close(got / ref.abs().max(), ref / ref.abs().max(), **F32_TOL)


def test_numba_gradcheck_features_weights_influence():
    f, q, s, nbrs, kp, w, sigma = _numba_case(nq=7, ns=12, k=6, c_in=3, c_out=2, radius=0.5)
    inf = kernel_influence(q, s, nbrs, kp, sigma).requires_grad_(True)
    f.requires_grad_(True)
    w.requires_grad_(True)
    for mode in ("valid", "positive"):
        assert torch.autograd.gradcheck(
            lambda f, w, h: kernel_point_conv(f, q, s, nbrs, kp, w, sigma, neighbor_count=mode, influence=h,
                                              backend="numba"), (f, w, inf))
    f1 = f.detach()[:, :1].clone().requires_grad_(True)  # the one-channel kernels
    assert torch.autograd.gradcheck(
        lambda f, w: kernel_point_conv(f, q, s, nbrs, kp, w, sigma, backend="numba"), (f1, w.detach()[:, :1]))


def test_numba_gradcheck_points_through_the_torch_influence():
    g = torch.Generator().manual_seed(16)
    sup = torch.rand(12, 3, generator=g, dtype=torch.float64, requires_grad=True)
    qry = (torch.rand(5, 3, generator=g, dtype=torch.float64) * 0.8 + 0.1).requires_grad_(True)
    nbrs = radius_neighbors(qry.detach(), sup.detach(), 0.6, 8)
    kp = random_kernel_points(15, 0.6, generator=g).double()
    f = torch.randn(12, 2, generator=g, dtype=torch.float64)
    w = torch.randn(15, 2, 3, generator=g, dtype=torch.float64)
    assert torch.autograd.gradcheck(
        lambda s, q: kernel_point_conv(f, q, s, nbrs, kp, w, 0.5, distance="direct", backend="numba"), (sup, qry))


def test_numba_does_not_depend_on_the_thread_count():
    import numba

    # large enough for several query blocks and several feature-gradient chunks
    case = _numba_case(nq=4500, ns=3000, k=20, c_in=6, c_out=3, dtype=torch.float32, radius=0.08)
    results = []
    for threads in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
        old = numba.get_num_threads()
        numba.set_num_threads(threads)
        try:
            results.append(_conv_and_grads(case, "numba", influence_grad=True)
                           + (kernel_influence(*case[1:5], case[6], backend="numba"),))
        finally:
            numba.set_num_threads(old)
    for a, b in zip(*results):
        assert torch.equal(a, b)


def test_numba_degenerate_sizes():
    f, q, s, nbrs, kp, w, sigma = _numba_case()
    for sl in (slice(0, 0), slice(None)):
        a = kernel_point_conv(f, q[sl], s, nbrs[sl, :0], kp, w, sigma, backend="numba")  # K = 0: zeros
        assert torch.equal(a, torch.zeros(q[sl].shape[0], w.shape[2], dtype=f.dtype))
    empty = kernel_point_conv(f[:0], q, s[:0], torch.zeros(q.shape[0], 3, dtype=torch.long), kp, w, sigma,
                              backend="numba")  # no supports
    assert torch.equal(empty, torch.zeros(q.shape[0], w.shape[2], dtype=f.dtype))


def test_numba_custom_ops_registration():
    f, q, s, nbrs, kp, w, sigma = _numba_case(nq=20, ns=30, c_in=3)
    from pcreg.nn import kpconv as mod

    inf = kernel_influence(q, s, nbrs, kp, sigma).requires_grad_(True)
    counted = torch.ones(s.shape[0], dtype=torch.bool)
    torch.library.opcheck(mod._aggregate_op, (f.requires_grad_(True), nbrs, inf, counted))
    torch.library.opcheck(mod._influence_op, (q, s, nbrs, kp, sigma, True))


def test_auto_backend_choice():
    from pcreg.nn import kpconv as mod

    f, q, s, nbrs, kp, w, sigma = _numba_case()
    assert mod._conv_backend("auto", f, w, q, s, kp, None) == "numba"
    assert mod._conv_backend("auto", f.half(), w, q, s, kp, None) == "torch"
    qg = q.clone().requires_grad_(True)
    assert mod._conv_backend("auto", f, w, qg, s, kp, None) == "torch"  # gradients into the geometry
    assert mod._conv_backend("auto", f, w, qg, s, kp, torch.zeros(1)) == "numba"  # influence given
    with torch.no_grad():
        assert mod._conv_backend("auto", f, w, qg, s, kp, None) == "numba"
    assert mod._influence_backend("auto", q, s, kp, "expanded") == "numba"
    assert mod._influence_backend("auto", q, s, kp, "direct") == "torch"
    assert mod._influence_backend("auto", qg, s, kp, "expanded") == "torch"
    # auto with points that require grad still gives gradients (torch path)
    out = kernel_point_conv(f, qg, s, nbrs, kp, w, sigma)
    out.sum().backward()
    assert qg.grad is not None and torch.isfinite(qg.grad).all()


@pytest.mark.parametrize(
    ("over", "match"),
    [
        (dict(features=torch.ones(10, 2, dtype=torch.float16)), r"backend='numba'.*features float16.*backend='torch'"),
        (dict(weights=torch.ones(15, 2, 3, dtype=torch.long)), r"backend='numba'.*weights.*backend='torch'"),
        (dict(influence=torch.zeros(3, 4, 15, dtype=torch.long)), r"backend='numba'.*influence.*backend='torch'"),
    ],
)
def test_numba_bad_inputs(over, match):
    with pytest.raises(ValueError, match=match):
        kernel_point_conv(**_args(**over), backend="numba")


def test_bad_backend_values_and_numba_influence_errors():
    with pytest.raises(ValueError, match="backend must be one of"):
        kernel_point_conv(**_args(), backend="cuda")
    with pytest.raises(ValueError, match="backend must be one of"):
        KPConv(2, 3, radius=0.3, sigma=0.2, backend="fast")
    a = _args()
    geo = (a["query_points"], a["support_points"], a["neighbors"], a["kernel_points"])
    with pytest.raises(ValueError, match="backend must be one of"):
        kernel_influence(*geo, 0.2, backend=None)
    with pytest.raises(ValueError, match=r"backend='numba'.*query_points.*requires grad.*backend='torch'"):
        kernel_influence(geo[0].clone().requires_grad_(True), *geo[1:], 0.2, backend="numba")
    with pytest.raises(ValueError, match=r"backend='numba'.*support_points float16.*backend='torch'"):
        kernel_influence(geo[0], geo[1].half(), *geo[2:], 0.2, backend="numba")
