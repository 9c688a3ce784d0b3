"""Inlier ratio (with CAST's IR@n selection), FMR, PIR and PMR against hand-computed values."""

import numpy as np
import pytest

from pcreg.metrics import feature_match_recall, inlier_ratio, patch_inlier_ratio, patch_matching_recall

from ._helpers import make_T, rot_z

# five hand-made correspondences under T_gt = (Rz 90, t = (1, 0, 0)): T_gt (x, y, z) = (1 - y, x, z)
T_GT = make_T(rot_z(90), (1.0, 0.0, 0.0))
SRC = np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0], [2.0, 2.0, 0], [0, 0, 1.0]])
GT_TGT = np.array([[1.0, 0, 0], [1.0, 1.0, 0], [0.0, 0, 0], [-1.0, 2.0, 0], [1.0, 0, 1.0]])
OFFSETS = np.array([0.0, 0.05, 0.2, 0.099, 0.5])  # residual of each correspondence
TGT = GT_TGT + OFFSETS[:, None] * np.array([0.0, 0.0, 1.0])
SCORES = np.array([0.9, 0.05, 1.0, 0.3, 0.5])


def test_inlier_ratio_hand_computed():
    # residuals 0, 0.05, 0.2, 0.099, 0.5 -> below 0.1: rows 0, 1, 3
    assert inlier_ratio(SRC, TGT, T_GT) == pytest.approx(3 / 5)
    assert inlier_ratio(SRC, TGT, T_GT, threshold=0.3) == pytest.approx(4 / 5)
    assert inlier_ratio(SRC, TGT, T_GT, threshold=0.01) == pytest.approx(1 / 5)


def test_inlier_ratio_top_k_and_relative_score():
    # by score: rows 2 (1.0), 0 (0.9), 4 (0.5), 3 (0.3), 1 (0.05)
    assert inlier_ratio(SRC, TGT, T_GT, scores=SCORES, top_k=2) == pytest.approx(1 / 2)  # rows 2, 0
    assert inlier_ratio(SRC, TGT, T_GT, scores=SCORES, top_k=4) == pytest.approx(2 / 4)  # rows 2, 0, 4, 3
    assert inlier_ratio(SRC, TGT, T_GT, scores=SCORES, top_k=100) == pytest.approx(3 / 5)  # all
    # CAST: score > 0.1 * max = 0.1 drops row 1 -> rows 0, 2, 3, 4: inliers 0, 3
    assert inlier_ratio(SRC, TGT, T_GT, scores=SCORES, min_relative_score=0.1) == pytest.approx(2 / 4)
    assert inlier_ratio(SRC, TGT, T_GT, scores=SCORES, top_k=3, min_relative_score=0.6) == pytest.approx(1 / 2)
    # ties keep the earlier rows
    assert inlier_ratio(SRC, TGT, T_GT, scores=np.ones(5), top_k=2) == 1.0


def test_inlier_ratio_empty_selection_is_zero():
    assert inlier_ratio(np.zeros((0, 3)), np.zeros((0, 3)), np.eye(4)) == 0.0
    assert inlier_ratio(SRC, TGT, T_GT, scores=np.zeros(5), min_relative_score=0.1) == 0.0


def test_inlier_ratio_torch():
    torch = pytest.importorskip("torch")
    ir = inlier_ratio(torch.tensor(SRC, dtype=torch.float32), torch.tensor(TGT), torch.tensor(T_GT),
                      scores=torch.tensor(SCORES), top_k=4)
    assert isinstance(ir, float) and ir == pytest.approx(0.5)


def test_inlier_ratio_bad_inputs():
    with pytest.raises(ValueError, match=r"source_points and target_points must hold one row per correspondence, got 5 and 4"):
        inlier_ratio(SRC, TGT[:4], T_GT)
    with pytest.raises(ValueError, match=r"target_points must have shape \(N, 3\), got \(3, 5\); it looks transposed"):
        inlier_ratio(SRC, TGT.T, T_GT)
    with pytest.raises(ValueError, match=r"threshold must be > 0.0, got 0.0"):
        inlier_ratio(SRC, TGT, T_GT, threshold=0.0)
    with pytest.raises(ValueError, match=r"pass scores=\(K,\)"):
        inlier_ratio(SRC, TGT, T_GT, top_k=3)
    with pytest.raises(ValueError, match=r"top_k must be >= 1"):
        inlier_ratio(SRC, TGT, T_GT, scores=SCORES, top_k=0)
    with pytest.raises(ValueError, match=r"scores must have one value per correspondence, shape \(5,\)"):
        inlier_ratio(SRC, TGT, T_GT, scores=SCORES[:3])
    with pytest.raises(ValueError, match=r"scores must be non-negative"):
        inlier_ratio(SRC, TGT, T_GT, scores=SCORES - 0.5, min_relative_score=0.1)
    with pytest.raises(ValueError, match=r"min_relative_score must be <= 1.0"):
        inlier_ratio(SRC, TGT, T_GT, scores=SCORES, min_relative_score=2.0)
    bad = SRC.copy()
    bad[3, 0] = np.nan
    with pytest.raises(ValueError, match=r"source_points contains 1 NaN .*row 3"):
        inlier_ratio(bad, TGT, T_GT)
    with pytest.raises(ValueError, match=r"T_gt must be one \(4, 4\) transform"):
        inlier_ratio(SRC, TGT, np.stack([T_GT] * 2))
    with pytest.raises(ValueError, match=r"T_gt must be a rigid transform"):
        inlier_ratio(SRC, TGT, T_GT * 2)


