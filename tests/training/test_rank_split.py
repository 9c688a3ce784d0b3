"""rank_split: which pairs the ranks of a distributed step train (strided, or grouped by size)."""

from __future__ import annotations

import numpy as np
import pytest

from pcreg.training import Trainer, rank_split
from pcreg.training.loop import _seed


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


@pytest.mark.parametrize("args, kwargs, exc, match", [
    ((np.arange(4), 0), {}, ValueError, "world must be >= 1"),
    ((np.arange(4), 2.0), {}, TypeError, "world"),
    ((np.arange(4), 2), {"window": 0}, ValueError, "window must be >= 1"),
    ((np.arange(4).reshape(2, 2), 2), {}, ValueError, "order must be a 1-D array"),
    ((np.array([0, -1]), 2), {}, ValueError, "order must be a 1-D array"),
    ((np.arange(4), 2, np.ones(3)), {}, ValueError, r"sizes must be 1-D .* \(at least 4\)"),
])
def test_bad_inputs_name_themselves(args, kwargs, exc, match):
    with pytest.raises(exc, match=match):
        rank_split(*args, **kwargs)


def test_balance_ranks_must_be_a_flag():
    from tests.training._toy import toy_model

    with pytest.raises(TypeError, match="balance_ranks"):
        Trainer(toy_model(), balance_ranks="yes")


class _Epochs(list):
    """A dataset that draws new pairs every epoch (it has ``set_epoch``)."""

    def set_epoch(self, epoch):
        pass


def _ranks_pairs(train, monkeypatch, **options):
    """The pairs rank 0 of 2 trains in one epoch of ``Trainer._fit`` (steps recorded, not run; the other rank's
    share of the sizes filled in as ``all_gather_object`` would)."""
    import torch.distributed as dist

    from pcreg.losses import LOSS_TERMS
    from pcreg.training.loop import _LossModule
    from tests.training._toy import toy_model

    def gather(shares, share):
        shares[0] = share
        shares[1] = {k: len(train[k].source) + len(train[k].target) for k in range(1, len(train), 2)}

    monkeypatch.setattr(dist, "all_gather_object", gather)
    trainer = Trainer(toy_model(), {"epochs": 1, "pretrain_epochs": 0}, verbose=0, random_state=5, **options)
    trained = []

    def step(net, data, mine, position, teacher, prepared=None):
        trained.append(int(mine[position]))
        return dict.fromkeys((*LOSS_TERMS, "total"), 0.0)

    trainer._step = step
    trainer._fit(_LossModule(trainer.model, trainer.criterion), train, None, 0, 2, None)
    order = np.random.default_rng(_seed(5, 0)).permutation(len(train))  # the loop's order of epoch 0
    return trained, order


def _pairs(sizes):
    from pcreg.data import RegistrationPair

    rng = np.random.default_rng(0)
    return [RegistrationPair(rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), np.eye(4), name=f"p{k}")
            for k, n in enumerate(sizes)]


def test_the_trainer_gives_rank_0_its_column_of_the_balanced_split(monkeypatch):
    sizes = [50, 300, 120, 80, 260, 10, 200, 30]
    trained, order = _ranks_pairs(_pairs(sizes), monkeypatch)
    expected = rank_split(order, 2, 2 * np.array(sizes))[:, 0]
    assert trained == expected.tolist()
    assert trained != order[0::2].tolist()  # not the strided split


@pytest.mark.parametrize("case", ["balance_ranks=False", "set_epoch"])
def test_the_strided_split_without_balancing_or_for_new_pairs_every_epoch(monkeypatch, case):
    sizes = [50, 300, 120, 80, 260, 10, 200, 30]
    train = _Epochs(_pairs(sizes)) if case == "set_epoch" else _pairs(sizes)
    options = {"balance_ranks": False} if case == "balance_ranks=False" else {}
    trained, order = _ranks_pairs(train, monkeypatch, **options)
    assert trained == order[0::2].tolist()
