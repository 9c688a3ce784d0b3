"""pcreg.ops.downsample: grid_subsample's barycentres plus the first input point of each voxel."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pcreg.ops import downsample, grid_subsample

from ._reference import read_lidar


def _first_points_ref(inverse: np.ndarray, m: int) -> np.ndarray:
    """Plain loop: the first input index that falls in each voxel."""
    first = np.full(m, -1, dtype=np.int64)
    for i, v in enumerate(inverse):
        if first[v] < 0:
            first[v] = i
    return first


@settings(deadline=None, max_examples=30)
@given(n=st.integers(1, 300), seed=st.integers(0, 2**32 - 1), voxel=st.floats(0.05, 2.0))
def test_barycentres_of_grid_subsample_and_first_points(n, seed, voxel):
    pts = np.random.default_rng(seed).normal(0, 1, (n, 3))
    sub, first = downsample(pts, voxel)
    ref = grid_subsample(pts, voxel)
    np.testing.assert_array_equal(sub, ref.points)
    np.testing.assert_array_equal(first, _first_points_ref(ref.inverse, len(ref.points)))
    assert first.dtype == np.int64 and np.all(np.diff(first) > 0)
    np.testing.assert_array_equal(ref.inverse[first], np.arange(len(first)))  # each representative is in its voxel


def test_real_scan_and_none():
    pts = read_lidar()
    sub, first = downsample(pts, 0.5)
    ref = grid_subsample(pts, 0.5)
    np.testing.assert_array_equal(first, _first_points_ref(ref.inverse, len(ref.points)))
    same, ids = downsample(pts, None)
    assert same is pts and ids.dtype == np.int64
    np.testing.assert_array_equal(ids, np.arange(len(pts)))


def test_torch_in_torch_out():
    pts = torch.rand(200, 3, dtype=torch.float32)
    sub, first = downsample(pts, 0.2)
    ref_sub, ref_first = downsample(pts.numpy(), 0.2)
    assert isinstance(sub, torch.Tensor) and sub.dtype == torch.float32 and first.dtype == torch.int64
    np.testing.assert_array_equal(sub.numpy(), ref_sub)
    np.testing.assert_array_equal(first.numpy(), ref_first)
    same, ids = downsample(pts, None)
    assert same is pts and isinstance(ids, torch.Tensor) and ids.tolist() == list(range(200))


def test_bad_inputs():
    with pytest.raises(ValueError, match="voxel_size must be > 0"):
        downsample(np.zeros((4, 3)), 0.0)
    with pytest.raises(ValueError, match="transposed"):
        downsample(np.zeros((3, 10)), None)
    with pytest.raises(ValueError, match="NaN"):
        downsample(np.full((4, 3), np.nan), 1.0)


def test_the_old_path_is_the_same_function():
    from pcreg.registration import classical

    assert classical.downsample is downsample
