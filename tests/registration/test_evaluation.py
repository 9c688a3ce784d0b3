"""pcreg.registration.evaluation: metrics hand-checked on a fake Registrator, ICP end to end, JSON and Markdown."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pcreg.data import RegistrationPair
from pcreg.ops import estimate_voxel_size
from pcreg.registration import BaseRegistrator, ICPRegistrator, RegistrationPipeline, RegistrationResult
from pcreg.registration.evaluation import (
    DEFAULT_NUM_CORRESPONDENCES,
    EVALUATION_CONVENTIONS,
    EvaluationConvention,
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


# ---------------------------------------------------------------------------------------------------------
# conventions, FMR threshold, IR over all confident correspondences
# ---------------------------------------------------------------------------------------------------------

# a tiny raw 3DMatch benchmark: (target id, source id) per scene; (0, 1) is consecutive
FAKE_SCENES = {"7-scenes-redkitchen": [(0, 1), (0, 2), (1, 3)], "sun3d-home_at": [(0, 2)]}


def _block(i, j, M):
    return f"{i} {j} 4\n" + "\n".join(" ".join(f"{v:.17g}" for v in row) for row in M) + "\n"


@pytest.fixture
def fake_3dmatch(tmp_path):
    """Every fragment the same 50 points, ground truth identity, gt.info 1000 * I."""
    from pcreg.io import write_points

    pts = np.random.default_rng(0).uniform(-1, 1, (50, 3))
    for scene, ids in FAKE_SCENES.items():
        d = tmp_path / "3DMatch" / scene
        d.mkdir(parents=True)
        d.joinpath("gt.log").write_text("".join(_block(i, j, np.eye(4)) for i, j in ids))
        d.joinpath("gt.info").write_text("".join(_block(i, j, 1000 * np.eye(6)) for i, j in ids))
        for k in sorted({k for ij in ids for k in ij}):
            write_points(tmp_path / "fragments" / scene / f"cloud_bin_{k}.ply", pts)
    return tmp_path


def _ir_outputs(n_pairs, residuals, weights=None):
    """Identity poses whose keypoint correspondences have the given residuals (and weights)."""
    w = np.ones(len(residuals)) if weights is None else weights
    return [(np.eye(4), residuals, w, [0.1], True)] * n_pairs


# 25 correspondences, 2 inliers (residual < 0.1): IR = 0.08, between the two papers' FMR thresholds
IR_008 = [0.0, 0.05] + [0.5] * 23


def test_conventions_resolve_to_their_thresholds_and_pair_lists(fake_3dmatch):
    from pcreg.data.threedmatch import ThreeDMatchPairs

    assert set(EVALUATION_CONVENTIONS) == {"cast", "mtpcr"}
    cast, mtpcr = EVALUATION_CONVENTIONS["cast"], EVALUATION_CONVENTIONS["mtpcr"]
    assert (cast.fmr_threshold, cast.pair_list, cast.non_consecutive) == (0.05, "cast", True)
    assert (mtpcr.fmr_threshold, mtpcr.pair_list, mtpcr.non_consecutive) == (0.1, "mtpcr", True)
    for c in (cast, mtpcr):
        assert c.num_correspondences == ("all",) and c.inlier_threshold == 0.1
        assert c.min_relative_confidence == 0.1 and c.pmr_threshold == 0.2 and c.protocol == "3dmatch"

    every = ThreeDMatchPairs(fake_3dmatch, "3DMatch")
    with pytest.warns(UserWarning, match="830 non-consecutive pairs"):
        report = evaluate(FakeRegistrator(_ir_outputs(4, IR_008)), every, convention="mtpcr")
    assert [r["name"] for r in report.records] == ["sun3d-home_at:0-2"]  # 7 scenes, non-consecutive
    st = report.settings
    assert st["convention"] == "mtpcr" and st["pair_list"] == "mtpcr" and st["non_consecutive"] is True
    assert st["benchmark"] == "3DMatch" and st["protocols"] == ["3dmatch"]
    assert st["fmr_threshold"] == 0.1 and st["num_correspondences"] == ["all"] and st["inlier_threshold"] == 0.1
    assert report.summary["feature_match_recall"] == {"all": 0.0}  # IR 0.08 is not > 0.1
    assert report.summary["protocols"]["3dmatch"]["recall"] == 1.0

    with pytest.warns(UserWarning, match="1279 non-consecutive pairs"):
        report = evaluate(FakeRegistrator(_ir_outputs(4, IR_008)), every, convention="cast")
    assert [r["name"] for r in report.records] == ["7-scenes-redkitchen:0-2", "7-scenes-redkitchen:1-3",
                                                   "sun3d-home_at:0-2"]
    assert report.settings["pair_list"] == "cast" and report.settings["fmr_threshold"] == 0.05
    assert report.summary["feature_match_recall"] == {"all": 1.0}  # IR 0.08 > 0.05
    assert report.summary["inlier_ratio"]["all"] == pytest.approx(0.08)


def test_convention_select(fake_3dmatch):
    from pcreg.data.threedmatch import ThreeDMatchPairs

    mtpcr = EVALUATION_CONVENTIONS["mtpcr"]
    with pytest.warns(UserWarning):
        ready = ThreeDMatchPairs(fake_3dmatch, "3DMatch", pair_list="mtpcr", non_consecutive=True)
    assert mtpcr.select(ready) is ready  # already the convention's list
    one_scene = ThreeDMatchPairs(fake_3dmatch, "3DMatch", scenes=["7-scenes-redkitchen"], max_points=20,
                                 random_state=5)
    narrowed = EVALUATION_CONVENTIONS["cast"].select(one_scene)  # the scenes selection stays
    assert [m["name"] for m in narrowed.metadata] == ["7-scenes-redkitchen:0-2", "7-scenes-redkitchen:1-3"]
    assert narrowed.seed == one_scene.seed and narrowed.max_points == 20 and narrowed.layout == one_scene.layout
    pairs = [(np.zeros((5, 3)), np.zeros((5, 3)), np.eye(4))]
    assert mtpcr.select(pairs) is pairs  # other pair sequences are scored as given
    with pytest.warns(UserWarning):
        cast_list = ThreeDMatchPairs(fake_3dmatch, "3DMatch", pair_list="cast")
    with pytest.raises(ValueError, match="convention 'mtpcr' evaluates pair_list='mtpcr'.*pair_list='cast'"):
        evaluate(FakeRegistrator(_ir_outputs(4, IR_008)), cast_list, convention="mtpcr")


def test_fmr_threshold_changes_fmr(pairs):
    outputs = _ir_outputs(3, IR_008)
    default = evaluate(FakeRegistrator(outputs), pairs, num_correspondences=(25,))
    assert default.settings["fmr_threshold"] == 0.05 and default.summary["feature_match_recall"]["25"] == 1.0
    strict = evaluate(FakeRegistrator(outputs), pairs, num_correspondences=(25,), fmr_threshold=0.1)
    assert strict.settings["fmr_threshold"] == 0.1 and strict.summary["feature_match_recall"]["25"] == 0.0
    assert strict.summary["inlier_ratio"] == default.summary["inlier_ratio"] == {"25": pytest.approx(0.08)}
    # an explicit argument wins over the convention's value
    loose = evaluate(FakeRegistrator(outputs), pairs, protocol="kitti", convention="mtpcr", fmr_threshold=0.05)
    assert loose.settings["fmr_threshold"] == 0.05 and loose.summary["feature_match_recall"]["all"] == 1.0
    assert loose.settings["convention"] == "mtpcr" and loose.settings["pair_list"] is None


def test_ir_over_all_confident_correspondences(pairs):
    # weights 1, 0.9, 0.8, 0.05: "all" keeps the three above 0.1 x max (residuals 0, 0.05, 0.2) -> 2/3;
    # IR@2 keeps the two most confident -> 1
    outputs = [(np.eye(4), [0.0, 0.05, 0.2, 0.5], [1.0, 0.9, 0.8, 0.05], [0.1], True)]
    report = evaluate(FakeRegistrator(outputs), pairs[:1], num_correspondences=("all", 2))
    assert report.summary["inlier_ratio"] == {"all": pytest.approx(2 / 3), "2": 1.0}
    assert report.settings["num_correspondences"] == ["all", 2]
    md = report.to_markdown()
    assert "IR / FMR (all confident correspondences)" in md and "IR@2 / FMR@2" in md


def test_report_states_convention_and_thresholds(pairs, tmp_path):
    report = evaluate(FakeRegistrator(_ir_outputs(3, IR_008)), pairs, protocol="kitti", convention="cast")
    md = report.to_markdown()
    assert "| convention" in md and "| cast: CAST's evaluator" in md
    assert "FMR: IR > 0.05" in md and "PMR: PIR > 0.2" in md and "inlier distance 0.1" in md
    back = EvaluationReport.from_json(report.to_json(tmp_path / "r.json"))
    assert back.settings["convention"] == "cast" and back.settings["fmr_threshold"] == 0.05
    assert "CAST's evaluator" in back.settings["convention_description"]
    plain = evaluate(FakeRegistrator(OUTPUTS), pairs, num_correspondences=(2,)).to_markdown()
    assert "none (pcreg defaults)" in plain and "FMR: IR > 0.05" in plain


def test_3dlomatch_pairs_use_the_3dlomatch_protocol(fake_3dmatch):
    from pcreg.data.threedmatch import ThreeDMatchPairs

    (fake_3dmatch / "3DMatch").rename(fake_3dmatch / "3DLoMatch")
    with pytest.warns(UserWarning, match="1726 non-consecutive pairs on 3DLoMatch"):
        report = evaluate(FakeRegistrator(_ir_outputs(4, IR_008)), ThreeDMatchPairs(fake_3dmatch, "3DLoMatch"),
                          convention="mtpcr")
    assert report.summary["num_pairs"] == 3  # 3DLoMatch keeps 7-scenes-redkitchen
    assert list(report.summary["protocols"]) == ["3dlomatch"]


def test_custom_convention(pairs):
    mine = EvaluationConvention("mine", "a stricter FMR", pair_list="cast", fmr_threshold=0.2,
                                num_correspondences=(25,))
    report = evaluate(FakeRegistrator(_ir_outputs(3, IR_008)), pairs, protocol="kitti", convention=mine)
    assert report.settings["convention"] == "mine" and report.summary["feature_match_recall"] == {"25": 0.0}
    with pytest.raises(ValueError, match="pair_list must be one of 'cast', 'mtpcr'"):
        EvaluationConvention("x", "", pair_list="fcgf", fmr_threshold=0.1)
    with pytest.raises(ValueError, match="fmr_threshold"):
        EvaluationConvention("x", "", pair_list="cast", fmr_threshold=0.0)


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        ({"convention": "geotransformer"}, ValueError, "convention must be one of 'cast', 'mtpcr'"),
        ({"convention": 3}, TypeError, "convention must be None, a name of EVALUATION_CONVENTIONS"),
        ({"fmr_threshold": 0.0}, ValueError, "fmr_threshold"),
        ({"fmr_threshold": 1.5}, ValueError, "fmr_threshold"),
        ({"num_correspondences": ("every",)}, ValueError, "num_correspondences[0] must be a positive int or 'all'"),
        ({"num_correspondences": (2, 2)}, ValueError, "twice"),
    ],
)
def test_bad_convention_arguments(pairs, kwargs, error, message):
    with pytest.raises(error) as exc:
        evaluate(FakeRegistrator(OUTPUTS), pairs, **kwargs)
    assert message in str(exc.value)


class RaisesOnSecondPair(FakeRegistrator):
    """Registers as FakeRegistrator, except that its second call raises (a cloud too small, say)."""

    def _register(self, source, target, init):
        if getattr(self, "calls_", -1) == 0:
            self.calls_ = 1
            raise ValueError("a cloud has 1 points at pyramid level 2\nsecond line")
        return super()._register(source, target, init)


def test_a_pair_that_raises_is_a_recorded_failure_and_the_run_goes_on(pairs, tmp_path):
    outputs = [OUTPUTS[0], None, OUTPUTS[0]]  # pair 0 and 2 succeed, pair 1 raises
    report = evaluate(RaisesOnSecondPair(outputs), pairs, num_correspondences=(2,))
    s, recs = report.summary, report.records
    assert [r["error"] for r in recs] == [None, "ValueError: a cloud has 1 points at pyramid level 2", None]
    assert s["errors"] == 1 and s["num_pairs"] == 3 and s["failures"] == 1
    (proto,) = s["protocols"].values()
    assert proto["num_successes"] == 2 and proto["recall"] == pytest.approx(2 / 3)
    assert [r["success"]["RRE<15deg,RTE<0.3"] for r in recs] == [True, False, True]
    assert math.isnan(recs[1]["rre"]) and s["rte_median_all"] == pytest.approx(0.1)  # over registered pairs
    table = report.to_markdown()
    row = next(line for line in table.splitlines() if line.startswith("| errors (register raised"))
    assert row.split("|")[2].strip() == "1 (first: p1: ValueError: a cloud has 1 points at pyramid level 2)"
    back = type(report).from_json(report.to_json(tmp_path / "r.json"))
    assert back.records[1]["error"] == recs[1]["error"] and back.summary["errors"] == 1


def test_failed_flags_in_the_recall_metrics():
    from pcreg.metrics import pose_error_summary, registration_recall

    T = np.stack([np.eye(4)] * 3)
    failed = np.array([False, True, False])
    assert registration_recall(T, T, rte_threshold=0.3, failed=failed) == pytest.approx(2 / 3)
    assert pose_error_summary(T, T, rte_threshold=0.3, failed=failed).num_successes == 2
    with pytest.raises(ValueError, match=r"failed must be a bool array of shape \(B,\) = \(3,\)"):
        registration_recall(T, T, rte_threshold=0.3, failed=[0, 1, 0])


def test_a_pairs_own_voxel_size_is_used_for_that_pair_and_then_restored():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-1, 1, (400, 3))
    T = np.eye(4)
    T[:3, 3] = [0.02, 0.0, 0.01]
    moved = pts @ T[:3, :3].T + T[:3, 3]
    pairs = [RegistrationPair(pts, moved, T, name="own", extras={"voxel_size": 0.2}),
             RegistrationPair(pts, moved, T, name="plain")]
    icp = ICPRegistrator(voxel_size=0.05)
    pipe = RegistrationPipeline([("a", icp), ("b", ICPRegistrator(voxel_size="auto"))])
    report = evaluate(pipe, pairs)
    assert [r["voxel_size"] for r in report.records] == [0.2, pytest.approx(estimate_voxel_size(pts, moved))]
    assert icp.voxel_size == 0.05 and pipe.steps[1][1].voxel_size == "auto"  # restored
    off = evaluate(ICPRegistrator(voxel_size=0.05), pairs, pair_voxel_size=False)
    assert [r["voxel_size"] for r in off.records] == [0.05, 0.05]
    with pytest.raises(TypeError, match="pair_voxel_size must be True or False"):
        evaluate(icp, pairs, pair_voxel_size="yes")
