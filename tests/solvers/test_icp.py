"""icp: convergence on surfaces and the real LiDAR pair, Open3D semantics, failure reporting, errors."""

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcreg.exceptions import ConvergenceWarning
from pcreg.geometry import (
    apply_transform,
    axis_angle_to_rotation,
    compose,
    invert_transform,
    make_transform,
    project_to_rotation,
    random_transform,
    rotation_angle,
)
from pcreg.solvers import IcpResult, icp


def wavy_surface(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(-1, 1, size=(2, n))
    return np.stack([u, v, 0.3 * np.sin(3 * u) * np.cos(2 * v)], axis=1)


def surface_normals(p):
    u, v = p[:, 0], p[:, 1]
    n = np.stack([-0.9 * np.cos(3 * u) * np.cos(2 * v), 0.6 * np.sin(3 * u) * np.sin(2 * v), np.ones_like(u)], 1)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def pose_error(T, T_gt):
    E = compose(invert_transform(T_gt), T)
    return rotation_angle(E), float(np.linalg.norm(E[:3, 3]))


@settings(max_examples=8, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["point_to_point", "point_to_plane"]))
def test_converges_from_a_small_perturbation(seed, method):
    src = wavy_surface(2000, seed=seed % 7)
    T = random_transform(rng=seed, max_angle=5.0, max_translation=0.05)
    res = icp(src, apply_transform(src, T), max_correspondence_distance=0.2, method=method, max_iterations=100)
    assert isinstance(res, IcpResult) and res.converged
    rot, trans = pose_error(res.transformation, T)
    assert rot < 1e-3 and trans < 1e-4
    assert res.fitness == 1.0 and res.inlier_rmse < 1e-5


def test_point_to_plane_with_given_normals_and_target_subset():
    rng = np.random.default_rng(1)
    tgt = wavy_surface(6000, seed=1)
    T = random_transform(rng=2, max_angle=4.0, max_translation=0.05)
    # the source is a different sampling of the same surface, moved by T^-1
    src = apply_transform(wavy_surface(1500, seed=3), invert_transform(T))
    res = icp(src, tgt, method="point_to_plane", target_normals=surface_normals(tgt) * rng.uniform(0.5, 2, (6000, 1)),
              max_correspondence_distance=0.2)
    rot, trans = pose_error(res.transformation, T)
    assert res.converged and rot < 0.1 and trans < 0.005
    est = icp(src, tgt, method="point_to_plane", max_correspondence_distance=0.2)
    rot, trans = pose_error(est.transformation, T)
    assert est.converged and rot < 0.2 and trans < 0.01


def test_real_lidar_pair(lidar_pair):
    from pcreg.ops import grid_subsample

    src = grid_subsample(lidar_pair.source, 0.3).points
    tgt = grid_subsample(lidar_pair.target, 0.3).points
    T = lidar_pair.T_target_source  # stored with 6 digits: orthonormal to 1e-6 only
    T_gt = make_transform(project_to_rotation(T[:3, :3]), T[:3, 3])
    init = compose(make_transform(axis_angle_to_rotation([0.02, -0.02, 0.01]), [0.2, -0.1, 0.1]), T_gt)
    res = icp(src, tgt, init, method="point_to_plane", max_correspondence_distance=1.0)
    rot, trans = pose_error(res.transformation, T_gt)
    assert res.converged and rot < 0.6 and trans < 0.1
    assert res.fitness > 0.9
    rot0, trans0 = pose_error(init, T_gt)
    assert rot < rot0 and trans < trans0


def test_fitness_rmse_and_correspondences_follow_open3d_definitions():
    rng = np.random.default_rng(0)
    src = rng.uniform(-1, 1, size=(200, 3))
    tgt = rng.uniform(-1, 1, size=(300, 3))
    max_d = 0.15
    with pytest.warns(ConvergenceWarning):
        res = icp(src, tgt, max_correspondence_distance=max_d, max_iterations=1)
    T = res.transformation
    moved = apply_transform(src, T)
    d = np.linalg.norm(moved[:, None] - tgt[None], axis=2)  # brute force
    nn, dmin = d.argmin(axis=1), d.min(axis=1)
    keep = dmin < max_d
    assert res.fitness == pytest.approx(keep.mean())
    assert res.inlier_rmse == pytest.approx(np.sqrt(np.mean(dmin[keep] ** 2)))
    np.testing.assert_array_equal(res.correspondences, np.stack([np.flatnonzero(keep), nn[keep]], 1))
    assert res.correspondences.dtype == np.int64 and res.num_iterations == 1 and not res.converged


