"""Tests of pcreg.nn.compatibility: the length-compatibility matrix and the outlier filter."""

from __future__ import annotations

import math

import pytest
import torch
from torch.autograd import gradcheck

from pcreg.geometry import random_rotation
from pcreg.nn.compatibility import CompatibilityGraphFilter, length_compatibility

D64 = torch.float64


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _corr(k=10, f=8, seed=0):
    g = _gen(seed)
    return (torch.randn(k, f, generator=g, dtype=D64), torch.rand(k, 3, generator=g, dtype=D64),
            torch.rand(k, 3, generator=g, dtype=D64))


def _filt(f=8, **kw):
    torch.manual_seed(0)
    kw = {"sigma": 0.1, "group_norm": 2, **kw}
    return CompatibilityGraphFilter(f, 8, **kw).double()


def test_beta_on_a_crafted_three_correspondence_case():
    p = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=D64)
    x = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1.05, 0]], dtype=D64) + 2.0
    beta = length_compatibility(p, x, 0.1)
    d13 = 1.05 - 1.0
    d23 = math.sqrt(1 + 1.05**2) - math.sqrt(2)
    expect = torch.tensor([[1, 1, 1 - d13**2 / 0.01],
                           [1, 1, 1 - d23**2 / 0.01],
                           [1 - d13**2 / 0.01, 1 - d23**2 / 0.01, 1]], dtype=D64)
    torch.testing.assert_close(beta, expect)
    assert beta[0, 2].item() == pytest.approx(0.75)
    # a gross outlier is incompatible with everything else
    x[2] = torch.tensor([5.0, 5, 5], dtype=D64)
    beta = length_compatibility(p, x, 0.1)
    assert beta[0, 2].item() == 0.0 and beta[1, 2].item() == 0.0 and beta[2, 2].item() == 1.0


def test_beta_is_invariant_to_rigid_motion_of_one_side():
    _, p, _ = _corr()
    R = torch.from_numpy(random_rotation(1))
    beta = length_compatibility(p, p @ R.T + 1.0, 0.1)
    torch.testing.assert_close(beta, torch.ones_like(beta), atol=1e-6, rtol=0)


def test_shapes_and_empty():
    filt = _filt()
    f, p, x = _corr()
    assert filt(f, p, x).shape == (10,)
    assert filt(f[:0], p[:0], x[:0]).shape == (0,)
    assert filt(f[:1], p[:1], x[:1]).shape == (1,)
    default = CompatibilityGraphFilter(sigma=0.1)
    assert default(torch.randn(5, 64), torch.rand(5, 3), torch.rand(5, 3)).shape == (5,)


@pytest.mark.parametrize("centering", ["row", "centroid", "none"])
def test_permutation_equivariance(centering):
    filt = _filt(centering=centering)
    f, p, x = _corr()
    out = filt(f, p, x)
    perm = torch.randperm(10, generator=_gen(4))
    torch.testing.assert_close(filt(f[perm], p[perm], x[perm]), out[perm])


def test_centering_modes():
    f, p, x = _corr()
    shift = torch.tensor([4.0, -1.0, 2.0], dtype=D64)
    cen = _filt(centering="centroid")
    torch.testing.assert_close(cen(f, p + shift, x - shift), cen(f, p, x))
    row = _filt(centering="row")
    # row centring subtracts the mean of each row's six numbers: a shift of every coordinate by the same
    # constant cancels, an anisotropic shift does not (CAST's quirk)
    torch.testing.assert_close(row(f, p + 3.0, x + 3.0), row(f, p, x))
    assert not torch.allclose(row(f, p + shift, x), row(f, p, x))


