"""VotingRegistrator: the views it runs, the vote, parameters, errors; pose_agreement."""

from __future__ import annotations

import numpy as np
import pytest

from pcreg.geometry import axis_angle_to_rotation, compose, invert_transform, make_transform, random_rotation, rotation_angle
from pcreg.metrics import rotation_error, translation_error
from pcreg.registration import BaseRegistrator, ICPRegistrator, RegistrationResult, VotingRegistrator, load
from pcreg.registration.voting import pose_agreement


class Scripted(BaseRegistrator):
    """Answers ``answers[k]`` on its k-th call (the ground truth where None); records every call's init."""

    def __init__(self, truth=None, answers=()):
        self.truth = truth
        self.answers = answers

    def _register(self, source, target, init):
        calls = self.__dict__.setdefault("calls", [])
        calls.append({"source": source, "target": target, "init": init})
        answer = self.answers[len(calls) - 1] if len(calls) <= len(self.answers) else None
        if answer is None:  # the right pose for the order the clouds came in
            swapped = np.array_equal(source, self._target)
            answer = invert_transform(self.truth) if swapped else self.truth
        return RegistrationResult(answer, fitness=0.5)

    def bind(self, target):
        self._target = target
        return self


@pytest.fixture
def pair():
    rng = np.random.default_rng(3)
    source = rng.uniform(0, 1, (300, 3)) * [1.0, 0.7, 0.4]
    T = make_transform(random_rotation(rng, 30.0), [0.1, -0.2, 0.05])
    return source, source @ T[:3, :3].T + T[:3, 3], T


def test_views_turn_the_source_about_its_centroid_and_swap(pair):
    source, target, T = pair
    fake = Scripted(T).bind(target)
    vote = VotingRegistrator(fake, turn_angle=30.0, translation_tolerance=0.01)
    assert vote.view_names() == ["given", "x+", "x-", "y+", "y-", "z+", "z-", "swap"]
    result = vote.register(source, target)
    calls = fake.calls
    assert len(calls) == 8 and calls[0]["init"] is None
    centroid = source.mean(axis=0)
    for call, axis in zip(calls[1:7], [0, 0, 1, 1, 2, 2]):
        init = call["init"]
        assert float(rotation_angle(init)) == pytest.approx(30.0)
        np.testing.assert_allclose(init[:3, :3] @ centroid + init[:3, 3], centroid, atol=1e-12)  # centroid fixed
        unit = np.eye(3)[axis]
        np.testing.assert_allclose(init[:3, :3] @ unit, unit, atol=1e-12)  # about that axis
    assert np.array_equal(calls[7]["source"], target) and np.array_equal(calls[7]["target"], source)
    views = result.info["views"]
    np.testing.assert_allclose(views[-1]["transformation"], T, atol=1e-12)  # swapped answer inverted back
    assert [v["support"] for v in views] == [8] * 8 and result.info["chosen"] == "given"
    np.testing.assert_allclose(result.transformation, T, atol=1e-12)
    assert result.fitness == 0.5 and views[0]["fitness"] == pytest.approx(1.0)  # its own; the vote's
    assert {"views", "vote", "total"} <= set(result.info["timings"])
    assert set(result.info["steps"]) == {"registrator"}


def test_a_swapped_result_is_turned_back():
    from pcreg.registration.voting import _unswapped

    T = make_transform(random_rotation(0, 40.0), [1.0, 2.0, 3.0])
    a, b, w = np.zeros((2, 3)), np.ones((2, 3)), np.array([0.2, 0.8])
    swapped = RegistrationResult(T, 0.4, 0.1, [[0, 5], [1, 6]], False,
                                 {"keypoint_correspondences": {"source": a, "target": b, "weights": w},
                                  "coarse_correspondences": {"source": b, "target": a}, "other": 1})
    back = _unswapped(swapped)
    np.testing.assert_allclose(back.transformation, invert_transform(T), atol=1e-12)
    assert back.correspondences.tolist() == [[5, 0], [6, 1]] and not back.converged and back.fitness == 0.4
    kc = back.info["keypoint_correspondences"]
    assert kc["source"] is b and kc["target"] is a and kc["weights"] is w
    assert back.info["coarse_correspondences"]["source"] is a and back.info["other"] == 1


