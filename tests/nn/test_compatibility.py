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


@pytest.mark.parametrize("centering", ["row", "centroid"])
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
