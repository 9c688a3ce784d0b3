"""Smoke test of benchmarks/bench_ablations.py: its --quick mode runs end to end and writes where told."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "bench_ablations.py"
REPORT = ROOT / "docs" / "benchmarks" / "ablations.md"


def test_quick_run_writes_its_report_only_where_told(tmp_path):
    before = REPORT.stat().st_mtime_ns if REPORT.exists() else None
    out = tmp_path / "ablations_quick.md"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--out", str(out)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    text = out.read_text()
    assert text.startswith("<!-- Ablations")
    assert "| ablation | configuration | loss | PIR | IR | RR |" in text
    assert "MT-PCR: hybrid, z-order, no indicator" in text and "Transformer only" in text
    assert "--quick" in text  # the exact command is recorded
    after = REPORT.stat().st_mtime_ns if REPORT.exists() else None
    assert after == before, "the quick run must not rewrite docs/benchmarks/ablations.md"


def test_bad_arguments_are_rejected():
    proc = subprocess.run([sys.executable, str(SCRIPT), "--steps", "5", "--epochs", "2"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "multiple of --epochs" in proc.stderr