def test_the_majority_wins_over_the_given_view(pair):
    source, target, T = pair
    wrong = compose(make_transform(random_rotation(0, 90.0), [0.5, 0, 0]), T)
    other = compose(make_transform(random_rotation(1, 90.0), [0, 0.5, 0]), T)
    fake = Scripted(T, answers=[wrong, other]).bind(target)  # the given and the first turned view go wrong
    result = VotingRegistrator(fake, axes="z", translation_tolerance=0.01).register(source, target)
    supports = {v["name"]: v["support"] for v in result.info["views"]}
    assert supports == {"given": 1, "z+": 1, "z-": 2, "swap": 2}
    assert result.info["chosen"] == "z-"  # tied with swap on support and fitness: the earlier view
    np.testing.assert_allclose(result.transformation, T, atol=1e-12)


def test_ties_go_to_the_higher_fitness(pair):
    source, target, T = pair
    wrong = compose(make_transform(np.eye(3), [0.3, 0, 0]), T)
    fake = Scripted(T, answers=[wrong, T]).bind(target)
    result = VotingRegistrator(fake, axes="", swap=False, translation_tolerance=0.01)
    assert result.view_names() == ["given"]
    two = VotingRegistrator(fake, axes="z", swap=False, translation_tolerance=0.01)
    fake.calls = []
    fake.answers = [wrong, T, wrong]  # support: 2 (the two wrong ones agree), 1, 2
    out = two.register(source, target)
    assert [v["support"] for v in out.info["views"]] == [2, 1, 2]
    assert out.info["chosen"] == "given"  # equal fitness among the wrong pair: the first
    fake.calls = []
    fake.answers = [wrong, T, T]  # support 1, 2, 2: the right pose, first of its two views
    out = two.register(source, target)
    assert out.info["chosen"] == "z+"
    np.testing.assert_allclose(out.transformation, T, atol=1e-12)


def test_an_init_starts_every_view(pair):
    source, target, T = pair
    fake = Scripted(T).bind(target)
    init = make_transform(random_rotation(5, 10.0), [0.01, 0.02, 0.0])
    VotingRegistrator(fake, axes="x", translation_tolerance=0.01).register(source, target, init=init)
    calls = fake.calls
    np.testing.assert_allclose(calls[0]["init"], init)
    moved_centroid = source.mean(0) @ init[:3, :3].T + init[:3, 3]
    turn = calls[1]["init"] @ invert_transform(init)
    assert float(rotation_angle(turn)) == pytest.approx(90.0)  # the default turn_angle
    np.testing.assert_allclose(turn[:3, :3] @ moved_centroid + turn[:3, 3], moved_centroid, atol=1e-12)
    np.testing.assert_allclose(calls[-1]["init"], invert_transform(init), atol=1e-12)


@pytest.mark.filterwarnings("ignore::pcreg.exceptions.ConvergenceWarning")
def test_a_refiner_refines_every_view(pair):
    source, target, T = pair
    start = compose(make_transform(random_rotation(2, 3.0), [0.01, 0, 0]), T)  # near the truth
    fake = Scripted(start, answers=[start] * 3 + [invert_transform(start)])
    icp = ICPRegistrator(max_correspondence_distance=0.1)
    result = VotingRegistrator(fake, icp, axes="z", translation_tolerance=0.01).register(source, target)
    assert len(fake.calls) == 4
    for v in result.info["views"]:
        np.testing.assert_allclose(v["transformation"], start, atol=1e-12)
        assert rotation_error(v["refined"], T) < 0.05 and translation_error(v["refined"], T) < 1e-3
    assert rotation_error(result.transformation, T) < 0.05