def test_centering_none_is_rigid_invariant():
    from pcreg.geometry import random_transform

    f, p, x = _corr()
    filt = _filt(centering="none")
    assert filt.input.in_features == f.shape[1]  # no coordinates in the input
    ta, tb = (torch.as_tensor(random_transform(rng=s), dtype=D64) for s in (1, 2))
    moved_p = p @ ta[:3, :3].T + ta[:3, 3]
    moved_x = x @ tb[:3, :3].T + tb[:3, 3]
    torch.testing.assert_close(filt(f, moved_p, moved_x), filt(f, p, x))


def test_compatibility_guides_the_attention():
    # with sigma tiny every off-diagonal beta is 0: the logits q.k * beta vanish except on the diagonal
    filt = _filt(num_layers=1, sigma=1e-9)
    f, p, x = _corr()
    out = filt(f, p, x)
    wide = _filt(num_layers=1, sigma=1e3)
    wide.load_state_dict(filt.state_dict())
    assert not torch.allclose(out, wide(f, p, x))


def test_gradcheck():
    filt = _filt(num_layers=2)
    f, p, x = _corr(k=4)
    args = [t.clone().requires_grad_(True) for t in (f, p, x)]
    assert gradcheck(lambda a: filt(a, p, x), args[:1], fast_mode=True)
    # beta is detached (as CAST); at a rigidly consistent set its derivative vanishes (quadratic in the length
    # difference), so the full gradient wrt the points is the analytic one there
    args[2] = (p + 0.5).clone().requires_grad_(True)
    assert gradcheck(filt, args, fast_mode=True)


def test_errors():
    filt = _filt()
    f, p, x = _corr()
    with pytest.raises(ValueError, match="features"):
        filt(f[:, :5], p, x)
    with pytest.raises(ValueError, match="target_points"):
        filt(f, p[:4], x)
    with pytest.raises(ValueError, match="source_points"):
        filt(f, p, x[:, :2])
    with pytest.raises(TypeError, match="features"):
        filt(f.long(), p, x)
    with pytest.raises(ValueError, match="centering"):
        CompatibilityGraphFilter(sigma=0.1, centering="mean")
    with pytest.raises(ValueError, match="sigma"):
        CompatibilityGraphFilter(sigma=-1.0)
    with pytest.raises(ValueError, match="group_norm"):
        CompatibilityGraphFilter(8, 10, sigma=0.1, group_norm=4)
    with pytest.raises(ValueError, match="sigma"):
        length_compatibility(p, x, 0.0)


# ---------------------------------------------------------------------------------------------------------------
# defaults frozen; CAST's code (the options unary_bias, detach_points)

# Keys and logits of a seeded CompatibilityGraphFilter(4, 4, num_layers=2, sigma=0.5, group_norm=2) on
# _corr(k=5, f=4), computed by the module as it was before the CAST options were added (float64, 17 digits).
_FROZEN_KEYS = [
    *(f"attentions.{i}.proj_{n}.{w}" for i in range(2) for n in ("k", "out", "q", "v") for w in ("bias", "weight")),
    "classifier.0.bias", "classifier.0.weight", "classifier.2.bias", "classifier.2.weight", "classifier.4.bias",
    "classifier.4.weight", "input.bias", "input.weight", "norms.0.bias", "norms.0.weight", "norms.1.bias",
    "norms.1.weight", "unaries.0.linear.weight", "unaries.0.norm.bias", "unaries.0.norm.weight",
    "unaries.1.linear.weight", "unaries.1.norm.bias", "unaries.1.norm.weight",
]
_FROZEN_LOGITS = [0.17452712013196908, 0.18891812791347667, 0.19378869683178862, 0.20609491577222294,
                  0.17483451908771347]


def _small(sigma=0.5, **kw):
    torch.manual_seed(0)
    return CompatibilityGraphFilter(4, 4, num_layers=2, sigma=sigma, group_norm=2, **kw).double()


@pytest.mark.parametrize("explicit", [False, True])
def test_default_matches_the_frozen_reference(explicit):
    filt = _small(**({"unary_bias": False, "detach_points": False} if explicit else {}))
    assert sorted(filt.state_dict()) == _FROZEN_KEYS
    # the tolerance only absorbs summation-order differences of BLAS builds
    torch.testing.assert_close(filt(*_corr(k=5, f=4)), torch.tensor(_FROZEN_LOGITS, dtype=D64), rtol=0, atol=1e-12)


