"""KITTIPairs on tiny fake odometry folders: pair selection, calib/pose frames, kitti_list files."""

from __future__ import annotations

import numpy as np
import pytest

from pcreg.data.kitti import (
    KITTI_EXCLUDED_PAIRS,
    KITTI_SPLITS,
    KITTIPairs,
    read_kitti_calib,
    read_kitti_list,
    read_kitti_poses,
    select_kitti_pairs,
    write_kitti_list,
)
from pcreg.geometry import apply_transform, invert_transform, make_transform, random_rotation, random_transform
from pcreg.io import read_points, write_points


def _reference_pairs(positions, min_distance=10.0, window=100):
    """FCGF's gen_kitti_data loop, written out with the full distance matrix."""
    pdist = np.sqrt(((positions[None] - positions[:, None]) ** 2).sum(-1))
    more = pdist > min_distance
    frames = set(range(len(positions)))
    out, curr = [], 0
    while curr in frames:
        nxt = np.where(more[curr][curr:curr + window])[0]
        if len(nxt) == 0:
            curr += 1
        else:
            j = nxt[0] + curr - 1
            if j > curr and j in frames:
                out.append((curr, int(j)))
                curr = int(j) + 1
            else:
                curr += 1
    return out


def _trajectory(rng, n):
    """A drive with varying speed (0 to 2.5 m per frame) and stops, turning slowly."""
    speed = rng.uniform(0.0, 2.5, n)
    speed[rng.random(n) < 0.15] = 0.0
    heading = np.cumsum(rng.normal(0, 0.05, n))
    steps = np.c_[np.cos(heading), np.sin(heading), rng.normal(0, 0.02, n)] * speed[:, None]
    return np.cumsum(steps, axis=0)


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("min_distance, window", [(10.0, 100), (5.0, 20), (10.0, 6)])
def test_selection_matches_brute_force(seed, min_distance, window):
    pos = _trajectory(np.random.default_rng(seed), 400)
    got = select_kitti_pairs(pos, min_distance=min_distance, window=window)
    assert got == _reference_pairs(pos, min_distance, window)
    assert all(j > i for i, j in got)
    for (i, j), nxt in zip(got, got[1:] + [(None, None)]):
        assert np.linalg.norm(pos[j] - pos[i]) <= min_distance        # at most min_distance apart
        assert np.linalg.norm(pos[j + 1] - pos[i]) > min_distance     # and the next frame is past it
        if nxt[0] is not None:
            assert nxt[0] >= j + 1


def test_selection_edge_cases():
    assert select_kitti_pairs(np.zeros((50, 3))) == []                  # never moves
    jump = np.zeros((5, 3)); jump[1:, 0] = 50.0                        # the next frame already too far
    assert select_kitti_pairs(jump) == []
    line = np.c_[np.arange(40.0), np.zeros((40, 2))]
    assert select_kitti_pairs(line, frames=range(0, 15)) == [(0, 10)]  # stops at the first missing frame
    with pytest.raises(ValueError, match="positions"):
        select_kitti_pairs(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="window"):
        select_kitti_pairs(line, window=1)
    with pytest.raises(ValueError, match="min_distance"):
        select_kitti_pairs(line, min_distance=0)


def _rows(T):
    return " ".join(f"{v:.17g}" for v in np.asarray(T)[:3, :4].reshape(-1))


def _write_sequence(root, seq, lidar_poses, Tr, n_points=200, seed=0):
    """Write a sequence whose scans are one world seen from LiDAR poses (world = first LiDAR frame)."""
    rng = np.random.default_rng(seed)
    world = rng.uniform(-30, 30, (n_points, 3))
    d = root / "sequences" / f"{seq:02d}"
    (d / "velodyne").mkdir(parents=True)
    (root / "poses").mkdir(exist_ok=True)
    (d / "calib.txt").write_text(f"P0: {_rows(np.eye(4))}\nP1: {_rows(np.eye(4))}\nTr: {_rows(Tr)}\n")
    cam = [Tr @ P @ invert_transform(Tr) for P in lidar_poses]  # T_cam0 = Tr T_lidar Tr^-1
    (root / "poses" / f"{seq:02d}.txt").write_text("".join(_rows(C) + "\n" for C in cam))
    for k, P in enumerate(lidar_poses):
        scan = apply_transform(world, invert_transform(P)).astype(np.float32)
        write_points(d / "velodyne" / f"{k:06d}.bin", scan, attributes={"intensity": np.full(n_points, k, np.float32)})
    return world


def _random_Tr(rng):
    # KITTI's Tr is close to the axis swap velo (x fwd, y left, z up) -> cam (x right, y down, z fwd)
    swap = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
    return make_transform(random_rotation(rng, max_angle=3.0), rng.normal(0, 0.3, 3)) @ swap


def _lidar_poses(positions, rng):
    return [make_transform(random_rotation(rng, max_angle=10.0), p) for p in positions]


@pytest.fixture()
def kitti_root(tmp_path):
    rng = np.random.default_rng(0)
    pos = np.c_[np.arange(30.0) * 1.5, np.zeros((30, 2))]  # 1.5 m per frame
    Tr = _random_Tr(rng)
    poses = _lidar_poses(pos, rng)
    _write_sequence(tmp_path, 0, poses, Tr)
    return tmp_path, poses, Tr


