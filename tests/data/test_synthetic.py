"""SyntheticScenes: ray-cast indoor pairs with exact poses and measured overlaps."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pcreg.data import RegistrationPair
from pcreg.data.scan_pairs import overlap_ratio
from pcreg.data.synthetic import KINECT_NOISE, SyntheticScenes, render_depth
from pcreg.geometry import apply_transform, compose, invert_transform, random_transform, rotation_angle


@pytest.fixture(scope="module")
def scenes():
    ds = SyntheticScenes(8, random_state=11)
    return ds, [ds[i] for i in range(len(ds))]


def _same(a: RegistrationPair, b: RegistrationPair) -> bool:
    return (
        np.array_equal(a.source, b.source)
        and np.array_equal(a.target, b.target)
        and np.array_equal(a.T_target_source, b.T_target_source)
        and a.overlap == b.overlap
        and a.name == b.name
    )


def _nearest(pair: RegistrationPair, T: np.ndarray) -> np.ndarray:
    return cKDTree(pair.target).query(apply_transform(pair.source, T))[0]


# --------------------------------------------------------------------------------------------------------------
# determinism
# --------------------------------------------------------------------------------------------------------------


def test_same_seed_same_pairs_in_any_order(scenes):
    ds, pairs = scenes
    again = SyntheticScenes(8, random_state=11)
    for i in (5, 2, 7, 0):
        assert _same(again[i], pairs[i])
    assert _same(ds[-1], pairs[7])
    assert [p.name for p in ds[1:3]] == ["synthetic:1", "synthetic:2"]


def test_different_seeds_differ(scenes):
    _, pairs = scenes
    assert not _same(SyntheticScenes(8, random_state=12)[0], pairs[0])
    assert not _same(pairs[0], pairs[1])


def test_generator_seed_is_drawn_once():
    ds = SyntheticScenes(2, random_state=np.random.default_rng(3))
    assert _same(ds[1], ds[1])


# --------------------------------------------------------------------------------------------------------------
# pose, overlap, geometry
# --------------------------------------------------------------------------------------------------------------


def test_pose_aligns_the_views(scenes):
    ds, pairs = scenes
    for pair in pairs:
        d = _nearest(pair, pair.T_target_source)
        close = d <= ds.overlap_radius
        # overlapping points lie at about the noise + resampling level, well below the voxel size
        assert np.median(d[close]) < 0.8 * ds.voxel_size
        # a pose off by a few degrees is visibly worse
        off = compose(pair.T_target_source, random_transform(0, 5.0, 0.05))
        assert np.mean(_nearest(pair, off) <= ds.overlap_radius) < pair.overlap


def test_overlap_is_in_range_and_matches_overlap_ratio(scenes):
    ds, pairs = scenes
    for pair in pairs:
        assert 0.3 <= pair.overlap <= 0.9
        assert pair.overlap == overlap_ratio(pair.source, pair.target, pair.T_target_source, ds.overlap_radius)
        assert pair.overlap == pytest.approx(np.mean(_nearest(pair, pair.T_target_source) <= ds.overlap_radius))
        assert pair.extras["overlap_radius"] == pytest.approx(1.5 * 0.025)


def test_low_overlap_pairs():
    ds = SyntheticScenes(4, overlap_range=(0.1, 0.3), random_state=0)
    for pair in ds:
        assert 0.1 <= pair.overlap <= 0.3


def test_points_lie_in_the_room_and_see_the_floor(scenes):
    _, pairs = scenes
    floors = 0
    for pair in pairs:
        size = pair.extras["room_size"]
        margin = 0.3  # several depth-noise sigmas at the far range
        for side in ("target", "source"):
            world = apply_transform(getattr(pair, side), pair.extras[f"T_world_{side}"])
            assert (world > -margin).all() and (world < size + margin).all()
            assert np.mean(world[:, 2] > 0.05) >= 0.2  # not a bare floor
            floors += np.any(np.abs(world[:, 2]) < 0.02)
        # cameras stand inside the room, at hand-held heights
        for cam in ("T_world_target_camera", "T_world_source_camera"):
            c = pair.extras[cam][:3, 3]
            assert (c > 0).all() and (c < size).all()
    assert floors >= len(pairs)  # most views see the floor


def test_world_frame_target_and_pose_chain(scenes):
    _, pairs = scenes
    pair = pairs[3]
    assert np.array_equal(pair.extras["T_world_target"], np.eye(4))
    T = compose(invert_transform(pair.extras["T_world_target"]), pair.extras["T_world_source"])
    np.testing.assert_allclose(T, pair.T_target_source, atol=1e-12)
    assert pair.source.shape[0] >= 200 and pair.target.shape[0] >= 200
    assert pair.source.dtype == np.float64


def test_camera_frame_without_motion_is_the_relative_camera_pose():
    ds = SyntheticScenes(2, frame="camera", max_rotation=0.0, max_translation=0.0, random_state=5)
    pair = ds[0]
    expected = compose(invert_transform(pair.extras["T_world_target_camera"]), pair.extras["T_world_source_camera"])
    np.testing.assert_allclose(pair.T_target_source, expected, atol=1e-9)
    assert (pair.target[:, 2] > 0.2).all()  # camera frame: depths along +z
    assert pair.target[:, 2].max() < ds.max_range + 0.5


def test_source_motion_is_bounded():
    ds = SyntheticScenes(3, frame="camera", max_rotation=10.0, max_translation=0.0, random_state=5)
    for pair in ds:
        rel = compose(invert_transform(pair.extras["T_world_source_camera"]), pair.extras["T_world_source"])
        assert rotation_angle(rel[:3, :3]) <= 10.0 + 1e-6


def test_noise_free_views_align_more_tightly():
    ds = SyntheticScenes(2, noise=0.0, jitter=0.0, dropout=0.0, random_state=2)
    pair = ds[0]
    d = _nearest(pair, pair.T_target_source)
    assert np.median(d[d <= ds.overlap_radius]) < 0.5 * ds.voxel_size


def test_render_depth_follows_the_noise_model(scenes):
    _, pairs = scenes
    pair = pairs[0]
    scene, T = pair.extras["scene"], pair.extras["T_world_target_camera"]
    exact = render_depth(scene, T, (64, 48), noise=0.0, jitter=0.0, dropout=0.0, rng=0)
    noisy = render_depth(scene, T, (64, 48), noise=1.0, jitter=0.0, dropout=0.0, rng=0)
    assert exact.shape == noisy.shape
    z = exact[:, 2]
    a, b, z0 = KINECT_NOISE
    ratio = (noisy[:, 2] - z) / (a + b * (z - z0) ** 2)
    assert 0.8 < ratio.std() < 1.2
    # noise is along the ray: the noisy point stays on the pixel's ray
    np.testing.assert_allclose(noisy[:, :2] / noisy[:, 2:], exact[:, :2] / exact[:, 2:], atol=1e-9)
    dropped = render_depth(scene, T, (64, 48), noise=0.0, jitter=0.0, dropout=0.5, rng=0)
    assert 0.3 * len(exact) < len(dropped) < 0.7 * len(exact)


def test_repr_and_len():
    ds = SyntheticScenes(3, random_state=1)
    assert len(ds) == 3 and "SyntheticScenes(num_pairs=3" in repr(ds) and ds.seed == 1


# --------------------------------------------------------------------------------------------------------------
# bad inputs
# --------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"overlap_range": (0.5, 0.4)}, "overlap_range"),
        ({"overlap_range": 0.5}, "overlap_range"),
        ({"voxel_size": 0.0}, "voxel_size"),
        ({"noise": -1.0}, "noise"),
        ({"dropout": 1.0}, "dropout"),
        ({"max_rotation": 200.0}, "max_rotation"),
        ({"image_size": (4, 100)}, "image_size"),
        ({"image_size": 100}, "image_size"),
        ({"num_objects": (5, 2)}, "num_objects"),
        ({"room_size": ((3, 3), (4, 4))}, "room_size"),
        ({"room_size": ((9, 3, 2.4), (8, 7, 3))}, "room_size"),
        ({"frame": "camera0"}, "frame"),
        ({"max_attempts": 0}, "max_attempts"),
        ({"random_state": -1}, "random_state"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        SyntheticScenes(2, **kwargs)


def test_bad_indices():
    ds = SyntheticScenes(2, random_state=0)
    with pytest.raises(IndexError, match="out of range"):
        ds[2]
    with pytest.raises(TypeError, match="integers"):
        ds[0.5]
    with pytest.raises(ValueError, match="num_pairs"):
        SyntheticScenes(0)


def test_render_depth_bad_inputs(scenes):
    _, pairs = scenes
    scene, T = pairs[0].extras["scene"], pairs[0].extras["T_world_target_camera"]
    with pytest.raises(TypeError, match="scene"):
        render_depth(np.zeros((3, 3)), T)
    with pytest.raises(ValueError, match="T_world_camera"):
        render_depth(scene, 2 * T)
    with pytest.raises(ValueError, match="dropout"):
        render_depth(scene, T, dropout=1.5)
    with pytest.raises(ValueError, match="max_range"):
        render_depth(scene, T, max_range=0.1)


def test_unreachable_overlap_is_a_clear_error():
    # views this noisy (10 x Kinect) cannot reach 99% overlap at a 3.75 cm radius
    ds = SyntheticScenes(1, overlap_range=(0.99, 1.0), noise=10.0, max_attempts=2, random_state=0)
    with pytest.raises(ValueError, match="overlap_range"):
        ds[0]
