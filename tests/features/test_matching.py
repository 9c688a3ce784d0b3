"""mutual_matches: against a brute-force reference, symmetry on real FPFH, fallback, array kinds, errors."""

import logging

import numpy as np
import pytest
import torch

from pcreg.features import compute_fpfh, mutual_matches
from pcreg.ops import grid_subsample

VOXEL = 0.5


def reference(fs, ft, mutual):
    d = ((fs[:, None, :] - ft[None, :, :]) ** 2).sum(axis=2)
    fwd = d.argmin(axis=1)
    rows = np.arange(len(fs))
    if not mutual:
        return np.stack([rows, fwd], axis=1)
    back = d.argmin(axis=0)
    keep = back[fwd] == rows
    return np.stack([rows[keep], fwd[keep]], axis=1)


@pytest.fixture(scope="module")
def real_features(lidar_pair):
    out = []
    for cloud in (lidar_pair.source, lidar_pair.target):
        pts = grid_subsample(cloud, VOXEL).points
        out.append(compute_fpfh(pts, radius=5 * VOXEL))
    return out


@pytest.mark.parametrize("mutual", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_brute_force_reference(seed, mutual):
    rng = np.random.default_rng(seed)
    fs, ft = rng.normal(size=(200, 8)), rng.normal(size=(150, 8))
    np.testing.assert_array_equal(mutual_matches(fs, ft, mutual=mutual, min_mutual=0), reference(fs, ft, mutual))


def test_real_pair_mutual_is_symmetric_and_a_subset(real_features):
    fs, ft = real_features
    m = mutual_matches(fs, ft)
    assert m.dtype == np.int64 and m.ndim == 2 and m.shape[1] == 2
    assert 50 < len(m) < len(fs)
    back = mutual_matches(ft, fs)
    assert {tuple(r) for r in m} == {tuple(r) for r in back[:, ::-1]}
    one_way = mutual_matches(fs, ft, mutual=False)
    np.testing.assert_array_equal(one_way[:, 0], np.arange(len(fs)))
    assert {tuple(r) for r in m} <= {tuple(r) for r in one_way}
    assert len(np.unique(m[:, 1])) == len(m)  # mutual: each target used once
    np.testing.assert_array_equal(mutual_matches(fs, ft), m)  # deterministic


def test_fallback_to_one_way_when_too_few_mutual(caplog):
    fs = np.array([[0.0], [0.1], [0.2], [10.0]])
    ft = np.array([[0.0]])
    with caplog.at_level(logging.WARNING, logger="pcreg.features.matching"):
        out = mutual_matches(fs, ft, min_mutual=2)
    assert out.tolist() == [[0, 0], [1, 0], [2, 0], [3, 0]]
    assert "falling back" in caplog.text
    assert mutual_matches(fs, ft, min_mutual=1).tolist() == [[0, 0]]


def test_torch_in_torch_out():
    rng = np.random.default_rng(0)
    fs, ft = rng.normal(size=(30, 33)), rng.normal(size=(40, 33))
    out = mutual_matches(torch.from_numpy(fs).float(), torch.from_numpy(ft).float(), min_mutual=0)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.int64
    np.testing.assert_array_equal(out.numpy(), mutual_matches(fs, ft, min_mutual=0))


@pytest.mark.parametrize(
    "fs, ft, kwargs, exc, match",
    [
        (np.zeros((5, 33)), np.zeros((5, 32)), {}, ValueError, "same number of channels"),
        (np.zeros(33), np.zeros((5, 33)), {}, ValueError, r"features_source must have shape \(N, C\).*\[None, :\]"),
        (np.zeros((0, 33)), np.zeros((5, 33)), {}, ValueError, "features_source must hold at least one"),
        (np.zeros((5, 33)), np.full((5, 33), np.nan), {}, ValueError, "features_target contains 165 NaN"),
        (np.zeros((5, 33)), np.array([["x"] * 33]), {}, TypeError, "features_target must hold numbers"),
        (np.zeros((5, 33)), np.zeros((5, 33)), {"mutual": "yes"}, TypeError, "mutual must be True or False"),
        (np.zeros((5, 33)), np.zeros((5, 33)), {"min_mutual": -1}, ValueError, "min_mutual must be >= 0"),
    ],
)
def test_bad_inputs(fs, ft, kwargs, exc, match):
    with pytest.raises(exc, match=match):
        mutual_matches(fs, ft, **kwargs)