def _cast_filter(filt, ref_keypts, src_keypts, corr_feat, bias, sigma_spat=None):
    """CAST's CompatibilityGraphEmbedding (inlier weights, after its sigmoid) from its semantics, ``filt``'s weights.

    ``sigma_spat``: CAST's frozen parameter (``torch.tensor(sigma).float()``, then the module's dtype); None uses
    ``filt.sigma`` as a Python float.
    """
    sigma = filt.sigma if sigma_spat is None else sigma_spat
    fn = torch.nn.functional
    geo = torch.cat([ref_keypts, src_keypts], dim=-1)
    geo = geo - geo.mean(-1, keepdim=True)
    feat = filt.input(torch.cat([corr_feat, geo], dim=-1))[None]  # (1, N, C)
    with torch.no_grad():
        beta = torch.cdist(ref_keypts, ref_keypts) - torch.cdist(src_keypts, src_keypts)
        beta = torch.clamp(1.0 - beta**2 / sigma**2, min=0)[None]
    for unary, att, norm in zip(filt.unaries, filt.attentions, filt.norms):
        y = fn.linear(feat, unary.linear.weight, unary.linear.bias if bias else None)  # CAST's UnaryBlock
        y = fn.group_norm(y.transpose(1, 2), unary.norm.num_groups, unary.norm.weight, unary.norm.bias, eps=1e-5)
        feat = fn.leaky_relu(y.transpose(1, 2), 0.1)
        q, k, v = att.proj_q(feat), att.proj_k(feat), att.proj_v(feat)  # one head (CAST's AttentionLayer)
        scores = beta * (torch.einsum("bnc,bmc->bnm", q, k) / feat.shape[-1] ** 0.5)
        hidden = att.proj_out(torch.softmax(scores, dim=-1) @ v)
        feat = norm(hidden + feat)
    feat = fn.normalize(feat, p=2, dim=-1)[0]
    return torch.sigmoid(filt.classifier(feat)).squeeze(-1)


def test_unary_bias_adds_the_biases_and_matches_cast():
    filt = _small(unary_bias=True)
    assert sorted(filt.state_dict()) == sorted([*_FROZEN_KEYS, "unaries.0.linear.bias", "unaries.1.linear.bias"])
    assert "unary_bias=True" in repr(filt)
    f, p, x = _corr(k=12, f=4, seed=2)
    with torch.no_grad():  # biases that GroupNorm does not remove (2 channels per group)
        filt.unaries[0].linear.bias.copy_(torch.tensor([0.5, -0.5, 0.2, 0.1], dtype=D64))
    torch.testing.assert_close(torch.sigmoid(filt(f, p, x)), _cast_filter(filt, p, x, f, True))
    plain = _small()
    plain.load_state_dict({k: v for k, v in filt.state_dict().items() if not k.endswith("linear.bias")})
    torch.testing.assert_close(torch.sigmoid(plain(f, p, x)), _cast_filter(plain, p, x, f, False))
    assert not torch.allclose(plain(f, p, x), filt(f, p, x))


def test_detach_points_stops_the_gradient_and_keeps_the_value():
    f, p, x = _corr(k=6, f=4, seed=3)
    out = {}
    for detach in (False, True):
        filt = _small(detach_points=detach)
        a, b, c = (t.clone().requires_grad_(True) for t in (f, p, x))
        y = filt(a, b, c)
        y.sum().backward()
        out[detach] = y.detach()
        assert a.grad is not None and bool(a.grad.abs().sum() > 0)
        if detach:
            assert b.grad is None and c.grad is None
        else:
            assert bool(b.grad.abs().sum() > 0) and bool(c.grad.abs().sum() > 0)
    torch.testing.assert_close(out[True], out[False], rtol=0, atol=0)
    assert "detach_points=True" in repr(_small(detach_points=True))


