"""benchmarks/bench_accuracy.py: its test pairs (the test split, each scan at its voxel, three bands, uniform
rotations), its weights and their training data, argument checks, and a --quick smoke run of every method."""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "bench_accuracy.py"
REPORT = ROOT / "docs" / "benchmarks" / "accuracy.md"


def _module(name: str):
    if str(ROOT / "benchmarks") not in sys.path:
        sys.path.insert(0, str(ROOT / "benchmarks"))
    return importlib.import_module(name)


def _run(*args: str, timeout: float = 120, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=None if env is None else {**os.environ, **env})


def _data_or_skip():
    scans = _module("_scans")
    try:
        scans.data_folder()
    except FileNotFoundError as exc:
        pytest.skip(str(exc))
    return scans


@pytest.mark.parametrize(
    "args, match",
    [
        (["--per-band", "0"], "--per-band and --threads must be >= 1"),
        (["--synthetic", "-1"], "--synthetic >= 0"),
        (["--max-rotation", "200"], "--max-rotation must be in [0, 180]"),
        (["--weights", "no/such/folder"], "neither a pretrained name"),
    ],
)
def test_bad_arguments_are_rejected(args, match):
    proc = _run(*args)
    assert proc.returncode == 2 and match in proc.stderr, proc.stderr[-2000:]


def test_a_missing_data_folder_names_the_variable(tmp_path):
    proc = _run(env={"PCREG_DATA": str(tmp_path / "nowhere")})
    assert proc.returncode == 2 and "PCREG_DATA" in proc.stderr and "nowhere" in proc.stderr


def test_the_test_scans_are_the_test_split_and_pairs_are_shared_over_every_scan():
    bench, scans = _module("bench_accuracy"), _module("_scans")
    assert bench.HELD_OUT_SCANS == scans.scan_names("test") and len(bench.HELD_OUT_SCANS) >= 2
    assert list(bench.BENCH_BANDS) == ["30-90 %", "10-30 %", bench.ANY_ROTATION]
    assert bench.BANDS == {"30-90 %": (0.3, 0.9), "10-30 %": (0.1, 0.3)}  # validate_shipped_model.py reads it
    assert bench._per_scan(48, 3, 1) == [16, 16, 16]
    assert bench._per_scan(2, 3, 0) == [1, 1, 0] and bench._per_scan(2, 3, 2) == [1, 0, 1]
    # a small run still cuts pairs from every scan over the three bands
    assert np.all(np.sum([bench._per_scan(2, 3, b) for b in range(3)], axis=0) == 2)


def test_the_any_rotation_band_is_uniform_on_so3():
    from pcreg.data import RegistrationPair
    from pcreg.geometry import rotation_angle

    bench = _module("bench_accuracy")
    pts = np.random.default_rng(0).random((10, 3))
    n = 1000
    pairs = bench._haar([RegistrationPair(pts, pts, np.eye(4))] * n, seed=0)
    angles = np.sort([np.radians(float(rotation_angle(p.T_target_source[:3, :3]))) for p in pairs])
    haar_cdf = (angles - np.sin(angles)) / np.pi  # the angle's distribution under the Haar measure
    # Kolmogorov-Smirnov distance: 0.028 here, 0.05 is its 1 % critical value; uniform angles in [0, 180]
    # (ScanPairs' max_rotation=180) are 0.29 away
    assert np.max(np.abs(haar_cdf - np.arange(1, n + 1) / n)) < 0.05
    for p in pairs[:3]:  # about the source's centroid: the overlap is unchanged
        np.testing.assert_allclose(p.source.mean(axis=0), pts.mean(axis=0), atol=1e-12)
        np.testing.assert_allclose(p.source @ p.T_target_source[:3, :3].T + p.T_target_source[:3, 3], pts,
                                   atol=1e-12)


