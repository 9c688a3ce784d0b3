"""The Trainer's throughput options: the prefetching thread and ``num_threads`` change no result (toy scale)."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from pcreg.data import RegistrationPair
from pcreg.training import CHECKPOINT_NAME, Trainer, TrainingRecipe, load_checkpoint
from pcreg.training import loop as loop_mod
from pcreg.training._prefetch import StepPrefetcher, thread_limit

from ._toy import flat_weights, toy_model

RECIPE = TrainingRecipe(epochs=2, pretrain_epochs=1, lr=1e-3, loss="cpu-small", overlap_threshold=0.2)


def _run(pairs, tmp=None, **options):
    model = toy_model(0)
    trainer = Trainer(model, RECIPE, checkpoint_dir=tmp, verbose=0, random_state=3, **options)
    history = trainer.fit(pairs)
    return model, trainer, history


def _without_seconds(history):
    return [{k: v for k, v in h.items() if k != "seconds"} for h in history]


@pytest.fixture(scope="module")
def plain_run(toy_pairs):
    """The plain loop (no prefetching): 2 epochs of 3 steps, the first teacher-forced."""
    model, trainer, history = _run(toy_pairs, prefetch=False)
    return flat_weights(model), history


def test_prefetching_gives_the_weights_of_the_plain_loop(toy_pairs, plain_run, monkeypatch):
    threads = []
    prepare = Trainer._prepare_step

    def spy(self, train, order, pos, global_step, teacher):
        threads.append((global_step, threading.current_thread() is threading.main_thread()))
        return prepare(self, train, order, pos, global_step, teacher)

    monkeypatch.setattr(Trainer, "_prepare_step", spy)
    model, trainer, history = _run(toy_pairs, prefetch=True)
    np.testing.assert_array_equal(flat_weights(model), plain_run[0])
    assert _without_seconds(history) == _without_seconds(plain_run[1])
    # each epoch's first step is prepared in the loop's thread, the others ahead in the prefetching thread
    assert sorted(threads) == [(0, True), (1, False), (2, False), (3, True), (4, False), (5, False)]
    assert not [t for t in threading.enumerate() if t.name.startswith("pcreg-prefetch")]  # the worker is gone


class _Killed(Exception):
    pass


def test_resume_with_prefetching_is_exact(toy_pairs, plain_run, tmp_path, monkeypatch):
    """Killed inside epoch 2 (the next step already prefetched), then resumed in chunks: the plain run's weights."""
    orig_step = Trainer._step

    def dying_step(self, *args):
        if self.state.global_step == 5:  # step 5 was prefetched during step 4 (after the checkpoint of step 4)
            raise _Killed
        return orig_step(self, *args)

    monkeypatch.setattr(Trainer, "_step", dying_step)
    with pytest.raises(_Killed):
        Trainer(toy_model(0), RECIPE, checkpoint_dir=tmp_path, checkpoint_every=4, verbose=0, random_state=3,
                prefetch=True).fit(toy_pairs)
    monkeypatch.undo()
    assert not [t for t in threading.enumerate() if t.name.startswith("pcreg-prefetch")]
    saved = load_checkpoint(tmp_path / CHECKPOINT_NAME)["state"]
    assert (saved["epoch"], saved["position"], saved["global_step"]) == (1, 1, 4)
    # one step with a tiny max_time (stops with the next step prefetched), then to the end
    chunk = Trainer(toy_model(1), RECIPE, checkpoint_dir=tmp_path, max_time=1e-9, verbose=0, random_state=3,
                    prefetch=True)
    chunk.fit(toy_pairs, resume=True)
    assert chunk.stopped_early and chunk.state.global_step == 5
    model = toy_model(2)
    history = Trainer(model, RECIPE, checkpoint_dir=tmp_path, verbose=0, random_state=3,
                      prefetch=True).fit(toy_pairs, resume=True)
    np.testing.assert_array_equal(flat_weights(model), plain_run[0])
    assert _without_seconds(history) == _without_seconds(plain_run[1])


def test_prefetching_skips_unusable_pairs_as_the_plain_loop(toy_pairs):
    """A pair too small for the network is skipped (the next one taken) the same way in the prefetching thread."""
    tiny = RegistrationPair(toy_pairs[0].source[:20], toy_pairs[0].target[:20], toy_pairs[0].T_target_source,
                            name="tiny")
    pairs = [toy_pairs[0], tiny, toy_pairs[1], toy_pairs[2]]
    recipe = RECIPE.replace(epochs=1, pretrain_epochs=0)
    weights = []
    for prefetch in (False, True):
        model = toy_model(0)
        Trainer(model, recipe, verbose=0, random_state=3, prefetch=prefetch).fit(pairs)
        weights.append(flat_weights(model))
    np.testing.assert_array_equal(weights[0], weights[1])


def test_a_bad_pair_fails_at_its_step_with_prefetching(toy_pairs):
    bad = RegistrationPair(toy_pairs[0].source, toy_pairs[0].target, None, name="no-pose")
    pairs = [toy_pairs[0], toy_pairs[1], bad]
    trainer = Trainer(toy_model(0), RECIPE.replace(epochs=1, pretrain_epochs=0), verbose=0, random_state=3)
    order = np.random.default_rng(loop_mod._seed(3, 0)).permutation(3)
    with pytest.raises(ValueError, match="has no T_target_source"):
        trainer.fit(pairs)
    assert trainer.state.global_step == int(np.flatnonzero(order == 2)[0])  # the steps before it ran
    assert not [t for t in threading.enumerate() if t.name.startswith("pcreg-prefetch")]


def test_num_threads_is_restored_and_changes_no_result(toy_pairs, plain_run):
    torch.set_num_threads(2)
    model, trainer, _ = _run(toy_pairs, prefetch=False, num_threads=1)
    assert torch.get_num_threads() == 2  # restored after fit
    np.testing.assert_array_equal(flat_weights(model), plain_run[0])
    with thread_limit(None):
        assert torch.get_num_threads() == 2


def test_step_prefetcher_contract():
    calls = []

    def fn(x):
        calls.append((x, threading.current_thread() is threading.main_thread()))
        if x < 0:
            raise ValueError(f"bad {x}")
        return 10 * x

    with StepPrefetcher(numba_threads=1) as pf:
        assert pf.take("a", fn, 1) == 10  # not submitted: computed here
        pf.submit("b", fn, 2)
        assert pf.take("b", fn, 2) == 20
        pf.submit("c", fn, -1)
        with pytest.raises(ValueError, match="bad -1"):  # raised where the step takes it
            pf.take("c", fn, -1)
        pf.submit("d", fn, 4)
        assert pf.take("e", fn, 5) == 50  # another step: the prefetched one is dropped
    assert calls[0] == (1, True) and (2, False) in calls and (5, True) in calls


@pytest.mark.parametrize("param, value, exc", [("prefetch", "yes", TypeError), ("num_threads", 0, ValueError),
                                               ("num_threads", 1.5, TypeError)])
def test_bad_throughput_options_name_themselves(param, value, exc):
    with pytest.raises(exc, match=param):
        Trainer(toy_model(0), **{param: value})
