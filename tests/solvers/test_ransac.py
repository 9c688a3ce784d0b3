"""ransac: recovery with outliers, determinism across seeds and thread counts, kernels vs references, errors."""

import warnings

import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcreg._numba import num_threads
from pcreg.exceptions import ConvergenceWarning
from pcreg.geometry import apply_transform, random_transform, rotation_angle
from pcreg.solvers import RansacResult, kabsch, ransac
from pcreg.solvers import _kernels as K

SEEDS = st.integers(0, 2**32 - 1)
two_threads = pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs 2 numba threads")


def make_problem(seed, n=300, outlier_ratio=0.5, noise=0.002):
    rng = np.random.default_rng(seed)
    src = rng.uniform(-1, 1, size=(n, 3))
    T = random_transform(rng=rng, max_translation=2.0)
    tgt = apply_transform(src, T) + noise * rng.normal(size=(n, 3))
    out = rng.permutation(n)[: int(outlier_ratio * n)]
    tgt[out] = rng.uniform(-3, 3, size=(out.size, 3))
    inliers = np.ones(n, bool)
    inliers[out] = False
    return src, tgt, T, inliers


@settings(max_examples=15, deadline=None)
@given(SEEDS)
def test_recovers_pose_with_half_outliers(seed):
    src, tgt, T, truth = make_problem(seed)
    res = ransac(src, tgt, distance_threshold=0.02, random_state=seed)
    assert isinstance(res, RansacResult) and res.converged
    assert res.transformation.shape == (4, 4) and res.transformation.dtype == np.float64
    assert rotation_angle(res.transformation[:3, :3].T @ T[:3, :3]) < 0.5
    assert np.linalg.norm(res.transformation[:3, 3] - T[:3, 3]) < 0.01
    assert res.inliers.dtype == bool and res.inliers.shape == (300,)
    assert res.num_inliers == res.inliers.sum()
    assert (res.inliers & truth).sum() >= 0.98 * truth.sum() and (res.inliers & ~truth).sum() <= 3
    assert 0 < res.inlier_rmse < 0.02


def test_noise_free_recovery_is_exact_after_refinement():
    src, tgt, T, truth = make_problem(1, noise=0.0)
    res = ransac(src, tgt, distance_threshold=0.01, random_state=0)
    np.testing.assert_allclose(res.transformation, T, atol=1e-10)
    np.testing.assert_array_equal(res.inliers, truth)


def test_correspondences_index_full_clouds():
    src, tgt, T, truth = make_problem(2)
    rng = np.random.default_rng(0)
    # scatter the matches into bigger clouds, in a shuffled order
    big_src = rng.uniform(-1, 1, size=(1000, 3))
    big_tgt = rng.uniform(-1, 1, size=(800, 3))
    i_src = rng.choice(1000, size=300, replace=False)
    i_tgt = rng.choice(800, size=300, replace=False)
    big_src[i_src], big_tgt[i_tgt] = src, tgt
    corr = np.stack([i_src, i_tgt], axis=1)
    res = ransac(big_src, big_tgt, corr, distance_threshold=0.02, random_state=0)
    paired = ransac(src, tgt, distance_threshold=0.02, random_state=0)
    np.testing.assert_array_equal(res.transformation, paired.transformation)
    np.testing.assert_array_equal(res.inliers, paired.inliers)


def test_same_random_state_same_result_and_seeds_differ():
    src, tgt, _, _ = make_problem(3, outlier_ratio=0.8)
    kw = dict(distance_threshold=0.02, max_iterations=5000, confidence=1.0)
    a = ransac(src, tgt, random_state=7, **kw)
    b = ransac(src, tgt, random_state=7, **kw)
    np.testing.assert_array_equal(a.transformation, b.transformation)
    np.testing.assert_array_equal(a.inliers, b.inliers)
    c = ransac(src, tgt, random_state=np.random.default_rng(7), **kw)
    np.testing.assert_array_equal(a.transformation, c.transformation)
    d = ransac(src, tgt, random_state=8, refine=False, **kw)
    e = ransac(src, tgt, random_state=7, refine=False, **kw)
    assert not np.array_equal(d.transformation, e.transformation)


@two_threads
@pytest.mark.parametrize("edge", [0.9, None])
def test_independent_of_thread_count(edge):
    src, tgt, _, _ = make_problem(4, n=500, outlier_ratio=0.9)
    kw = dict(distance_threshold=0.02, max_iterations=6000, confidence=1.0, edge_length_ratio=edge, refine=False)
    with num_threads(1):
        one = ransac(src, tgt, random_state=11, **kw)
    with num_threads(2):
        two = ransac(src, tgt, random_state=11, **kw)
    np.testing.assert_array_equal(one.transformation, two.transformation)
    np.testing.assert_array_equal(one.inliers, two.inliers)
    assert one.num_iterations == two.num_iterations == 6000


