"""local_hypotheses: recovery where one global solve fails, exact scores, weights, kinds, degeneracy, errors."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pcreg.geometry import apply_transform, random_transform, rotation_angle
from pcreg.solvers import PoseHypotheses, kabsch, local_hypotheses


def shifted_problem(seed, n=240, shifted=0.4, shift=(0.6, 0.0, 0.0), noise=0.003):
    """Pairs under a pose T, a spatially coherent block of which is matched one 'window' over."""
    rng = np.random.default_rng(seed)
    src = rng.uniform(-1, 1, size=(n, 3))
    T = random_transform(rng=rng, max_translation=1.0)
    tgt = apply_transform(src, T) + noise * rng.normal(size=(n, 3))
    block = np.argsort(src[:, 0])[: int(shifted * n)]  # the pairs with the smallest x: a coherent region
    tgt[block] += np.asarray(shift)
    return src, tgt, T, block


def pose_error(A, B):
    return rotation_angle(A[:3, :3].T @ B[:3, :3]), float(np.linalg.norm(A[:3, 3] - B[:3, 3]))


def reference_scores(src, tgt, w, Ts, thr):
    return np.array([sum(w[i] for i in range(len(src))
                         if np.linalg.norm(T[:3, :3] @ src[i] + T[:3, 3] - tgt[i]) < thr) for T in Ts])


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_best_hypothesis_recovers_the_pose_a_global_solve_misses(seed):
    src, tgt, T, _ = shifted_problem(seed)
    assert pose_error(kabsch(src, tgt), T)[1] > 0.1  # the global least squares is pulled off
    hyp = local_hypotheses(src, tgt, inlier_threshold=0.03)
    angle, dt = pose_error(hyp.transformations[0], T)
    assert angle < 0.5 and dt < 0.01
    assert hyp.scores[0] >= 0.55 * len(src)


def test_scores_are_exact_weighted_inlier_counts_sorted_best_first():
    src, tgt, _, _ = shifted_problem(1, n=120)
    w = np.random.default_rng(2).uniform(0.1, 1.0, len(src))
    hyp = local_hypotheses(src, tgt, w, inlier_threshold=0.03, num_hypotheses=10)
    assert isinstance(hyp, PoseHypotheses)
    assert hyp.transformations.shape == (10, 4, 4) and hyp.scores.shape == (10,)
    assert np.all(np.diff(hyp.scores) <= 0)
    np.testing.assert_allclose(hyp.scores, reference_scores(src, tgt, w, hyp.transformations, 0.03), rtol=1e-12)
    for H in hyp.transformations:  # proper rigid transforms
        np.testing.assert_allclose(H[:3, :3] @ H[:3, :3].T, np.eye(3), atol=1e-10)
        assert np.linalg.det(H[:3, :3]) == pytest.approx(1.0)
        np.testing.assert_array_equal(H[3], [0, 0, 0, 1])


def test_weights_decide_which_group_wins():
    src, tgt, T, block = shifted_problem(3)
    w = np.ones(len(src))
    w[block] = 10.0  # the shifted block now carries most of the weight
    best = local_hypotheses(src, tgt, w, inlier_threshold=0.03).transformations[0]
    T_shifted = T.copy()
    T_shifted[:3, 3] += [0.6, 0.0, 0.0]
    assert pose_error(best, T_shifted)[1] < 0.01
    w = np.ones(len(src))
    w[block] = 0.0  # zero-weight pairs neither vote nor count
    hyp = local_hypotheses(src, tgt, w, inlier_threshold=0.03)
    assert pose_error(hyp.transformations[0], T)[1] < 0.01
    assert hyp.scores[0] == pytest.approx(len(src) - len(block))


def test_refinement_never_lowers_a_score():
    src, tgt, _, _ = shifted_problem(4, noise=0.01)
    raw = local_hypotheses(src, tgt, inlier_threshold=0.02, refine_iterations=0, num_hypotheses=8)
    refined = local_hypotheses(src, tgt, inlier_threshold=0.02, refine_iterations=3, num_hypotheses=8)
    assert np.all(refined.scores >= raw.scores)


def test_tensors_in_give_float64_tensors_out_equal_to_numpy():
    src, tgt, _, _ = shifted_problem(5, n=80)
    w = np.linspace(0.5, 1.0, len(src))
    a = local_hypotheses(src, tgt, w, inlier_threshold=0.03)
    b = local_hypotheses(torch.from_numpy(src), torch.from_numpy(tgt).float(), torch.from_numpy(w),
                         inlier_threshold=0.03)
    assert isinstance(b.transformations, torch.Tensor) and b.transformations.dtype == torch.float64
    assert isinstance(b.scores, torch.Tensor)
    assert torch.allclose(b.transformations[0], torch.from_numpy(a.transformations[0]), atol=1e-4)
    assert torch.allclose(b.scores, torch.from_numpy(a.scores))


def test_deterministic():
    src, tgt, _, _ = shifted_problem(6)
    a = local_hypotheses(src, tgt, inlier_threshold=0.03)
    b = local_hypotheses(src.copy(), tgt.copy(), inlier_threshold=0.03)
    np.testing.assert_array_equal(a.transformations, b.transformations)
    np.testing.assert_array_equal(a.scores, b.scores)


def test_degenerate_local_groups_are_skipped():
    rng = np.random.default_rng(7)
    line = np.c_[np.linspace(-1, 1, 60), np.zeros(60), np.zeros(60)]  # 60 collinear pairs: their groups fail
    blob = rng.uniform(-1, 1, (20, 3)) + [5.0, 0, 0]
    src = np.concatenate([line, blob])
    T = random_transform(rng=8)
    hyp = local_hypotheses(src, apply_transform(src, T), inlier_threshold=0.01, neighbors=8)
    assert np.isfinite(hyp.transformations).all()
    assert pose_error(hyp.transformations[0], T)[1] < 1e-6 and hyp.scores[0] == len(src)


def test_few_pairs_and_caps():
    src, tgt, T, _ = shifted_problem(9, n=5, shifted=0.0)
    hyp = local_hypotheses(src, tgt, inlier_threshold=0.03, neighbors=50, num_hypotheses=100)
    assert 1 <= len(hyp.scores) <= 6  # at most 5 local groups and the global one
    assert pose_error(hyp.transformations[0], T)[1] < 0.01


def test_all_collinear_raises():
    line = np.c_[np.linspace(-1, 1, 30), np.zeros(30), np.zeros(30)]
    with pytest.raises(ValueError, match="collinear"):
        local_hypotheses(line, line + 1.0, inlier_threshold=0.1)


@pytest.mark.parametrize("kwargs, match", [
    (dict(inlier_threshold=0.0), "inlier_threshold"),
    (dict(inlier_threshold=0.1, neighbors=2), "neighbors"),
    (dict(inlier_threshold=0.1, num_hypotheses=0), "num_hypotheses"),
    (dict(inlier_threshold=0.1, refine_iterations=-1), "refine_iterations"),
    (dict(inlier_threshold=0.1, weights=-np.ones(20)), "weights"),
    (dict(inlier_threshold=0.1, weights=np.ones(19)), "weights"),
])
def test_bad_arguments_name_the_argument(kwargs, match):
    src = np.random.default_rng(0).normal(size=(20, 3))
    with pytest.raises(ValueError, match=match):
        local_hypotheses(src, src + 1.0, **kwargs)


def test_bad_points():
    src = np.random.default_rng(0).normal(size=(20, 3))
    with pytest.raises(ValueError, match="same shape"):
        local_hypotheses(src, src[:19], inlier_threshold=0.1)
    bad = src.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="source"):
        local_hypotheses(bad, src, inlier_threshold=0.1)
    with pytest.raises(ValueError, match="source"):
        local_hypotheses(src[:2], src[:2], inlier_threshold=0.1)


def test_a_candidate_without_inliers_is_kept_as_it_is():
    src, tgt, _, _ = shifted_problem(10, n=60)
    hyp = local_hypotheses(src, tgt, inlier_threshold=1e-9)  # no pair is ever an inlier: nothing to refit
    assert np.isfinite(hyp.transformations).all() and np.all(hyp.scores == 0)