def test_pairs_of_the_test_scans_in_their_units_at_their_voxels():
    scans = _data_or_skip()
    bench = _module("bench_accuracy")
    from pcreg.geometry import rotation_angle

    test = scans.load_split("test")
    names = list(test)
    groups = bench.make_pairs(len(names), 45.0, scans=test, synthetic=1)
    assert list(groups) == [(d, b) for b in bench.BENCH_BANDS for d in ("real scans", "synthetic")]
    for (dataset, band), items in groups.items():
        (low, high), so3 = bench.BENCH_BANDS[band]
        angles = [float(rotation_angle(p.T_target_source[:3, :3])) for p, _, _ in items]
        assert all(low - 0.01 <= p.overlap <= high + 0.01 for p, _, _ in items)
        if not so3:
            assert max(angles) <= 45.0 + 1e-6
        if dataset == "synthetic":
            assert [(v, dv) for _, v, dv in items] == [(1.5 * bench.SYNTHETIC_VOXEL, bench.SYNTHETIC_VOXEL)]
            continue
        assert [p.name for p, _, _ in items] == [f"{n}:0" for n in names]
        for pair, voxel, data_voxel in items:
            scan = pair.name.split(":")[0]
            assert voxel == data_voxel == pair.extras["voxel_size"] == test[scan].voxel
        if so3:
            assert max(angles) > 90.0  # uniform rotations: most are beyond 90 degrees
    # the same pairs every time; the bands a caller names (bench_inference.py passes its own)
    again = bench.make_pairs(len(names), 45.0, scans=test, synthetic=0, bands=("10-30 %",))
    assert list(again) == [("real scans", "10-30 %")]
    np.testing.assert_array_equal(again[("real scans", "10-30 %")][0][0].source,
                                  groups[("real scans", "10-30 %")][0][0].source)
    with pytest.raises(ValueError, match="unknown"):
        bench.make_pairs(1, 60.0, scans=test, bands=("5-10 %",))


def test_the_default_weights_and_their_training_data_are_named():
    bench, scans = _module("bench_accuracy"), _module("_scans")
    from pcreg.registration.learned import RECOMMENDED

    assert bench.recommended_weights() == RECOMMENDED == "cpu-small-so3"
    for name, rotation in (("cpu-small", "rotations up to 60 deg"), ("cpu-small-so3", "uniform SO(3) rotations")):
        folder = bench.weights_folder(name)
        assert (folder / "config.json").is_file()
        text = bench.training_data_text(folder)
        trained = bench.training_scans(folder)
        assert trained and all(n in text for n in trained) and rotation in text
        assert not set(trained) & (set(scans.scan_names("test")) | set(scans.scan_names("validation")))
    with pytest.raises(FileNotFoundError, match="neither a pretrained name"):
        bench.weights_folder("no-such-weights")


@pytest.mark.parametrize("as_folder", [False, True])
def test_mtpcr_with_ransac_runs_ransac_from_a_name_or_a_saved_folder(as_folder, lidar_pair):
    bench = _module("bench_accuracy")
    weights = str(bench.weights_folder("cpu-small")) if as_folder else "cpu-small"
    reg = bench.load_mtpcr(weights, **bench.RANSAC_INFERENCE)
    plain = bench.load_mtpcr(weights)
    assert reg.verbose == 0 and plain.model_.config.inference.pose != "ransac"
    if not as_folder:  # from_pretrained(config=...) rebuilt the network with the options
        assert reg.model_.config.inference.pose == "ransac"
    src, tgt = lidar_pair.source[::40], lidar_pair.target[::40]
    reg.set_params(voxel_size=0.3).register(src, tgt)  # a loaded folder's options apply at register time
    assert reg.model_.config.inference.pose == "ransac"


def test_quick_run_is_a_smoke_run_of_every_method_in_every_band(tmp_path):
    scans = _data_or_skip()
    bench = _module("bench_accuracy")
    before = REPORT.stat().st_mtime_ns if REPORT.exists() else None
    out, pairs_json = tmp_path / "accuracy.md", tmp_path / "pairs.json"
    proc = _run("--quick", "--out", str(out), "--pairs-json", str(pairs_json), timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    after = REPORT.stat().st_mtime_ns if REPORT.exists() else None
    assert after == before, "a quick run must not rewrite docs/benchmarks/accuracy.md"
    text = out.read_text()
    assert text.startswith("<!-- Accuracy on the held-out test scans") and "--quick" in text
    assert "Weights `cpu-small-so3`" in text and "real scans: autzen" in text and "real_scans.json" in text
    assert all(name in text for name in scans.scan_names("test"))
    for band in ("30-90 %, rotation <= 60 deg", "10-30 %, rotation <= 60 deg", "30-90 %, any rotation"):
        for method in bench.METHODS:
            assert f"| {band} | {bench.LABEL[method]} | 2 |" in text  # test scans
            assert f"| {band} | {bench.LABEL[method]} | 1 |" in text  # synthetic
    rows = json.loads(pairs_json.read_text())["rows"]
    assert len(rows) == 3 * (2 + 1) * len(bench.METHODS)
    assert {r["scan"] for r in rows if r["dataset"] == "real scans"} == set(scans.scan_names("test"))
    assert all(r["rre"] >= 0 and r["rte"] >= 0 and r["time"] > 0 for r in rows)
