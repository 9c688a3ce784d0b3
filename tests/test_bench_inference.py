"""benchmarks/bench_inference.py --profile: every stage of one register call, and a fresh process's first call."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_profile_quick_lists_every_stage():
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_inference.py"), "--profile", "--quick"],
                         cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        from bench_inference import PROFILE_STAGES
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    for stage in (*PROFILE_STAGES, "other", "total"):
        assert f"| {stage} |" in out.stdout
    assert "first call" in out.stdout and "Peak resident memory" in out.stdout
    assert "sets numba's CPU target up" in out.stdout  # the set-up no package of cached kernels avoids
    assert "After `reg.warm_up()` (which took" in out.stdout


def test_stage_clock_skips_callables_a_revision_lacks():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        from bench_inference import _StageClock
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    from pcreg.registration import MTPCRRegistrator

    reg = MTPCRRegistrator.from_pretrained("cpu-small", verbose=0)
    clock = _StageClock(reg)
    names = {(type(o).__name__, n) for o, n, _ in clock._patches}
    assert ("MTPCR", "_verified_hypothesis") in names
    assert all(hasattr(o, n) for o, n, _ in clock._patches)