@two_threads
def test_block_kernel_thread_independent_counts():
    src, tgt, _, _ = make_problem(5, n=400, outlier_ratio=0.7)
    sx, tx = np.ascontiguousarray(src.T), np.ascontiguousarray(tgt.T)
    outs = []
    for nt in (1, 2):
        n = 700
        counts = np.empty(n, np.int64)
        Rs, ts = np.zeros((n, 3, 3)), np.zeros((n, 3))
        with num_threads(nt):
            K.ransac_block(sx, tx, np.uint64(99), 123, 4, 0.02**2, 0.9, True, counts, Rs, ts,
                           np.zeros((n, 8), np.int64), np.zeros((n, K.FWORK)))
        outs.append((counts, Rs, ts))
    for a, b in zip(*outs):
        np.testing.assert_array_equal(a, b)


def test_block_kernel_against_numpy_reference():
    """Every iteration's sample, hypothesis and count recomputed with plain numpy."""
    src, tgt, _, _ = make_problem(6, n=200, outlier_ratio=0.5)
    sx, tx = np.ascontiguousarray(src.T), np.ascontiguousarray(tgt.T)
    n, m, thr = 300, 3, 0.05
    counts = np.empty(n, np.int64)
    Rs, ts = np.zeros((n, 3, 3)), np.zeros((n, 3))
    iwork = np.zeros((n, 2 * m), np.int64)
    K.ransac_block(sx, tx, np.uint64(5), 1000, m, thr**2, 0.0, False, counts, Rs, ts, iwork, np.zeros((n, K.FWORK)))
    scratch = np.zeros((1, 2 * m), np.int64)
    for b in range(n):
        K.draw_sample(np.uint64(5), 1000 + b, 200, m, scratch, 0)
        idx = scratch[0, :m]
        np.testing.assert_array_equal(idx, iwork[b, :m])
        assert len(set(idx.tolist())) == m
        T = kabsch(src[idx], tgt[idx])
        np.testing.assert_allclose(Rs[b], T[:3, :3], atol=1e-9)
        np.testing.assert_allclose(ts[b], T[:3, 3], atol=1e-9)
        ref = (np.linalg.norm(src @ Rs[b].T + ts[b] - tgt, axis=1) < thr).sum()
        assert counts[b] == ref


def test_draw_sample_is_uniform_without_replacement():
    n, m, draws = 10, 4, 20000
    out = np.zeros((1, 2 * m), np.int64)
    freq = np.zeros(n)
    firsts = np.zeros(n)
    for it in range(draws):
        K.draw_sample(np.uint64(3), it, n, m, out, 0)
        idx = out[0, :m]
        assert len(set(idx.tolist())) == m and idx.min() >= 0 and idx.max() < n
        freq[idx] += 1
        firsts[idx[0]] += 1
    # each index appears with probability m / n; chi-square-ish bounds
    np.testing.assert_allclose(freq / draws, m / n, atol=0.015)
    np.testing.assert_allclose(firsts / draws, 1 / n, atol=0.01)


def test_fit_rotation_matches_svd_kabsch_on_noisy_samples():
    rng = np.random.default_rng(0)
    for i in range(200):
        m = int(rng.integers(3, 8))
        s = rng.normal(size=(m, 3))
        q = apply_transform(s, random_transform(rng=rng)) + rng.choice([0.0, 0.01, 0.5]) * rng.normal(size=(m, 3))
        w = np.zeros((1, K.FWORK))
        cs, ct = s.mean(0), q.mean(0)
        w[0, 36:45] = ((s - cs).T @ (q - ct)).ravel()
        w[0, 45:48], w[0, 48:51] = cs, ct
        Rs, ts = np.zeros((1, 3, 3)), np.zeros((1, 3))
        assert K.fit_rotation(w, 0, Rs, ts, 0)
        T = kabsch(s, q)
        np.testing.assert_allclose(Rs[0], T[:3, :3], atol=1e-8)
        np.testing.assert_allclose(ts[0], T[:3, 3], atol=1e-8)


def test_early_termination_and_iteration_cap():
    src, tgt, _, _ = make_problem(7, outlier_ratio=0.0)
    res = ransac(src, tgt, distance_threshold=0.02, random_state=0)
    assert res.num_iterations == 1024  # the bound is met after the first block
    res = ransac(src, tgt, distance_threshold=0.02, random_state=0, max_iterations=10)
    assert res.num_iterations == 10 and res.converged
    src, tgt, _, _ = make_problem(7, outlier_ratio=0.8)
    res = ransac(src, tgt, distance_threshold=0.02, random_state=0, max_iterations=3000, confidence=1.0)
    assert res.num_iterations == 3000 and res.converged