def test_calib_and_pose_frames(kitti_root):
    root, poses, Tr = kitti_root
    np.testing.assert_allclose(read_kitti_calib(root / "sequences" / "00" / "calib.txt"), Tr, atol=1e-12)
    cam = read_kitti_poses(root / "poses" / "00.txt")
    lidar = read_kitti_poses(root / "poses" / "00.txt", Tr)
    assert cam.shape == lidar.shape == (30, 4, 4)
    np.testing.assert_allclose(lidar, np.stack(poses), atol=1e-9)
    np.testing.assert_allclose(cam[3], Tr @ poses[3] @ invert_transform(Tr), atol=1e-9)


def test_pairs_and_ground_truth(kitti_root):
    root, poses, Tr = kitti_root
    pairs = KITTIPairs(root, [0])
    cam = read_kitti_poses(root / "poses" / "00.txt")
    expected = _reference_pairs(cam[:, :3, 3])  # selection on the cam0 positions, as FCGF
    assert expected and pairs.pairs == [(0, i, j) for i, j in expected]
    assert pairs.pair_list() == pairs.pairs
    with pytest.raises(TypeError, match="with_transforms must be True or False"):
        pairs.pair_list("no")
    assert len(pairs) == len(expected) and [m["name"] for m in pairs.metadata] == [f"00:{i}-{j}" for i, j in expected]
    for (i, j), pair in zip(expected, pairs):
        np.testing.assert_allclose(pair.T_target_source, invert_transform(poses[i]) @ poses[j], atol=1e-9)
        # the source really lands on the target (float32 scans)
        np.testing.assert_allclose(apply_transform(pair.source, pair.T_target_source), pair.target, atol=1e-4)
        assert pair.extras["seq"] == 0 and (pair.extras["target_frame"], pair.extras["source_frame"]) == (i, j)
        assert (pair.extras["target_intensity"] == i).all() and (pair.extras["source_intensity"] == j).all()
        assert pair.overlap is None
    assert pairs[-1].name == pairs[len(pairs) - 1].name
    assert "KITTIPairs" in repr(pairs) and f"{len(pairs)} pairs" in repr(pairs)


def test_splits_and_excluded_pair(tmp_path):
    assert KITTI_SPLITS == {"train": (0, 1, 2, 3, 4, 5), "val": (6, 7), "test": (8, 9, 10)}
    assert (8, 15, 58) in KITTI_EXCLUDED_PAIRS
    rng = np.random.default_rng(1)
    Tr = _random_Tr(rng)
    # sequence 08: frames 0-14 at x=0, 15-58 at x=12, 59-64 at x=24 -> pairs (0, 14) and (15, 58)
    x = np.r_[np.zeros(15), np.full(44, 12.0), np.full(6, 24.0)]
    _write_sequence(tmp_path, 8, _lidar_poses(np.c_[x, np.zeros((65, 2))], rng), Tr, n_points=20)
    line = np.c_[np.arange(15.0) * 2.0, np.zeros((15, 2))]
    for seq in (9, 10):
        _write_sequence(tmp_path, seq, _lidar_poses(line, rng), Tr, n_points=20)
    ref = {seq: [(seq, i, j) for i, j in _reference_pairs(read_kitti_poses(tmp_path / "poses" / f"{seq:02d}.txt")[:, :3, 3])]
           for seq in (8, 9, 10)}
    assert ref[8] == [(8, 0, 14), (8, 15, 58)] and ref[9] and ref[10]
    test = KITTIPairs(tmp_path, "test")
    assert test.pairs == [(8, 0, 14)] + ref[9] + ref[10]
    assert KITTIPairs(tmp_path, [8], exclude=()).pairs == ref[8]
    assert KITTIPairs(tmp_path, [10, 9], exclude=[ref[9][0]]).pairs == ref[10] + ref[9][1:]
    with pytest.raises(FileNotFoundError, match="(?s)sequence 00.*velodyne"):
        KITTIPairs(tmp_path, "train")


def test_kitti_list_round_trip(kitti_root, tmp_path_factory):
    root, poses, _ = kitti_root
    pairs = KITTIPairs(root, [0])
    rows = pairs.pair_list(with_transforms=True)
    path = write_kitti_list(tmp_path_factory.mktemp("list") / "train.txt", rows)
    back = read_kitti_list(path)
    assert [r[:3] for r in back] == pairs.pairs
    for (_, _, _, T), (_, _, _, U) in zip(rows, back):
        np.testing.assert_allclose(T, U, atol=1e-8)
    line = path.read_text().splitlines()[0].split()
    assert len(line) == 15 and line[:3] == ["0", str(pairs.pairs[0][1]), str(pairs.pairs[0][2])]
    # a pairs_file gives both the pairs and their transforms (e.g. CAST's refined kitti_list)
    shifted = [(s, i, j, T @ make_transform(np.eye(3), [0.01, 0, 0])) for s, i, j, T in rows[:2]]
    write_kitti_list(path, shifted + [(5, 0, 9, np.eye(4))])
    listed = KITTIPairs(root, [0], pairs_file=path)
    assert listed.pairs == pairs.pairs[:2]
    np.testing.assert_allclose(listed[1].T_target_source, shifted[1][3], atol=1e-8)
    bad = path.with_name("bad.txt")
    bad.write_text("0 1 2 3\n")
    with pytest.raises(ValueError, match="15 values"):
        read_kitti_list(bad)
    with pytest.raises(FileNotFoundError):
        read_kitti_list(path.with_name("none.txt"))


