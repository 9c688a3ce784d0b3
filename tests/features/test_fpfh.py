"""compute_fpfh on the real LiDAR pair: shape, dtype, determinism, invariance, array kinds, errors."""

import numpy as np
import pytest
import torch

from pcreg.features import compute_fpfh
from pcreg.geometry import apply_transform, random_transform
from pcreg.ops import grid_subsample

VOXEL = 0.5


@pytest.fixture(scope="module")
def cloud(lidar_pair):
    return np.ascontiguousarray(grid_subsample(lidar_pair.target, VOXEL).points)


@pytest.fixture(scope="module")
def features(cloud):
    return compute_fpfh(cloud, radius=5 * VOXEL)


def test_shape_dtype_and_histogram_structure(cloud, features):
    assert features.shape == (len(cloud), 33)
    assert features.dtype == np.float64
    assert features.flags["C_CONTIGUOUS"]
    thirds = features.reshape(-1, 3, 11).sum(axis=2)
    has_nbrs = thirds[:, 0] > 0
    assert has_nbrs.mean() > 0.95
    np.testing.assert_allclose(thirds[has_nbrs], 200.0, rtol=1e-9)  # own SPFH + weighted neighbours', each 100
    assert (features >= 0).all()


def test_deterministic(cloud, features):
    np.testing.assert_array_equal(compute_fpfh(cloud, radius=5 * VOXEL), features)


def test_rigid_invariance(cloud, features):
    moved = compute_fpfh(apply_transform(cloud, random_transform(rng=3, max_translation=50.0)), radius=5 * VOXEL)
    # Relative L1 change per point: tiny for most points. A few normals are ambiguous (neighbourhoods with
    # two equal eigenvalues, a neighbour right at the radius) and change with the pose, and every FPFH
    # within the radius of such a point changes with them.
    rel = np.abs(moved - features).sum(axis=1) / 600.0
    assert np.median(rel) < 1e-3
    assert (rel < 0.01).mean() > 0.6


def test_exactly_invariant_given_rotated_normals(cloud):
    from pcreg.features.fpfh import _radius_normals

    normals = _radius_normals(cloud, 2 * VOXEL, 30)
    T = random_transform(rng=4, max_translation=50.0)
    f = compute_fpfh(cloud, radius=5 * VOXEL, normals=normals)
    g = compute_fpfh(apply_transform(cloud, T), radius=5 * VOXEL, normals=normals @ T[:3, :3].T)
    diff = np.abs(g - f).max(axis=1)
    assert (diff < 1e-9).mean() > 0.95  # the rest: a neighbour right at the radius, a bin edge


def test_given_normals_match_estimated(cloud, features):
    from pcreg.features.fpfh import _radius_normals

    normals = _radius_normals(cloud, 2 * VOXEL, 30)
    for given in (normals, 3.0 * normals):  # normalised again: rounding only (a bin edge may flip)
        same = np.abs(compute_fpfh(cloud, radius=5 * VOXEL, normals=given) - features).max(axis=1) < 1e-9
        assert same.mean() > 0.95
    explicit = compute_fpfh(cloud, radius=5 * VOXEL, normal_radius=2 * VOXEL)
    np.testing.assert_array_equal(explicit, features)  # normal_radius defaults to 0.4 * radius
    other = compute_fpfh(cloud, radius=5 * VOXEL, normal_radius=VOXEL, max_nn=20)
    assert not np.array_equal(other, features)


def test_normals_face_away_from_the_centroid(cloud):
    from pcreg.features.fpfh import _radius_normals

    n = _radius_normals(cloud, 2 * VOXEL, 30)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
    assert (np.einsum("ij,ij->i", n, cloud - cloud.mean(axis=0)) >= 0).all()


def test_torch_in_torch_out(cloud, features):
    out = compute_fpfh(torch.from_numpy(cloud.astype(np.float32)), radius=5 * VOXEL)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float64 and out.shape == features.shape
    assert np.abs(out.numpy() - features).max(axis=1).mean() < 1.0  # float32 input: tiny changes only


def test_float32_and_single_point():
    pts = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    assert compute_fpfh(pts, radius=1.0).dtype == np.float64
    np.testing.assert_array_equal(compute_fpfh(np.zeros((1, 3)), radius=1.0), np.zeros((1, 33)))


@pytest.mark.parametrize(
    "points, kwargs, exc, match",
    [
        (np.zeros((3, 40)), {}, ValueError, "points.*transposed"),
        (np.zeros((0, 3)), {}, ValueError, "points has no points"),
        (np.array([[0.0, np.nan, 0.0]] * 5), {}, ValueError, "points contains 5 NaN"),
        (np.array([["a", "b", "c"]]), {}, TypeError, "points must hold numbers"),
        (np.zeros((5, 3)), {"radius": -1.0}, ValueError, "radius must be > 0"),
        (np.zeros((5, 3)), {"radius": None}, TypeError, "radius must be a real number"),
        (np.zeros((5, 3)), {"max_nn": 0}, ValueError, "max_nn must be >= 1"),
        (np.zeros((5, 3)), {"normal_radius": 0.0}, ValueError, "normal_radius must be > 0"),
        (np.zeros((5, 3)), {"normal_max_nn": 2.5}, TypeError, "normal_max_nn must be an integer"),
        (np.zeros((5, 3)), {"normals": np.ones((4, 3))}, ValueError, r"normals must have one row per point"),
        (np.zeros((5, 3)), {"normals": np.zeros((5, 3))}, ValueError, "normals has 5 zero-length"),
        (np.zeros((5, 3)), {"normals": np.ones((3, 5))}, ValueError, "normals.*transposed"),
    ],
)
def test_bad_inputs(points, kwargs, exc, match):
    kwargs = {"radius": 1.0, **kwargs}
    with pytest.raises(exc, match=match):
        compute_fpfh(points, **kwargs)


def test_import_does_not_load_open3d():
    import subprocess
    import sys

    code = "import sys, pcreg.features; print('open3d' in sys.modules, 'torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]
