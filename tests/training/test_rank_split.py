"""rank_split: which pairs the ranks of a distributed step train (strided, or grouped by size)."""

from __future__ import annotations

import numpy as np
import pytest

from pcreg.training import Trainer, rank_split


@pytest.mark.parametrize("world", [1, 2, 3])
def test_without_sizes_it_is_the_strided_split(world):
    order = np.random.default_rng(world).permutation(23)
    table = rank_split(order, world)
    steps = 23 // world
    assert table.shape == (steps, world)
    for r in range(world):
        np.testing.assert_array_equal(table[:, r], order[: steps * world][r::world])


@pytest.mark.parametrize("world", [2, 3])
@pytest.mark.parametrize("window", [1, 4, 16])
def test_every_pair_once_and_steps_stay_in_their_window(world, window):
    rng = np.random.default_rng(7)
    order = rng.permutation(50)
    sizes = rng.integers(100, 30000, 50)
    table = rank_split(order, world, sizes, window=window)
    kept = order[: (50 // world) * world]
    assert sorted(table.ravel().tolist()) == sorted(kept.tolist())
    where = {int(k): i // (window * world) for i, k in enumerate(kept)}  # the window of each pair
    for s, row in enumerate(table):
        assert {where[int(k)] for k in row} == {s // window}


def test_the_steps_pairs_are_of_similar_size():
    """Heavy-tailed sizes (the shipped model's data: 2.6k-32k points): the slowest rank's pair per step, summed,
    comes close to the mean (the ideal) and far below the strided split's."""
    rng = np.random.default_rng(0)
    sizes = np.concatenate([rng.integers(2500, 4600, 384), rng.integers(9000, 32000, 384)])
    order = rng.permutation(len(sizes))
    strided = sizes[rank_split(order, 2)].max(axis=1).sum()
    balanced = sizes[rank_split(order, 2, sizes)].max(axis=1).sum()
    ideal = sizes.sum() / 2
    assert balanced < 1.1 * ideal < strided


def test_equal_sizes_keep_the_strided_split_and_the_result_is_deterministic():
    order = np.random.default_rng(3).permutation(40)
    np.testing.assert_array_equal(rank_split(order, 2, np.ones(40)), rank_split(order, 2))
    sizes = np.random.default_rng(4).integers(1, 9, 40)  # many ties
    np.testing.assert_array_equal(rank_split(order, 2, sizes), rank_split(order.copy(), 2, sizes.copy()))


def test_steps_follow_the_epochs_order():
    """Within a window the steps run in the order of their earliest pair: the largest pairs do not all come first."""
    order = np.arange(8)
    sizes = np.array([1, 2, 3, 4, 5, 6, 7, 8])
    table = rank_split(order, 2, sizes)
    assert table.tolist() == [[1, 0], [3, 2], [5, 4], [7, 6]]  # grouped by size, run from the earliest pair on
    firsts = [int(np.flatnonzero(np.isin(order, row)).min()) for row in table]
    assert firsts == sorted(firsts)


def test_balance_ranks_must_be_a_flag():
    from tests.training._toy import toy_model

    with pytest.raises(TypeError, match="balance_ranks"):
        Trainer(toy_model(), balance_ranks="yes")
