"""The split of the real scans (benchmarks/real_scans.json) and its loader (benchmarks/_scans.py)."""

from __future__ import annotations

import importlib.util
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("_scans", ROOT / "benchmarks" / "_scans.py")
scans_mod = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(scans_mod)

TABLE = scans_mod.split_table()
SCANS = TABLE["scans"]
FIELDS = {"path", "sensor", "unit", "points", "voxel", "licence", "vendor", "split"}
#: the files data/README.md lets the package bundle; every other scan must say vendor: false
VENDORABLE = {"lidar_pair/source.ply", "lidar_pair/target.ply", "outdoor/autzen_trim_xyz.npy"}
POINT_FILES = (".ply", ".off", ".xyz", ".npy", ".las", ".laz")


def _data_or_skip() -> Path:
    try:
        return scans_mod.data_folder()
    except FileNotFoundError as exc:
        pytest.skip(str(exc))


def _split(name):
    return [n for n, e in SCANS.items() if e["split"] == name]


def test_every_entry_is_complete():
    assert TABLE["voxel_rule"].strip() and TABLE["notes"].strip()
    paths = [e["path"] for e in SCANS.values()]
    assert len(set(paths)) == len(paths), "a file listed twice could sit in two splits"
    for name, e in SCANS.items():
        assert FIELDS <= set(e), (name, FIELDS - set(e))
        assert not Path(e["path"]).is_absolute() and ".." not in Path(e["path"]).parts, name
        assert e["split"] in (*scans_mod.SPLITS, None), name
        assert isinstance(e["vendor"], bool), name
        assert isinstance(e["voxel"], float) and math.isfinite(e["voxel"]) and e["voxel"] > 0, name
        assert e["sensor"].strip() and e["unit"].strip() and e["licence"].strip() and e["points"] > 0, name


def test_split_rules():
    train, validation, test = (set(_split(s)) for s in scans_mod.SPLITS)
    assert not (train & validation or train & test or validation & test)
    sensors = {s: {SCANS[n]["sensor"] for n in _split(s)} for s in scans_mod.SPLITS}
    assert len(validation) >= 3 and len(sensors["validation"]) >= 3
    assert len(test) >= 2 and {"armadillo", "building"} <= test
    assert all(len(kinds) >= 3 for kinds in sensors.values()), sensors  # each split has varied sensors
    demo = [n for n, e in SCANS.items() if e["path"].startswith("lidar_pair/")]
    assert len(demo) == 2 and all(SCANS[n]["split"] is None for n in demo)
    assert scans_mod.scan_names("validation") == tuple(_split("validation"))


def test_vendor_flags_follow_the_data_readme():
    for name, e in SCANS.items():
        assert e["vendor"] == (e["path"] in VENDORABLE), name
        if "training only" in e["licence"]:
            assert e["split"] == "train" and not e["vendor"], name
    assert {e["path"] for e in SCANS.values() if "uwa" in e["path"] or "parasaurolophus" in e["path"]} == {
        "indoor/uwa_rs1_scene_mm.npy", "indoor/uwa_rs22_scene_mm.npy", "objects/parasaurolophus_mm.npy"}


def test_no_unbundled_scan_is_tracked_in_the_repository():
    try:
        out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        pytest.skip("git is not available")
    if out.returncode != 0:
        pytest.skip("not a git checkout")
    tracked = {Path(p).name for p in out.stdout.splitlines()}
    copied = sorted(e["path"] for e in SCANS.values() if not e["vendor"] and Path(e["path"]).name in tracked)
    assert not copied


def test_every_listed_file_exists_and_every_scan_is_listed():
    folder = _data_or_skip()
    missing = [e["path"] for e in SCANS.values() if not (folder / e["path"]).is_file()]
    assert not missing
    on_disk = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.suffix.lower() in POINT_FILES}
    assert on_disk - {e["path"] for e in SCANS.values()} == set()


def test_load_split_reads_the_small_validation_scans():
    _data_or_skip()
    pytest.importorskip("laspy")  # one validation scan is a .las file
    loaded = scans_mod.load_split("validation")
    assert tuple(loaded) == scans_mod.scan_names("validation")
    for name, (points, voxel) in loaded.items():
        assert points.dtype == np.float64 and points.ndim == 2 and points.shape == (SCANS[name]["points"], 3)
        assert points.flags.c_contiguous
        np.testing.assert_allclose((points.min(axis=0) + points.max(axis=0)) / 2, 0.0, atol=1e-9 * np.ptp(points))
        assert voxel == SCANS[name]["voxel"]


def test_stored_voxel_follows_the_rule_on_a_small_scan():
    _data_or_skip()
    points = scans_mod.read_scan("hippo2")  # 4,387 points: the spacing floor decides
    assert scans_mod.registration_voxel(points) == SCANS["hippo2"]["voxel"]


def test_registration_voxel_rule():
    g = np.arange(200, dtype=np.float64)
    plane = np.stack(np.meshgrid(g, g, [0.0], indexing="ij"), axis=-1).reshape(-1, 3)  # 40,000 points, spacing 1
    v = scans_mod.registration_voxel(plane)
    assert abs(v - math.sqrt(40000 / 5000)) < 0.3  # about 5000 occupied cells
    assert scans_mod.registration_voxel(plane * 1000.0) == pytest.approx(1000.0 * v, rel=5e-3)  # unit-free
    assert scans_mod.registration_voxel(plane[:2000]) == 2.0  # fewer points than cells: 2 x the spacing


def test_missing_data_folder_names_the_environment_variable(monkeypatch, tmp_path):
    monkeypatch.setenv("PCREG_DATA", str(tmp_path / "nowhere"))
    with pytest.raises(FileNotFoundError, match="PCREG_DATA"):
        scans_mod.load_split("validation")


def test_unknown_split_and_scan():
    with pytest.raises(ValueError, match="split must be one of"):
        scans_mod.load_split("holdout")
    with pytest.raises(KeyError, match="no scan 'nope'"):
        scans_mod.read_scan("nope")
