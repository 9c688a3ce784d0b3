"""ScanPairs: registration pairs cut from one real scan, and overlap_ratio."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pcreg.data import RegistrationPair
from pcreg.data.scan_pairs import ScanPairs, overlap_ratio
from pcreg.geometry import apply_transform, random_transform, rotation_angle

AUTZEN = Path("/work/shared/data/outdoor/autzen_trim_xyz.npy")


@pytest.fixture(scope="module")
def scan(lidar_pair):
    """A third of a real LiDAR frame (about 23k points): fast, and real geometry."""
    return lidar_pair.target[::3].copy()


@pytest.fixture(scope="module")
def pairs30(scan):
    ds = ScanPairs(scan, num_pairs=30, overlap_range=(0.3, 0.9), random_state=7)
    return ds, list(ds)


def _reference_overlap(pair: RegistrationPair, radius: float) -> float:
    moved = pair.source @ pair.T_target_source[:3, :3].T + pair.T_target_source[:3, 3]
    dist, _ = cKDTree(pair.target).query(moved, k=1)
    return float(np.mean(dist <= radius))


def _same_pair(a: RegistrationPair, b: RegistrationPair) -> bool:
    return (
        np.array_equal(a.source, b.source)
        and np.array_equal(a.target, b.target)
        and np.array_equal(a.T_target_source, b.T_target_source)
        and a.overlap == b.overlap
        and a.name == b.name
    )


# --------------------------------------------------------------------------------------------------------------
# overlap
# --------------------------------------------------------------------------------------------------------------


def test_overlaps_are_in_range_and_match_an_independent_kdtree(pairs30):
    ds, pairs = pairs30
    radius = ds.overlap_radii[0]
    for pair in pairs:
        assert isinstance(pair, RegistrationPair)
        assert 0.3 <= pair.overlap <= 0.9
        assert pair.overlap == pytest.approx(_reference_overlap(pair, radius), abs=1e-9)
        assert pair.extras["overlap_radius"] == radius


def test_overlaps_spread_over_the_range(pairs30):
    _, pairs = pairs30
    overlaps = np.array([p.overlap for p in pairs])
    assert overlaps.min() < 0.45 and overlaps.max() > 0.75
    # the drawn target overlap is hit closely
    targets = np.array([p.extras["target_overlap"] for p in pairs])
    assert np.median(np.abs(overlaps - targets)) < 0.02


def test_views_are_partial_and_sized(pairs30, scan):
    _, pairs = pairs30
    for pair in pairs[:10]:
        assert 10 <= pair.source.shape[0] < scan.shape[0] // 2
        assert 10 <= pair.target.shape[0] < scan.shape[0] // 2


def test_points_per_view_is_respected(scan):
    ds = ScanPairs(scan, num_pairs=4, points_per_view=(1000, 3000), random_state=1)
    for pair in ds:
        assert 1000 <= pair.source.shape[0] <= 3000
        assert 1000 <= pair.target.shape[0] <= 3000


def test_overlap_ratio_by_hand_and_against_kdtree(rng):
    src = np.array([[0.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0], [9.0, 0, 0]])
    T = np.eye(4)
    T[0, 3] = 1.0
    assert overlap_ratio(src, src[:2] + [1.0, 0, 0], T, 0.1) == 0.5
    assert overlap_ratio(src, src, None, 1e-9) == 1.0
    a = rng.uniform(0, 1, (500, 3))
    b = rng.uniform(0, 1, (400, 3))
    T = random_transform(rng, 30.0, 0.2)
    dist, _ = cKDTree(b).query(apply_transform(a, T))
    assert overlap_ratio(a, b, T, 0.05) == pytest.approx(np.mean(dist <= 0.05), abs=1e-12)


def test_overlap_ratio_bad_inputs():
    pts = np.zeros((4, 3))
    with pytest.raises(ValueError, match="radius"):
        overlap_ratio(pts, pts, np.eye(4), 0.0)
    with pytest.raises(ValueError, match="rigid"):
        overlap_ratio(pts, pts, 2 * np.eye(4), 0.1)
    with pytest.raises(ValueError, match="transposed"):
        overlap_ratio(np.zeros((3, 5)), pts, None, 0.1)


# --------------------------------------------------------------------------------------------------------------
# geometry: disjoint views, exact ground truth, motion
# --------------------------------------------------------------------------------------------------------------


def test_no_point_is_shared_between_the_views(scan):
    static = ScanPairs(scan, num_pairs=3, noise=0.0, max_rotation=0.0, max_translation=0.0, random_state=3)
    for pair in static:
        assert np.array_equal(pair.T_target_source, np.eye(4))  # no motion: the source is in the scan frame
        rows = lambda x: {tuple(r) for r in x.tolist()}  # noqa: E731
        assert not rows(pair.source) & rows(pair.target)
        dist, _ = cKDTree(pair.target).query(pair.source)
        assert dist.min() > 0.0
    moving = ScanPairs(scan, num_pairs=3, noise=0.0, random_state=3)
    for pair in moving:
        back = apply_transform(pair.source, pair.T_target_source)
        dist, _ = cKDTree(pair.target).query(back)
        assert dist.min() > 1e-6 * moving.voxel_sizes[0]


def test_ground_truth_maps_the_source_onto_the_target(scan):
    """Same seed with and without motion: the recorded T undoes the motion exactly (to rounding)."""
    kw = dict(num_pairs=3, noise=0.0, random_state=11)
    static = ScanPairs(scan, max_rotation=0.0, max_translation=0.0, **kw)
    moving = ScanPairs(scan, max_rotation=180.0, **kw)
    scale = np.abs(scan).max()
    for a, b in zip(static, moving):
        assert np.array_equal(a.target, b.target)
        assert rotation_angle(b.T_target_source[:3, :3]) > 0.0
        np.testing.assert_allclose(apply_transform(b.source, b.T_target_source), a.source, atol=1e-12 * scale)
        assert b.overlap == pytest.approx(a.overlap, abs=1e-9)
        # the overlap lies on the target (residual below the voxel size); a pose off by 3 voxels per axis does not
        voxel = moving.voxel_sizes[0]
        dist, _ = cKDTree(b.target).query(apply_transform(b.source, b.T_target_source))
        assert np.median(dist[dist <= moving.overlap_radii[0]]) < 0.75 * voxel
        off = b.T_target_source.copy()
        off[:3, 3] += 3 * voxel
        assert overlap_ratio(b.source, b.target, off, moving.overlap_radii[0]) < 0.5 * b.overlap


def test_motion_respects_max_rotation_and_noise_is_scaled(scan):
    ds = ScanPairs(scan, num_pairs=4, max_rotation=15.0, random_state=5)
    assert ds.noise_sigmas[0] == pytest.approx(0.2 * ds.voxel_sizes[0])
    assert ds.overlap_radii[0] == pytest.approx(1.5 * ds.voxel_sizes[0])
    for pair in ds:
        assert rotation_angle(pair.T_target_source[:3, :3]) <= 15.0 + 1e-9
        assert pair.extras["noise"] == ds.noise_sigmas[0]
    distinct = np.unique(scan, axis=0)
    spacing = np.median(cKDTree(distinct).query(distinct, k=2)[0][:, 1])
    assert ds.voxel_sizes[0] == pytest.approx(2.0 * spacing, rel=0.05)


# --------------------------------------------------------------------------------------------------------------
# determinism
# --------------------------------------------------------------------------------------------------------------


def test_same_seed_gives_bit_identical_pairs(scan, pairs30):
    _, pairs = pairs30
    again = ScanPairs(scan, num_pairs=30, overlap_range=(0.3, 0.9), random_state=7)
    for i in (0, 13, 29):
        assert _same_pair(again[i], pairs[i])
    other = ScanPairs(scan, num_pairs=30, overlap_range=(0.3, 0.9), random_state=8)
    assert not np.array_equal(other[0].source[:10], pairs[0].source[:10])


def test_pair_is_independent_of_access_order(scan, pairs30):
    _, pairs = pairs30
    fresh = ScanPairs(scan, num_pairs=30, overlap_range=(0.3, 0.9), random_state=7)
    assert _same_pair(fresh[17], pairs[17])  # first access, nothing generated before
    assert _same_pair(fresh[-1], pairs[29])
    assert all(_same_pair(a, b) for a, b in zip(fresh[3:6], pairs[3:6]))
    assert _same_pair(fresh[17], pairs[17])


def test_independent_of_numba_thread_count(scan):
    numba = pytest.importorskip("numba")
    ds = ScanPairs(scan, num_pairs=2, random_state=21)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        single = ds[1]
    finally:
        numba.set_num_threads(before)
    assert _same_pair(single, ds[1])


def test_generator_and_none_random_state(scan):
    a = ScanPairs(scan, num_pairs=2, random_state=np.random.default_rng(4))
    b = ScanPairs(scan, num_pairs=2, random_state=np.random.default_rng(4))
    assert a.seed == b.seed and _same_pair(a[0], b[0])
    c, d = ScanPairs(scan, num_pairs=2), ScanPairs(scan, num_pairs=2)
    assert c.seed != d.seed
    assert _same_pair(c[1], c[1])  # fixed at construction


# --------------------------------------------------------------------------------------------------------------
# several scans, views, real scans
# --------------------------------------------------------------------------------------------------------------


def test_several_scans_by_dict_and_list(scan, lidar_pair):
    other = lidar_pair.source[::3]
    ds = ScanPairs({"front": scan, "back": other}, num_pairs=6, random_state=2)
    assert ds.cloud_names == ("front", "back") and len(ds.voxel_sizes) == 2
    used = {p.extras["cloud"] for p in ds}
    assert used <= {"front", "back"} and all(p.name.split(":")[0] in used for p in ds)
    ds = ScanPairs([scan, other], num_pairs=2, names=["a", "b"], random_state=2)
    assert ds.cloud_names == ("a", "b")
    assert ScanPairs([scan, other], num_pairs=1).cloud_names == ("scan0", "scan1")
    assert ScanPairs(scan, num_pairs=1).cloud_names == ("scan",)


def test_sequence_protocol(scan):
    ds = ScanPairs(scan, num_pairs=3, random_state=0)
    assert len(ds) == 3 and len(list(ds)) == 3 and len(ds[1:]) == 2
    assert "ScanPairs" in repr(ds)
    with pytest.raises(IndexError, match="out of range"):
        ds[3]
    with pytest.raises(TypeError, match="integers or slices"):
        ds["0"]


def test_visibility_view(scan):
    ds = ScanPairs(scan, num_pairs=3, view="visibility", overlap_range=(0.3, 0.8), random_state=0)
    for pair in ds:
        assert 0.3 <= pair.overlap <= 0.8
        assert pair.overlap == pytest.approx(_reference_overlap(pair, ds.overlap_radii[0]), abs=1e-9)
        assert pair.extras["view"] == "visibility"


@pytest.mark.skipif(not AUTZEN.is_file(), reason="optional real scan not present")
def test_airborne_lidar_scan():
    cloud = np.load(AUTZEN)[::4]
    ds = ScanPairs(cloud, num_pairs=3, overlap_range=(0.2, 0.6), random_state=0)
    for pair in ds:
        assert 0.2 <= pair.overlap <= 0.6
        assert pair.overlap == pytest.approx(_reference_overlap(pair, ds.overlap_radii[0]), abs=1e-9)


# --------------------------------------------------------------------------------------------------------------
# bad inputs
# --------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [(0.5, 0.3), (0.0, 0.5), (0.3, 1.2), (0.4, 0.4), (-0.1, 0.5)])
def test_bad_overlap_range(scan, bad):
    with pytest.raises(ValueError, match="overlap_range"):
        ScanPairs(scan, num_pairs=1, overlap_range=bad)


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"num_pairs": 0}, ValueError, "num_pairs"),
        ({"num_pairs": 1.5}, TypeError, "num_pairs"),
        ({"overlap_range": 0.5}, TypeError, "overlap_range"),
        ({"view": "lidar"}, ValueError, "view"),
        ({"points_per_view": (5, 100)}, ValueError, "points_per_view"),
        ({"points_per_view": (300, 100)}, ValueError, "min <= max"),
        ({"points_per_view": (10**7, 10**7)}, ValueError, "lower points_per_view"),
        ({"noise": -1.0}, ValueError, "noise"),
        ({"voxel_size": 0.0}, ValueError, "voxel_size"),
        ({"voxel_size": 1e3}, ValueError, "too large"),
        ({"max_rotation": 200.0}, ValueError, "max_rotation"),
        ({"max_translation": -1.0}, ValueError, "max_translation"),
        ({"overlap_radius": 0.0}, ValueError, "overlap_radius"),
        ({"max_attempts": 0}, ValueError, "max_attempts"),
        ({"random_state": -1}, ValueError, "random_state"),
        ({"random_state": "seed"}, TypeError, "random_state"),
        ({"names": ["a", "b"]}, ValueError, "names"),
    ],
)
def test_bad_parameters(scan, kwargs, error, match):
    kwargs = {"num_pairs": 2, **kwargs}
    with pytest.raises(error, match=match):
        ScanPairs(scan, **kwargs)


def test_bad_clouds(scan):
    nan = scan.copy()
    nan[5, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        ScanPairs(nan, num_pairs=1)
    with pytest.raises(ValueError, match="at least 100"):
        ScanPairs(np.random.default_rng(0).uniform(size=(50, 3)), num_pairs=1)
    with pytest.raises(ValueError, match="at least 100"):
        ScanPairs(np.zeros((500, 3)), num_pairs=1)  # duplicates are dropped
    with pytest.raises(ValueError, match="transposed"):
        ScanPairs(scan[:200].T, num_pairs=1)
    with pytest.raises(ValueError, match="empty"):
        ScanPairs([], num_pairs=1)
    with pytest.raises(ValueError, match="empty"):
        ScanPairs({}, num_pairs=1)
    with pytest.raises(ValueError, match="names must be None"):
        ScanPairs({"a": scan}, num_pairs=1, names=["a"])
    with pytest.raises(ValueError, match="unique"):
        ScanPairs([scan, scan], num_pairs=1, names=["a", "a"])


def test_unreachable_overlap_says_what_to_change(scan):
    ds = ScanPairs(scan, num_pairs=1, overlap_range=(0.99, 1.0), noise=0.05, max_attempts=2, random_state=0)
    with pytest.raises(ValueError, match="could not cut pair 0.*widen overlap_range"):
        ds[0]
