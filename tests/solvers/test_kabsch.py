"""kabsch: exactness, equivariance, permutation and weight properties, batching, torch parity, gradients, errors."""

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from pcreg.exceptions import DegenerateInputError
from pcreg.geometry import apply_transform, compose, invert_transform, random_transform, rotation_angle
from pcreg.solvers import kabsch

torch = pytest.importorskip("torch")

SEEDS = st.integers(0, 2**32 - 1)


def well_spread(x):
    s = np.linalg.svd(x - x.mean(axis=0), compute_uv=False)
    return s[1] > 1e-2 * s[0]


def reference_kabsch(src, tgt, w):
    """Plain weighted Kabsch (Umeyama without scale), written independently of the module."""
    w = w / w.sum()
    cs, ct = w @ src, w @ tgt
    H = (src - cs).T @ np.diag(w) @ (tgt - ct)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, ct - R @ cs
    return T


@settings(max_examples=60, deadline=None)
@given(SEEDS, st.integers(3, 60), st.booleans())
def test_exact_recovery_noise_free(seed, n, planar):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(n, 3)) * rng.uniform(0.1, 10)
    if planar:  # rank-2 covariance: the reflection fix decides the answer
        src[:, 2] = 0.0
    assume(well_spread(src))
    T = random_transform(rng=rng, max_translation=10.0)
    est = kabsch(src, apply_transform(src, T))
    assert est.dtype == np.float64 and est.shape == (4, 4)
    np.testing.assert_allclose(est, T, atol=1e-10)
    assert np.linalg.det(est[:3, :3]) == pytest.approx(1.0)


def test_matches_reference_on_noisy_weighted_data():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(40, 3))
    tgt = apply_transform(src, random_transform(rng=1)) + 0.1 * rng.normal(size=(40, 3))
    w = rng.uniform(0, 2, size=40)
    np.testing.assert_allclose(kabsch(src, tgt, w), reference_kabsch(src, tgt, w), atol=1e-12)


