import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcreg._numba import num_threads
from pcreg.ops import Subsampled, grid_subsample

from ._reference import grid_subsample_ref, read_lidar, split_lengths

TWO = min(2, numba.config.NUMBA_NUM_THREADS)  # a second numba thread, where the machine has one


@settings(deadline=None, max_examples=30)
@given(
    n=st.integers(1, 400),
    seed=st.integers(0, 2**32 - 1),
    voxel=st.floats(0.05, 2.0),
    parts=st.integers(1, 4),
)
def test_matches_groupby_reference(n, seed, voxel, parts):
    rng = np.random.default_rng(seed)
    pts = rng.normal(0, 1, (n, 3)) * rng.uniform(0.1, 3, 3) + rng.uniform(-100, 100, 3)
    lengths = split_lengths(n, parts, rng)
    out = grid_subsample(pts, voxel, lengths=lengths)
    ref_pts, ref_len, ref_inv = grid_subsample_ref(pts, voxel, lengths)
    np.testing.assert_array_equal(out.inverse, ref_inv)
    np.testing.assert_array_equal(out.lengths, ref_len)
    np.testing.assert_array_equal(out.points, ref_pts)  # same float64 summation order: exact
    assert out.inverse.dtype == np.int64 and out.lengths.dtype == np.int64


def test_real_scan_and_first_occurrence_order():
    pts = read_lidar()
    out = grid_subsample(pts, 0.3)
    assert isinstance(out, Subsampled)
    ref_pts, ref_len, ref_inv = grid_subsample_ref(pts, 0.3)
    np.testing.assert_array_equal(out.inverse, ref_inv)
    np.testing.assert_allclose(out.points, ref_pts, rtol=0, atol=1e-12)
    assert out.lengths.tolist() == [len(ref_pts)]
    # first-occurrence order: the first point of each voxel appears in increasing order
    first = np.full(len(out.points), len(pts))
    np.minimum.at(first, out.inverse, np.arange(len(pts)))
    assert (np.diff(first) > 0).all()
    # every barycentre lies in its voxel's bounds
    lo = pts.min(axis=0)
    cell = np.floor((pts - lo) / 0.3)
    np.testing.assert_array_equal(np.floor((out.points[out.inverse] - lo) / 0.3 + 1e-9), cell)


@settings(deadline=None, max_examples=15)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 500))
def test_order_invariance_as_a_set(seed, n):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-2, 2, (n, 3))
    perm = rng.permutation(n)
    a = grid_subsample(pts, 0.5)
    b = grid_subsample(pts[perm], 0.5)
    sa = a.points[np.lexsort(a.points.T)]
    sb = b.points[np.lexsort(b.points.T)]
    np.testing.assert_allclose(sa, sb, rtol=0, atol=1e-12)
    # the voxel partition is the same: points sharing a voxel still share it
    np.testing.assert_allclose(a.points[a.inverse][perm], b.points[b.inverse], rtol=0, atol=1e-12)


def test_batch_never_mixes_clouds():
    pts = np.random.default_rng(1).uniform(0, 1, (200, 3))
    both = np.concatenate([pts, pts])
    out = grid_subsample(both, 0.25, lengths=[200, 200])
    m = out.lengths[0]
    assert out.lengths.tolist() == [m, m]
    np.testing.assert_array_equal(out.points[:m], out.points[m:])
    assert (out.inverse[:200] < m).all() and (out.inverse[200:] >= m).all()
    single = grid_subsample(pts, 0.25)
    np.testing.assert_array_equal(out.points[:m], single.points)


def test_empty_cloud_in_batch_and_duplicates():
    pts = np.repeat([[1.0, 2.0, 3.0]], 7, axis=0)
    out = grid_subsample(pts, 0.1, lengths=[0, 7, 0])
    assert out.lengths.tolist() == [0, 1, 0]
    np.testing.assert_array_equal(out.points, [[1.0, 2.0, 3.0]])
    np.testing.assert_array_equal(out.inverse, np.zeros(7))


def test_dtypes():
    pts = np.random.default_rng(2).uniform(0, 1, (100, 3))
    assert grid_subsample(pts.astype(np.float32), 0.3).points.dtype == np.float32
    assert grid_subsample((pts * 10).astype(np.int32), 3).points.dtype == np.float64
    out32 = grid_subsample(pts.astype(np.float32), 0.3)
    ref = grid_subsample_ref(pts.astype(np.float32), 0.3)[0]
    np.testing.assert_array_equal(out32.points, ref.astype(np.float32))


def test_deterministic_and_thread_independent():
    pts = read_lidar("target")
    with num_threads(1):
        a = grid_subsample(pts, 0.2)
    with num_threads(TWO):
        b = grid_subsample(pts, 0.2)
    c = grid_subsample(pts, 0.2)
    for x, y in ((a, b), (a, c)):
        np.testing.assert_array_equal(x.points, y.points)
        np.testing.assert_array_equal(x.inverse, y.inverse)


def test_torch_in_torch_out():
    torch = pytest.importorskip("torch")
    pts = torch.rand(300, 3, dtype=torch.float32)
    out = grid_subsample(pts, 0.2, lengths=torch.tensor([100, 200]))
    assert isinstance(out.points, torch.Tensor) and out.points.dtype == torch.float32
    assert out.inverse.dtype == torch.int64 and out.lengths.dtype == torch.int64
    ref = grid_subsample(pts.numpy(), 0.2, lengths=[100, 200])
    np.testing.assert_array_equal(out.points.numpy(), ref.points)
    np.testing.assert_array_equal(out.inverse.numpy(), ref.inverse)


@pytest.mark.parametrize(
    ("points", "kwargs", "error", "match"),
    [
        (np.zeros((5, 3)), {"voxel_size": 0.0}, ValueError, "voxel_size"),
        (np.zeros((5, 3)), {"voxel_size": -1.0}, ValueError, "voxel_size"),
        (np.zeros((5, 3)), {"voxel_size": "a"}, TypeError, "voxel_size"),
        (np.zeros((3, 5)), {"voxel_size": 0.1}, ValueError, "transposed"),
        (np.zeros((0, 3)), {"voxel_size": 0.1}, ValueError, "points has no points"),
        (np.array([[0.0, np.nan, 0.0]]), {"voxel_size": 0.1}, ValueError, "points contains 1 NaN"),
        (np.zeros((5, 3)), {"voxel_size": 0.1, "lengths": [2, 2]}, ValueError, "lengths must sum"),
        (np.array([[0.0, 0, 0], [1e9, 0, 0]]), {"voxel_size": 1e-6}, ValueError, "voxel_size=1e-06 is too small"),
        ("abc", {"voxel_size": 0.1}, TypeError, "points"),
    ],
)
def test_bad_inputs(points, kwargs, error, match):
    with pytest.raises(error, match=match):
        grid_subsample(points, **kwargs)