def test_refine_with_icp(tmp_path):
    rng = np.random.default_rng(2)
    # a structured scene (ground plane and two walls) so point-to-point ICP is well posed
    u = rng.uniform(-20, 20, (3000, 2))
    world = np.r_[np.c_[u, np.zeros(3000)], np.c_[u[:1000, 0], np.full(1000, 8.0), np.abs(u[:1000, 1]) / 5],
                  np.c_[np.full(1000, -15.0), u[1000:2000, 0], np.abs(u[1000:2000, 1]) / 5]]
    pos = np.c_[np.arange(12.0) * 2.0, np.zeros((12, 2))]
    poses = _lidar_poses(pos, rng)
    d = tmp_path / "sequences" / "03"
    (d / "velodyne").mkdir(parents=True)
    (tmp_path / "poses").mkdir()
    (d / "calib.txt").write_text(f"Tr: {_rows(np.eye(4))}\n")
    noisy = [P @ random_transform(rng=rng, max_angle=0.3, max_translation=0.05) for P in poses]  # pose file error
    (tmp_path / "poses" / "03.txt").write_text("".join(_rows(P) + "\n" for P in noisy))
    for k, P in enumerate(poses):
        write_points(d / "velodyne" / f"{k:06d}.bin", apply_transform(world, invert_transform(P)).astype(np.float32))
    raw = KITTIPairs(tmp_path, [3])
    refined = KITTIPairs(tmp_path, [3], refine=True)
    assert len(raw.pairs) == 2
    for k, (_, i, j) in enumerate(raw.pairs):
        truth = invert_transform(poses[i]) @ poses[j]
        err_raw = np.abs(raw[k].T_target_source - truth).max()
        err_ref = np.abs(refined[k].T_target_source - truth).max()
        assert err_raw > 0.01 and err_ref < 0.2 * err_raw
    np.testing.assert_array_equal(refined.pair_list(True)[0][3], refined[0].T_target_source)  # cached


def test_sampling_options(kitti_root):
    root, _, _ = kitti_root
    a = KITTIPairs(root, [0], max_points=50, random_state=0)
    b = KITTIPairs(root, [0], max_points=50, random_state=0)
    c = KITTIPairs(root, [0], max_points=50, random_state=1)
    pa = a[0]
    assert pa.source.shape == (50, 3) and pa.extras["source_intensity"].shape == (50,)
    np.testing.assert_array_equal(pa.source, b[0].source)
    assert not np.array_equal(pa.source, c[0].source)
    # subsets stay aligned with their intensities
    full = read_points(a.metadata[0]["source_file"])
    assert np.isin(pa.source.view([("", pa.source.dtype)] * 3), full.view([("", full.dtype)] * 3)).all()
    near = KITTIPairs(root, [0], min_range=25.0)[0]
    assert (np.linalg.norm(near.target, axis=1) >= 25.0).all() and near.target.shape[0] < 200
    vox = KITTIPairs(root, [0], voxel_size=20.0)[0]
    assert vox.source.shape[0] < 200 and "source_intensity" not in vox.extras


def test_errors(tmp_path, kitti_root):
    with pytest.raises(FileNotFoundError, match="(?s)not a directory.*calib.txt"):
        KITTIPairs(tmp_path / "nowhere")
    root, _, _ = kitti_root
    with pytest.raises(ValueError, match="split"):
        KITTIPairs(root, "training")
    with pytest.raises(TypeError, match="split"):
        KITTIPairs(root, 3)
    with pytest.raises(ValueError, match="min_distance"):
        KITTIPairs(root, [0], min_distance=-1)
    with pytest.raises(TypeError, match="refine"):
        KITTIPairs(root, [0], refine="yes")
    calib = root / "sequences" / "00" / "calib.txt"
    calib.write_text("P0: 1 2 3\n")
    with pytest.raises(ValueError, match="no 'Tr:' line"):
        KITTIPairs(root, [0])
    calib.write_text("Tr: 1 2 3\n")
    with pytest.raises(ValueError, match="12 numbers"):
        KITTIPairs(root, [0])
    calib.unlink()
    with pytest.raises(FileNotFoundError, match="calib.txt"):
        KITTIPairs(root, [0])
    calib.write_text(f"Tr: {_rows(np.eye(4))}\n")
    (root / "poses" / "00.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="12 numbers"):
        KITTIPairs(root, [0])
    (root / "poses" / "00.txt").unlink()
    with pytest.raises(FileNotFoundError, match="poses"):
        KITTIPairs(root, [0])
