"""pcreg's numba normals and FPFH against Open3D's (the reference), and the Open3D-free pcreg engine."""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from pcreg.features import compute_fpfh
from pcreg.features import _fpfh_kernels as FK
from pcreg.features.fpfh import _fpfh, _hybrid, _radius_normals
from pcreg.ops import downsample

o3d = pytest.importorskip("open3d")

VOXEL = 0.3


# -- Open3D references (the code pcreg used before its own kernels) --------------------------------------


def _cloud(centred, normals=None):
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(centred))
    if normals is not None:
        cloud.normals = o3d.utility.Vector3dVector(normals)
    return cloud


def o3d_normals(points, radius, max_nn):
    centred = points - points.mean(axis=0)
    cloud = _cloud(centred)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    normals = np.array(np.asarray(cloud.normals), dtype=np.float64, order="C")
    normals[np.einsum("ij,ij->i", normals, centred) < 0] *= -1.0
    return normals


def o3d_fpfh(points, normals, radius, max_nn):
    feature = o3d.pipelines.registration.compute_fpfh_feature(
        _cloud(points - points.mean(axis=0), normals), o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn)
    )
    return np.array(np.asarray(feature.data).T, dtype=np.float64, order="C")


# -- clouds --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lidar_clouds(lidar_pair):
    return [np.ascontiguousarray(downsample(p, VOXEL)[0]) for p in (lidar_pair.source, lidar_pair.target)]


@pytest.fixture(scope="module")
def random_cloud():
    # a noisy slab with sparse parts: neighbourhoods of every size, some with fewer than 3 points
    rng = np.random.default_rng(0)
    return rng.uniform(-1.0, 1.0, (3000, 3)) * [5.0, 5.0, 1.0] + [100.0, -50.0, 20.0]


@pytest.fixture(scope="module")
def degenerate_cloud():
    """Exact lines, an exact plane (zero off-diagonal covariance entries), duplicates, isolated points.

    No two distances from a point are equal except at zero (duplicates): Open3D orders exact ties by its
    kd-tree, pcreg by index, which changes the rounding of a covariance (see the module notes).
    """
    rng = np.random.default_rng(1)
    line = np.c_[np.sort(rng.uniform(0, 0.6, 8)), np.zeros(8), np.zeros(8)] + [0.0, 3.0, 0.0]
    diagonal = np.sort(rng.uniform(0, 0.4, 8))[:, None] * [1.0, 2.0, -0.5] + [0.0, 0.0, 3.0]
    plane = np.c_[rng.uniform(0, 0.6, (40, 2)), np.zeros(40)] + [3.0, 0.0, 0.0]
    blob = rng.normal(size=(20, 3)) * 0.1 + [-3.0, 0.0, 0.0]
    isolated = np.array([[10.0, 10.0, 10.0], [-10.0, 10.0, 10.0], [10.0, -10.0, 10.05]])
    return np.r_[line, diagonal, plane, blob, blob[:5], isolated, rng.normal(size=(300, 3)) * [0.5, 0.5, 0.05]]


