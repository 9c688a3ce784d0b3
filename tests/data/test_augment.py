"""Joint augmentations keep T_target_source exact; AugmentedPairs is deterministic per (seed, epoch, index)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pcreg.data import RegistrationPair
from pcreg.data.augment import (
    AUGMENTATION_PRESETS,
    AugmentedPairs,
    Compose,
    GaussianNoise,
    RandomCrop,
    RandomRotation,
    RandomScale,
    RandomSubsample,
    RandomTransform,
    UniformNoise,
    euler_to_rotation,
)
from pcreg.data.scan_pairs import overlap_ratio
from pcreg.geometry import apply_transform, random_transform, rotation_angle


@pytest.fixture(scope="module")
def pair():
    """An exact pair: the target is the source moved by a known pose, so alignment error must stay ~0."""
    rng = np.random.default_rng(0)
    source = rng.uniform(-1.0, 1.0, (400, 3))
    T = random_transform(1, None, 2.0)
    extras = {"source_intensity": np.arange(400.0), "target_intensity": -np.arange(400.0), "overlap_radius": 0.05}
    return RegistrationPair(source, apply_transform(source, T), T, name="exact", overlap=1.0, extras=extras)


def _residual(p: RegistrationPair) -> float:
    """Largest distance between the moved source and the target, point for point (same order, no crop)."""
    return float(np.abs(apply_transform(p.source, p.T_target_source) - p.target).max())


RIGID = [
    RandomRotation(roll=45, pitch=60, yaw=0, p=1.0),
    RandomRotation(roll=(-10, 20), pitch=5, yaw=180, p=1.0, apply_to="target", center="centroid"),
    RandomRotation(yaw=180, p=1.0, apply_to="both"),
    RandomRotation(yaw=90, p=1.0, apply_to="either"),
    RandomTransform(None, 2.0, apply_to="both"),
    RandomTransform(30.0, 0.5, apply_to="either", center="centroid"),
    RandomScale(0.5, 2.0),
    RandomScale(0.5, 2.0, per_axis=True),
    AUGMENTATION_PRESETS["3dmatch"],
    AUGMENTATION_PRESETS["kitti"],
    Compose([RandomRotation(yaw=180, p=1.0), RandomScale(), RandomTransform(10.0, 1.0, apply_to="target")]),
]


@pytest.mark.parametrize("aug", RIGID, ids=lambda a: type(a).__name__)
def test_moving_augmentations_keep_the_pose(pair, aug):
    for seed in range(5):
        out = aug(pair, np.random.default_rng(seed))
        assert isinstance(out, RegistrationPair)
        assert _residual(out) < 1e-9
        assert out.overlap == pair.overlap and out.name == pair.name
    assert _residual(pair) < 1e-9  # the input is untouched


def test_rotation_moves_only_the_chosen_cloud(pair):
    out = RandomRotation(roll=45, pitch=60, p=1.0, apply_to="source")(pair, np.random.default_rng(0))
    assert np.array_equal(out.target, pair.target) and not np.allclose(out.source, pair.source)
    # the source moved about the origin by a rotation whose yaw is 0: R = Ry(pitch) Rx(roll)
    R = out.source.T @ np.linalg.pinv(pair.source.T)
    assert abs(np.arctan2(R[1, 0], R[0, 0])) < 1e-6
    out = RandomRotation(yaw=180, p=1.0, apply_to="target")(pair, np.random.default_rng(0))
    assert np.array_equal(out.source, pair.source) and not np.allclose(out.target, pair.target)


def test_rotation_probability(pair):
    aug = RandomRotation(roll=45, pitch=60, p=0.5)
    moved = [not np.array_equal(aug(pair, np.random.default_rng(s)).source, pair.source) for s in range(200)]
    assert 70 < sum(moved) < 130
    assert np.array_equal(RandomRotation(yaw=180, p=0.0)(pair, np.random.default_rng(0)).source, pair.source)


def test_rotation_ranges_are_respected(pair):
    aug = RandomRotation(roll=0, pitch=0, yaw=(10, 20), p=1.0)
    for s in range(20):
        out = aug(pair, np.random.default_rng(s))
        R = (out.source.T @ np.linalg.pinv(pair.source.T))
        assert 10 - 1e-6 <= rotation_angle(R) <= 20 + 1e-6


def test_euler_convention():
    R = euler_to_rotation(30, 20, 10)
    Rx = euler_to_rotation(30, 0, 0)
    Ry = euler_to_rotation(0, 20, 0)
    Rz = euler_to_rotation(0, 0, 10)
    np.testing.assert_allclose(R, Rz @ Ry @ Rx)
    np.testing.assert_allclose(Rx @ [0, 1.0, 0], [0, np.cos(np.pi / 6), np.sin(np.pi / 6)])
    np.testing.assert_allclose(euler_to_rotation(np.pi / 6, 0, 0, degrees=False), Rx)
    with pytest.raises(TypeError, match="degrees must be True or False"):
        euler_to_rotation(30, 0, 0, degrees="no")


def test_scale_scales_translation_and_radius(pair):
    out = RandomScale(2.0, 2.0)(pair, np.random.default_rng(0))
    np.testing.assert_allclose(out.source, 2 * pair.source)
    np.testing.assert_allclose(out.T_target_source[:3, 3], 2 * pair.T_target_source[:3, 3])
    np.testing.assert_allclose(out.T_target_source[:3, :3], pair.T_target_source[:3, :3])
    assert out.extras["overlap_radius"] == pytest.approx(0.1)


def test_per_axis_scale_stretches_the_shape_and_keeps_the_pose(pair):
    out = RandomScale(0.5, 2.0, per_axis=True)(pair, np.random.default_rng(3))
    np.testing.assert_array_equal(out.T_target_source, pair.T_target_source)
    factors = np.linalg.lstsq(pair.target, out.target, rcond=None)[0]  # the target was mapped by diag(factors)
    np.testing.assert_allclose(factors, np.diag(np.diag(factors)), atol=1e-9)
    s = np.diag(factors)
    assert np.all((0.5 <= s) & (s <= 2.0)) and np.ptp(s) > 0.1  # a stretch, not a similarity
    assert out.extras["overlap_radius"] == pytest.approx(0.05 * np.prod(s) ** (1 / 3))
    # the overlap is recomputed: a cropped target loses its far half
    half = RegistrationPair(pair.source, pair.target[pair.target[:, 0] < np.median(pair.target[:, 0])],
                            pair.T_target_source, overlap=0.5, extras={"overlap_radius": 0.05})
    out = RandomScale(0.8, 1.25, per_axis=True)(half, np.random.default_rng(0))
    radius = out.extras["overlap_radius"]
    assert out.overlap == pytest.approx(overlap_ratio(out.source, out.target, out.T_target_source, radius))
    assert 0.4 < out.overlap < 0.6


def test_per_axis_scale_needs_a_pose(pair):
    unposed = dataclasses.replace(pair, T_target_source=None)
    with pytest.raises(ValueError, match=r"per_axis=True\) needs the pair.s T_target_source"):
        RandomScale(per_axis=True, p=0.0)(unposed, np.random.default_rng(0))
    out = RandomScale(2.0, 2.0)(unposed, np.random.default_rng(0))  # isotropic scaling needs none
    np.testing.assert_allclose(out.target, 2 * pair.target)


@pytest.mark.parametrize("aug", [GaussianNoise(0.01), GaussianNoise(0.01, clip=0.015), UniformNoise(0.0025)])
def test_noise_keeps_the_pose_within_the_noise(pair, aug):
    out = aug(pair, np.random.default_rng(0))
    assert np.array_equal(out.T_target_source, pair.T_target_source)
    residual = apply_transform(out.source, out.T_target_source) - out.target
    assert 0 < np.abs(residual).max() < 0.1
    if isinstance(aug, UniformNoise):
        assert np.abs(out.source - pair.source).max() <= 0.0025 + 1e-12
    elif aug.clip is not None:
        assert np.abs(out.source - pair.source).max() <= 0.015 + 1e-12
    else:
        assert np.std(out.source - pair.source) == pytest.approx(0.01, rel=0.15)


def test_noise_on_one_side_only(pair):
    out = GaussianNoise(0.01, apply_to="target")(pair, np.random.default_rng(0))
    assert np.array_equal(out.source, pair.source) and not np.array_equal(out.target, pair.target)


def test_crop_keeps_a_half_space_and_updates_the_overlap(pair):
    out = RandomCrop(keep=(0.4, 0.6), apply_to="both")(pair, np.random.default_rng(3))
    for side in ("source", "target"):
        n = getattr(out, side).shape[0]
        assert 0.4 * 400 - 1 <= n <= 0.6 * 400 + 1
        # per-point extras follow the points
        full, kept = getattr(pair, side), getattr(out, side)
        index = out.extras[f"{side}_intensity"].astype(int)
        index = index if side == "source" else -index
        np.testing.assert_array_equal(full[index], kept)
    # the pose is untouched and the kept points still align exactly where both clouds kept them
    assert np.array_equal(out.T_target_source, pair.T_target_source)
    expected = overlap_ratio(out.source, out.target, out.T_target_source, 0.05)
    assert out.overlap == expected and out.overlap < 1.0
    # a plane cut: the kept source points are separable from the dropped ones
    kept = out.extras["source_intensity"].astype(int)
    dropped = np.setdiff1d(np.arange(400), kept)
    assert _separable(pair.source[kept], pair.source[dropped])


def _separable(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether a plane separates the point sets ``a`` and ``b`` (a feasibility linear program)."""
    from scipy.optimize import linprog

    # find (w, c) with a @ w - c <= -1 and b @ w - c >= 1
    A = np.vstack([np.hstack([a, -np.ones((len(a), 1))]), -np.hstack([b, -np.ones((len(b), 1))])])
    res = linprog(np.zeros(4), A_ub=A, b_ub=-np.ones(len(A)), bounds=[(None, None)] * 4)
    return res.status == 0


