"""ETHPairs on a tiny fake ETH folder (gt.log + Hokuyo scans in .ply, .pcd and .npy)."""

from __future__ import annotations

import numpy as np
import pytest

from pcreg.data.eth import ETH_SCENES, ETHPairs
from pcreg.geometry import apply_transform, invert_transform, random_transform
from pcreg.io import write_points

PAIRS = {"gazebo_summer": [(0, 1), (0, 2)], "wood_autmn": [(1, 2)]}
EXT = {"gazebo_summer": ".ply", "wood_autmn": ".pcd"}


def _block(i, j, n, M):
    return f"{i}\t{j}\t{n}\n" + "\n".join(" ".join(f"{v:.17g}" for v in row) for row in M) + "\n"


@pytest.fixture()
def eth_root(tmp_path):
    truth = {}
    for s, (scene, pairs) in enumerate(PAIRS.items()):
        rng = np.random.default_rng(s)
        world = rng.uniform(-10, 10, (400, 3))
        poses = {k: random_transform(rng=rng, max_angle=90.0, max_translation=5.0) for k in range(3)}
        d = tmp_path / scene
        d.mkdir()
        for k, P in poses.items():
            scan = apply_transform(world, invert_transform(P))
            if k == 2 and scene == "gazebo_summer":
                np.save(d / f"Hokuyo_{k}.npy", scan)
            else:
                write_points(d / f"Hokuyo_{k}{EXT[scene]}", scan)
        T = {(i, j): invert_transform(poses[i]) @ poses[j] for i, j in pairs}
        (d / "gt.log").write_text("".join(_block(i, j, 3, M) for (i, j), M in T.items()))
        truth[scene] = T
    return tmp_path, truth


def test_pairs_and_ground_truth(eth_root):
    root, truth = eth_root
    pairs = ETHPairs(root, scenes=list(PAIRS))
    assert len(pairs) == 3 and pairs.scenes == tuple(PAIRS)
    assert [m["name"] for m in pairs.metadata] == ["gazebo_summer:0-1", "gazebo_summer:0-2", "wood_autmn:1-2"]
    for pair, m in zip(pairs, pairs.metadata):
        T = truth[m["scene"]][(m["target_id"], m["source_id"])]
        np.testing.assert_allclose(pair.T_target_source, T, atol=1e-9)
        np.testing.assert_allclose(apply_transform(pair.source, pair.T_target_source), pair.target, atol=1e-4)
        assert pair.extras["scene"] == m["scene"] and pair.overlap is None
    assert pairs.metadata[1]["source_file"].suffix == ".npy" and pairs.metadata[2]["target_file"].suffix == ".pcd"
    assert pairs[-1].name == "wood_autmn:1-2"
    assert [p.name for p in pairs[:2]] == ["gazebo_summer:0-1", "gazebo_summer:0-2"]
    assert "ETHPairs" in repr(pairs) and "3 pairs" in repr(pairs)
    assert len(ETHPairs(root, scenes="wood_autmn")) == 1


def test_sampling(eth_root):
    root, _ = eth_root
    a = ETHPairs(root, scenes=list(PAIRS), max_points=64, random_state=5)
    b = ETHPairs(root, scenes=list(PAIRS), max_points=64, random_state=5)
    assert a[0].source.shape == (64, 3)
    np.testing.assert_array_equal(a[2].target, b[2].target)
    assert not np.array_equal(a[2].target, ETHPairs(root, scenes=list(PAIRS), max_points=64, random_state=6)[2].target)
    assert ETHPairs(root, scenes=list(PAIRS), voxel_size=5.0)[0].source.shape[0] < 400


def test_errors(eth_root, tmp_path_factory):
    root, _ = eth_root
    assert ETH_SCENES == ("gazebo_summer", "gazebo_winter", "wood_autmn", "wood_summer")
    with pytest.raises(FileNotFoundError, match="(?s)gazebo_winter.*gt.log.*Hokuyo_<i>"):
        ETHPairs(root)  # the default scenes: two are missing here
    with pytest.raises(FileNotFoundError, match="(?s)not a directory.*Hokuyo"):
        ETHPairs(tmp_path_factory.mktemp("e") / "none")
    (root / "wood_autmn" / "Hokuyo_2.pcd").unlink()
    with pytest.raises(FileNotFoundError, match=r"Hokuyo_2\.ply' \(or \.pcd / \.npy\)"):
        ETHPairs(root, scenes=["wood_autmn"])
    with pytest.raises(ValueError, match="scenes"):
        ETHPairs(root, scenes=[])
    with pytest.raises(TypeError, match="scenes"):
        ETHPairs(root, scenes=3)
    with pytest.raises(ValueError, match="max_points"):
        ETHPairs(root, scenes=["gazebo_summer"], max_points=-2)
    (root / "gazebo_summer" / "gt.log").write_text("0 1 3\n1 0 0\n")
    with pytest.raises(ValueError, match="gt.log"):
        ETHPairs(root, scenes=["gazebo_summer"])
