"""The training loop: exact resume, checkpoints, teacher forcing, determinism, parameter checks (toy scale)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pcreg.models import MTPCRConfig
from pcreg.training import CHECKPOINT_NAME, Trainer, TrainingRecipe, load_checkpoint, save_checkpoint
from pcreg.training import loop as loop_mod

from ._toy import flat_weights, toy_config, toy_model

RECIPE = dict(recipe=TrainingRecipe(epochs=2, pretrain_epochs=1, lr=1e-3, loss="cpu-small", overlap_threshold=0.2),
              verbose=0, random_state=3)


def recipe(**changes) -> TrainingRecipe:
    """The toy runs' recipe with some fields changed."""
    return TrainingRecipe(loss="cpu-small", overlap_threshold=0.2).replace(**changes)


def _same_state(a, b) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def _without_seconds(history):
    return [{k: v for k, v in h.items() if k != "seconds"} for h in history]


class _Killed(Exception):
    pass


def test_resume_is_exact(toy_pairs, tmp_path, monkeypatch):
    # 2 epochs of 3 steps, uninterrupted
    full = toy_model(0)
    ref = Trainer(full, checkpoint_dir=tmp_path / "a", **RECIPE)
    ref_history = ref.fit(toy_pairs)
    assert ref.state.global_step == 6 and len(ref_history) == 2

    # the same run killed after the checkpoint of step 4 (inside epoch 2) ...
    orig_step = Trainer._step

    def dying_step(self, *args):
        if self.state.global_step == 4:
            raise _Killed
        return orig_step(self, *args)

    monkeypatch.setattr(Trainer, "_step", dying_step)
    with pytest.raises(_Killed):
        Trainer(toy_model(0), checkpoint_dir=tmp_path / "b", checkpoint_every=4, **RECIPE).fit(toy_pairs)
    monkeypatch.undo()
    saved = load_checkpoint(tmp_path / "b" / CHECKPOINT_NAME)["state"]
    assert (saved["epoch"], saved["position"], saved["global_step"]) == (1, 1, 4)
    before_kill = saved["running"]["_seconds"]  # the time of epoch 2's first step
    assert before_kill > 0

    # ... continued in a "new process" (fresh model) for one step with a tiny max_time, then to the end
    chunk = Trainer(toy_model(123), checkpoint_dir=tmp_path / "b", max_time=1e-9, **RECIPE)
    chunk.fit(toy_pairs, resume=True)
    assert chunk.stopped_early and chunk.state.global_step == 5
    model = toy_model(456)
    last = Trainer(model, checkpoint_dir=tmp_path / "b", **RECIPE)
    history = last.fit(toy_pairs, resume=True)
    assert not last.stopped_early and last.state.global_step == 6
    assert _same_state(model, full)
    assert _without_seconds(history) == _without_seconds(ref_history)
    assert history[1]["seconds"] > before_kill  # the epoch's time adds up over its three chunks
    # a finished run resumes to itself
    again = Trainer(toy_model(7), checkpoint_dir=tmp_path / "b", **RECIPE)
    assert _without_seconds(again.fit(toy_pairs, resume=True)) == _without_seconds(ref_history)
    assert _same_state(again.model, full)


@pytest.fixture(scope="module")
def one_step_run(tmp_path_factory, toy_pairs):
    folder = tmp_path_factory.mktemp("run")
    torch.set_num_threads(1)
    trainer = Trainer(toy_model(0), recipe(epochs=1, max_steps_per_epoch=1), checkpoint_dir=folder, verbose=0)
    trainer.fit(toy_pairs)
    return folder


def test_checkpoint_content(one_step_run):
    ckpt = load_checkpoint(one_step_run / CHECKPOINT_NAME)
    assert ckpt["format"] == "pcreg-mtpcr-checkpoint-2"
    assert ckpt["recipe"] == recipe(epochs=1, max_steps_per_epoch=1).to_dict() and ckpt["random_state"] == 0
    assert ckpt["config"] == toy_config().to_dict()
    assert ckpt["state"]["global_step"] == 1 and len(ckpt["state"]["history"]) == 1
    assert sorted(p.name for p in one_step_run.iterdir()) == [CHECKPOINT_NAME]


def test_resume_with_other_config_raises(one_step_run, toy_pairs):
    other = toy_model(0, toy_config().replace(coarse__coarse_dim=32))
    trainer = Trainer(other, recipe(epochs=1, max_steps_per_epoch=1), checkpoint_dir=one_step_run, verbose=0)
    with pytest.raises(ValueError, match=r"another model configuration \(differs in \['coarse.coarse_dim'\]\)"):
        trainer.fit(toy_pairs, resume=True)