def test_reflected_target_still_gives_a_rotation():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(30, 3))
    est = kabsch(src, src * [1.0, 1.0, -1.0])
    assert np.linalg.det(est[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(est[:3, :3] @ est[:3, :3].T, np.eye(3), atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(SEEDS)
def test_equivariance(seed):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(25, 3))
    tgt = apply_transform(src, random_transform(rng=rng)) + 0.05 * rng.normal(size=(25, 3))
    w = rng.uniform(0.1, 1.0, size=25)
    A, B = random_transform(rng=rng, max_translation=5.0), random_transform(rng=rng, max_translation=5.0)
    T = kabsch(src, tgt, w)
    T2 = kabsch(apply_transform(src, A), apply_transform(tgt, B), w)
    np.testing.assert_allclose(T2, compose(B, T, invert_transform(A)), atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(SEEDS)
def test_permutation_invariance_and_weight_scale(seed):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(20, 3))
    tgt = apply_transform(src, random_transform(rng=rng)) + 0.1 * rng.normal(size=(20, 3))
    w = rng.uniform(0.1, 1.0, size=20)
    perm = rng.permutation(20)
    T = kabsch(src, tgt, w)
    np.testing.assert_allclose(kabsch(src[perm], tgt[perm], w[perm]), T, atol=1e-10)
    np.testing.assert_allclose(kabsch(src, tgt, 7.5 * w), T, atol=1e-10)


@settings(max_examples=30, deadline=None)
@given(SEEDS)
def test_zero_weights_drop_points(seed):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(20, 3))
    tgt = apply_transform(src, random_transform(rng=rng)) + 0.1 * rng.normal(size=(20, 3))
    tgt[:5] += 100.0  # wild outliers, weighted out
    w = rng.uniform(0.1, 1.0, size=20)
    w[:5] = 0.0
    np.testing.assert_allclose(kabsch(src, tgt, w), kabsch(src[5:], tgt[5:], w[5:]), atol=1e-10)


def test_batched_equals_loop_and_weight_broadcast():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(4, 15, 3))
    tgt = apply_transform(src, random_transform(rng=1, size=4)) + 0.05 * rng.normal(size=(4, 15, 3))
    w = rng.uniform(0.1, 1.0, size=(4, 15))
    out = kabsch(src, tgt, w)
    assert out.shape == (4, 4, 4)
    for b in range(4):
        np.testing.assert_allclose(out[b], kabsch(src[b], tgt[b], w[b]), atol=1e-12)
    shared = kabsch(src, tgt, w[0])
    for b in range(4):
        np.testing.assert_allclose(shared[b], kabsch(src[b], tgt[b], w[0]), atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_torch_matches_numpy(dtype):
    rng = np.random.default_rng(0)
    src = rng.normal(size=(3, 30, 3))
    tgt = apply_transform(src, random_transform(rng=1, size=3)) + 0.05 * rng.normal(size=(3, 30, 3))
    w = rng.uniform(0.0, 1.0, size=(3, 30))
    ref = kabsch(src, tgt, w)
    out = kabsch(torch.as_tensor(src, dtype=dtype), torch.as_tensor(tgt, dtype=dtype), torch.as_tensor(w, dtype=dtype))
    assert isinstance(out, torch.Tensor) and out.dtype == dtype and out.shape == (3, 4, 4)
    np.testing.assert_allclose(out.numpy(), ref, atol=1e-12 if dtype == torch.float64 else 1e-5)
    # mixed kinds: a numpy target with tensor source gives a tensor
    single = kabsch(torch.as_tensor(src[0], dtype=dtype), tgt[0])
    np.testing.assert_allclose(single.numpy(), kabsch(src[0], tgt[0]), atol=1e-5)


def test_gradcheck_wrt_source_target_weights():
    from torch.autograd import gradcheck

    rng = np.random.default_rng(0)
    f64 = dict(dtype=torch.float64)
    src = torch.tensor(rng.normal(size=(8, 3)), requires_grad=True, **f64)
    tgt_np = apply_transform(src.detach().numpy(), random_transform(rng=1)) + 0.1 * rng.normal(size=(8, 3))
    tgt = torch.tensor(tgt_np, requires_grad=True, **f64)
    w = torch.tensor(rng.uniform(0.5, 1.5, size=8), requires_grad=True, **f64)
    assert gradcheck(kabsch, (src, tgt, w))
    # batched, weights broadcast
    sb = torch.tensor(rng.normal(size=(2, 6, 3)), requires_grad=True, **f64)
    tb = torch.tensor(rng.normal(size=(2, 6, 3)), requires_grad=True, **f64)
    assert gradcheck(lambda a, b: kabsch(a, b), (sb, tb))


def test_gradient_trains_a_weight_towards_inliers():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3))
    T = random_transform(rng=1, max_angle=30.0)
    tgt = apply_transform(src, T)
    tgt[0] += 3.0  # one outlier
    logits = torch.zeros(20, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.SGD([logits], lr=5.0)
    for _ in range(30):
        est = kabsch(torch.as_tensor(src), torch.as_tensor(tgt), torch.sigmoid(logits))
        loss = ((est - torch.as_tensor(T)) ** 2).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert logits[0] < logits[1:].min()
    assert rotation_angle(est.detach().numpy()[:3, :3] @ T[:3, :3].T) < 1.0


# ---------------------------------------------------------------------------------------------- errors


def test_degenerate_inputs_raise():
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0]) + 0.5
    with pytest.raises(DegenerateInputError, match="source points are collinear"):
        kabsch(line, line)
    with pytest.raises(ValueError, match="collinear"):  # DegenerateInputError is a ValueError
        kabsch(line, line)
    same = np.tile([[1.0, 2.0, 3.0]], (6, 1))
    with pytest.raises(DegenerateInputError, match="source points are coincident"):
        kabsch(same, same)
    rng = np.random.default_rng(0)
    good = rng.normal(size=(5, 3))
    with pytest.raises(DegenerateInputError, match="target points are collinear"):
        kabsch(good, line)
    # zero weights can make a cloud degenerate: only 3 collinear points keep weight
    pts = np.concatenate([line[:3], good[:2]])
    with pytest.raises(DegenerateInputError, match="collinear"):
        kabsch(pts, pts, np.array([1.0, 1.0, 1.0, 0.0, 0.0]))
    batch = np.stack([good, line, good])
    with pytest.raises(DegenerateInputError, match=r"source\[1\] points are collinear"):
        kabsch(batch, batch)
    with pytest.raises(DegenerateInputError, match=r"source\[1\]"):
        kabsch(torch.as_tensor(batch), torch.as_tensor(batch))


