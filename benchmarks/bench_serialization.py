"""Serializer speed: numba Morton / Hilbert kernels against pure-torch references and the bandwidth floor.

1M points, depth 16, numba pinned to ONE thread (``num_threads(1)``) and torch to one thread, so the
numbers compare single-core work. The pure-torch references live in this script:

- ``morton_torch_ref``: the plain per-bit loop (``code |= bit << (3*level + 2)`` ...), the obvious torch
  implementation; ``morton_torch_magic``: the same magic-number spreading the numba kernel uses, as torch
  ops (a stronger baseline, shown for honesty).
- ``hilbert_torch_ref``: Skilling's AxesToTranspose vectorised over bit planes (boolean (N, 3, depth)
  tensors), the approach of Pointcept's ``hilbert.py``; it is slow, so it runs on 100k points and its time
  is scaled by 10 (marked in the table).

The floor is the time to move the bytes once at this machine's copy bandwidth (``np.copyto`` of a 256 MB
array, best of 5, counting read + write): encode reads N*3*8 bytes and writes N*8; decode the reverse.

Run: ``.venv/bin/python benchmarks/bench_serialization.py``
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import best_time, markdown_table, write_report  # noqa: E402

from pcreg._numba import num_threads  # noqa: E402
from pcreg.serialization import decode, encode, quantize, serialize  # noqa: E402
from pcreg.serialization import _kernels as K  # noqa: E402

N = 1_000_000
N_SLOW = 100_000
DEPTH = 16

# ---------------------------------------------------------------------------------------------------------
# pure-torch references
# ---------------------------------------------------------------------------------------------------------


def morton_torch_ref(grid: torch.Tensor, depth: int) -> torch.Tensor:
    """Plain per-bit interleave, x most significant in each triple."""
    x, y, z = grid[:, 0], grid[:, 1], grid[:, 2]
    code = torch.zeros_like(x)
    for level in range(depth):
        code |= ((x >> level) & 1) << (3 * level + 2)
        code |= ((y >> level) & 1) << (3 * level + 1)
        code |= ((z >> level) & 1) << (3 * level)
    return code


def morton_decode_torch_ref(code: torch.Tensor, depth: int) -> torch.Tensor:
    x = torch.zeros_like(code)
    y = torch.zeros_like(code)
    z = torch.zeros_like(code)
    for level in range(depth):
        x |= ((code >> (3 * level + 2)) & 1) << level
        y |= ((code >> (3 * level + 1)) & 1) << level
        z |= ((code >> (3 * level)) & 1) << level
    return torch.stack([x, y, z], dim=1)


_SPREAD = ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F), (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249))


def _spread_torch(v: torch.Tensor) -> torch.Tensor:
    v = v & 0x1FFFFF
    for shift, mask in _SPREAD:
        v = (v | (v << shift)) & mask
    return v


def _compact_torch(v: torch.Tensor) -> torch.Tensor:
    v = v & 0x1249249249249249
    for shift, mask in ((2, 0x10C30C30C30C30C3), (4, 0x100F00F00F00F00F), (8, 0x1F0000FF0000FF), (16, 0x1F00000000FFFF), (32, 0x1FFFFF)):
        v = (v ^ (v >> shift)) & mask
    return v


def morton_torch_magic(grid: torch.Tensor, depth: int) -> torch.Tensor:
    return (_spread_torch(grid[:, 0]) << 2) | (_spread_torch(grid[:, 1]) << 1) | _spread_torch(grid[:, 2])


def morton_decode_torch_magic(code: torch.Tensor, depth: int) -> torch.Tensor:
    return torch.stack([_compact_torch(code >> 2), _compact_torch(code >> 1), _compact_torch(code)], dim=1)


def _bits_msb_first(v: torch.Tensor, nbits: int) -> torch.Tensor:
    shifts = torch.arange(nbits - 1, -1, -1, device=v.device)
    return ((v.unsqueeze(-1) >> shifts) & 1).bool()


def _pack_msb_first(bits: torch.Tensor) -> torch.Tensor:
    nbits = bits.shape[-1]
    weights = torch.ones(1, dtype=torch.int64, device=bits.device) << torch.arange(nbits - 1, -1, -1, device=bits.device)
    return (bits.long() * weights).sum(-1)


def hilbert_torch_ref(grid: torch.Tensor, depth: int) -> torch.Tensor:
    """Skilling's AxesToTranspose on boolean bit planes (N, 3, depth), then interleave + Gray decode."""
    g = _bits_msb_first(grid, depth)  # (N, 3, depth)
    for bit in range(depth):
        for dim in range(3):
            mask = g[:, dim, bit : bit + 1]
            g[:, 0, bit + 1 :] ^= mask
            flip = ~mask & (g[:, 0, bit + 1 :] ^ g[:, dim, bit + 1 :])
            g[:, dim, bit + 1 :] ^= flip
            g[:, 0, bit + 1 :] ^= flip
    s = g.transpose(1, 2).reshape(g.shape[0], 3 * depth)
    s = torch.cumsum(s.to(torch.int8), dim=1) & 1  # Gray decode: running XOR
    return _pack_msb_first(s.bool())


