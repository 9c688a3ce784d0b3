"""Registration recall per protocol, per-scene averaging, the pose-error summary and bad inputs."""

import dataclasses

import numpy as np
import pytest

from pcreg.metrics import (
    PROTOCOL_GROUPS,
    PROTOCOLS,
    PoseErrorSummary,
    RecallProtocol,
    pose_error_summary,
    registration_recall,
)

from ._helpers import make_T, rot_z


def _poses(rre_deg, rte_m):
    """Estimates with the given RRE (about z) and RTE (along x) against identity ground truths."""
    T_est = np.stack([make_T(rot_z(a), (t, 0, 0)) for a, t in zip(rre_deg, rte_m)])
    return T_est, np.stack([np.eye(4)] * len(rre_deg))


def test_registry_thresholds():
    assert PROTOCOLS["3dmatch"].rmse_threshold == 0.2 and PROTOCOLS["3dmatch"].per_scene
    assert PROTOCOLS["3dlomatch"].rmse_threshold == 0.2 and PROTOCOLS["3dlomatch"].skip_consecutive
    assert (PROTOCOLS["kitti"].rre_threshold, PROTOCOLS["kitti"].rte_threshold) == (5.0, 2.0)
    eth = [(PROTOCOLS[n].rte_threshold, PROTOCOLS[n].rre_threshold) for n in PROTOCOL_GROUPS["eth"]]
    assert eth == [(0.3, 2.0), (0.3, 5.0), (2.0, 5.0)]
    with pytest.raises(dataclasses.FrozenInstanceError):
        PROTOCOLS["kitti"].rre_threshold = 10.0


def test_kitti_recall_hand_computed():
    # success needs RRE < 5 and RTE < 2 (strict)
    T_est, T_gt = _poses([1, 4.9, 6, 1, 0, 5.001], [0.5, 1.9, 0.1, 2.5, 2.0, 0.0])
    rr, mask = registration_recall(T_est, T_gt, "kitti", return_mask=True)
    assert mask.tolist() == [True, True, False, False, False, False]
    assert rr == pytest.approx(2 / 6)
    assert registration_recall(T_est, T_gt, "KITTI") == rr  # case-insensitive


def test_eth_group_returns_one_recall_per_level():
    T_est, T_gt = _poses([1, 3, 3, 1], [0.1, 0.1, 1.0, 3.0])
    rr = registration_recall(T_est, T_gt, "eth")
    assert rr == {"eth-0.3m-2deg": 0.25, "eth-0.3m-5deg": 0.5, "eth-2m-5deg": 0.75}
    rr, masks = registration_recall(T_est, T_gt, "eth", return_mask=True)
    assert masks["eth-2m-5deg"].tolist() == [True, True, True, False]
    assert registration_recall(T_est, T_gt, "eth-0.3m-5deg") == 0.5


def test_generic_thresholds_and_overrides():
    T_est, T_gt = _poses([1, 3, 10, 1], [0.1, 0.5, 0.1, 1.0])
    assert registration_recall(T_est, T_gt, rre_threshold=5.0) == 0.75
    assert registration_recall(T_est, T_gt, rte_threshold=0.3) == 0.5
    assert registration_recall(T_est, T_gt, rre_threshold=5.0, rte_threshold=0.6) == 0.5
    # override one threshold of a named protocol, keep the other
    assert registration_recall(T_est, T_gt, "kitti", rte_threshold=0.3) == 0.25
    custom = RecallProtocol("mine", rre_threshold=2.0)
    assert registration_recall(T_est, T_gt, custom) == 0.5


def test_3dmatch_recall_uses_info_rmse_and_per_scene_average():
    info = np.diag([100.0] * 3 + [4.0] * 3)
    # translation-only errors: RMSE = |dt| with this info (q_xyz = 0)
    T_est, T_gt = _poses([0, 0, 0, 0], [0.1, 0.19, 0.3, 0.5])
    infos = np.stack([info] * 4)
    scenes = ["kitchen", "kitchen", "kitchen", "office"]
    rr, mask = registration_recall(T_est, T_gt, "3dmatch", infos=infos, scenes=scenes, return_mask=True)
    assert mask.tolist() == [True, True, False, False]
    # per scene: kitchen 2/3, office 0/1 -> (2/3 + 0) / 2 = 1/3; over pairs it would be 1/2
    assert rr == pytest.approx(1 / 3)
    assert registration_recall(T_est, T_gt, "3dmatch", infos=infos) == 0.5
    # the rotation part counts too: 30 deg about z, q_z = sin 15 deg, RMSE = sqrt(4/100) * sin15 = 0.0518
    T_rot, _ = _poses([30], [0.0])
    assert registration_recall(T_rot, np.eye(4)[None], "3dlomatch", infos=info[None]) == 1.0
    assert registration_recall(T_rot, np.eye(4)[None], "3dlomatch", infos=info[None], rmse_threshold=0.05) == 0.0