def test_translation_tolerance_defaults_to_the_refiner_voxel(pair):
    source, target, T = pair
    assert VotingRegistrator(Scripted(T), ICPRegistrator(voxel_size=0.05))._tolerance(source, target) == 0.05
    auto = VotingRegistrator(Scripted(T), ICPRegistrator(voxel_size="auto"))
    from pcreg.ops import estimate_voxel_size

    assert auto._tolerance(source, target) == estimate_voxel_size(source, target)
    with pytest.raises(ValueError, match="translation_tolerance is None and the refiner has no voxel_size"):
        VotingRegistrator(Scripted(T)).register(source, target)
    with pytest.raises(ValueError, match="translation_tolerance is None and the refiner has no voxel_size"):
        VotingRegistrator(Scripted(T), ICPRegistrator(max_correspondence_distance=0.1)).register(source, target)


@pytest.mark.parametrize("params, error, match", [
    (dict(registrator="icp"), TypeError, "registrator must be a pcreg Registrator"),
    (dict(refiner=3), TypeError, "refiner must be a pcreg Registrator or None"),
    (dict(turn_angle=0.0), ValueError, "turn_angle must be > 0"),
    (dict(turn_angle=200.0), ValueError, "turn_angle must be <= 180"),
    (dict(axes="xx"), ValueError, "axes must be a string of distinct letters"),
    (dict(axes="w"), ValueError, "axes must be a string of distinct letters"),
    (dict(axes=["x"]), ValueError, "axes must be a string"),
    (dict(swap="yes"), TypeError, "swap must be True or False"),
    (dict(rotation_tolerance=0.0), ValueError, "rotation_tolerance must be > 0"),
    (dict(translation_tolerance=-1.0), ValueError, "translation_tolerance must be > 0"),
])
def test_bad_parameters_name_themselves(pair, params, error, match):
    source, target, T = pair
    kw = dict(registrator=Scripted(T), translation_tolerance=0.01)
    kw.update(params)
    with pytest.raises(error, match=match):
        VotingRegistrator(**kw).register(source, target)


@pytest.mark.filterwarnings("ignore::pcreg.exceptions.ConvergenceWarning")
def test_nested_parameters_clone_and_save(pair, tmp_path):
    from sklearn.base import clone

    source, target, T = pair
    vote = VotingRegistrator(ICPRegistrator(voxel_size=0.05), ICPRegistrator(voxel_size=0.02), axes="z")
    params = vote.get_params()
    assert params["registrator__voxel_size"] == 0.05 and params["refiner__voxel_size"] == 0.02
    vote.set_params(refiner__max_iterations=7, turn_angle=30.0)
    assert vote.refiner.max_iterations == 7 and vote.turn_angle == 30.0
    twin = clone(vote)
    assert twin.refiner is not vote.refiner and twin.get_params()["refiner__max_iterations"] == 7
    assert "axes='z'" in repr(vote) and "turn_angle=30.0" in repr(vote)
    back = load(vote.save(tmp_path / "vote"))
    assert isinstance(back, VotingRegistrator) and repr(back) == repr(vote)
    np.testing.assert_array_equal(back.predict(source, target), vote.predict(source, target))


def test_pose_agreement():
    poses = np.stack([np.eye(4)] * 4)
    poses[1, 0, 3] = 0.05  # 0.05 away: agrees within 0.1
    poses[2, :3, :3] = axis_angle_to_rotation([0.0, 0.0, np.radians(1.0)])  # 1 degree
    poses[3, :3, :3] = axis_angle_to_rotation([np.radians(5.0), 0.0, 0.0])  # 5 degrees
    agree = pose_agreement(poses, 2.0, 0.1)
    assert agree.dtype == bool and (agree == agree.T).all() and agree.diagonal().all()
    assert agree[0, 1] and agree[0, 2] and not agree[0, 3] and not agree[1, 3]
    assert pose_agreement(poses, 6.0, 0.01)[0, 3] and not pose_agreement(poses, 6.0, 0.01)[0, 1]
    with pytest.raises(ValueError, match=r"poses must have shape \(P, 4, 4\)"):
        pose_agreement(np.eye(4), 1.0, 1.0)
    with pytest.raises(ValueError, match="rotation_tolerance must be > 0"):
        pose_agreement(poses, 0.0, 1.0)
