import numpy as np
import pytest
from scipy.spatial import cKDTree

from pcreg.ops import calibrate_neighbor_limits, grid_subsample

from ._reference import grid_subsample_ref, read_lidar


def _reference_limits(clouds, voxel, levels, mult, keep, voxelize_input=False):
    hists = [[] for _ in range(levels)]
    for pts in clouds:
        for i in range(levels):
            if i > 0 or voxelize_input:
                pts = grid_subsample_ref(pts, voxel * 2**i)[0]
            counts = cKDTree(pts).query_ball_point(pts, voxel * mult * 2**i, return_length=True)
            hists[i].append(counts)
    out = []
    for c in hists:
        c = np.concatenate(c)
        h = np.bincount(c)
        cum = np.cumsum(h)
        out.append(int(np.flatnonzero(cum >= keep * cum[-1])[0]))
    return out


@pytest.fixture(scope="module")
def clouds():
    src, tgt = read_lidar("source"), read_lidar("target")
    keep = lambda p: p[np.linalg.norm(p, axis=1) < 15]  # noqa: E731
    return [grid_subsample(keep(src), 0.1).points, grid_subsample(keep(tgt), 0.1).points]


def test_matches_reference_on_real_scans(clouds):
    got = calibrate_neighbor_limits(clouds, 0.1, 4, radius_multiplier=2.5, keep_ratio=0.8)
    assert got == _reference_limits(clouds, 0.1, 4, 2.5, 0.8)
    assert all(isinstance(v, int) and 1 <= v for v in got)
    raw = calibrate_neighbor_limits([c for c in clouds], 0.1, 2, voxelize_input=True, keep_ratio=0.5)
    assert raw == _reference_limits(clouds, 0.1, 2, 2.5, 0.5, voxelize_input=True)


def test_keep_ratio_one_is_max_and_monotone(clouds):
    full = calibrate_neighbor_limits(clouds[:1], 0.1, 2, keep_ratio=1.0)
    counts = cKDTree(clouds[0]).query_ball_point(clouds[0], 0.25, return_length=True)
    assert full[0] == counts.max()
    lo = calibrate_neighbor_limits(clouds[:1], 0.1, 2, keep_ratio=0.5)
    assert all(a <= b for a, b in zip(lo, full))


def test_input_forms_agree(clouds):
    as_list = calibrate_neighbor_limits(clouds, 0.1, 3)
    as_gen = calibrate_neighbor_limits((c for c in clouds), 0.1, 3)
    packed = calibrate_neighbor_limits([(np.concatenate(clouds), [len(clouds[0]), len(clouds[1])])], 0.1, 3)
    assert as_list == as_gen == packed
    assert calibrate_neighbor_limits(clouds[0], 0.1, 3) == calibrate_neighbor_limits([clouds[0]], 0.1, 3)
    dicts = [{"points": np.concatenate(clouds), "lengths": np.array([len(c) for c in clouds])}]
    assert calibrate_neighbor_limits(dicts, 0.1, 3) == as_list
    assert calibrate_neighbor_limits(lambda: iter(clouds), 0.1, 3) == as_list


def test_max_clouds_stops_early(clouds):
    def stream():
        yield clouds[0]
        raise AssertionError("read past max_clouds")

    assert calibrate_neighbor_limits(stream(), 0.1, 2, max_clouds=1) == calibrate_neighbor_limits(clouds[:1], 0.1, 2)


def test_torch_clouds(clouds):
    torch = pytest.importorskip("torch")
    assert calibrate_neighbor_limits([torch.from_numpy(c) for c in clouds], 0.1, 2) == calibrate_neighbor_limits(
        clouds, 0.1, 2
    )


@pytest.mark.parametrize(
    ("args", "kwargs", "error", "match"),
    [
        (([], 0.1, 2), {}, ValueError, "clouds is empty"),
        ((None, 0.1, 2), {}, TypeError, "clouds must be an iterable"),
        (([np.zeros((4, 3))], 0.0, 2), {}, ValueError, "voxel_size must be > 0"),
        (([np.zeros((4, 3))], 0.1, 0), {}, ValueError, "num_levels must be >= 1"),
        (([np.zeros((4, 3))], 0.1, 2), {"keep_ratio": 0.0}, ValueError, "keep_ratio must be > 0"),
        (([np.zeros((4, 3))], 0.1, 2), {"keep_ratio": 1.5}, ValueError, "keep_ratio must be <= 1"),
        (([np.zeros((4, 3))], 0.1, 2), {"radius_multiplier": -1}, ValueError, "radius_multiplier"),
        (([np.zeros((4, 3))], 0.1, 2), {"max_clouds": 0}, ValueError, "max_clouds must be >= 1"),
        (([np.zeros((4, 3))], 0.1, 2), {"voxelize_input": "yes"}, TypeError, "voxelize_input must be True or False"),
        (([np.zeros((3, 4))], 0.1, 2), {}, ValueError, "transposed"),
        (([(np.zeros((4, 3)), [1, 2])], 0.1, 2), {}, ValueError, "lengths must sum"),
        (([{"xyz": np.zeros((4, 3))}], 0.1, 2), {}, TypeError, "need a 'points' key"),
        (({"points": np.zeros((4, 3))}, 0.1, 2), {}, TypeError, "clouds must be an iterable"),
    ],
)
def test_bad_inputs(args, kwargs, error, match):
    with pytest.raises(error, match=match):
        calibrate_neighbor_limits(*args, **kwargs)