def test_no_consensus_is_reported_not_hidden():
    rng = np.random.default_rng(0)
    src, tgt = rng.uniform(-1, 1, size=(50, 3)), rng.uniform(-1, 1, size=(50, 3))
    with pytest.warns(ConvergenceWarning, match="no hypothesis with at least 3 inliers"):
        res = ransac(src, tgt, distance_threshold=1e-6, random_state=0, max_iterations=2000)
    assert not res.converged and res.num_inliers == 0 and not res.inliers.any()
    np.testing.assert_array_equal(res.transformation, np.eye(4))
    assert res.inlier_rmse == np.inf and res.num_iterations == 2000


def test_checkers_and_options():
    src, tgt, T, _ = make_problem(8, outlier_ratio=0.6)
    for kw in (dict(edge_length_ratio=None), dict(distance_check=False), dict(sample_size=4), dict(refine=False)):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            res = ransac(src, tgt, distance_threshold=0.02, random_state=0, **kw)
        assert res.converged, kw
        assert rotation_angle(res.transformation[:3, :3].T @ T[:3, :3]) < 1.0, kw
    # the edge-length checker rejects samples whose pairwise distances disagree: an exact 90% outlier problem
    # needs far fewer scored hypotheses with it, so both find the pose at the same seed
    src, tgt, T, _ = make_problem(9, outlier_ratio=0.9)
    res = ransac(src, tgt, distance_threshold=0.02, random_state=0, max_iterations=20000)
    assert res.converged and rotation_angle(res.transformation[:3, :3].T @ T[:3, :3]) < 1.0


def test_torch_in_torch_out():
    torch = pytest.importorskip("torch")
    src, tgt, T, _ = make_problem(10)
    ref = ransac(src, tgt, distance_threshold=0.02, random_state=0)
    res = ransac(torch.as_tensor(src, dtype=torch.float32), torch.as_tensor(tgt, dtype=torch.float32),
                 distance_threshold=0.02, random_state=0)
    assert isinstance(res.transformation, torch.Tensor) and res.transformation.dtype == torch.float64
    assert res.inliers.dtype == torch.bool
    np.testing.assert_allclose(res.transformation.numpy(), ref.transformation, atol=1e-4)


@pytest.mark.parametrize(
    "kwargs, exc, match",
    [
        (dict(distance_threshold=0.0), ValueError, "distance_threshold must be > 0"),
        (dict(distance_threshold="a"), TypeError, "distance_threshold must be a real number"),
        (dict(max_iterations=0), ValueError, "max_iterations must be >= 1"),
        (dict(max_iterations=1.5), TypeError, "max_iterations must be an integer"),
        (dict(confidence=0.0), ValueError, "confidence must be > 0"),
        (dict(confidence=1.5), ValueError, "confidence must be <= 1"),
        (dict(sample_size=2), ValueError, "sample_size must be >= 3"),
        (dict(edge_length_ratio=1.5), ValueError, "edge_length_ratio must be <= 1"),
        (dict(edge_length_ratio=0.0), ValueError, "edge_length_ratio must be > 0"),
        (dict(random_state=-1), ValueError, "random_state must be a non-negative"),
        (dict(refine="yes"), TypeError, "refine must be True or False"),
        (dict(refine_iterations=0), ValueError, "refine_iterations must be >= 1"),
        (dict(correspondences=np.array([[0, 99]])), ValueError, r"correspondences\[:, 1\] indexes the target"),
        (dict(correspondences=np.zeros((2, 5), np.int64)), ValueError, "looks transposed"),
        (dict(correspondences=np.zeros((5, 2))), TypeError, "correspondences must be an integer array"),
        (dict(correspondences=np.zeros((2, 2), np.int64)), ValueError, "only 2 pair"),
        (dict(target=np.zeros((9, 3))), ValueError, "same length"),
        (dict(source=np.full((10, 3), np.nan)), ValueError, "source contains 30 NaN"),
        (dict(source=np.zeros((10, 3)), target=np.zeros((3, 10))), ValueError, "target.*looks transposed"),
        (dict(source=np.zeros((0, 3)), target=np.zeros((0, 3))), ValueError, "source has no points"),
    ],
)
def test_bad_inputs(kwargs, exc, match):
    rng = np.random.default_rng(0)
    args = dict(source=rng.normal(size=(10, 3)), target=rng.normal(size=(10, 3)), distance_threshold=0.1)
    args.update(kwargs)
    with pytest.raises(exc, match=match):
        ransac(**args)


def test_distance_threshold_is_required():
    with pytest.raises(TypeError, match="distance_threshold"):
        ransac(np.zeros((5, 3)), np.zeros((5, 3)))
