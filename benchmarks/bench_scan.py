"""Selective scan: numba kernels vs the reference torch loop, forward + backward, one thread.

Setup (the Mamba block's scan): B=1, D=512, N=16, float32, u/delta/z (1, 512, L), B/C (1, 16, L), A = -(1..16),
D = 1, Mamba dt-bias init, ``delta_softplus=True``, loss ``(out * w).sum()``, gradients for all 8 inputs.
Each (implementation, L) runs in a fresh subprocess so its peak extra memory (``ru_maxrss`` after one
forward + backward minus before it, after a small warm-up) is its own.

Run: ``python benchmarks/bench_scan.py`` (``--quick`` for L = 512 only).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import best_time, markdown_table, write_report  # noqa: E402

D_INNER, D_STATE = 512, 16
LENGTHS = (512, 2048, 8192)


def make_inputs(L, seed=0):
    import torch

    g = torch.Generator().manual_seed(seed)
    dt = torch.exp(torch.rand(D_INNER, generator=g) * (math.log(0.1) - math.log(1e-3)) + math.log(1e-3)).clamp(min=1e-4)
    x = {
        "u": torch.randn(1, D_INNER, L, generator=g),
        "delta": torch.randn(1, D_INNER, L, generator=g) * 0.2,
        "A": -torch.arange(1, D_STATE + 1, dtype=torch.float32).repeat(D_INNER, 1),
        "B": torch.randn(1, D_STATE, L, generator=g),
        "C": torch.randn(1, D_STATE, L, generator=g),
        "D": torch.ones(D_INNER),
        "z": torch.randn(1, D_INNER, L, generator=g),
        "delta_bias": dt + torch.log(-torch.expm1(-dt)),
    }
    return {k: v.requires_grad_() for k, v in x.items()}, torch.randn(1, D_INNER, L, generator=g)


def step(x, w, backend):
    from pcreg.nn.scan import selective_scan

    for v in x.values():
        v.grad = None
    out = selective_scan(**x, delta_softplus=True, backend=backend)
    (out * w).sum().backward()


def forward(x, backend):
    import torch

    from pcreg.nn.scan import selective_scan

    with torch.no_grad():
        selective_scan(**x, delta_softplus=True, backend=backend)


def worker(impl, L):
    """Time one (impl, L) in this process; print a JSON line."""
    import resource

    import torch

    from pcreg._numba import num_threads

    torch.set_num_threads(1)
    with num_threads(1):
        xs, ws = make_inputs(64)
        step(xs, ws, impl)  # compile / load the kernels
        x, w = make_inputs(L)
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        step(x, w, impl)
        peak = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024.0
        reps = 5 if impl == "numba" else (3 if L < 8192 else 2)
        t_fb = best_time(lambda: step(x, w, impl), repeats=reps, warmup=0)
        t_f = best_time(lambda: forward(x, impl), repeats=reps, warmup=1)
    print(json.dumps({"impl": impl, "L": L, "fwd": t_f, "fwdbwd": t_fb, "peak_mib": peak}))


def machine_rates():
    """Single-thread sgemm GFLOP/s and torch.exp ns per element."""
    import torch

    torch.set_num_threads(1)
    a = torch.randn(1024, 1024)
    gemm = best_time(lambda: a @ a, repeats=5)
    v = torch.randn(1 << 14)  # cache-resident: the compute rate of exp, not memory bandwidth
    o = torch.empty_like(v)

    def exps():
        for _ in range(100):
            torch.exp(v, out=o)

    t_exp = best_time(exps, repeats=5) / 100
    return 2 * 1024**3 / gemm / 1e9, t_exp / v.numel() * 1e9


def main():
    if len(sys.argv) >= 4 and sys.argv[1] == "--worker":
        worker(sys.argv[2], int(sys.argv[3]))
        return
    lengths = (512,) if "--quick" in sys.argv else LENGTHS
    res = {}
    for L in lengths:
        for impl in ("numba", "reference"):
            proc = subprocess.run(
                [sys.executable, __file__, "--worker", impl, str(L)], capture_output=True, text=True, check=True
            )
            r = json.loads(proc.stdout.strip().splitlines()[-1])
            res[impl, L] = r
            print(r, file=sys.stderr)
    gflops, exp_ns = machine_rates()
    rows = []
    for L in lengths:
        n, r = res["numba", L], res["reference", L]
        E = D_INNER * L * D_STATE
        floor = E * (30 / (gflops * 1e9) + 2 * exp_ns * 1e-9)
        rows.append([
            L,
            f"{n['fwd'] * 1e3:.1f}", f"{n['fwdbwd'] * 1e3:.1f}", f"{r['fwd'] * 1e3:.1f}", f"{r['fwdbwd'] * 1e3:.1f}",
            f"{r['fwdbwd'] / n['fwdbwd']:.1f}x", f"{n['fwdbwd'] / E * 1e9:.1f}",
            f"{n['peak_mib']:.0f}", f"{r['peak_mib']:.0f}", f"{floor * 1e3:.1f}",
        ])
    table = markdown_table(
        ["L", "numba fwd ms", "numba fwd+bwd ms", "ref fwd ms", "ref fwd+bwd ms", "speed-up (fwd+bwd)",
         "numba ns/elem (fwd+bwd)", "numba peak extra MiB", "ref peak extra MiB", "floor fwd+bwd ms"],
        rows,
    )
    body = (
        "B=1, D=512, N=16, float32, forward + backward with gradients for all 8 inputs, one thread "
        "(`torch.set_num_threads(1)`, numba 1 thread); Mamba dt-bias init, `delta_softplus=True`, A = -(1..16). "
        "Best of 5 (numba) or 3 (reference; 2 at L=8192). Peak extra memory: `ru_maxrss` delta over one "
        "forward + backward in a fresh process.\n\n"
        f"{table}\n\n"
        f"Arithmetic floor: ~30 flops + 2 exp per element of B·D·L·N (kernels.md 2.3), with this machine's "
        f"measured single-thread rates: sgemm {gflops:.0f} GFLOP/s and `torch.exp` {exp_ns:.2f} ns/element (on a "
        f"cache-resident tensor). The floor assumes fully vectorised exp and FMAs; the float32 kernels evaluate exp "
        f"as a vectorised polynomial (within 2.1e-9 of `np.exp`), which still takes about half of the forward and "
        f"of the backward's recompute.\n"
    )
    write_report("scan", "Selective scan: numba vs reference", "python benchmarks/bench_scan.py", body)


if __name__ == "__main__":
    main()
