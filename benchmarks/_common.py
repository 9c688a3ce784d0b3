"""Shared helpers of the benchmark scripts: timing, machine description, atomic table write-up.

Each script prints a Markdown table and writes it to ``docs/benchmarks/<name>.md``, which
``docs/benchmarks.md`` includes. Timings are the minimum over repeats after a warm-up, so a noisy shared
machine inflates them less; compare ratios measured side by side in one run.
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Sequence

ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = ROOT / "docs" / "benchmarks"


def set_threads(n: int) -> None:
    """Use ``n`` threads in torch and numba (numba capped at its pool size).

    Set both: a numba team left at every core idle-waits beside another job and stalls each parallel kernel
    (training beside a second job ran 8x slower with only torch pinned).
    """
    import numba
    import torch

    torch.set_num_threads(n)
    numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))


def best_time(fn: Callable[[], object], repeats: int = 5, warmup: int = 1) -> float:
    """Minimum wall time of ``fn()`` in seconds over ``repeats`` runs, after ``warmup`` runs."""
    for _ in range(warmup):
        fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def machine_description() -> str:
    """One line: CPU model, core count, Python, numpy/numba/torch versions."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    versions = []
    for mod in ("numpy", "numba", "torch", "scipy", "open3d"):
        m = sys.modules.get(mod)
        if m is not None:
            versions.append(f"{mod} {getattr(m, '__version__', '?')}")
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, " + ", ".join(versions)


def git_revision() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=5)
        rev = out.stdout.strip() or "uncommitted"
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=ROOT, capture_output=True, text=True, timeout=5)
        return rev + ("+dirty" if dirty.stdout.strip() else "")
    except Exception:
        return "unknown"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A GitHub-flavoured Markdown table."""
    lines = ["| " + " | ".join(map(str, header)) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(map(str, r)) + " |" for r in rows]
    return "\n".join(lines)


def write_report(name: str, title: str, command: str, body: str) -> Path:
    """Atomically write ``docs/benchmarks/<name>.md`` with machine, date, command and ``body``; print it.

    The title is an HTML comment: the section of ``docs/benchmarks.md`` that includes the file has its heading.
    """
    text = (
        f"<!-- {title} -->\n\n"
        f"- Machine: {machine_description()}\n"
        f"- Date: {_dt.datetime.now(_dt.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}, revision {git_revision()}\n"
        f"- Command: `{command}`\n\n"
        f"{body.rstrip()}\n"
    )
    print(text)
    return write_text_atomic(RESULTS_DIR / f"{name}.md", text)


def write_text_atomic(target: Path, text: str) -> Path:
    """Write ``text`` to ``target`` through a temporary file beside it (never a half-written file)."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.chmod(tmp, 0o644)  # mkstemp makes it owner-only; a report is for everyone to read
    os.replace(tmp, target)
    return target
