"""Smoke tests of the training helpers in scripts/: argument checks, and a tiny held-out validation run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
VALIDATE = ROOT / "scripts" / "validate_shipped_model.py"
TRAIN = ROOT / "scripts" / "train_shipped_model.py"


def _run(script: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(script), *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


def _hippo2_file() -> Path:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import bench_classical
    finally:
        sys.path.pop(0)
    return bench_classical.DATA / bench_classical.OTHER_SCANS["hippo2"]


@pytest.mark.parametrize(
    "args, match",
    [
        (["--scans", "nope"], "--scans: unknown ['nope']"),
        (["--scans", "armadillo"], "are the benchmark's test scans"),
        (["--per-scan", "0"], "--per-scan and --synthetic must be >= 1"),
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


def test_validation_on_the_held_out_scan_writes_every_pair(tmp_path):
    if not _hippo2_file().is_file():
        pytest.skip(f"the scan {_hippo2_file()} is missing (set PCREG_DATA)")
    out = tmp_path / "pairs.json"
    proc = _run(VALIDATE, "--per-scan", "1", "--synthetic", "1", "--bands", "30-90 %", "--pairs-json", str(out))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "| shipped cpu-small | real scans | 30-90 % | 1 |" in proc.stdout
    records = json.loads(out.read_text())
    assert [(r["data"], r["band"]) for r in records] == [("real scans", "30-90 %"), ("synthetic", "30-90 %")]
    assert records[0]["name"].startswith("hippo2:")
    assert all(r["rre"] >= 0 and r["rte_icp_voxels"] >= 0 and 0.3 <= r["overlap"] <= 0.9 for r in records)
