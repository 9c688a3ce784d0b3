"""Selective scan: numba backend vs the reference loop, gradients, stress inputs, determinism, FLOPs, errors."""

from __future__ import annotations

import itertools

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from pcreg._numba import num_threads
from pcreg.nn import _scan_kernels
from pcreg.nn.scan import scan_backward_flops, scan_flops, selective_scan, selective_scan_ref

NAMES = ("u", "delta", "A", "B", "C", "D", "z", "delta_bias")


@pytest.fixture(autouse=True)
def small_chunk(monkeypatch):
    """A tiny checkpoint interval so short sequences cross several chunks (and end inside one)."""
    monkeypatch.setattr(_scan_kernels, "CHUNK", 4)


def make(b=2, d=4, n=3, l=13, groups=None, dtype=torch.float64, seed=0, flags=(True, True, True)):
    """Random inputs as a dict; flags = (use D, use z, use delta_bias)."""
    g = torch.Generator().manual_seed(seed)

    def r(*s):
        return torch.randn(*s, generator=g, dtype=torch.float64).to(dtype)

    bc = (b, n, l) if groups is None else (b, groups, n, l)
    x = {
        "u": r(b, d, l),
        "delta": r(b, d, l) * 0.5,
        "A": -(torch.rand(d, n, generator=g, dtype=torch.float64) + 0.2).to(dtype),
        "B": r(*bc),
        "C": r(*bc),
        "D": r(d) if flags[0] else None,
        "z": r(b, d, l) if flags[1] else None,
        "delta_bias": r(d) * 0.3 if flags[2] else None,
    }
    return x


def run(x, backend, softplus=True, last=True, seed=1):
    """Forward + backward of a random linear loss on out (and last_state); returns (out, last, grads)."""
    leaves = {k: (v.detach().clone().requires_grad_() if v is not None else None) for k, v in x.items()}
    res = selective_scan(**leaves, delta_softplus=softplus, return_last_state=last, backend=backend)
    out, h = res if last else (res, None)
    g = torch.Generator().manual_seed(seed)
    loss = (out * torch.randn(out.shape, generator=g, dtype=out.dtype)).sum()
    if h is not None:
        loss = loss + (h * torch.randn(h.shape, generator=g, dtype=torch.float64).to(h.dtype)).sum()
    loss.backward()
    grads = {k: v.grad for k, v in leaves.items() if v is not None}
    return out.detach(), None if h is None else h.detach(), grads


def assert_close(a, b, tol, rel=False, what=""):
    assert torch.isfinite(a).all(), f"{what}: non-finite"
    err = (a.double() - b.double()).norm()
    scale = b.double().norm() if rel else 1.0
    assert err <= tol * max(float(scale), 1e-30) or err <= tol, f"{what}: error {float(err)} (scale {float(scale)})"


def compare(x, softplus=True, last=True, dtype=torch.float64):
    tol, rel = (1e-10, False) if dtype == torch.float64 else (1e-5, True)
    o1, h1, g1 = run(x, "numba", softplus, last)
    o0, h0, g0 = run(x, "reference", softplus, last)
    assert o1.dtype == x["u"].dtype and o1.shape == x["u"].shape
    assert_close(o1, o0, tol, rel, "out")
    if last:
        assert h1.shape == (x["u"].shape[0], x["u"].shape[1], x["A"].shape[1])
        assert_close(h1, h0, tol, rel, "last_state")
    assert set(g1) == set(g0)
    for k in g0:
        assert g1[k].shape == x[k].shape, k
        assert_close(g1[k], g0[k], tol, rel, f"grad {k}")


@pytest.mark.parametrize("groups", [None, 2])
@pytest.mark.parametrize("flags", list(itertools.product([False, True], repeat=3)))
def test_numba_matches_reference_all_flags_fp64(flags, groups):
    x = make(groups=groups, flags=flags)
    for softplus, last in itertools.product([False, True], repeat=2):
        compare(x, softplus, last)


@pytest.mark.parametrize("groups", [None, 4])
def test_numba_matches_reference_fp32(groups):
    compare(make(b=2, d=8, n=4, l=41, groups=groups, dtype=torch.float32), dtype=torch.float32)
    compare(make(b=1, d=8, n=4, l=9, groups=groups, dtype=torch.float32, flags=(False,) * 3), False, False, torch.float32)