def test_crop_without_radius_sets_overlap_to_none(pair):
    bare = dataclasses.replace(pair, extras={})
    out = RandomCrop(keep=(0.5, 0.9))(bare, np.random.default_rng(0))
    assert out.overlap is None
    out = RandomCrop(keep=(0.5, 0.9), overlap_radius=0.05)(bare, np.random.default_rng(0))
    assert out.overlap is not None


def test_subsample(pair):
    out = RandomSubsample(100)(pair, np.random.default_rng(0))
    assert out.source.shape == (100, 3) and out.target.shape == (100, 3)
    assert len(np.unique(out.extras["source_intensity"])) == 100
    np.testing.assert_array_equal(pair.source[out.extras["source_intensity"].astype(int)], out.source)
    assert out.overlap == overlap_ratio(out.source, out.target, out.T_target_source, 0.05)
    same = RandomSubsample(1000)(pair, np.random.default_rng(0))
    assert same is pair


def test_pair_without_pose_stays_without(pair):
    bare = dataclasses.replace(pair, T_target_source=None)
    for aug in (RandomRotation(yaw=180), RandomScale(), RandomTransform(), RandomCrop()):
        assert aug(bare, np.random.default_rng(0)).T_target_source is None


def test_presets_match_cast():
    r = AUGMENTATION_PRESETS["3dmatch"].augmentations[0]
    assert (r.roll, r.pitch, r.yaw, r.p, r.apply_to) == ((-45.0, 45.0), (-60.0, 60.0), (0.0, 0.0), 0.5, "source")
    r = AUGMENTATION_PRESETS["kitti"].augmentations[0]
    assert (r.roll, r.pitch, r.yaw, r.p) == ((-1.0, 1.0), (-1.0, 1.0), (-180.0, 180.0), 0.5)


