"""Smoke tests of the training helpers in scripts/: argument checks, their real-scan data, a tiny validation run."""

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
VALIDATE = ROOT / "scripts" / "validate_shipped_model.py"
TRAIN = ROOT / "scripts" / "train_shipped_model.py"


def _run(script: Path, *args: str, timeout: float = 300, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(script), *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=None if env is None else {**os.environ, **env})


def _import_script(name: str):
    """A script of scripts/ as a module (its own sys.path entries: scripts/ and benchmarks/)."""
    for folder in ("benchmarks", "scripts"):
        if str(ROOT / folder) not in sys.path:
            sys.path.insert(0, str(ROOT / folder))
    return importlib.import_module(name)


def _data_or_skip():
    scans = _import_script("_scans")
    try:
        scans.data_folder()
    except FileNotFoundError as exc:
        pytest.skip(str(exc))
    return scans


@pytest.mark.parametrize(
    "args, match",
    [
        (["--scans", "nope"], "--scans: unknown ['nope']"),
        (["--scans", "armadillo"], "are the benchmark's test scans"),
        (["--scans", "haystack_rock"], "are the benchmark's test scans"),
        (["--scans", "lidar_pair_source"], "are in no split"),
        (["--pairs", "0"], "--pairs must be >= 1 and --synthetic >= 0"),
        (["--synthetic", "-1"], "--pairs must be >= 1 and --synthetic >= 0"),
        (["--pose-hypotheses", "-1"], "--pose-hypotheses must be >= 0"),
    ],
)
def test_validation_refuses_bad_arguments(args, match):
    proc = _run(VALIDATE, *args, timeout=120)
    assert proc.returncode == 2 and match in proc.stderr


@pytest.mark.parametrize(
    "args, match",
    [
        (["--scale-jitter", "1.2", "0.8"], "--scale-jitter needs 0 < LOW <= HIGH"),
        (["--scale-jitter", "0", "1.2"], "--scale-jitter needs 0 < LOW <= HIGH"),
        (["--scan-seed", "300"], "is a seed of held-out pairs"),
    ],
)
def test_training_refuses_bad_arguments(args, match):
    proc = _run(TRAIN, *args, timeout=120)
    assert proc.returncode == 2 and match in proc.stderr


@pytest.mark.parametrize("script", [VALIDATE, TRAIN])
def test_scripts_name_the_data_variable_when_the_scans_are_missing(script, tmp_path):
    args = ("--run", str(tmp_path / "run"), "--hours", "0.0001") if script == TRAIN else ()
    proc = _run(script, *args, env={"PCREG_DATA": str(tmp_path / "nowhere")}, timeout=120)
    assert proc.returncode == 2 and "PCREG_DATA" in proc.stderr and "nowhere" in proc.stderr


def test_validation_on_the_validation_split_writes_every_pair(tmp_path):
    scans = _data_or_skip()
    names = scans.scan_names("validation")
    out = tmp_path / "pairs.json"
    proc = _run(VALIDATE, "--weights", "cpu-small", "--pairs", str(len(names)), "--synthetic", "1",
                "--bands", "30-90 %", "--pairs-json", str(out))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert f"| cpu-small | real scans | 30-90 % | {len(names)} |" in proc.stdout
    assert f"/ {len(names)} |" in proc.stdout.split("all bands")[1]  # the selection rule's sum
    records = json.loads(out.read_text())
    assert [(r["data"], r["band"]) for r in records] == [("real scans", "30-90 %")] * len(names) + [
        ("synthetic", "30-90 %")]
    assert [r["name"].split(":")[0] for r in records[:-1]] == list(names)
    assert all(r["rre"] >= 0 and r["rte_icp_voxels"] >= 0 and 0.3 <= r["overlap"] <= 0.9 for r in records)


def test_validation_votes_at_each_turn_angle(tmp_path):
    _data_or_skip()
    out = tmp_path / "pairs.json"
    proc = _run(VALIDATE, "--weights", "cpu-small", "--pairs", "1", "--bands", "30-90 %", "--vote",
                "--vote-turn-angle", "45", "90", "--pairs-json", str(out))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "| MT-PCR + ICP, voting 45 deg | MT-PCR + ICP, voting 90 deg |" in proc.stdout
    assert "voting 90 deg, all bands" in proc.stdout
    (record,) = json.loads(out.read_text())
    assert record["rre_vote_45"] >= 0 and record["rte_vote_90_voxels"] >= 0


@pytest.mark.parametrize("args, match", [(["--vote-turn-angle", "90"], "--vote-turn-angle needs --vote"),
                                         (["--vote", "--vote-turn-angle", "0"], "angles in (0, 180]")])
def test_validation_refuses_bad_vote_angles(args, match):
    _data_or_skip()
    proc = _run(VALIDATE, *args, timeout=120)
    assert proc.returncode == 2 and match in proc.stderr


def test_validation_pairs_are_the_benchmarks_at_the_validation_seeds():
    scans = _data_or_skip()
    validate = _import_script("validate_shipped_model")
    bench = _import_script("bench_accuracy")
    assert validate.SCAN_SETS["validation"] == validate.SCAN_SETS["held-out"] == scans.scan_names("validation")
    groups = validate.validation_pairs(("hippo2",), 2, 1, [bench.ANY_ROTATION], 60.0)
    assert list(groups) == [("real scans", bench.ANY_ROTATION), ("synthetic", bench.ANY_ROTATION)]
    (pair, voxel, data_voxel), _ = groups[("real scans", bench.ANY_ROTATION)]
    assert pair.name == "hippo2:0" and voxel == scans.scan_voxels("validation")["hippo2"]
    assert data_voxel == pair.extras["voxel_size"] and 0.3 <= pair.overlap <= 0.9
    # the test pairs of the benchmark are other pairs: other seeds
    test_pairs = bench.make_pairs(2, 60.0, scans={"hippo2": scans.load_scan("hippo2")}, synthetic=0,
                                  bands=(bench.ANY_ROTATION,))[("real scans", bench.ANY_ROTATION)]
    assert not np.array_equal(test_pairs[0][0].source, pair.source)


def test_training_pairs_come_from_the_train_split_at_each_scans_voxel():
    scans = _data_or_skip()
    train_script = _import_script("train_shipped_model")
    names, voxels = scans.scan_names("train"), scans.scan_voxels("train")
    assert train_script.TRAIN_SCANS == names
    assert not set(names) & (set(scans.scan_names("validation")) | set(scans.scan_names("test")))
    train, validation = train_script.training_data(1, len(names) + 1, 60.0)
    assert len(train) == 1 + len(names) + 1 and len(validation) == 24
    scan_pairs = [train[i] for i in range(1, len(train))]
    # shared evenly: the first scan takes the extra pair
    assert [p.name for p in scan_pairs] == [f"{names[0]}:0", f"{names[0]}:1"] + [f"{n}:0" for n in names[1:]]
    for pair in scan_pairs:
        assert pair.extras["voxel_size"] == voxels[pair.extras["cloud"]]
        assert 0.1 <= pair.overlap <= 0.9
    again = train_script.training_data(1, len(names) + 1, 60.0)[0]
    np.testing.assert_array_equal(again[len(train) - 1].source, train[len(train) - 1].source)
