"""pcreg.metrics.evaluate_registration: fitness, inlier RMSE and pairs against a brute-force reference."""

import math

import numpy as np
import pytest
import torch

from pcreg.geometry import apply_transform, random_transform
from pcreg.metrics import evaluate_registration


def _reference(source, target, T, distance):
    moved = source @ T[:3, :3].T + T[:3, 3]
    d = np.linalg.norm(moved[:, None, :] - target[None, :, :], axis=-1)
    j, dmin = d.argmin(axis=1), d.min(axis=1)
    rows = np.flatnonzero(dmin < distance)
    rmse = math.sqrt(np.mean(dmin[rows] ** 2)) if rows.size else math.inf
    return rows.size / len(source), rmse, np.stack([rows, j[rows]], axis=1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    target = rng.uniform(-1, 1, (150, 3))
    T = random_transform(rng=seed)
    source = apply_transform(target[:100] + rng.normal(0, 0.02, (100, 3)), np.linalg.inv(T))
    source = np.concatenate([source, rng.uniform(5, 6, (20, 3))])  # outliers
    fitness, rmse, pairs = evaluate_registration(source, target, T, 0.1)
    ref = _reference(source, target, T, 0.1)
    assert fitness == pytest.approx(ref[0]) and rmse == pytest.approx(ref[1], rel=1e-12)
    np.testing.assert_array_equal(pairs, ref[2])
    assert isinstance(fitness, float) and isinstance(rmse, float) and pairs.dtype == np.int64
    assert fitness <= 100 / 120


def test_hand_computed_strict_threshold_and_no_inliers():
    source = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    target = np.array([[0.0, 0.0, 0.3], [1.0, 0.0, 0.4]])
    fitness, rmse, pairs = evaluate_registration(source, target, np.eye(4), 0.4)  # 0.4 itself is out
    assert fitness == pytest.approx(1 / 3) and rmse == pytest.approx(0.3) and pairs.tolist() == [[0, 0]]
    fitness, rmse, pairs = evaluate_registration(source, target, np.eye(4), 0.01)
    assert fitness == 0.0 and rmse == math.inf and pairs.shape == (0, 2)


def test_torch_inputs_give_the_numpy_answer():
    rng = np.random.default_rng(3)
    source, target = rng.normal(size=(50, 3)), rng.normal(size=(60, 3))
    T = random_transform(rng=3)
    want = evaluate_registration(source, target, T, 0.5)
    got = evaluate_registration(torch.from_numpy(source), torch.from_numpy(target), torch.from_numpy(T), 0.5)
    assert got[:2] == want[:2]
    np.testing.assert_array_equal(got[2], want[2])


def test_bad_inputs():
    pts = np.zeros((5, 3))
    with pytest.raises(ValueError, match="max_correspondence_distance must be > 0"):
        evaluate_registration(pts, pts, np.eye(4), 0.0)
    with pytest.raises(ValueError, match="transposed"):
        evaluate_registration(pts.T, pts, np.eye(4), 1.0)
    with pytest.raises(ValueError, match="transformation"):
        evaluate_registration(pts, pts, 2 * np.eye(4), 1.0)
    with pytest.raises(ValueError, match="one \\(4, 4\\) transform"):
        evaluate_registration(pts, pts, np.stack([np.eye(4)] * 2), 1.0)
    with pytest.raises(ValueError, match="no points"):
        evaluate_registration(np.zeros((0, 3)), pts, np.eye(4), 1.0)
