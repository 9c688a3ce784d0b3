"""The learned match filter: candidates, invariance, fitting, saving, and the shipped filter."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pcreg.geometry import apply_transform, random_transform
from pcreg.models.match_filter import (INPUTS, LabelledCandidates, MatchCandidates, MatchFilter, fit_match_filter,
                                       label_candidates, match_candidates)


def _cloud_and_features(n=300, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.random((n, 3)) * 10.0
    feats = rng.random((n, 12))
    return pts, feats


def test_candidates_are_both_directions_ranked_and_flag_mutual():
    fs = np.array([[0.0], [1.0], [5.0]])
    ft = np.array([[0.1], [0.9], [2.5]])
    pts = np.arange(9.0).reshape(3, 3)
    cand = match_candidates(pts, pts, fs, ft, voxel_size=1.0)
    # source 0 -> target 0, source 1 -> target 1 (both mutual), source 2 -> target 2 (its nearest, not mutual:
    # target 2's nearest source is 1)
    assert sorted(map(tuple, cand.pairs.tolist())) == [(0, 0), (1, 1), (1, 2), (2, 2)]
    mutual = {tuple(p): bool(m) for p, m in zip(cand.pairs.tolist(), cand.inputs[:, 2])}
    assert mutual == {(0, 0): True, (1, 1): True, (1, 2): False, (2, 2): False}
    best = np.minimum(cand.inputs[:, 0], cand.inputs[:, 1])
    assert np.all(np.diff(best) >= 0)  # best ratio first
    assert cand.inputs.shape == (4, len(INPUTS))
    assert len(match_candidates(pts, pts, fs, ft, 1.0, max_candidates=2).pairs) == 2


def test_inputs_do_not_change_under_rigid_motions():
    pts, feats = _cloud_and_features()
    cand = match_candidates(pts, pts, feats, feats[::-1].copy(), voxel_size=0.5)
    moved = match_candidates(apply_transform(pts, random_transform(rng=1)), apply_transform(pts, random_transform(rng=2)),
                             feats, feats[::-1].copy(), voxel_size=0.5)
    assert np.array_equal(cand.pairs, moved.pairs)
    np.testing.assert_allclose(moved.inputs, cand.inputs, atol=0.1)  # float32 lengths at the 1.5-voxel edge
    assert np.array_equal(moved.inputs[:, :4], cand.inputs[:, :4])


def test_candidates_errors():
    pts, feats = _cloud_and_features(5)
    with pytest.raises(ValueError, match="voxel_size"):
        match_candidates(pts, pts, feats, feats, voxel_size=0.0)
    with pytest.raises(ValueError, match="at least 2 descriptors"):
        match_candidates(pts[:1], pts, feats[:1], feats, voxel_size=1.0)


def _samples(num, seed, k=150, noise=0.3):
    """Labelled candidates of random clouds and their moved copies, with descriptors that are noisy copies of
    each other: noisy enough that most nearest neighbours in feature space are wrong, as FPFH's are."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(num):
        src = rng.random((k, 3)) * 20.0
        T = random_transform(rng=int(rng.integers(1 << 30)))
        tgt = apply_transform(src, T)
        fs = rng.random((k, 8))
        ft = fs + rng.normal(scale=noise, size=fs.shape)
        out.append(label_candidates(match_candidates(src, tgt, fs, ft, 1.0), src, tgt, 1.0, T))
    return out


def test_fit_learns_consistent_matches_and_is_deterministic():
    train = _samples(16, seed=0)
    assert 0.1 < np.mean([s.labels.mean() for s in train]) < 0.6
    model = fit_match_filter(train, epochs=4, random_state=0, log=None, hidden_dim=16)
    again = fit_match_filter(train, epochs=4, random_state=0, log=None, hidden_dim=16)
    for a, b in zip(model.state_dict().values(), again.state_dict().values()):
        assert torch.equal(a, b)
    test = _samples(4, seed=1)
    for s in test:
        prob = model.probabilities(s.candidates, s.source, s.target, s.voxel_size)
        assert prob[s.labels].mean() > prob[~s.labels].mean() + 0.2


def test_fit_needs_a_usable_sample():
    empty = _samples(1, seed=0)[0]
    empty = LabelledCandidates(*empty[:4], np.zeros_like(empty.labels))
    with pytest.raises(ValueError, match="no sample has a true match"):
        fit_match_filter([empty], epochs=1, log=None)


def test_save_load_round_trip(tmp_path):
    model = MatchFilter(hidden_dim=8, num_layers=1, group_norm=2, random_state=3)
    model.save(tmp_path / "f", extra={"training": {"note": "test"}})
    back = MatchFilter.load(tmp_path / "f")
    s = _samples(1, seed=2)[0]
    np.testing.assert_array_equal(model.probabilities(s.candidates, s.source, s.target, 1.0),
                                  back.probabilities(s.candidates, s.source, s.target, 1.0))
    with pytest.raises(FileNotFoundError, match="fpfh-filter"):
        MatchFilter.load(tmp_path / "missing")


def test_the_shipped_filter_loads_with_its_training_record():
    import json
    from pathlib import Path

    import pcreg

    model = MatchFilter.load("fpfh-filter")
    assert not model.training and model.sigma == 1.5
    meta = json.loads((Path(pcreg.__file__).parent / "weights" / "fpfh-filter" / "config.json").read_text())
    assert meta["training"]["pairs"] > 0 and meta["training"]["scans"]


def test_the_registrator_reloads_a_filter_saved_again(tmp_path):
    import os
    import time

    from pcreg.registration.classical import _load_match_filter

    folder = tmp_path / "f"
    MatchFilter(hidden_dim=8, num_layers=1, group_norm=2, random_state=1).save(folder)
    path = MatchFilter.weights_file(folder)
    first = _load_match_filter(str(path), path.stat().st_mtime_ns)
    assert _load_match_filter(str(path), path.stat().st_mtime_ns) is first  # loaded once per version
    time.sleep(0.01)
    MatchFilter(hidden_dim=8, num_layers=1, group_norm=2, random_state=2).save(folder)
    os.utime(path, ns=(time.time_ns(), time.time_ns()))
    second = _load_match_filter(str(path), path.stat().st_mtime_ns)
    assert second is not first
    assert not torch.equal(next(iter(first.state_dict().values())), next(iter(second.state_dict().values())))