def test_fixed_b_and_c():
    x = make(flags=(True, True, True))
    g = torch.Generator().manual_seed(3)
    x["B"] = torch.randn(4, 3, generator=g, dtype=torch.float64)
    compare(x)
    x["C"] = torch.randn(4, 3, generator=g, dtype=torch.float64)
    compare(x)


@pytest.mark.parametrize("l", [1, 9, 37])
@pytest.mark.parametrize("groups", [None, 3])
def test_gradcheck(l, groups):
    for flags, softplus in [((True, True, True), True), ((False, False, False), False), ((True, False, True), True)]:
        x = make(b=2, d=3, n=2, l=l, groups=groups, flags=flags, seed=l)
        keys = [k for k in NAMES if x[k] is not None]
        leaves = [x[k].clone().requires_grad_() for k in keys]

        def f(*args):
            kw = dict(zip(keys, args))
            out, h = selective_scan(**kw, delta_softplus=softplus, return_last_state=True, backend="numba")
            return out, h

        assert torch.autograd.gradcheck(f, leaves, fast_mode=True)


def test_stress_inputs_no_nan():
    x = make(b=2, d=4, n=3, l=23)
    x["delta"] = x["delta"] * 40.0 + 10.0  # softplus inputs well above 20
    x["A"] = x["A"] * 100.0  # |delta * A| > 100: abar underflows
    compare(x)
    o, h, g = run(x, "numba")
    assert torch.isfinite(o).all() and all(torch.isfinite(v).all() for v in g.values())
    x32 = {k: v.float() for k, v in x.items()}
    o, h, g = run(x32, "numba")
    assert torch.isfinite(o).all() and all(torch.isfinite(v).all() for v in g.values())


def test_length_one_and_long_chunks(monkeypatch):
    compare(make(l=1))
    monkeypatch.setattr(_scan_kernels, "CHUNK", 512)
    compare(make(b=1, d=2, n=2, l=1100))  # several real chunks, the last one partial


def test_non_contiguous_inputs():
    x = make(b=2, d=4, n=3, l=10)
    x = {k: (v.transpose(-1, 0).contiguous().transpose(-1, 0) if v is not None and v.ndim > 1 else v) for k, v in x.items()}
    assert not x["u"].is_contiguous()
    x["D"] = torch.randn(8, dtype=torch.float64)[::2]
    compare(x)


def test_identical_across_thread_counts():
    x = make(b=2, d=24, n=4, l=30, groups=2)
    with num_threads(1):
        a = run(x, "numba")
    with num_threads(2):
        b = run(x, "numba")
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert all(torch.equal(a[2][k], b[2][k]) for k in a[2])


def test_mixed_dtypes_cast_back():
    x = make(dtype=torch.float32)
    x["A"] = x["A"].double()
    o, h, g = run(x, "numba")
    assert o.dtype == torch.float32 and g["u"].dtype == torch.float32 and g["A"].dtype == torch.float64


def test_auto_picks_numba_and_reference_for_half():
    x = make(dtype=torch.float32)
    auto = selective_scan(**x, delta_softplus=True)
    assert torch.equal(auto, selective_scan(**x, delta_softplus=True, backend="numba"))
    xb = {k: (v.bfloat16() if k == "u" else v) for k, v in x.items()}
    out = selective_scan(**xb, delta_softplus=True)
    assert out.dtype == torch.bfloat16
    with pytest.raises(ValueError, match="float32 or float64"):
        selective_scan(**xb, backend="numba")


def test_flop_counter_sees_custom_op():
    x = make(b=1, d=4, n=3, l=11)
    leaves = {k: v.clone().requires_grad_() for k, v in x.items()}
    with FlopCounterMode(display=False) as fc:
        out = selective_scan(**leaves, delta_softplus=True, backend="numba")
        out.sum().backward()
    counts = {str(k): v for k, v in fc.get_flop_counts()["Global"].items()}
    assert counts["pcreg.selective_scan_fwd"] == scan_flops(1, 4, 11, 3) == 9 * 4 * 11 * 3 + 3 * 4 * 11
    assert counts["pcreg.selective_scan_bwd"] == scan_backward_flops(1, 4, 11, 3)