def test_matches_open3d_point_to_point():
    o3d = pytest.importorskip("open3d")
    src = wavy_surface(1500, seed=4)
    tgt = apply_transform(wavy_surface(3000, seed=5), random_transform(rng=6, max_angle=3.0, max_translation=0.03))
    init = random_transform(rng=7, max_angle=1.0, max_translation=0.01)
    with pytest.warns(ConvergenceWarning):  # 30 iterations do not reach tolerance 1e-10: same budget as Open3D
        ours = icp(src, tgt, init, max_correspondence_distance=0.1, max_iterations=30, tolerance=1e-10)
    ref = o3d.pipelines.registration.registration_icp(
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src)),
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt)),
        0.1, init, o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(1e-10, 1e-10, 30),
    )
    rot, trans = pose_error(ours.transformation, np.asarray(ref.transformation))
    assert rot < 0.05 and trans < 1e-3
    assert ours.fitness == pytest.approx(ref.fitness, abs=0.01)
    assert ours.inlier_rmse == pytest.approx(ref.inlier_rmse, rel=0.02)


def _reference_point_to_point(src, tgt, T, max_d, max_iterations, tolerance):
    """The plain loop: a fresh knn and a Kabsch per iteration, the same stopping rule."""
    from pcreg.ops import knn
    from pcreg.solvers import kabsch

    def match(T):
        moved = apply_transform(src, T)
        idx, dist = knn(moved, tgt, 1)
        rows = np.flatnonzero(dist[:, 0] < max_d)
        return moved, rows, idx[rows, 0], float(np.sqrt(np.mean(dist[rows, 0] ** 2)))

    moved, rows, cols, rmse = match(T)
    for it in range(1, max_iterations + 1):
        delta = kabsch(moved[rows], tgt[cols])
        T = delta @ T
        prev_rmse, prev_count = rmse, rows.size
        moved, rows, cols, rmse = match(T)
        step = rotation_angle(delta) + np.linalg.norm(delta[:3, 3]) / max_d
        if step < tolerance or (rows.size == prev_count and abs(prev_rmse - rmse) <= tolerance * prev_rmse):
            break
    return T, it, np.stack([rows, cols], 1), rmse


