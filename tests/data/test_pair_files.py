"""PairFiles: your own pairs from a folder of .npz files or a CSV manifest; bad input names the file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pcreg import cli
from pcreg.data import PairFiles
from pcreg.io import write_points, write_transform


def _pair(seed=0, n=400):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-1, 1, (n, 3))
    T = np.eye(4)
    T[:3, 3] = [0.05, -0.02, 0.01]
    return pts, pts @ T[:3, :3].T + T[:3, 3], T


@pytest.fixture
def npz_folder(tmp_path):
    folder = tmp_path / "pairs"
    folder.mkdir()
    for i in range(3):
        s, t, T = _pair(i)
        extra = {"voxel_size": 0.05} if i == 1 else {}
        np.savez(folder / f"p{i}.npz", source=s, target=t, T_target_source=T, **extra)
    return folder


@pytest.fixture
def manifest(tmp_path):
    rows = ["source,target,T_target_source,voxel_size"]
    for i in range(2):
        s, t, T = _pair(i)
        write_points(tmp_path / f"s{i}.ply", s)
        write_points(tmp_path / f"t{i}.xyz", t)
        write_transform(tmp_path / f"T{i}.txt", T)
        rows.append(f"s{i}.ply,{tmp_path / f't{i}.xyz'},T{i}.txt,{'0.05' if i else ''}")
    path = tmp_path / "pairs.csv"
    path.write_text("\n".join(rows) + "\n")
    return path


def test_a_folder_of_npz_pairs(npz_folder):
    pairs = PairFiles(npz_folder)
    assert len(pairs) == 3 and [pairs[i].name for i in range(3)] == ["p0", "p1", "p2"]
    s, t, T = _pair(1)
    p = pairs[1]
    np.testing.assert_array_equal(p.source, s)
    np.testing.assert_allclose(p.T_target_source, T)
    assert p.extras == {"voxel_size": 0.05} and pairs[0].extras == {} and pairs[-1].name == "p2"
    with pytest.raises(IndexError):
        pairs[3]


def test_a_manifest_with_relative_and_absolute_paths(manifest):
    pairs = PairFiles(manifest)
    assert len(pairs) == 2 and pairs[0].name == "s0-t0"
    s, t, T = _pair(1)
    np.testing.assert_allclose(pairs[1].target, t, atol=1e-6)
    assert pairs[1].extras["voxel_size"] == 0.05 and "voxel_size" not in pairs[0].extras


@pytest.mark.parametrize("make, message", [
    (lambda d: None, "has no .npz files"),
    (lambda d: np.savez(d / "a.npz", source=np.zeros((3, 3)), target=np.zeros((3, 3))), "misses T_target_source"),
    (lambda d: np.savez(d / "a.npz", source=np.zeros((3, 3)), target=np.zeros((3, 3)),
                        T_target_source=2 * np.eye(4)), "a.npz"),
    (lambda d: (d / "a.npz").write_bytes(b"junk"), "is not a readable .npz file"),
    (lambda d: np.savez(d / "a.npz", source=np.zeros((3, 3)), target=np.zeros((3, 3)),
                        T_target_source=np.eye(4), voxel_size=-1.0), "voxel_size must be a positive number"),
])
def test_bad_folders_name_the_file(tmp_path, make, message):
    make(tmp_path)
    with pytest.raises(ValueError, match=message) as err:
        PairFiles(tmp_path)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("text, message", [
    ("", "is empty"),
    ("source,target\n", "misses the column(s) T_target_source"),
    ("source,target,T_target_source\n", "lists no pairs"),
    ("source,target,T_target_source\nnope.ply,nope.ply,T.txt\n", "row 2: the source file"),
    ("source,target,T_target_source\ns.ply,s.ply,bad.txt\n", "row 2: the pose file"),
])
def test_bad_manifests_name_the_file_and_row(tmp_path, text, message):
    write_points(tmp_path / "s.ply", np.random.default_rng(0).uniform(size=(10, 3)))
    (tmp_path / "bad.txt").write_text("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")  # not rigid
    (tmp_path / "m.csv").write_text(text)
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")) as err:
        PairFiles(tmp_path / "m.csv")
    assert "m.csv" in str(err.value) and "\n" not in str(err.value)


def test_an_unreadable_cloud_fails_when_read_naming_the_file(tmp_path):
    (tmp_path / "s.ply").write_text("not a ply file\n")
    write_transform(tmp_path / "T.txt", np.eye(4))
    (tmp_path / "m.csv").write_text("source,target,T_target_source\ns.ply,s.ply,T.txt\n")
    pairs = PairFiles(tmp_path / "m.csv")
    with pytest.raises(ValueError, match="the source file .*s.ply"):
        pairs[0]


def test_evaluate_on_your_pairs_writes_per_pair_records(npz_folder, tmp_path, capsys):
    out = tmp_path / "report.json"
    code = cli.main(["evaluate", "--method", "icp", "--voxel-size", "0.05", "--data", f"pairs:{npz_folder}",
                     "--json", str(out), "--quiet"])
    assert code == 0
    report = json.loads(out.read_text())
    assert [r["name"] for r in report["records"]] == ["p0", "p1", "p2"]
    assert report["summary"]["num_pairs"] == 3


def test_evaluate_pairs_errors_are_one_line_and_write_nothing(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    out = tmp_path / "report.json"
    code = cli.main(["evaluate", "--method", "icp", "--data", f"pairs:{tmp_path / 'empty'}", "--json", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "has no .npz files" in err[0] and not out.exists()
    assert cli.main(["evaluate", "--method", "icp", "--data", "pairs:"]) == 2
