"""ThreeDMatchPairs on tiny fake datasets written in the GeoTransformer, Predator and raw layouts."""

from __future__ import annotations

import os
import pickle

import numpy as np
import pytest

from pcreg.data import RegistrationPair
from pcreg.exceptions import UnsafePickleError
from pcreg.data.threedmatch import ThreeDMatchPairs
from pcreg.geometry import apply_transform, invert_transform, random_transform
from pcreg.io import write_points

torch = pytest.importorskip("torch")

# two scenes; pairs (target id, source id): (0, 1) is consecutive, the others are not
SCENES = {"7-scenes-redkitchen": [(0, 1), (0, 2), (1, 3)], "sun3d-home_at": [(0, 2)]}
N_POINTS = 300


def _fragments(scene_seed: int, ids):
    """Fragment k = the same world points seen from pose P_k: fragment_i = T_ij fragment_j exactly."""
    rng = np.random.default_rng(scene_seed)
    world = rng.uniform(-1.0, 1.0, (N_POINTS, 3))
    poses = {k: random_transform(rng=rng, max_angle=60.0, max_translation=1.0) for k in ids}
    clouds = {k: apply_transform(world, invert_transform(P)) for k, P in poses.items()}
    return clouds, poses


def _scene_data():
    data = {}
    for s, (scene, pairs) in enumerate(SCENES.items()):
        ids = sorted({k for p in pairs for k in p})
        clouds, poses = _fragments(s, ids)
        T = {(i, j): invert_transform(poses[i]) @ poses[j] for i, j in pairs}
        overlap = {(i, j): 0.1 + 0.2 * n + 0.05 * s for n, (i, j) in enumerate(pairs)}
        data[scene] = (clouds, T, overlap)
    return data


def _block(i, j, n, M):
    return f"{i} {j} {n}\n" + "\n".join("\t".join(f"{v:.17g}" for v in row) for row in M) + "\n"


@pytest.fixture()
def geo_root(tmp_path):
    data = _scene_data()
    meta = []
    for scene, (clouds, T, overlap) in data.items():
        d = tmp_path / "data" / "test" / scene
        d.mkdir(parents=True)
        for k, c in clouds.items():
            # one fragment as a tensor, the others as numpy arrays (both appear in the wild)
            obj = torch.from_numpy(c) if k == 3 else c.astype(np.float64)
            torch.save(obj, d / f"cloud_bin_{k}.pth")
        for (i, j), M in T.items():
            meta.append(dict(scene_name=scene, frag_id0=i, frag_id1=j, overlap=overlap[(i, j)],
                             pcd0=f"test/{scene}/cloud_bin_{i}.pth", pcd1=f"test/{scene}/cloud_bin_{j}.pth",
                             rotation=M[:3, :3].copy(), translation=M[:3, 3].copy()))
    (tmp_path / "metadata").mkdir()
    (tmp_path / "metadata" / "3DMatch.pkl").write_bytes(pickle.dumps(meta))
    return tmp_path, data


@pytest.fixture()
def predator_root(tmp_path):
    data = _scene_data()
    info = {"src": [], "tgt": [], "rot": [], "trans": [], "overlap": []}
    for scene, (clouds, T, overlap) in data.items():
        d = tmp_path / "test" / scene
        d.mkdir(parents=True)
        for k, c in clouds.items():
            torch.save(c.astype(np.float32), d / f"cloud_bin_{k}.pth")
        for (i, j), M in T.items():
            info["src"].append(f"test/{scene}/cloud_bin_{j}.pth")
            info["tgt"].append(f"test/{scene}/cloud_bin_{i}.pth")
            info["rot"].append(M[:3, :3])
            info["trans"].append(M[:3, 3:4])
            info["overlap"].append(overlap[(i, j)])
    info["rot"], info["trans"], info["overlap"] = np.stack(info["rot"]), np.stack(info["trans"]), np.array(info["overlap"])
    (tmp_path / "3DLoMatch.pkl").write_bytes(pickle.dumps(info))
    return tmp_path, data


def _write_raw(root, data, bench_dir, fragment_dir, ext=".ply"):
    for scene, (clouds, T, overlap) in data.items():
        b = root / bench_dir / scene
        b.mkdir(parents=True)
        n = len(clouds)
        (b / "gt.log").write_text("".join(_block(i, j, n, M) for (i, j), M in T.items()))
        (b / "gt.info").write_text("".join(_block(i, j, n, np.eye(6) * (1000 + i + j)) for (i, j) in T))
        (b / "gt_overlap.log").write_text("".join(f"{i} {j} {v}\n" for (i, j), v in overlap.items()))
        for k, c in clouds.items():
            write_points(root / fragment_dir.format(scene=scene) / f"cloud_bin_{k}{ext}", c)