def test_bad_inputs():
    x = make()
    with pytest.raises(ValueError, match="backend must be one of"):
        selective_scan(**x, backend="triton")
    with pytest.raises(ValueError, match="delta must have the shape of u"):
        selective_scan(**{**x, "delta": x["delta"][..., :-1]})
    with pytest.raises(ValueError, match="A must have shape"):
        selective_scan(**{**x, "A": x["A"][:-1]})
    with pytest.raises(ValueError, match="B must have shape"):
        selective_scan(**{**x, "B": x["B"][..., :-1]})
    with pytest.raises(ValueError, match="C has 3 groups"):
        selective_scan(**{**x, "C": torch.zeros(2, 3, 3, 13, dtype=torch.float64)})
    with pytest.raises(ValueError, match="D must have shape"):
        selective_scan(**{**x, "D": torch.zeros(5, dtype=torch.float64)})
    with pytest.raises(ValueError, match="u must have shape"):
        selective_scan(**{**x, "u": x["u"][0]})
    for backend in ("auto", "reference"):
        with pytest.raises(TypeError, match="delta_softplus must be True or False"):
            selective_scan(**x, delta_softplus="no", backend=backend)
        with pytest.raises(TypeError, match="return_last_state must be True or False"):
            selective_scan(**x, return_last_state=1, backend=backend)
    with pytest.raises(TypeError, match="floating-point"):
        selective_scan(**{**x, "u": x["u"].long()})
    with pytest.raises(TypeError, match="complex"):
        selective_scan(**{**x, "A": x["A"].to(torch.complex128)})
    with pytest.raises(TypeError, match="torch.Tensor"):
        selective_scan(**{**x, "u": x["u"].numpy()})
    with pytest.raises(ValueError, match="one device"):
        selective_scan(**{**x, "A": x["A"].to("meta")})
    with pytest.raises(ValueError, match="mamba_ssm"):
        selective_scan(**x, backend="cuda")
    with pytest.raises(ValueError, match="u must have length"):
        selective_scan_ref(**{k: (v[..., :0] if k in ("u", "delta", "z", "B", "C") else v) for k, v in x.items()})


def test_mixed_b_c_kinds():
    x = make(d=6, groups=3)
    g = torch.Generator().manual_seed(4)
    x["C"] = torch.randn(2, 2, 3, 13, generator=g, dtype=torch.float64)  # 2 groups vs 3 groups
    compare(x)
    x["C"] = torch.randn(2, 3, 13, generator=g, dtype=torch.float64)  # variable vs grouped
    compare(x)


def test_fast_exp_and_log1p_accuracy():
    """The float32 path's polynomial exp and log1p against numpy, over the ranges that occur."""
    import numba
    import numpy as np

    @numba.njit
    def ev(x, which):
        o = np.empty(x.size)
        for i in range(x.size):
            o[i] = _scan_kernels._exp_poly(x[i]) if which == 0 else _scan_kernels._log1p_unit(x[i])
        return o

    # exp(δA) with δA <= 0 (and positive arguments up to expf's overflow), as float32 values
    x = np.concatenate([np.linspace(-103.9, 0.0, 400_001), np.linspace(0.0, 88.7, 40_001)]).astype(np.float32)
    x = x.astype(np.float64)
    ref = np.exp(x)
    assert np.max(np.abs(ev(x, 0) - ref) / ref) < 2.5e-9  # < 0.05 float32 ulp
    special = np.array([np.nan, -np.inf, np.inf, -104.0, -1e30, 88.8, 1e30, 0.0])
    got = ev(special, 0)
    assert np.isnan(got[0]) and list(got[1:]) == [0.0, np.inf, 0.0, 0.0, np.inf, np.inf, 1.0]
    e = np.concatenate([np.linspace(0.0, 1.0, 100_001), np.logspace(-300, 0, 1001)])
    ref = np.log1p(e)
    got = ev(e, 1)
    assert got[0] == 0.0 and np.max(np.abs(got[1:] - ref[1:]) / ref[1:]) < 1e-11