def test_resume_across_inference_only_fields(one_step_run, toy_pairs, tmp_path):
    """The inference section never touches a training step: a run resumes across it."""
    model = toy_model(0, toy_config().replace(inference__pose="svd"))
    trainer = Trainer(model, recipe(epochs=1, max_steps_per_epoch=1), checkpoint_dir=one_step_run, verbose=0)
    history = trainer.fit(toy_pairs, resume=True)  # the finished run resumes to itself
    assert len(history) == 1 and trainer.state.global_step == 1


def test_the_optimizer_is_fused_also_after_resuming_an_unfused_checkpoint(one_step_run, toy_pairs, tmp_path):
    ckpt = load_checkpoint(one_step_run / CHECKPOINT_NAME)
    assert all(g["fused"] for g in ckpt["optimizer"]["param_groups"])
    for g in ckpt["optimizer"]["param_groups"]:  # as the loop's unfused AdamW wrote them
        g.update(fused=None, foreach=None)
    (tmp_path / "old").mkdir()
    save_checkpoint(ckpt, tmp_path / "old" / CHECKPOINT_NAME)
    trainer = Trainer(toy_model(0), recipe(epochs=2, max_steps_per_epoch=1), checkpoint_dir=tmp_path / "old", verbose=0)
    trainer.fit(toy_pairs, resume=True)
    assert trainer.state.global_step == 2 and all(g["fused"] for g in trainer.optimizer.param_groups)


def test_resume_from_a_checkpoint_of_the_flat_format(one_step_run, toy_pairs, tmp_path):
    """A checkpoint of an earlier release (flat config, the Trainer's former arguments) still resumes."""
    ckpt = load_checkpoint(one_step_run / CHECKPOINT_NAME)
    flat = {"backbone": {k: v for k, v in ckpt["config"]["backbone"].items() if k != "max_points"},
            "max_points": 400, "hidden_dim": 64, "group_norm": 8, "coarse_dim": 64, "num_blocks": 1,
            "orders": ["z"], "sigma_c": 1.8, "sigma_d": 4.8, "detector_k": 16, "keypoint_embed_dim": 32,
            "descriptor_dim": 32, "keypoint_node_radius": ckpt["config"]["keypoints"]["node_radius"],
            "filter_sigma": 1.0, "filter_layers": 2, "local_matching_radius": 0.75, "fine_descriptor_dim": 16,
            "pretrain_feat_epochs": 1, "overlap_threshold": 0.2, "loss": "cpu-small"}
    old = {**ckpt, "format": "pcreg-mtpcr-checkpoint-1", "config": flat,
           "recipe": {"epochs": 1, "lr": 1e-4, "weight_decay": 1e-4, "lr_step": 5, "lr_gamma": 0.9, "grad_clip": 0.5,
                      "pretrain_epochs": None, "random_state": 0, "max_steps_per_epoch": 1}}
    old.pop("random_state")
    save_checkpoint(old, tmp_path / CHECKPOINT_NAME)
    trainer = Trainer(toy_model(5), recipe(epochs=2, max_steps_per_epoch=1), checkpoint_dir=tmp_path, verbose=0)
    history = trainer.fit(toy_pairs, resume=True)
    assert len(history) == 2 and trainer.state.global_step == 2
    with pytest.raises(ValueError, match=r"other training settings \(\['lr'\]\)"):
        Trainer(toy_model(5), recipe(epochs=2, max_steps_per_epoch=1, lr=1e-3), checkpoint_dir=tmp_path,
                verbose=0).fit(toy_pairs, resume=True)


def test_the_scheduler_also_steps_every_lr_step_iterations(toy_pairs):
    trainer = Trainer(toy_model(0), recipe(epochs=1, max_steps_per_epoch=3, lr_step=1, lr_gamma=0.5,
                                           lr_step_iterations=2), verbose=0)
    history = trainer.fit(toy_pairs)
    # one step after iteration 2, one at the epoch's end: 1e-4 * 0.5 ** 2
    assert trainer.optimizer.param_groups[0]["lr"] == pytest.approx(2.5e-5)
    assert history[0]["lr"] == pytest.approx(5e-5)  # recorded before the epoch-end step


def test_resume_with_other_recipe_raises(one_step_run, toy_pairs):
    trainer = Trainer(toy_model(0), recipe(epochs=1, max_steps_per_epoch=1, lr=5e-4), checkpoint_dir=one_step_run, verbose=0)
    with pytest.raises(ValueError, match=r"other training settings \(\['lr'\]\)"):
        trainer.fit(toy_pairs, resume=True)


def test_resume_needs_checkpoint_dir(toy_pairs):
    with pytest.raises(ValueError, match="resume=True needs checkpoint_dir"):
        Trainer(toy_model(0), recipe(epochs=1), verbose=0).fit(toy_pairs, resume=True)


def test_resume_must_be_a_flag(toy_pairs, tmp_path):
    trainer = Trainer(toy_model(0), recipe(epochs=1), checkpoint_dir=tmp_path, verbose=0)
    with pytest.raises(TypeError, match="resume must be True or False"):
        trainer.fit(toy_pairs, resume="no")  # a truthy string must not resume