# --------------------------------------------------------------------------------------------------------------
# AugmentedPairs
# --------------------------------------------------------------------------------------------------------------


def test_augmented_pairs_are_deterministic_per_seed_epoch_index(pair):
    base = [pair, dataclasses.replace(pair, name="second")]
    aug = Compose([RandomRotation(yaw=180, p=1.0), GaussianNoise(0.01)])
    a = AugmentedPairs(base, aug, random_state=0)
    b = AugmentedPairs(base, aug, random_state=0)
    first = a[1].source
    assert np.array_equal(b[1].source, first) and np.array_equal(b[0].source, a[0].source)
    a.set_epoch(1)
    assert not np.array_equal(a[1].source, first)
    a.set_epoch(0)
    assert np.array_equal(a[1].source, first) and np.array_equal(a[-1].source, first)
    assert not np.array_equal(a[0].source, a[1].source)
    assert len(a) == 2 and [p.name for p in a[0:2]] == ["exact", "second"]
    assert _residual(a[0]) < 0.1 and "AugmentedPairs(2 pairs" in repr(a)  # noise 0.01


def test_augmented_pairs_accept_presets_and_lists(pair):
    assert AugmentedPairs([pair], "kitti", random_state=0).augmentation is AUGMENTATION_PRESETS["kitti"]
    data = AugmentedPairs([pair], [RandomScale(), UniformNoise(0.001)], random_state=0)
    assert isinstance(data.augmentation, Compose)