@pytest.fixture()
def raw_root(tmp_path):
    data = _scene_data()
    _write_raw(tmp_path, data, "3DMatch", "fragments/{scene}")
    return tmp_path, data


def _check_pairs(pairs, data, atol):
    expected = [(scene, i, j) for scene, (_, T, _) in data.items() for (i, j) in T]
    assert len(pairs) == len(expected)
    assert [p.name for p in pairs] == [f"{s}:{i}-{j}" for s, i, j in expected]
    for pair, (scene, i, j) in zip(pairs, expected):
        clouds, T, overlap = data[scene]
        assert isinstance(pair, RegistrationPair)
        np.testing.assert_allclose(pair.T_target_source, T[(i, j)], atol=1e-6)
        np.testing.assert_allclose(pair.target, clouds[i], atol=atol)
        np.testing.assert_allclose(pair.source, clouds[j], atol=atol)
        # the ground truth really maps the source onto the target
        np.testing.assert_allclose(apply_transform(pair.source, pair.T_target_source), pair.target, atol=10 * atol)
        assert pair.overlap == pytest.approx(overlap[(i, j)])
        assert pair.extras["scene"] == scene and (pair.extras["target_id"], pair.extras["source_id"]) == (i, j)


def test_geotransformer_layout(geo_root):
    root, data = geo_root
    pairs = ThreeDMatchPairs(root, "3DMatch")
    assert pairs.layout == "geotransformer"
    assert pairs.scenes == tuple(SCENES)
    _check_pairs(pairs, data, atol=1e-9)
    assert ThreeDMatchPairs(root, "3DMatch", layout="geotransformer").layout == "geotransformer"


def test_predator_layout(predator_root):
    root, data = predator_root
    pairs = ThreeDMatchPairs(root, "3DLoMatch")
    assert pairs.layout == "predator"
    _check_pairs(pairs, data, atol=1e-5)  # float32 fragments
    # the info pickle may also be named by path (absolute or relative to root), or <name>_info.pkl
    assert len(ThreeDMatchPairs(root, root / "3DLoMatch.pkl", layout="predator")) == 4
    assert len(ThreeDMatchPairs(root, "3DLoMatch.pkl", layout="predator")) == 4
    os.rename(root / "3DLoMatch.pkl", root / "val_info.pkl")
    assert len(ThreeDMatchPairs(root, "val")) == 4


def test_raw_layout(raw_root):
    root, data = raw_root
    pairs = ThreeDMatchPairs(root, "3DMatch")
    assert pairs.layout == "raw"
    _check_pairs(pairs, data, atol=1e-9)
    info = pairs[1].extras["info"]
    assert info.shape == (6, 6) and info[0, 0] == 1002  # gt.info of pair (0, 2)


@pytest.mark.parametrize("bench_dir, fragment_dir, ext", [
    ("benchmark/3DLoMatch", "{scene}", ".ply"),
    ("3DLoMatch", "{scene}/fragments", ".ply"),
    ("benchmarks/3DLoMatch", "test/{scene}/fragments", ".ply"),
    ("3DLoMatch", "test/{scene}", ".pth"),
])
def test_raw_fragment_arrangements(tmp_path, bench_dir, fragment_dir, ext):
    data = _scene_data()
    if ext == ".pth":
        _write_raw(tmp_path, data, bench_dir, fragment_dir, ext=".npy")
        for p in tmp_path.rglob("*.npy"):
            torch.save(np.load(p), p.with_suffix(".pth"))
            p.unlink()
    else:
        _write_raw(tmp_path, data, bench_dir, fragment_dir, ext=ext)
    pairs = ThreeDMatchPairs(tmp_path, "3DLoMatch", layout="raw")
    _check_pairs(pairs, data, atol=1e-9)


def test_raw_without_optional_files(raw_root):
    root, data = raw_root
    for p in list(root.rglob("gt.info")) + list(root.rglob("gt_overlap.log")):
        p.unlink()
    pair = ThreeDMatchPairs(root, "3DMatch")[0]
    assert pair.overlap is None and "info" not in pair.extras


