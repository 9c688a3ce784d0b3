"""Efficiency of the coarse-matching block stack at varying token lengths (the paper's efficiency table).

For each token count L, two clouds of L superpoints go through one stack of 3 blocks (width 128, 4 heads)
in inference (``torch.no_grad``), for:

- MT-PCR's hybrid block (Mamba over Z-order serialized superpoints, then full softmax cross-attention),
- the same with linear (elu+1) cross-attention, linear in L end to end,
- the CAST-style block (geometric self-attention with GeoTransformer's structure embedding, then cross),
- plain attention (multi-head self- and cross-attention without positional information).

Per configuration, in a fresh subprocess: GFLOPs (torch FlopCounterMode with formulas for the scan and
for CPU fused attention, :func:`pcreg.nn.flops.count_flops`), peak extra memory (peak RSS during the
forward minus RSS before it) and the forward time. A configuration whose memory, extrapolated from the
last measured length, would exceed 16 GB is skipped with "needs X GB".

Run: ``python benchmarks/bench_efficiency.py`` (``--quick`` for lengths up to 1024, no report).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _common import RESULTS_DIR, ROOT, markdown_table, write_report  # noqa: E402

LENGTHS = (128, 256, 512, 768, 1024, 1536, 2048, 4096, 8192, 16384)
VARIANTS = {
    "hybrid": ("MT-PCR hybrid (Mamba + full cross-attention)", dict(block="hybrid", cross_attention="full")),
    "hybrid-linear": ("MT-PCR hybrid, linear cross-attention", dict(block="hybrid", cross_attention="linear")),
    "geometric": ("CAST geometric self-attention + cross", dict(block="geometric", cross_attention="full")),
    "attention": ("plain self- + cross-attention", dict(block="transformer", cross_attention="full")),
}
MEMORY_LIMIT_GB = 16.0
D_MODEL, HEADS, BLOCKS = 128, 4, 3


def _rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def worker(variant: str, length: int, repeats: int) -> dict:
    """Measure one configuration in this process (called in a fresh subprocess)."""
    import numba
    import torch

    from pcreg.nn.flops import count_flops
    from pcreg.nn.hybrid import CoarseMatchingStack

    torch.set_num_threads(1)  # one thread: stable timings on a shared machine
    numba.set_num_threads(1)
    torch.manual_seed(0)
    stack = CoarseMatchingStack(D_MODEL, HEADS, num_blocks=BLOCKS, **VARIANTS[variant][1]).eval()
    g = torch.Generator().manual_seed(0)
    side = 0.3 * length ** (1 / 3)  # superpoints about 0.3 m apart, as at the coarsest KPConv level
    ref_f, src_f = torch.randn(length, D_MODEL, generator=g), torch.randn(length, D_MODEL, generator=g)
    ref_p, src_p = side * torch.rand(length, 3, generator=g), side * torch.rand(length, 3, generator=g)
    run = lambda: stack(ref_f, src_f, ref_p, src_p)  # noqa: E731
    with torch.no_grad():
        stack(ref_f[:64], src_f[:64], ref_p[:64], src_p[:64])  # compile the numba kernels
        before = _rss_mb()
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            run()
            best = min(best, time.perf_counter() - t0)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        flops, _ = count_flops(run)
    return {"gflops": flops / 1e9, "memory_mb": max(peak - before, 0.0), "time_s": best}


def measure(variant: str, length: int) -> dict:
    repeats = 1 if length >= 4096 else 3
    cmd = [sys.executable, __file__, "--worker", variant, str(length), str(repeats)]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=1800)
    if proc.returncode != 0:
        return {"error": (proc.stderr.strip().splitlines() or ["failed"])[-1][:120]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _estimate_gb(previous: tuple[int, float] | None, length: int, variant: str) -> float:
    """Memory extrapolated from the last measured length: quadratic, or linear for the linear variant."""
    if previous is None:
        return 0.0
    l0, mb = previous
    power = 1 if variant == "hybrid-linear" else 2
    return max(mb, 64.0) * (length / l0) ** power / 1024.0


def _plot(results: dict, path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4.2))
    FigureCanvasAgg(fig)
    for ax, key, label in zip(fig.subplots(1, 3), ("gflops", "memory_mb", "time_s"),
                              ("GFLOPs", "peak extra memory (MB)", "forward time (s)")):
        for variant, rows in results.items():
            xs = [l for l, r in rows.items() if key in r]
            ax.loglog(xs, [rows[l][key] for l in xs], marker="o", label=VARIANTS[variant][0])
        ax.set_xlabel("tokens per cloud")
        ax.set_title(label)
        ax.grid(True, which="both", alpha=0.3)
    fig.axes[0].legend(fontsize=7)
    fig.suptitle(f"Coarse block stack ({BLOCKS} blocks, width {D_MODEL}, {HEADS} heads, 2 clouds), CPU")
    fig.tight_layout()
    tmp = str(path) + ".tmp.png"
    fig.savefig(tmp, dpi=100)
    os.replace(tmp, path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="lengths up to 1024, no report")
    parser.add_argument("--worker", nargs=3, metavar=("VARIANT", "LENGTH", "REPEATS"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        variant, length, repeats = args.worker[0], int(args.worker[1]), int(args.worker[2])
        print(json.dumps(worker(variant, length, repeats)))
        return 0

    lengths = [l for l in LENGTHS if not args.quick or l <= 1024]
    results: dict[str, dict[int, dict]] = {v: {} for v in VARIANTS}
    for variant in VARIANTS:
        previous = None
        for length in lengths:
            need = _estimate_gb(previous, length, variant)
            if need > MEMORY_LIMIT_GB:
                results[variant][length] = {"skipped": f"needs {need:.0f} GB"}
                print(f"{variant:14s} L={length:6d}  skipped: needs {need:.0f} GB", flush=True)
                continue
            r = measure(variant, length)
            results[variant][length] = r
            if "memory_mb" in r:
                previous = (length, r["memory_mb"])
            print(f"{variant:14s} L={length:6d}  {r}", flush=True)

    def cell(r: dict, key: str, fmt: str) -> str:
        if "skipped" in r:
            return r["skipped"]
        if "error" in r:
            return "error"
        return format(r[key], fmt)

    body = [
        f"One stack of {BLOCKS} coarse blocks (width {D_MODEL}, {HEADS} heads), two clouds of L tokens each, "
        "inference (`torch.no_grad`), float32, one thread (torch and numba). GFLOPs by FlopCounterMode with the "
        "scan formula and CPU fused attention counted (`pcreg.nn.flops.count_flops`); memory = peak RSS during the "
        "forward minus RSS before it, each configuration in a fresh process; time = best of 3 (1 from 4096 tokens). "
        f"Configurations whose extrapolated memory exceeds {MEMORY_LIMIT_GB:.0f} GB are skipped.",
        "",
    ]
    for key, title, fmt in (("gflops", "GFLOPs", ".2f"), ("memory_mb", "Peak extra memory (MB)", ".0f"),
                            ("time_s", "Forward time (s)", ".3f")):
        body += [f"**{title}**", "", markdown_table(["tokens"] + [VARIANTS[v][0] for v in VARIANTS],
                 [[l] + [cell(results[v][l], key, fmt) for v in VARIANTS] for l in lengths]), ""]

    def value(v, l, key):
        r = results[v].get(l, {})
        return r.get(key)

    ratios = []
    if 1536 in lengths:
        hf, gf = value("hybrid", 1536, "gflops"), value("geometric", 1536, "gflops")
        hm, gm = value("hybrid", 1536, "memory_mb"), value("geometric", 1536, "memory_mb")
        if None not in (hf, gf, hm, gm):
            ratios.append(("GFLOPs at 1536 tokens, hybrid / geometric", f"{hf:.2f} / {gf:.2f} = {hf / gf:.3f}"))
            ratios.append(("peak memory at 1536 tokens, hybrid / geometric", f"{hm:.0f} / {gm:.0f} MB = {hm / gm:.3f}"))
    if 16384 in lengths:
        lf16, lf15 = value("hybrid-linear", 16384, "gflops"), value("hybrid-linear", 1536, "gflops")
        if None not in (lf16, lf15):
            ratios.append(("linear cross-attention, GFLOPs(16384) / GFLOPs(1536)", f"{lf16 / lf15:.2f} "
                           f"(tokens x {16384 / 1536:.2f})"))
    if ratios:
        body += ["**Ratios**", "", markdown_table(["ratio", "measured"], [list(r) for r in ratios]), ""]
    if not args.quick:
        from pathlib import Path

        png = Path(ROOT) / "docs" / "gallery" / "efficiency.png"
        png.parent.mkdir(parents=True, exist_ok=True)
        _plot({v: {l: r for l, r in rows.items() if "gflops" in r} for v, rows in results.items()}, png)
        body += ["![cost vs tokens, log-log](gallery/efficiency.png)", ""]
        write_report("efficiency", "Coarse block efficiency at varying token lengths",
                     "python benchmarks/bench_efficiency.py", "\n".join(body))
    else:
        print("\n".join(body))
    return 0


if __name__ == "__main__":
    sys.exit(main())
