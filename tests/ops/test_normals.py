import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcreg._numba import num_threads
from pcreg.ops import estimate_normals, grid_subsample
from pcreg.ops._kernels import smallest_eigenvector

from ._reference import normals_ref, read_lidar

TWO = min(2, numba.config.NUMBA_NUM_THREADS)  # a second numba thread, where the machine has one


@settings(deadline=None, max_examples=50)
@given(seed=st.integers(0, 2**32 - 1), log_scale=st.floats(-6, 6), flat=st.floats(1e-4, 1.0))
def test_closed_form_eigenvector_matches_eigh(seed, log_scale, flat):
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    lam = np.sort(rng.uniform(0.5, 1.0, 3)) * 10.0**log_scale
    lam[0] *= flat  # from isotropic-ish to very flat
    a = (q * lam) @ q.T
    a = (a + a.T) / 2
    v = np.array(smallest_eigenvector(a[0, 0], a[0, 1], a[0, 2], a[1, 1], a[1, 2], a[2, 2]))
    w, vecs = np.linalg.eigh(a)
    assert abs(np.linalg.norm(v) - 1) < 1e-12
    gap = (w[1] - w[0]) / w[2]
    if gap > 1e-3:
        assert abs(v @ vecs[:, 0]) > 1 - 1e-6
    # always an approximate eigenvector of the smallest eigenvalue (residual relative to the scale)
    assert np.linalg.norm(a @ v - w[0] * v) <= 1e-6 * w[2] + 2 * (w[1] - w[0])


def test_degenerate_matrices():
    assert smallest_eigenvector(0, 0, 0, 0, 0, 0) == (0.0, 0.0, 1.0)
    assert smallest_eigenvector(2, 0, 0, 2, 0, 2) == (0.0, 0.0, 1.0)
    # rank one (a line along (1, 1, 0)): any unit vector orthogonal to the line
    d = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)
    a = np.outer(d, d)
    v = np.array(smallest_eigenvector(a[0, 0], a[0, 1], a[0, 2], a[1, 1], a[1, 2], a[2, 2]))
    assert abs(v @ d) < 1e-12 and abs(np.linalg.norm(v) - 1) < 1e-12


def test_plane_orientation_rules():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-1, 1, (500, 2))
    plane = np.c_[xy, 0.001 * rng.normal(size=500)]
    up = estimate_normals(plane, 12, viewpoint=[0, 0, 5])
    np.testing.assert_allclose(up[:, 2], 1.0, atol=1e-3)
    down = estimate_normals(plane, 12, viewpoint=np.array([0.0, 0.0, -5.0]))
    np.testing.assert_allclose(down, -up)
    np.testing.assert_allclose(np.linalg.norm(up, axis=1), 1.0, rtol=1e-12)


def test_sphere_outwards_from_centroid():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(2000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    p += [3.0, -2.0, 1.0]
    n = estimate_normals(p, 16)
    radial = p - [3.0, -2.0, 1.0]
    assert (np.einsum("ij,ij->i", n, radial) > 0.95).all()


def test_real_scan_matches_eigh_reference():
    pts = grid_subsample(read_lidar(), 0.15).points
    n = estimate_normals(pts, 16, viewpoint=np.zeros(3))
    ref, w = normals_ref(pts, 16)
    ok = (w[:, 1] - w[:, 0]) > 1e-3 * w[:, 2]
    assert ok.mean() > 0.95
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", n, ref))[ok], 1.0, atol=1e-6)
    assert (np.einsum("ij,ij->i", n, -pts) >= 0).all()  # faces the sensor at the origin


def test_batches_per_cloud_and_viewpoints():
    rng = np.random.default_rng(2)
    a, b = rng.uniform(0, 1, (300, 3)), rng.uniform(0, 1, (200, 3))
    both = estimate_normals(np.r_[a, b], 10, lengths=[300, 200], viewpoint=[[0, 0, 9], [9, 0, 0]])
    np.testing.assert_array_equal(both[:300], estimate_normals(a, 10, viewpoint=[0, 0, 9]))
    np.testing.assert_array_equal(both[300:], estimate_normals(b, 10, viewpoint=[9, 0, 0]))
    default = estimate_normals(np.r_[a, b], 10, lengths=[300, 200])
    np.testing.assert_array_equal(default[300:], estimate_normals(b, 10))


def test_small_and_degenerate_clouds():
    line = np.c_[np.linspace(0, 1, 10), np.zeros(10), np.zeros(10)]
    n = estimate_normals(line, 4)
    np.testing.assert_allclose(n[:, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)
    same = estimate_normals(np.ones((5, 3)), 3)  # coincident points: (0, 0, 1)
    np.testing.assert_array_equal(same, np.tile([0.0, 0.0, 1.0], (5, 1)))
    tri = estimate_normals(np.eye(3), 16, viewpoint=[0, 0, 0])  # k > N uses all points
    np.testing.assert_allclose(tri, -np.ones((3, 3)) / np.sqrt(3), atol=1e-12)


def test_deterministic_threads_dtype_torch():
    pts = grid_subsample(read_lidar("target"), 0.2).points
    with num_threads(1):
        a = estimate_normals(pts, 16)
    with num_threads(TWO):
        b = estimate_normals(pts, 16)
    np.testing.assert_array_equal(a, b)
    assert estimate_normals(pts.astype(np.float32), 8).dtype == np.float32
    torch = pytest.importorskip("torch")
    t = estimate_normals(torch.from_numpy(pts).float(), 8)
    assert isinstance(t, torch.Tensor) and t.dtype == torch.float32
    np.testing.assert_array_equal(t.numpy(), estimate_normals(pts.astype(np.float32), 8))
    # a host viewpoint goes with tensors on any device
    assert estimate_normals(torch.from_numpy(pts), 8, viewpoint=[0, 0, 0]).dtype == torch.float64


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"k": 2}, ValueError, "k must be >= 3"),
        ({"k": 0}, ValueError, "k must be >= 3"),
        ({"k": 4.0}, TypeError, "k must be an integer"),
        ({"viewpoint": [0.0, 1.0]}, ValueError, "viewpoint must have shape"),
        ({"viewpoint": [[0.0, 1.0, 2.0]] * 2}, ValueError, "viewpoint must have shape"),
        ({"viewpoint": [np.nan, 0, 0]}, ValueError, "viewpoint contains 1 NaN"),
        ({"lengths": [3, 3]}, ValueError, "lengths must sum"),
    ],
)
def test_bad_inputs(kwargs, error, match):
    with pytest.raises(error, match=match):
        estimate_normals(np.random.default_rng(0).uniform(size=(10, 3)), **{"k": 4, **kwargs})


def test_bad_points():
    with pytest.raises(ValueError, match="points must have shape .* looks transposed"):
        estimate_normals(np.zeros((3, 10)))