@pytest.mark.parametrize("fixture", ["geo_root", "predator_root", "raw_root"])
def test_non_consecutive(request, fixture):
    root, _ = request.getfixturevalue(fixture)
    bench = "3DLoMatch" if fixture == "predator_root" else "3DMatch"
    every = ThreeDMatchPairs(root, bench)
    kept = ThreeDMatchPairs(root, bench, non_consecutive=True)
    assert len(every) == 4 and len(kept) == 3
    assert "7-scenes-redkitchen:0-1" not in [m["name"] for m in kept.metadata]
    assert all(m["source_id"] - m["target_id"] != 1 for m in kept.metadata)


def test_metadata_without_loading_points(geo_root, monkeypatch):
    root, data = geo_root
    pairs = ThreeDMatchPairs(root, "3DMatch")
    import pcreg.data.threedmatch as tm

    monkeypatch.setattr(tm, "_read_cloud", lambda path: pytest.fail("metadata loaded points"))
    meta = pairs.metadata
    assert len(meta) == 4
    assert set(meta[0]) >= {"name", "scene", "target_id", "source_id", "target_file", "source_file",
                            "T_target_source", "overlap"}
    assert meta[2]["target_file"].name == "cloud_bin_1.pth" and meta[2]["source_file"].name == "cloud_bin_3.pth"
    meta[0]["name"] = "changed"  # a copy
    assert pairs.metadata[0]["name"] != "changed"


def test_sequence_protocol(geo_root):
    root, _ = geo_root
    pairs = ThreeDMatchPairs(root, "3DMatch")
    assert pairs[-1].name == pairs[3].name == "sun3d-home_at:0-2"
    assert [p.name for p in pairs[1:3]] == [pairs[1].name, pairs[2].name]
    with pytest.raises(IndexError, match="out of range"):
        pairs[4]
    with pytest.raises(IndexError):
        pairs[-5]
    with pytest.raises(TypeError, match="indices must be integers"):
        pairs["a"]
    text = repr(pairs)
    assert "ThreeDMatchPairs" in text and "4 pairs" in text and "geotransformer" in text


def test_max_points_and_voxel_size(geo_root):
    root, _ = geo_root
    a = ThreeDMatchPairs(root, "3DMatch", max_points=100, random_state=3)
    b = ThreeDMatchPairs(root, "3DMatch", max_points=100, random_state=3)
    c = ThreeDMatchPairs(root, "3DMatch", max_points=100, random_state=4)
    assert a[0].source.shape == (100, 3) and a[0].target.shape == (100, 3)
    np.testing.assert_array_equal(a[2].source, b[2].source)
    np.testing.assert_array_equal(a[2].source, a[2].source)  # same on every access
    assert not np.array_equal(a[2].source, c[2].source)
    full = ThreeDMatchPairs(root, "3DMatch")[0]
    assert ThreeDMatchPairs(root, "3DMatch", max_points=10_000)[0].source.shape == full.source.shape
    vox = ThreeDMatchPairs(root, "3DMatch", voxel_size=0.5)[0]
    assert vox.source.shape[0] < N_POINTS and vox.target.shape[0] < N_POINTS
    both = ThreeDMatchPairs(root, "3DMatch", voxel_size=0.2, max_points=20, random_state=0)[0]
    assert both.source.shape == (20, 3)


def test_missing_root_and_files(tmp_path_factory, geo_root):
    empty = tmp_path_factory.mktemp("empty")
    with pytest.raises(FileNotFoundError, match=r"(?s)is not a directory.*metadata/<benchmark>\.pkl"):
        ThreeDMatchPairs(empty / "nowhere")
    with pytest.raises(FileNotFoundError, match="(?s)no 3DMatch benchmark .3DMatch.*gt.log"):
        ThreeDMatchPairs(empty)
    root, _ = geo_root
    with pytest.raises(FileNotFoundError, match="3DLoMatch.pkl"):
        ThreeDMatchPairs(root, "3DLoMatch", layout="geotransformer")
    with pytest.raises(FileNotFoundError, match="layout='raw' needs"):
        ThreeDMatchPairs(root, "3DMatch", layout="raw")
    pairs = ThreeDMatchPairs(root, "3DMatch")
    (root / "data" / "test" / "sun3d-home_at" / "cloud_bin_2.pth").unlink()
    with pytest.raises(FileNotFoundError, match="(?s)source cloud .*cloud_bin_2.pth"):
        pairs[3]


def test_raw_missing_fragments(raw_root):
    root, _ = raw_root
    (root / "fragments" / "sun3d-home_at" / "cloud_bin_2.ply").unlink()
    with pytest.raises(FileNotFoundError, match=r"(?s)no fragments of scene 'sun3d-home_at'.*fragments/sun3d-home_at"):
        ThreeDMatchPairs(root, "3DMatch")