# --------------------------------------------------------------------------------------------------------------
# bad inputs
# --------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: RandomRotation(roll=200), "roll"),
        (lambda: RandomRotation(pitch=(10, -10)), "pitch"),
        (lambda: RandomRotation(yaw="a lot"), "yaw"),
        (lambda: RandomRotation(p=1.5), "p must"),
        (lambda: RandomRotation(apply_to="sources"), "apply_to"),
        (lambda: RandomRotation(center="middle"), "center"),
        (lambda: RandomTransform(max_rotation=270), "max_rotation"),
        (lambda: RandomTransform(max_translation=-1), "max_translation"),
        (lambda: GaussianNoise(-0.1), "sigma"),
        (lambda: GaussianNoise(0.1, clip=0), "clip"),
        (lambda: UniformNoise(-1), "amplitude"),
        (lambda: RandomScale(1.2, 0.8), "low"),
        (lambda: RandomScale(0.0, 1.0), "low"),
        (lambda: RandomScale(per_axis="yes"), "per_axis"),
        (lambda: RandomCrop(keep=(0.0, 0.5)), "keep"),
        (lambda: RandomCrop(keep=(0.9, 0.5)), "keep"),
        (lambda: RandomCrop(keep=0.5), "keep"),
        (lambda: RandomSubsample(0), "max_points"),
        (lambda: Compose([RandomScale(), 3]), "augmentations"),
        (lambda: AugmentedPairs([], "imagenet"), "augmentation"),
        (lambda: AugmentedPairs(5, "3dmatch"), "dataset"),
        (lambda: AugmentedPairs([], "3dmatch").set_epoch(-1), "epoch"),
    ],
)
def test_bad_arguments(make, match):
    with pytest.raises((ValueError, TypeError), match=match):
        make()


def test_bad_calls(pair):
    with pytest.raises(TypeError, match="RegistrationPair"):
        RandomRotation()(np.zeros((3, 3)), np.random.default_rng(0))
    with pytest.raises(TypeError, match="rng"):
        RandomRotation()(pair, "seed")
    data = AugmentedPairs([pair], "3dmatch", random_state=0)
    with pytest.raises(IndexError):
        data[1]
    with pytest.raises(TypeError):
        data["0"]