# -- parity --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("which", [0, 1])
def test_lidar_normals_and_fpfh_match_open3d(lidar_clouds, which):
    pts = lidar_clouds[which]
    ref_n = o3d_normals(pts, 2 * VOXEL, 30)
    normals = _radius_normals(pts, 2 * VOXEL, 30)
    # the same covariance arithmetic and eigensolver as Open3D: bit-identical here (tolerance 1e-12)
    np.testing.assert_allclose(normals, ref_n, rtol=0, atol=1e-12)
    ref_f = o3d_fpfh(pts, ref_n, 5 * VOXEL, 100)
    np.testing.assert_allclose(_fpfh(pts, ref_n, 5 * VOXEL, 100), ref_f, rtol=1e-9, atol=1e-9)  # kernel alone
    np.testing.assert_allclose(_fpfh(pts, normals, 5 * VOXEL, 100), ref_f, rtol=1e-6, atol=1e-9)  # end to end
    np.testing.assert_allclose(compute_fpfh(pts, radius=5 * VOXEL), ref_f, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("fixture", ["random_cloud", "degenerate_cloud"])
@pytest.mark.parametrize(("radius", "max_nn"), [(0.3, 30), (0.6, 5), (0.9, 100)])
def test_synthetic_normals_and_fpfh_match_open3d(request, fixture, radius, max_nn):
    pts = request.getfixturevalue(fixture)
    ref_n = o3d_normals(pts, radius, max_nn)
    normals = _radius_normals(pts, radius, max_nn)
    np.testing.assert_allclose(normals, ref_n, rtol=0, atol=1e-12)
    ref_f = o3d_fpfh(pts, ref_n, 2 * radius, max_nn)
    np.testing.assert_allclose(_fpfh(pts, normals, 2 * radius, max_nn), ref_f, rtol=1e-6, atol=1e-9)


def test_few_neighbours_give_open3d_defaults(degenerate_cloud):
    pts = degenerate_cloud
    _, counts, _ = _hybrid(pts - pts.mean(axis=0), 0.3, 30)
    lonely = counts < 3
    assert lonely.sum() >= 3  # the isolated points at least
    n = _radius_normals(pts, 0.3, 30)
    np.testing.assert_array_equal(np.abs(n[lonely]), [[0.0, 0.0, 1.0]] * int(lonely.sum()))
    f = compute_fpfh(pts, radius=0.3, max_nn=30)
    np.testing.assert_array_equal(f[counts <= 1], 0.0)  # alone in its radius: a zero descriptor


def test_radius_is_strict_and_neighbours_nearest_first():
    pts = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.5, 0, 0], [0.0, 0.25, 0]])
    tree = o3d.geometry.KDTreeFlann(_cloud(pts))
    for radius in (1.0, 0.5):
        idx, counts, d2 = _hybrid(pts, radius, 10)
        k, ref_idx, ref_d2 = tree.search_hybrid_vector_3d(pts[0], radius, 10)
        assert counts[0] == k
        np.testing.assert_array_equal(idx[0, :k], list(ref_idx))
        np.testing.assert_array_equal(d2[0, :k], list(ref_d2))
        assert np.isinf(d2[0, k:]).all()


def test_pair_feature_takes_the_end_with_the_larger_cosine():
    # two normals 1 ulp apart: Open3D swaps by |n . d| exactly (an acos would round both to one angle)
    p1, p2 = np.zeros(3), np.array([0.3, 0.1, -0.2])
    n1 = np.array([0.6, 0.0, 0.8])
    n2 = n1.copy()
    n2[0] = np.nextafter(n2[0], 1.0)
    d = (p2 - p1) / np.linalg.norm(p2 - p1)
    assert abs(n1 @ d) < abs(n2 @ d)
    f = FK.pair_feature(*p1, *n1, *p2, *n2)
    g = FK.pair_feature(*p2, *n2, *p1, *n1)
    assert f == g  # the same end chosen from both sides
    assert f[2] == pytest.approx(-(n2 @ d))  # f3 from the second end (the opposite sign of n1 . d)
    assert FK.pair_feature(*p1, *n1, *p1, *n2) == (0.0, 0.0, 0.0)  # coincident points


def test_deterministic(lidar_clouds):
    pts = lidar_clouds[0]
    a = compute_fpfh(pts, radius=5 * VOXEL)
    b = compute_fpfh(pts.copy(), radius=5 * VOXEL)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(_radius_normals(pts, 2 * VOXEL, 30), _radius_normals(pts, 2 * VOXEL, 30))


# -- the pipeline --------------------------------------------------------------------------------------


def test_fpfh_ransac_unchanged_against_open3d_features(lidar_pair, monkeypatch):
    from pcreg.features import fpfh as fpfh_module
    from pcreg.registration.classical import FPFHRansacRegistrator

    def reg():
        return FPFHRansacRegistrator(voxel_size=VOXEL, random_state=0)

    ours = reg().register(lidar_pair.source, lidar_pair.target)
    monkeypatch.setattr(fpfh_module, "_radius_normals", o3d_normals)
    monkeypatch.setattr(fpfh_module, "_fpfh", o3d_fpfh)
    ref = reg().register(lidar_pair.source, lidar_pair.target)
    assert ours.converged and ref.converged
    np.testing.assert_allclose(ours.transformation, ref.transformation, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(ours.correspondences, ref.correspondences)
    assert ours.info["num_matches"] == ref.info["num_matches"]


def test_pcreg_engine_never_imports_open3d():
    code = textwrap.dedent(
        """
        import sys
        from pcreg.data import load_lidar_pair
        from pcreg.registration import FPFHRansacRegistrator
        pair = load_lidar_pair()
        result = FPFHRansacRegistrator(engine="pcreg", voxel_size=0.3).register(pair.source, pair.target)
        assert result.converged
        print("open3d" in sys.modules)
        """
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "False"
