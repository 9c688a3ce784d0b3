"""benchmarks/bench_match_filter.py: a --quick run trains a filter, saves it with its recipe and measures it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "bench_match_filter.py"


def test_quick_run_trains_saves_and_measures(tmp_path):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import _scans

        _scans.data_folder()
    except FileNotFoundError as exc:
        pytest.skip(str(exc))
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    out = subprocess.run([sys.executable, str(SCRIPT), "--quick"], cwd=ROOT, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "| validation | **sum** |" in out.stdout and "| test | **sum** |" in out.stdout
    folder = ROOT / "benchmarks" / "out" / "match-filter-quick"
    meta = json.loads((folder / "config.json").read_text())
    assert meta["training"]["epochs"] == 1 and meta["training"]["scans"]
    assert "## Recipe" in (folder / "README.md").read_text()
    from pcreg.models.match_filter import MatchFilter

    assert MatchFilter.load(folder).sigma == 1.5


def test_shipped_report_names_both_splits():
    text = (ROOT / "docs" / "benchmarks" / "match-filter.md").read_text()
    assert "| validation | **sum** |" in text and "| test | **sum** |" in text
    assert "--export pcreg/weights/fpfh-filter" in text