def test_malicious_metadata_is_refused(tmp_path):
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    (tmp_path / "metadata").mkdir()
    (tmp_path / "metadata" / "3DMatch.pkl").write_bytes(pickle.dumps([{"scene_name": Evil()}]))
    with pytest.raises(UnsafePickleError, match="system"):
        ThreeDMatchPairs(tmp_path, "3DMatch")
    (tmp_path / "3DLoMatch.pkl").write_bytes(pickle.dumps({"src": Evil()}))
    with pytest.raises(UnsafePickleError):
        ThreeDMatchPairs(tmp_path, "3DLoMatch")
    assert not marker.exists()


def test_malicious_fragment_is_refused(geo_root):
    root, _ = geo_root
    marker = root / "pwned"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    torch.save(Evil(), root / "data" / "test" / "sun3d-home_at" / "cloud_bin_2.pth")
    pairs = ThreeDMatchPairs(root, "3DMatch")
    with pytest.raises(ValueError, match="weights_only"):
        pairs[3]
    assert not marker.exists()


def test_malformed_metadata(tmp_path):
    (tmp_path / "metadata").mkdir()
    (tmp_path / "metadata" / "3DMatch.pkl").write_bytes(pickle.dumps([{"scene_name": "a", "frag_id0": 0}]))
    with pytest.raises(ValueError, match="lacks the key"):
        ThreeDMatchPairs(tmp_path, "3DMatch")
    (tmp_path / "metadata" / "3DMatch.pkl").write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(ValueError, match="list of dicts"):
        ThreeDMatchPairs(tmp_path, "3DMatch")
    (tmp_path / "val.pkl").write_bytes(pickle.dumps({"src": ["x"], "tgt": ["y"]}))
    with pytest.raises(ValueError, match="src, tgt, rot, trans"):
        ThreeDMatchPairs(tmp_path, "val")
    (tmp_path / "val.pkl").write_bytes(pickle.dumps({"src": ["x"], "tgt": ["y"], "rot": [np.eye(3)], "trans": []}))
    with pytest.raises(ValueError, match="same length"):
        ThreeDMatchPairs(tmp_path, "val")


def test_bad_parameters(geo_root):
    root, _ = geo_root
    with pytest.raises(ValueError, match="layout"):
        ThreeDMatchPairs(root, "3DMatch", layout="fcgf")
    with pytest.raises(ValueError, match="max_points"):
        ThreeDMatchPairs(root, "3DMatch", max_points=0)
    with pytest.raises(ValueError, match="voxel_size"):
        ThreeDMatchPairs(root, "3DMatch", voxel_size=-1.0)
    with pytest.raises(TypeError, match="non_consecutive"):
        ThreeDMatchPairs(root, "3DMatch", non_consecutive=1)
    with pytest.raises(TypeError, match="root"):
        ThreeDMatchPairs(3)
    with pytest.raises(TypeError, match="benchmark"):
        ThreeDMatchPairs(root, 3)


def test_auto_prefers_geotransformer_then_predator_then_raw(geo_root):
    root, data = geo_root
    _write_raw(root, data, "3DMatch", "fragments/{scene}")
    assert ThreeDMatchPairs(root, "3DMatch").layout == "geotransformer"
    assert ThreeDMatchPairs(root, "3DMatch", layout="raw").layout == "raw"
    (root / "metadata" / "3DMatch.pkl").unlink()
    assert ThreeDMatchPairs(root, "3DMatch").layout == "raw"


def test_generator_random_state(geo_root):
    root, _ = geo_root
    a = ThreeDMatchPairs(root, "3DMatch", max_points=50, random_state=np.random.default_rng(1))
    b = ThreeDMatchPairs(root, "3DMatch", max_points=50, random_state=np.random.default_rng(1))
    assert a.seed == b.seed
    np.testing.assert_array_equal(a[0].target, b[0].target)


# ---------------------------------------------------------------------------------------------------------
# named pair lists and scene selection
# ---------------------------------------------------------------------------------------------------------


def test_pair_list_values():
    from pcreg.data.threedmatch import THREEDMATCH_PAIR_LISTS

    assert set(THREEDMATCH_PAIR_LISTS) == {"cast", "mtpcr"}
    cast, mtpcr = THREEDMATCH_PAIR_LISTS["cast"], THREEDMATCH_PAIR_LISTS["mtpcr"]
    # the counts of the authors' data/3dmatch_list/benchmark files: (pairs, non-consecutive pairs)
    assert cast.num_pairs == {"3DMatch": (1623, 1279), "3DLoMatch": (1781, 1726)}
    assert mtpcr.num_pairs == {"3DMatch": (1117, 830), "3DLoMatch": (1781, 1726)}
    assert not mtpcr.keeps("3DMatch", "7-scenes-redkitchen") and mtpcr.keeps("3DMatch", "sun3d-home_at")
    assert mtpcr.keeps("3DLoMatch", "7-scenes-redkitchen") and cast.keeps("3DMatch", "7-scenes-redkitchen")