@pytest.mark.parametrize("dtype", [torch.float32, D64])
def test_all_cast_options_match_cast_exactly(dtype):
    filt = _small(sigma=0.1, unary_bias=True, detach_points=True, sigma_as_parameter=True).to(dtype)
    assert sorted(filt.state_dict()) == sorted([*_FROZEN_KEYS, "unaries.0.linear.bias", "unaries.1.linear.bias",
                                                "sigma_spat"])
    spat = filt.sigma_spat
    assert not spat.requires_grad and spat.dtype == dtype and "sigma_as_parameter=True" in repr(filt)
    assert spat.item() == torch.tensor(0.1, dtype=torch.float32).item() != 0.1  # created in float32, as CAST
    f, p, x = (t.to(dtype) for t in _corr(k=30, f=4, seed=5))
    x = p @ torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=dtype) + 0.2  # a rigid motion, then noise
    x = x + 0.03 * torch.randn(30, 3, generator=_gen(6), dtype=D64).to(dtype)
    expect = _cast_filter(filt, p, x, f, True, torch.tensor(0.1).float().to(dtype))
    tol = {"rtol": 0, "atol": 1e-6 if dtype == torch.float32 else 1e-14}
    torch.testing.assert_close(torch.sigmoid(filt(f, p, x)), expect, **tol)
    # the float32-rounded sigma is what CAST divides by: a Python-float sigma is (slightly) another function
    assert (torch.tensor(0.1, dtype=torch.float32) ** 2).item() != torch.tensor(0.01, dtype=torch.float32).item()
    if dtype == D64:
        plain = _small(sigma=0.1, unary_bias=True)
        plain.load_state_dict({k: v for k, v in filt.state_dict().items() if k != "sigma_spat"})
        torch.testing.assert_close(torch.sigmoid(plain(f, p, x)), _cast_filter(plain, p, x, f, True), **tol)
        assert not torch.equal(plain(f, p, x), filt(f, p, x))


def test_sigma_as_parameter_loads_from_the_state_dict():
    filt = _small(sigma=0.1, sigma_as_parameter=True)
    f, p, x = _corr(k=8, f=4, seed=7)
    sd = filt.state_dict()
    sd["sigma_spat"] = torch.tensor(0.5, dtype=D64)
    filt.load_state_dict(sd)  # as in CAST, a checkpoint's value replaces the configured one
    torch.testing.assert_close(torch.sigmoid(filt(f, p, x)), _cast_filter(filt, p, x, f, False, filt.sigma_spat))
    other = _small(sigma=0.5)
    other.load_state_dict({k: v for k, v in sd.items() if k != "sigma_spat"})
    torch.testing.assert_close(filt(f, p, x), other(f, p, x))


def test_unary_bias_gradcheck():
    filt = _small(unary_bias=True)
    f, p, x = _corr(k=4, f=4, seed=4)
    params = dict(filt.named_parameters())
    names = ["unaries.0.linear.bias", "unaries.1.linear.bias"]

    def fn(b0, b1, feats):
        return torch.func.functional_call(filt, {**params, names[0]: b0, names[1]: b1}, (feats, p, x))

    args = [t.detach().clone().requires_grad_(True) for t in (params[names[0]], params[names[1]], f)]
    assert gradcheck(fn, args, fast_mode=True)


def test_option_errors():
    with pytest.raises(TypeError, match="unary_bias"):
        CompatibilityGraphFilter(sigma=0.1, unary_bias=1)
    with pytest.raises(TypeError, match="detach_points"):
        CompatibilityGraphFilter(sigma=0.1, detach_points="no")
    with pytest.raises(TypeError, match="sigma_as_parameter"):
        CompatibilityGraphFilter(sigma=0.1, sigma_as_parameter=None)
