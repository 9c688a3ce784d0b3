"""estimate_voxel_size: the rule of voxel_size="auto"."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pcreg.ops import estimate_voxel_size, grid_subsample
from pcreg.ops.voxel import AUTO_CELLS, AUTO_POINTS_PER_VOXEL, _occupied


def _plane(n: int, size: float = 10.0) -> np.ndarray:
    u, v = np.meshgrid(np.linspace(0, size, n), np.linspace(0, size, n))
    return np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], axis=1)


def test_a_dense_cloud_gets_about_cells_voxels():
    pts = np.random.default_rng(0).uniform(0, 1, (60000, 3)) * [10, 10, 0.01]
    v = estimate_voxel_size(pts)
    assert _occupied(pts, v) == pytest.approx(AUTO_CELLS, rel=0.05)
    assert grid_subsample(pts, v).points.shape[0] == _occupied(pts, v)  # the count of grid_subsample's voxels


def test_a_sparse_cloud_gets_points_per_voxel():
    pts = _plane(40)  # 1600 points: fewer than AUTO_CELLS voxels can hold 1.5 points each
    v = estimate_voxel_size(pts)
    assert _occupied(pts, v) == pytest.approx(len(pts) / AUTO_POINTS_PER_VOXEL, rel=0.1)
    assert v > np.linalg.norm(pts[1] - pts[0])  # coarser than the spacing: neighbours merge


def test_the_estimate_follows_the_unit_and_ignores_the_position():
    pts = np.random.default_rng(1).normal(size=(20000, 3)) * [5, 2, 0.3]
    v = estimate_voxel_size(pts)
    assert estimate_voxel_size(pts * 1000) == pytest.approx(1000 * v, rel=0.02)
    assert estimate_voxel_size(pts + [1e5, -3e5, 20.0]) == pytest.approx(v, rel=0.02)


def test_the_pair_gets_the_coarser_of_its_clouds_estimates():
    dense, sparse = _plane(300), _plane(40)
    assert estimate_voxel_size(dense, sparse) == max(estimate_voxel_size(dense), estimate_voxel_size(sparse))


def test_the_bundled_lidar_pair_gets_its_tuned_voxel(lidar_pair):
    assert estimate_voxel_size(lidar_pair.source, lidar_pair.target) == pytest.approx(0.3, rel=0.1)


def test_deterministic_and_accepts_tensors():
    pts = np.random.default_rng(2).uniform(-1, 1, (5000, 3))
    assert estimate_voxel_size(pts) == estimate_voxel_size(pts.copy())
    assert estimate_voxel_size(torch.from_numpy(pts).float()) == pytest.approx(estimate_voxel_size(pts), rel=0.02)


@pytest.mark.parametrize("clouds, kwargs, match", [
    ((), {}, "at least one cloud"),
    ((np.zeros((5, 3)),), {}, "all its points are at one place"),
    ((np.zeros((1, 3)),), {}, "at least 2 needed"),
    ((np.full((5, 3), np.nan),), {}, "NaN"),
    ((np.zeros((5, 2)),), {}, r"shape \(N, 3\)"),
    ((np.eye(3), np.zeros((4, 3))), {}, r"clouds\[1\]: all its points"),
    ((np.eye(3),), {"cells": 0}, "cells must be >= 1"),
    ((np.eye(3),), {"points_per_voxel": 0.5}, "points_per_voxel must be >= 1"),
])
def test_bad_input_is_named(clouds, kwargs, match):
    with pytest.raises(ValueError, match=match):
        estimate_voxel_size(*clouds, **kwargs)