@pytest.mark.parametrize("fixture", ["geo_root", "raw_root"])
def test_mtpcr_pair_list_leaves_out_redkitchen_on_3dmatch(request, fixture):
    root, _ = request.getfixturevalue(fixture)
    with pytest.warns(UserWarning, match=r"pair_list='mtpcr' has 1117 pairs on 3DMatch, but .* gives 1"):
        pairs = ThreeDMatchPairs(root, "3DMatch", pair_list="mtpcr")
    assert [m["name"] for m in pairs.metadata] == ["sun3d-home_at:0-2"]
    assert pairs.scenes == ("sun3d-home_at",) and pairs.pair_list == "mtpcr" and pairs.benchmark_name == "3DMatch"
    assert "pair_list='mtpcr'" in repr(pairs)
    with pytest.warns(UserWarning, match="has 830 non-consecutive pairs"):
        assert len(ThreeDMatchPairs(root, "3DMatch", pair_list="mtpcr", non_consecutive=True)) == 1
    with pytest.warns(UserWarning, match="has 1279 non-consecutive pairs on 3DMatch, but .* gives 3"):
        cast = ThreeDMatchPairs(root, "3DMatch", pair_list="cast", non_consecutive=True)
    assert cast.scenes == tuple(SCENES) and len(cast) == 3


def test_mtpcr_pair_list_keeps_every_3dlomatch_scene(predator_root):
    root, _ = predator_root
    with pytest.warns(UserWarning, match="1781 pairs on 3DLoMatch"):
        pairs = ThreeDMatchPairs(root, "3DLoMatch", pair_list="mtpcr")
    assert len(pairs) == 4 and pairs.benchmark_name == "3DLoMatch"
    with pytest.warns(UserWarning, match="3DLoMatch"):  # the benchmark named by its pickle
        assert ThreeDMatchPairs(root, root / "3DLoMatch.pkl", layout="predator", pair_list="mtpcr").benchmark_name \
            == "3DLoMatch"


def test_scenes_selection(raw_root):
    root, _ = raw_root
    pairs = ThreeDMatchPairs(root, "3DMatch", scenes=["sun3d-home_at"])
    assert [m["name"] for m in pairs.metadata] == ["sun3d-home_at:0-2"] and pairs.scene_selection == ("sun3d-home_at",)
    assert len(ThreeDMatchPairs(root, "3DMatch", scenes=("7-scenes-redkitchen",), non_consecutive=True)) == 2
    with pytest.raises(ValueError, match=r"scenes \['nowhere'\] are not in .*its scenes are"):
        ThreeDMatchPairs(root, "3DMatch", scenes=["nowhere"])
    with pytest.raises(ValueError, match="leaves no pair"):
        ThreeDMatchPairs(root, "3DMatch", scenes=["7-scenes-redkitchen"], pair_list="mtpcr")
    with pytest.raises(TypeError, match=r"scenes=\['sun3d-home_at'\]"):
        ThreeDMatchPairs(root, "3DMatch", scenes="sun3d-home_at")
    with pytest.raises(ValueError, match="scenes is empty"):
        ThreeDMatchPairs(root, "3DMatch", scenes=[])
    with pytest.raises(TypeError, match="scene names"):
        ThreeDMatchPairs(root, "3DMatch", scenes=[1])


def test_bad_pair_list(geo_root):
    root, _ = geo_root
    with pytest.raises(ValueError, match="pair_list must be one of 'cast', 'mtpcr'; got 'fcgf'"):
        ThreeDMatchPairs(root, "3DMatch", pair_list="fcgf")
    with pytest.raises(TypeError, match="pair_list must be None or a name"):
        ThreeDMatchPairs(root, "3DMatch", pair_list=1)


def test_pair_list_needs_a_test_benchmark(predator_root):
    root, _ = predator_root
    os.rename(root / "3DLoMatch.pkl", root / "val_info.pkl")
    with pytest.raises(ValueError, match="benchmark 'val' is neither"):
        ThreeDMatchPairs(root, "val", pair_list="cast")
    assert ThreeDMatchPairs(root, "val").benchmark_name is None