def test_feature_match_recall():
    irs = [0.5, 0.04, 0.06, 0.05, 0.0, 0.2]
    # > 0.05 (strict): 0.5, 0.06, 0.2
    assert feature_match_recall(irs) == pytest.approx(3 / 6)
    assert feature_match_recall(irs, threshold=0.1) == pytest.approx(2 / 6)  # the old CAST / MT-PCR line
    # per scene: a = [0.5, 0.04] -> 1/2, b = [0.06, 0.05, 0.0, 0.2] -> 2/4 ... make them differ:
    scenes = ["a", "a", "b", "b", "b", "c"]
    # a: 1/2, b: [0.06, 0.05, 0.0] -> 1/3, c: 1/1 -> mean = (0.5 + 1/3 + 1) / 3
    assert feature_match_recall(irs, scenes=scenes) == pytest.approx((0.5 + 1 / 3 + 1.0) / 3)


def test_patch_inlier_ratio_and_pmr():
    nodes = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]])
    T = make_T(rot_z(90), (0.0, 0.0, 2.0))
    moved = nodes @ T[:3, :3].T + T[:3, 3]
    shifted = moved + np.array([[0.0, 0, 0.1], [0, 0, 0.149], [0, 0, 0.151], [0, 0, 1.0]])
    # under 2 sigma_r = 0.15: rows 0, 1
    assert patch_inlier_ratio(nodes, shifted, T) == pytest.approx(0.5)
    assert patch_inlier_ratio(nodes, shifted, T, radius=2.4) == 1.0  # KITTI: 2 * 1.2 m
    assert patch_inlier_ratio(np.zeros((0, 3)), np.zeros((0, 3)), T) == 0.0
    assert patch_matching_recall([0.9, 0.1, 0.25, 0.2]) == pytest.approx(2 / 4)
    assert patch_matching_recall([0.9, 0.1, 0.25, 0.2], scenes=[1, 1, 2, 2]) == pytest.approx(0.5)


def test_patch_inlier_ratio_matches_cast_overlap_kernel():
    # o = relu(1 - 0.75 d + d^3 / 16), d = min(dist / sigma_r, 2); o > 0 <=> dist < 2 sigma_r
    rng = np.random.default_rng(0)
    sigma_r = 0.075
    src = rng.uniform(-1, 1, size=(400, 3))
    tgt = src + rng.normal(scale=0.1, size=(400, 3))
    d = np.minimum(np.linalg.norm(src - tgt, axis=1) / sigma_r, 2.0)
    o = np.maximum(1 - 0.75 * d + d**3 / 16, 0.0)
    expected = np.mean(o > 1e-12)  # the kernel touches 0 at d = 2 up to rounding
    assert patch_inlier_ratio(src, tgt, np.eye(4), radius=2 * sigma_r) == pytest.approx(expected)


@pytest.mark.parametrize("fn, name", [(feature_match_recall, "inlier_ratios"), (patch_matching_recall, "patch_inlier_ratios")])
def test_ratio_recall_bad_inputs(fn, name):
    with pytest.raises(ValueError, match=rf"{name} is empty"):
        fn([])
    with pytest.raises(ValueError, match=rf"{name} must be ratios in \[0, 1\], got 1.5 at index 1"):
        fn([0.2, 1.5])
    with pytest.raises(ValueError, match=rf"{name} contains 1 NaN"):
        fn([0.2, np.nan])
    with pytest.raises(ValueError, match=r"threshold must be > 0.0"):
        fn([0.2], threshold=0.0)
    with pytest.raises(ValueError, match=r"threshold must be <= 1.0"):
        fn([0.2], threshold=2.0)
    with pytest.raises(ValueError, match=rf"{name} must have 1 dimension"):
        fn(np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"scenes must have one label per pair \(2\), got 3"):
        fn([0.2, 0.3], scenes=[1, 2, 3])