@pytest.mark.parametrize("start", ["identity", "far"])
def test_equals_the_plain_loop_on_the_lidar_pair(lidar_pair, start):
    # the matching skips searches for points that moved little; the answers must be those of a fresh knn
    from pcreg.ops import grid_subsample

    src = grid_subsample(lidar_pair.source, 0.25).points
    tgt = grid_subsample(lidar_pair.target, 0.25).points
    init = np.eye(4) if start == "identity" else make_transform(axis_angle_to_rotation([0.0, 0.0, 0.1]), [1.5, 0, 0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        res = icp(src, tgt, init, max_correspondence_distance=1.25, max_iterations=40, tolerance=1e-9)
    T, iterations, corr, rmse = _reference_point_to_point(src, tgt, init, 1.25, 40, 1e-9)
    assert res.num_iterations == iterations > 10
    np.testing.assert_allclose(res.transformation, T, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(res.correspondences, corr)
    assert res.inlier_rmse == pytest.approx(rmse, rel=1e-9)


@pytest.mark.parametrize("method", ["point_to_point", "point_to_plane"])
def test_thread_count_does_not_change_the_result(lidar_pair, method):
    import numba

    from pcreg._numba import num_threads
    from pcreg.ops import grid_subsample

    src = grid_subsample(lidar_pair.source, 0.3).points
    tgt = grid_subsample(lidar_pair.target, 0.3).points
    out = []
    for threads in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
        with num_threads(threads):
            out.append(icp(src, tgt, method=method, max_correspondence_distance=1.0))
    np.testing.assert_array_equal(out[0].transformation, out[1].transformation)
    np.testing.assert_array_equal(out[0].correspondences, out[1].correspondences)
    assert out[0].num_iterations == out[1].num_iterations and out[0].inlier_rmse == out[1].inlier_rmse


def test_planar_target_point_to_plane_stays_finite():
    # a plane leaves 3 of 6 degrees of freedom unconstrained: the step must not blow up along them
    rng = np.random.default_rng(0)
    tgt = np.c_[rng.uniform(-1, 1, size=(2000, 2)), np.zeros(2000)]
    src = tgt[:500] + [0.0, 0.0, 0.03]
    res = icp(src, tgt, method="point_to_plane", target_normals=np.tile([0.0, 0.0, 1.0], (2000, 1)),
              max_correspondence_distance=0.2)
    assert res.converged and np.isfinite(res.transformation).all()
    assert abs(res.transformation[2, 3] + 0.03) < 1e-9
    assert np.abs(res.transformation[:2, 3]).max() < 1e-9 and rotation_angle(res.transformation) < 1e-6


def test_failures_warn_and_say_so():
    src = wavy_surface(500)
    far = np.eye(4)
    far[:3, 3] = 100.0
    with pytest.warns(ConvergenceWarning, match="only 0 source point"):
        res = icp(src, src, far, max_correspondence_distance=0.1)
    assert not res.converged and res.num_iterations == 0 and res.fitness == 0.0 and res.inlier_rmse == np.inf
    np.testing.assert_array_equal(res.transformation, far)
    assert res.correspondences.shape == (0, 2)
    line = np.outer(np.linspace(0, 1, 50), [1.0, 0.0, 0.0])
    with pytest.warns(ConvergenceWarning, match="collinear"):
        icp(line, line + 0.01, max_correspondence_distance=0.1)
    T = random_transform(rng=0, max_angle=10.0, max_translation=0.1)
    with pytest.warns(ConvergenceWarning, match="max_iterations=2"):
        res = icp(src, apply_transform(src, T), max_correspondence_distance=0.3, max_iterations=2)
    assert res.num_iterations == 2 and not res.converged


def test_init_is_used_and_identity_is_a_fixed_point():
    src = wavy_surface(800)
    T = random_transform(rng=1, max_angle=30.0, max_translation=1.0)
    res = icp(src, apply_transform(src, T), T, max_correspondence_distance=0.05)
    assert res.converged and res.num_iterations == 1
    np.testing.assert_allclose(res.transformation, T, atol=1e-12)


def test_torch_in_torch_out():
    torch = pytest.importorskip("torch")
    src = wavy_surface(800)
    T = random_transform(rng=1, max_angle=3.0, max_translation=0.02)
    tgt = apply_transform(src, T)
    res = icp(torch.as_tensor(src), torch.as_tensor(tgt), torch.as_tensor(np.eye(4)), max_correspondence_distance=0.1)
    assert isinstance(res.transformation, torch.Tensor) and res.transformation.dtype == torch.float64
    assert isinstance(res.correspondences, torch.Tensor) and res.correspondences.dtype == torch.int64
    np.testing.assert_allclose(res.transformation.numpy(), T, atol=1e-6)


@pytest.mark.parametrize(
    "kwargs, exc, match",
    [
        (dict(init=np.diag([2.0, 1.0, 1.0, 1.0])), ValueError, "init must be a rigid transform"),
        (dict(init=np.eye(3)), ValueError, r"init must have shape \(4, 4\)"),
        (dict(max_correspondence_distance=0.0), ValueError, "max_correspondence_distance must be > 0"),
        (dict(method="plane"), ValueError, "method must be one of 'point_to_point', 'point_to_plane'"),
        (dict(max_iterations=0), ValueError, "max_iterations must be >= 1"),
        (dict(tolerance=-1.0), ValueError, "tolerance must be > 0"),
        (dict(normals_k=2), ValueError, "normals_k must be >= 3"),
        (dict(target_normals=np.ones((20, 3))), ValueError, "only used with method='point_to_plane'"),
        (dict(method="point_to_plane", target_normals=np.ones((19, 3))), ValueError, "one row per target point"),
        (dict(method="point_to_plane", target_normals=np.zeros((20, 3))), ValueError, "zero-length normal"),
        (dict(source=np.zeros((3, 20))), ValueError, "source.*looks transposed"),
        (dict(target=np.full((20, 3), np.nan)), ValueError, "target contains 60 NaN"),
        (dict(source=np.zeros((0, 3))), ValueError, "source has no points"),
        (dict(source=np.array([["x", "y", "z"]])), TypeError, "source must hold numbers"),
    ],
)
def test_bad_inputs(kwargs, exc, match):
    rng = np.random.default_rng(0)
    args = dict(source=rng.normal(size=(20, 3)), target=rng.normal(size=(20, 3)), max_correspondence_distance=0.5)
    args.update(kwargs)
    with pytest.raises(exc, match=match):
        icp(**args)


def test_two_cycle_counts_as_converged(lidar_pair):
    """Correspondences flipping between two sets make the estimate alternate; ICP must stop, converged.

    This start (a coarse ICP result on the LiDAR pair) alternated for ever before 2-cycles were detected.
    """
    import warnings

    from pcreg.ops import grid_subsample
    from pcreg.solvers import icp as run_icp

    src = grid_subsample(grid_subsample(lidar_pair.source, 0.3).points, 0.6).points
    tgt = grid_subsample(grid_subsample(lidar_pair.target, 0.3).points, 0.6).points
    coarse = run_icp(src, tgt, np.eye(4), method="point_to_plane", max_correspondence_distance=1.5)
    src = grid_subsample(grid_subsample(lidar_pair.source, 0.3).points, 0.3).points
    tgt = grid_subsample(grid_subsample(lidar_pair.target, 0.3).points, 0.3).points
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = run_icp(src, tgt, coarse.transformation, method="point_to_plane", max_correspondence_distance=0.6,
                      max_iterations=50)
    assert res.converged and res.num_iterations < 50