def test_single_pair_and_torch_inputs():
    torch = pytest.importorskip("torch")
    T_est, T_gt = _poses([1, 10], [0.1, 0.1])
    rr = registration_recall(torch.tensor(T_est, dtype=torch.float32), torch.tensor(T_gt), "kitti")
    assert isinstance(rr, float) and rr == 0.5
    assert registration_recall(T_est[0], T_gt[0], "kitti") == 1.0
    rr, mask = registration_recall(T_est, T_gt, "kitti", scenes=np.array(["a", "b"]), return_mask=True)
    assert mask.dtype == bool and rr == 0.5


def test_pose_error_summary_averages_over_successes_only():
    T_est, T_gt = _poses([1, 3, 20, 2], [0.2, 0.4, 0.1, 5.0])
    s = pose_error_summary(T_est, T_gt, "kitti")
    assert isinstance(s, PoseErrorSummary)
    assert (s.num_pairs, s.num_successes) == (4, 2)
    assert s.recall == 0.5
    assert s.rre_mean == pytest.approx(2.0, abs=1e-6) and s.rre_median == pytest.approx(2.0, abs=1e-6)
    assert s.rte_mean == pytest.approx(0.3) and s.rte_median == pytest.approx(0.3)
    assert s.as_dict()["protocol"] == "kitti"
    eth = pose_error_summary(T_est, T_gt, "eth")
    assert set(eth) == set(PROTOCOL_GROUPS["eth"])
    assert eth["eth-0.3m-2deg"].num_successes == 1 and eth["eth-0.3m-2deg"].rte_mean == pytest.approx(0.2)


def test_pose_error_summary_no_success_gives_nan_statistics():
    T_est, T_gt = _poses([30], [5.0])
    s = pose_error_summary(T_est, T_gt, rre_threshold=1.0)
    assert s.recall == 0.0 and s.num_successes == 0 and np.isnan(s.rre_mean) and np.isnan(s.rte_median)


def test_pose_error_summary_recall_per_scene():
    T_est, T_gt = _poses([0, 0, 0], [0.1, 0.1, 9.0])
    s = pose_error_summary(T_est, T_gt, "kitti", scenes=[0, 1, 1])
    assert s.recall == pytest.approx((1.0 + 0.5) / 2)


# ---------------------------------------------------------------- bad inputs


def test_unknown_protocol_lists_the_valid_ones():
    T = np.eye(4)[None]
    with pytest.raises(ValueError, match=r"protocol must be one of '3dmatch', '3dlomatch', 'kitti', .*'eth'.*got 'modelnet'"):
        registration_recall(T, T, "modelnet")
    with pytest.raises(TypeError, match=r"protocol must be a protocol name"):
        registration_recall(T, T, 3)
    with pytest.raises(ValueError, match=r"give a protocol .* or at least one of rre_threshold"):
        registration_recall(T, T)
    with pytest.raises(ValueError, match=r"thresholds cannot override a group"):
        registration_recall(T, T, "eth", rre_threshold=3.0)


@pytest.mark.parametrize("kw", ["rre_threshold", "rte_threshold", "rmse_threshold"])
@pytest.mark.parametrize("value", [0.0, -1.0])
def test_non_positive_thresholds(kw, value):
    T = np.eye(4)[None]
    with pytest.raises(ValueError, match=rf"{kw} must be > 0.0, got {value}"):
        registration_recall(T, T, **{kw: value})
    with pytest.raises(ValueError, match=rf"{kw} must be > 0.0"):
        RecallProtocol("x", **{kw: value})


def test_recall_input_errors():
    T_est, T_gt = _poses([0, 0, 0], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"T_est and T_gt must describe the same pairs, got 3 and 2"):
        registration_recall(T_est, T_gt[:2], "kitti")
    with pytest.raises(ValueError, match=r"needs infos"):
        registration_recall(T_est, T_gt, "3dmatch")
    with pytest.raises(ValueError, match=r"T_est and infos must describe the same pairs, got 3 and 2"):
        registration_recall(T_est, T_gt, "3dmatch", infos=np.stack([np.eye(6)] * 2))
    with pytest.raises(ValueError, match=r"scenes must have one label per pair \(3\), got 2"):
        registration_recall(T_est, T_gt, "kitti", scenes=["a", "b"])
    with pytest.raises(TypeError, match=r"scenes must be a sequence"):
        registration_recall(T_est, T_gt, "kitti", scenes="abc")
    with pytest.raises(TypeError, match=r"scenes\[0\] must be a hashable label"):
        registration_recall(T_est, T_gt, "kitti", scenes=[[1], [2], [3]])
    bad = T_est.copy()
    bad[1, :3, :3] *= 2
    with pytest.raises(ValueError, match=r"T_est\[1\] must be a rigid transform"):
        registration_recall(bad, T_gt, "kitti")
    bad = T_est.copy()
    bad[2, 1, 1] = np.nan
    with pytest.raises(ValueError, match=r"T_est contains 1 NaN .*first in T_est\[2\]"):
        registration_recall(bad, T_gt, "kitti")
    with pytest.raises(TypeError, match=r"return_mask must be True or False"):
        registration_recall(T_est, T_gt, "kitti", return_mask="yes")
    assert registration_recall(T_est, T_gt, "kitti", return_mask=np.bool_(False)) == \
        registration_recall(T_est, T_gt, "kitti")