def test_float32_collinear_points_are_degenerate():
    line = (np.outer(np.linspace(-1, 1, 10), [1.0, 2.0, 3.0]) + 0.3).astype(np.float32)
    with pytest.raises(DegenerateInputError, match="collinear"):
        kabsch(torch.as_tensor(line), torch.as_tensor(line))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(source=np.zeros((2, 3)), target=np.zeros((2, 3))), "source has only 2 point"),
        (dict(source=np.zeros((0, 3)), target=np.zeros((0, 3))), "source has no points"),
        (dict(target=np.zeros((9, 3))), "same shape"),
        (dict(target=np.zeros((2, 10, 3))), "same shape"),
        (dict(source=np.zeros((3, 10))), "looks transposed"),
        (dict(source=np.full((10, 3), np.nan)), "source contains 30 NaN"),
        (dict(target=np.full((10, 3), np.inf)), "target contains 30 NaN or infinite"),
        (dict(weights=-np.ones(10)), "weights must be non-negative"),
        (dict(weights=np.full(10, np.nan)), "weights contains 10 NaN"),
        (dict(weights=np.ones(9)), r"weights must have one entry per point \(10\)"),
        (dict(weights=np.ones((2, 10))), r"weights must have shape \(10,\)"),
        (dict(weights=np.zeros(10)), "weights has 0 non-zero entries"),
        (dict(weights=np.r_[1.0, 1.0, np.zeros(8)]), "weights has 2 non-zero entries; at least 3"),
    ],
)
def test_bad_inputs_name_the_argument(kwargs, match):
    rng = np.random.default_rng(0)
    args = dict(source=rng.normal(size=(10, 3)), target=rng.normal(size=(10, 3)), weights=None)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        kabsch(**args)


def test_bad_dtypes_raise_type_errors():
    with pytest.raises(TypeError, match="source must hold numbers"):
        kabsch(np.array([["a", "b", "c"]] * 3), np.zeros((3, 3)))
    with pytest.raises(TypeError, match="target must be a numpy array"):
        kabsch(np.zeros((3, 3)), None)
    with pytest.raises(TypeError, match="weights must be real-valued"):
        kabsch(np.eye(3), np.eye(3), np.array([1j, 1, 1]))


def test_batched_weight_support_names_the_item():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(3, 6, 3))
    w = np.ones((3, 6))
    w[2, :4] = 0.0
    with pytest.raises(ValueError, match=r"weights\[2\] has 2 non-zero"):
        kabsch(src, src, w)


def test_integer_input_is_accepted():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3]])
    np.testing.assert_allclose(kabsch(pts, pts + 1), np.r_[np.c_[np.eye(3), np.ones(3)], [[0, 0, 0, 1]]], atol=1e-12)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_devices_must_match():
    with pytest.raises(ValueError, match="one device"):
        kabsch(torch.zeros(5, 3, device="cuda"), torch.zeros(5, 3))


def test_weight_eps_is_the_authors_weighted_svd_and_orthogonalize_changes_nothing_but_rounding():
    """weights / (sum + eps) used as they are (CAST's weighted_svd), checked against the formula written out."""
    import torch

    rng = np.random.default_rng(3)
    src = rng.normal(size=(40, 3))
    T = random_transform(rng=4)
    tgt = apply_transform(src, T) + rng.normal(0, 0.01, (40, 3))
    w = rng.random(40)
    ww = w / (w.sum() + 1e-5)
    cs, ct = ww @ src, ww @ tgt
    U, _, Vt = np.linalg.svd((src - cs).T @ (ww[:, None] * (tgt - ct)))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    expected = np.eye(4)
    expected[:3, :3], expected[:3, 3] = R, ct - R @ cs
    got = kabsch(src, tgt, w, weight_eps=1e-5)
    np.testing.assert_allclose(got, expected, atol=1e-12)
    assert np.abs(got - kabsch(src, tgt, w)).max() > 1e-9  # the shrunk centroids move the translation
    both = kabsch(src, tgt, w, weight_eps=1e-5, orthogonalize=True)
    np.testing.assert_allclose(both, got, atol=1e-12)
    t = kabsch(torch.tensor(src), torch.tensor(tgt), torch.tensor(w), weight_eps=1e-5, orthogonalize=True)
    np.testing.assert_allclose(t.numpy(), both, atol=1e-12)
    with pytest.raises(ValueError, match="weight_eps"):
        kabsch(src, tgt, w, weight_eps=-1.0)
    with pytest.raises(TypeError, match="orthogonalize"):
        kabsch(src, tgt, w, orthogonalize="yes")
