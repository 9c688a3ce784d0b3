"""pcreg.registration.evaluation: metrics hand-checked on a fake Registrator, ICP end to end, JSON and Markdown."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pcreg.data import RegistrationPair
from pcreg.registration import BaseRegistrator, ICPRegistrator, RegistrationPipeline, RegistrationResult
from pcreg.registration.evaluation import (
    DEFAULT_NUM_CORRESPONDENCES,
    EvaluationReport,
    evaluate,
)


def _rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    T = np.eye(4)
    T[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    return T


def _shift(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


def _offsets(residuals):
    """Keypoint correspondences whose residuals under the identity are ``residuals``."""
    r = np.asarray(residuals, dtype=float)
    return np.zeros((len(r), 3)), np.c_[r, np.zeros((len(r), 2))]


class FakeRegistrator(BaseRegistrator):
    """Returns preset results, one per call, in order."""

    def __init__(self, outputs=None):
        self.outputs = outputs

    def _register(self, source, target, init):
        k = self.calls_ = getattr(self, "calls_", -1) + 1
        T, kp_res, kp_w, coarse_res, converged = self.outputs[k]
        p, q = _offsets(kp_res)
        cp, cq = _offsets(coarse_res)
        info = {"keypoint_correspondences": {"source": p, "target": q, "weights": np.asarray(kp_w, dtype=float)},
                "coarse_correspondences": {"source": cp, "target": cq}}
        return RegistrationResult(T, converged=converged, info=info)


OUTPUTS = [
    # T_est, keypoint residuals, keypoint weights, coarse residuals, converged
    (_shift(0.1), [0.0, 0.05, 0.2, 0.5], [1.0, 0.9, 0.8, 0.05], [0.1, 0.3], True),  # success (RTE 0.1)
    (_rot_z(20.0), [0.5, 0.5], [1.0, 1.0], [0.1, 0.1, 0.1, 0.3], False),          # RRE 20: fails
    (_shift(0.5), [], [], [0.3], True),                                             # RTE 0.5: fails
]


@pytest.fixture
def pairs():
    pts = np.random.default_rng(0).uniform(-1, 1, (20, 3))
    return [RegistrationPair(pts, pts, np.eye(4), name=f"p{i}") for i in range(3)]


def test_fake_registrator_metrics_by_hand(pairs):
    report = evaluate(FakeRegistrator(OUTPUTS), pairs, num_correspondences=(2, 4))
    s = report.summary
    (name,) = s["protocols"]
    assert name == "RRE<15deg,RTE<0.3"
    p = s["protocols"][name]
    assert p["recall"] == pytest.approx(1 / 3) and p["num_successes"] == 1
    assert p["rre_mean"] == pytest.approx(0.0, abs=1e-6) and p["rte_mean"] == pytest.approx(0.1)
    assert s["rre_mean_all"] == pytest.approx(20 / 3) and s["rre_median_all"] == pytest.approx(0.0, abs=1e-6)
    assert s["rte_mean_all"] == pytest.approx(0.2) and s["rte_median_all"] == pytest.approx(0.1)
    # IR@2: top-2 weights of pair 0 -> residuals 0, 0.05 (both inliers); pair 1 none; pair 2 no correspondences
    assert s["inlier_ratio"]["2"] == pytest.approx(1 / 3)
    # IR@4: pair 0 drops the weight-0.05 match (<= 0.1 * max), keeps 0, 0.05, 0.2 -> 2/3
    assert s["inlier_ratio"]["4"] == pytest.approx(2 / 9)
    assert s["feature_match_recall"] == {"2": pytest.approx(1 / 3), "4": pytest.approx(1 / 3)}
    # PIR (radius 0.15): 1/2, 3/4, 0 -> PMR (> 0.2): 2 of 3
    assert s["patch_inlier_ratio"] == pytest.approx((0.5 + 0.75 + 0.0) / 3)
    assert s["patch_matching_recall"] == pytest.approx(2 / 3)
    assert s["failures"] == 1 and s["num_pairs"] == 3
    assert s["time_median"] >= 0 and s["time_mean"] >= 0
    r = report.records
    assert [rec["success"][name] for rec in r] == [True, False, False]
    assert r[0]["inlier_ratio"]["4"] == pytest.approx(2 / 3) and math.isnan(r[2]["inlier_ratio"]["2"])
    assert r[1]["rre"] == pytest.approx(20.0) and r[1]["converged"] is False
    assert [rec["num_correspondences"] for rec in r] == [4, 2, 0]
    assert [rec["name"] for rec in r] == ["p0", "p1", "p2"]


def test_thresholds_and_protocols(pairs):
    report = evaluate(FakeRegistrator(OUTPUTS), pairs, rre_threshold=25.0, rte_threshold=0.6, inlier_threshold=0.3,
                      num_correspondences=4)
    (p,) = report.summary["protocols"].values()
    assert p["recall"] == pytest.approx(1.0)
    assert report.summary["inlier_ratio"]["4"] == pytest.approx(1 / 3)  # pair 0: 3 of 3 kept are < 0.3
    assert report.settings["patch_radius"] == pytest.approx(0.45)
    eth = evaluate(FakeRegistrator(OUTPUTS), pairs, protocol="eth", num_correspondences=(2,))
    assert sorted(eth.summary["protocols"]) == ["eth-0.3m-2deg", "eth-0.3m-5deg", "eth-2m-5deg"]
    assert eth.summary["protocols"]["eth-2m-5deg"]["recall"] == pytest.approx(2 / 3)


def test_icp_on_tiny_pairs_uses_index_correspondences():
    rng = np.random.default_rng(1)
    pairs = []
    for i in range(2):
        pts = rng.uniform(-1, 1, (300, 3))
        T = _rot_z(2.0 * (i + 1)) @ _shift(0.03)
        pairs.append((pts, pts @ T[:3, :3].T + T[:3, 3], T))
    report = evaluate(ICPRegistrator(voxel_size=0.05), pairs, num_correspondences=(50, 5000), verbose=0)
    s = report.summary
    assert next(iter(s["protocols"].values()))["recall"] == 1.0
    assert s["inlier_ratio"]["5000"] > 0.9 and s["feature_match_recall"]["50"] == 1.0
    assert all(rec["num_correspondences"] > 0 for rec in report.records)
    assert math.isnan(s["patch_inlier_ratio"]) and math.isnan(s["patch_matching_recall"])
    assert "PIR" not in report.to_markdown()


def test_pipeline_scores_the_learned_steps_keypoints(pairs):
    pipe = RegistrationPipeline([("fake", FakeRegistrator(OUTPUTS[:1])), ("icp", ICPRegistrator(voxel_size=0.2))])
    report = evaluate(pipe, pairs[:1], num_correspondences=(2,), method="fake+icp")
    assert report.records[0]["num_correspondences"] == 4 and report.method == "fake+icp"
    assert report.summary["patch_inlier_ratio"] == pytest.approx(0.5)


def test_voting_scores_the_chosen_views_keypoints(pairs):
    from pcreg.registration import VotingRegistrator

    # two views (given, swap) answering the first output; whichever wins, its keypoints (the swapped view's
    # turned back) are scored
    vote = VotingRegistrator(FakeRegistrator([OUTPUTS[0], OUTPUTS[0]]), axes="", translation_tolerance=0.05)
    report = evaluate(vote, pairs[:1], num_correspondences=(2,))
    assert report.records[0]["num_correspondences"] == 4
    assert report.summary["patch_inlier_ratio"] == pytest.approx(0.5)


def test_json_round_trip_and_markdown(pairs, tmp_path):
    report = evaluate(FakeRegistrator(OUTPUTS), pairs, num_correspondences=(2, 4))
    path = report.to_json(tmp_path / "sub" / "report.json")
    data = json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"non-standard JSON {c}"))
    assert data["records"][2]["inlier_ratio"]["2"] is None
    back = EvaluationReport.from_json(path)
    assert back.to_dict() == report.to_dict()
    assert math.isnan(back.records[2]["inlier_ratio"]["2"])
    assert not list(tmp_path.joinpath("sub").glob(".*"))  # no temporary file left
    md = report.to_markdown()
    lines = md.splitlines()
    assert lines[0].startswith("| metric") and all(line.startswith("|") for line in lines)
    assert "| RR (RRE<15deg,RTE<0.3)" in md and "33.3 %" in md and "IR@2 / FMR@2" in md and "PIR / PMR" in md


def test_default_counts():
    assert DEFAULT_NUM_CORRESPONDENCES == (250, 500, 1000, 2500, 5000)


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        ({"registrator": "icp"}, TypeError, "registrator"),
        ({"pairs": []}, ValueError, "pairs is empty"),
        ({"pairs": [(np.zeros((5, 3)), np.zeros((5, 3)))]}, ValueError, "ground truth"),
        ({"pairs": [42]}, TypeError, "pairs[0]"),
        ({"inlier_threshold": -1.0}, ValueError, "inlier_threshold"),
        ({"num_correspondences": ()}, ValueError, "num_correspondences"),
        ({"num_correspondences": (0,)}, ValueError, "num_correspondences[0]"),
        ({"protocol": "nope"}, ValueError, "protocol must be one of"),
        ({"protocol": "3dmatch"}, ValueError, "extras['info']"),
    ],
)
def test_bad_inputs(pairs, kwargs, error, message):
    args = {"registrator": FakeRegistrator(OUTPUTS), "pairs": pairs, **kwargs}
    with pytest.raises(error) as exc:
        evaluate(args.pop("registrator"), args.pop("pairs"), **args)
    assert message in str(exc.value)


def test_from_dict_rejects_other_dicts():
    with pytest.raises(ValueError, match="lacks"):
        EvaluationReport.from_dict({"method": "x"})