def test_resume_without_checkpoint_starts_fresh(toy_pairs, tmp_path):
    trainer = Trainer(toy_model(0), recipe(epochs=1, max_steps_per_epoch=1), checkpoint_dir=tmp_path / "new", verbose=0)
    history = trainer.fit(toy_pairs, resume=True)
    assert len(history) == 1 and trainer.state.global_step == 1
    assert (tmp_path / "new" / CHECKPOINT_NAME).is_file()


def test_teacher_forcing_then_pose(toy_pairs, monkeypatch):
    model = toy_model(0)
    trainer = Trainer(model, recipe(epochs=2, pretrain_epochs=1, max_steps_per_epoch=1), verbose=0)
    seen = []
    forward, criterion_forward = model.forward, trainer.criterion.forward
    masks = []

    def spy_forward(inputs, *, coarse_mask=None):
        out = forward(inputs, coarse_mask=coarse_mask)
        masks.append((coarse_mask, out.coarse_correspondences))
        return out

    def spy_criterion(output, T, *, pose=True):
        terms = criterion_forward(output, T, pose=pose)
        seen.append((pose, float(terms["pose"].detach())))
        return terms

    monkeypatch.setattr(model, "forward", spy_forward)
    monkeypatch.setattr(trainer.criterion, "forward", spy_criterion)
    history = trainer.fit(toy_pairs)

    (mask0, corr0), (mask1, _) = masks
    assert mask0 is not None and mask0.dtype == torch.bool and mask1 is None
    assert len(corr0) > 0 and bool(mask0[corr0[:, 0], corr0[:, 1]].all())
    assert seen[0] == (False, 0.0) and seen[1][0] is True and seen[1][1] > 0
    assert history[0]["pose"] == 0.0 and history[0]["teacher_forced"] == 1.0
    assert history[1]["pose"] > 0.0 and history[1]["teacher_forced"] == 0.0


def test_same_random_state_same_weights(toy_pairs):
    a, b = toy_model(0), toy_model(0)
    start = flat_weights(a)
    for m in (a, b):
        Trainer(m, recipe(epochs=1, max_steps_per_epoch=2, pretrain_epochs=0, lr=1e-3), random_state=5, verbose=0).fit(toy_pairs)
    assert _same_state(a, b)
    assert not np.array_equal(flat_weights(a), start)


def test_data_order_depends_on_random_state_and_epoch():
    orders = [np.random.default_rng(loop_mod._seed(rs, e)).permutation(10) for rs, e in ((0, 0), (0, 1), (1, 0))]
    assert not np.array_equal(orders[0], orders[1]) and not np.array_equal(orders[0], orders[2])


@pytest.mark.parametrize("param, value, exc", [
    ("checkpoint_every", 0, ValueError), ("max_time", -1.0, ValueError), ("random_state", 1.5, TypeError),
    ("recipe", 3, TypeError), ("recipe", "modelnet", ValueError),
])
def test_bad_parameters_name_themselves(param, value, exc):
    with pytest.raises(exc, match=param):
        Trainer(toy_model(0), **{param: value})


def test_bad_training_data(toy_pairs):
    from pcreg.data import RegistrationPair

    trainer = Trainer(toy_model(0), recipe(epochs=1), verbose=0)
    with pytest.raises(ValueError, match="train has no pairs"):
        trainer.fit([])
    p = toy_pairs[0]
    with pytest.raises(ValueError, match="no T_target_source"):
        trainer.fit([RegistrationPair(p.source, p.target, None)])


def test_a_ddp_checkpoint_inside_an_epoch_resumes_only_with_its_split(one_step_run, toy_pairs, tmp_path, monkeypatch):
    """balance_ranks decides each rank's pairs: a DDP run stopped mid-epoch resumes with the split it was written
    with (a checkpoint without the key predates the option: the strided split)."""
    ckpt = load_checkpoint(one_step_run / CHECKPOINT_NAME)
    assert ckpt["balance_ranks"] is True
    del ckpt["balance_ranks"]
    ckpt["state"]["position"] = 1
    (tmp_path / "old").mkdir()
    save_checkpoint(ckpt, tmp_path / "old" / CHECKPOINT_NAME)
    monkeypatch.setattr(loop_mod, "_distributed", lambda: (0, 2))
    trainer = Trainer(toy_model(0), recipe(epochs=1, max_steps_per_epoch=1), checkpoint_dir=tmp_path / "old", verbose=0)
    before = flat_weights(trainer.model)
    with pytest.raises(ValueError, match=r"balance_ranks=False"):
        trainer.fit(toy_pairs, resume=True)
    np.testing.assert_array_equal(flat_weights(trainer.model), before)  # refused before loading anything
    assert trainer.state.global_step == 0