def hilbert_decode_torch_ref(code: torch.Tensor, depth: int) -> torch.Tensor:
    b = _bits_msb_first(code, 3 * depth)
    gray = b.clone()
    gray[:, 1:] ^= b[:, :-1]  # Gray encode
    g = gray.reshape(-1, depth, 3).transpose(1, 2).contiguous()  # (N, 3, depth)
    for bit in range(depth - 1, -1, -1):
        for dim in range(2, -1, -1):
            mask = g[:, dim, bit : bit + 1]
            g[:, 0, bit + 1 :] ^= mask
            flip = ~mask & (g[:, 0, bit + 1 :] ^ g[:, dim, bit + 1 :])
            g[:, dim, bit + 1 :] ^= flip
            g[:, 0, bit + 1 :] ^= flip
    return _pack_msb_first(g)


# ---------------------------------------------------------------------------------------------------------


def copy_bandwidth() -> float:
    """Bytes per second of np.copyto on a 256 MB array, counting read + write."""
    src = np.ones(256 * 2**20 // 8)
    dst = np.empty_like(src)
    t = best_time(lambda: np.copyto(dst, src), repeats=5)
    return 2 * src.nbytes / t


def main() -> None:
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    grid = rng.integers(0, 1 << DEPTH, size=(N, 3))
    grid_t = torch.from_numpy(grid)
    points = rng.random((N, 3))
    bw = copy_bandwidth()
    floor_enc = (N * 3 * 8 + N * 8) / bw
    floor_dec = floor_enc

    zc = encode(grid, "z", DEPTH)
    hc = encode(grid, "hilbert", DEPTH)
    # the references must agree with the kernels before they are timed
    assert torch.equal(morton_torch_ref(grid_t, DEPTH), torch.from_numpy(zc))
    assert torch.equal(morton_torch_magic(grid_t, DEPTH), torch.from_numpy(zc))
    assert torch.equal(morton_decode_torch_ref(torch.from_numpy(zc), DEPTH), grid_t)
    assert torch.equal(morton_decode_torch_magic(torch.from_numpy(zc), DEPTH), grid_t)
    assert torch.equal(hilbert_torch_ref(grid_t[:N_SLOW], DEPTH), torch.from_numpy(hc[:N_SLOW]))
    assert torch.equal(hilbert_decode_torch_ref(torch.from_numpy(hc[:N_SLOW]), DEPTH), grid_t[:N_SLOW])

    R = 30  # the machine is shared: many repeats, keep the best
    t = {}
    with num_threads(1):
        t["z_enc"] = best_time(lambda: encode(grid, "z", DEPTH), repeats=R)
        t["z_dec"] = best_time(lambda: decode(zc, "z", DEPTH), repeats=R)
        t["h_enc"] = best_time(lambda: encode(grid, "hilbert", DEPTH), repeats=R)
        t["h_dec"] = best_time(lambda: decode(hc, "hilbert", DEPTH), repeats=R)
        out = np.empty(N, dtype=np.int64)
        t["z_kernel"] = best_time(lambda: K.morton_encode_kernel(grid, 0, 1, 2, K_EMPTY, 48, out), repeats=R)
        t["quantize"] = best_time(lambda: quantize(points, depth=DEPTH), repeats=10)
        t["argsort"] = best_time(lambda: K.stable_argsort(hc), repeats=10)
        t["radix"] = best_time(lambda: K.stable_argsort_kernel(hc, 3 * DEPTH), repeats=10)
        t["ser_z"] = best_time(lambda: serialize(points, "z", depth=DEPTH), repeats=10)
        t["ser_h"] = best_time(lambda: serialize(points, "hilbert", depth=DEPTH), repeats=10)
        t["ser_4"] = best_time(lambda: serialize(points, ("z", "z-trans", "hilbert", "hilbert-trans"), depth=DEPTH), repeats=5)
    t2 = {
        "z_enc": best_time(lambda: encode(grid, "z", DEPTH), repeats=R),
        "h_enc": best_time(lambda: encode(grid, "hilbert", DEPTH), repeats=R),
        "ser_h": best_time(lambda: serialize(points, "hilbert", depth=DEPTH), repeats=10),
    }
    t["np_argsort"] = best_time(lambda: np.argsort(hc, kind="stable"), repeats=5)
    t["torch_z"] = best_time(lambda: morton_torch_ref(grid_t, DEPTH), repeats=5)
    t["torch_z_dec"] = best_time(lambda: morton_decode_torch_ref(torch.from_numpy(zc), DEPTH), repeats=5)
    t["torch_z_magic"] = best_time(lambda: morton_torch_magic(grid_t, DEPTH), repeats=5)
    t["torch_z_magic_dec"] = best_time(lambda: morton_decode_torch_magic(torch.from_numpy(zc), DEPTH), repeats=5)
    small_g, small_h = grid_t[:N_SLOW], torch.from_numpy(hc[:N_SLOW])
    t["torch_h"] = best_time(lambda: hilbert_torch_ref(small_g, DEPTH), repeats=3) * (N / N_SLOW)
    t["torch_h_dec"] = best_time(lambda: hilbert_decode_torch_ref(small_h, DEPTH), repeats=3) * (N / N_SLOW)

    ms = lambda s: f"{1e3 * s:.2f}"  # noqa: E731
    rows = [
        ["Morton encode (`encode(grid, 'z')`)", ms(t["z_enc"]),
         f"{t['torch_z'] / t['z_enc']:.0f}x (magic-bit torch: {t['torch_z_magic'] / t['z_enc']:.1f}x)", f"{t['z_enc'] / floor_enc:.1f}x"],
        ["Morton decode (`decode(codes, 'z')`)", ms(t["z_dec"]),
         f"{t['torch_z_dec'] / t['z_dec']:.0f}x (magic-bit torch: {t['torch_z_magic_dec'] / t['z_dec']:.1f}x)", f"{t['z_dec'] / floor_dec:.1f}x"],
        ["Hilbert encode (`encode(grid, 'hilbert')`)", ms(t["h_enc"]),
         f"{t['torch_h'] / t['h_enc']:.0f}x", f"{t['h_enc'] / floor_enc:.1f}x"],
        ["Hilbert decode (`decode(codes, 'hilbert')`)", ms(t["h_dec"]),
         f"{t['torch_h_dec'] / t['h_dec']:.0f}x", f"{t['h_dec'] / floor_dec:.1f}x"],
        ["quantize (grid_size=None, depth 16: fit the extent)", ms(t["quantize"]), "", ""],
        ["stable argsort of the codes (MSD radix)", ms(t["argsort"]), f"vs np.argsort(kind='stable'): {t['np_argsort'] / t['argsort']:.1f}x", ""],
        ["stable argsort, LSD radix fallback (used when > 12 low bits do not fit)", ms(t["radix"]), f"vs np.argsort(kind='stable'): {t['np_argsort'] / t['radix']:.1f}x", ""],
        ["serialize, 1 order 'z' (quantize+encode+argsort+inverse)", ms(t["ser_z"]), "", ""],
        ["serialize, 1 order 'hilbert'", ms(t["ser_h"]), "", ""],
        ["serialize, 4 orders (z, z-trans, hilbert, hilbert-trans)", ms(t["ser_4"]), "", ""],
    ]
    refs = [
        ["torch ref Morton encode (per-bit loop)", ms(t["torch_z"])],
        ["torch ref Morton decode (per-bit loop)", ms(t["torch_z_dec"])],
        ["torch Morton encode (magic bits)", ms(t["torch_z_magic"])],
        ["torch Morton decode (magic bits)", ms(t["torch_z_magic_dec"])],
        [f"torch ref Hilbert encode (Skilling on bit planes; {N_SLOW // 1000}k points x {N // N_SLOW})", ms(t["torch_h"])],
        [f"torch ref Hilbert decode (Skilling on bit planes; {N_SLOW // 1000}k points x {N // N_SLOW})", ms(t["torch_h_dec"])],
    ]
    threads = [
        ["Morton encode", ms(t["z_enc"]), ms(t2["z_enc"])],
        ["Hilbert encode", ms(t["h_enc"]), ms(t2["h_enc"])],
        ["serialize 'hilbert'", ms(t["ser_h"]), ms(t2["ser_h"])],
    ]
    import numba

    body = (
        f"{N:,} points, depth {DEPTH}, int64 codes; numba and torch on **one thread**; best of up to {R} runs.\n"
        f"Copy bandwidth (np.copyto 256 MB, read+write): {bw / 1e9:.1f} GB/s, so the floor for encode or decode "
        f"(read {N * 24 // 10**6} MB + write {N * 8 // 10**6} MB) is {1e3 * floor_enc:.2f} ms.\n"
        f"Morton kernel alone (no validation): {ms(t['z_kernel'])} ms.\n\n"
        + markdown_table(["operation (numba, 1 thread)", "time (ms)", "speed-up vs torch", "vs floor"], rows)
        + "\n\nPure-torch references (1 thread):\n\n"
        + markdown_table(["reference", "time (ms)"], refs)
        + f"\n\nThreads (this machine has {numba.config.NUMBA_NUM_THREADS} numba threads; the kernels split points "
        "into fixed chunks, so results are identical; the second column only means something on an idle machine):\n\n"
        + markdown_table(["operation", "1 thread (ms)", f"{numba.config.NUMBA_NUM_THREADS} threads (ms)"], threads)
        + "\n"
    )
    write_report("serialization", "Serialization", "python benchmarks/bench_serialization.py", body)


K_EMPTY = np.zeros(0, dtype=np.int64)

if __name__ == "__main__":
    main()
