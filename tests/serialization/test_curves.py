"""Morton, Hilbert and axis-order codes: golden values, references, bijectivity, locality properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcreg._numba import num_threads
from pcreg.serialization import (
    MAX_DEPTH,
    ORDERS,
    decode,
    encode,
    hilbert_decode,
    hilbert_encode,
    morton_decode,
    morton_encode,
)
from pcreg.serialization._kernels import hilbert_tables, stable_argsort, stable_argsort_kernel

from ._reference import encode_ref, full_cube, hilbert_ref, morton_ref

CURVES = ("z", "z-trans", "hilbert", "hilbert-trans")

# Appendix A of kernels.md: Pointcept's encode output; x is the most significant bit of each triple.
GOLDEN_DEPTH4 = [  # coord, z, z-trans, hilbert, hilbert-trans
    ((0, 0, 0), 0, 0, 0, 0),
    ((1, 0, 0), 4, 2, 7, 3),
    ((0, 1, 0), 2, 4, 3, 7),
    ((0, 0, 1), 1, 1, 1, 1),
    ((1, 1, 1), 7, 7, 5, 5),
    ((3, 5, 7), 239, 351, 391, 305),
    ((15, 0, 9), 2853, 1683, 3580, 1258),
    ((15, 15, 15), 4095, 4095, 2925, 2925),
]
GOLDEN_DEPTH16 = [  # coord, z, hilbert
    ((12345, 54321, 777), 81778476018183, 131844176086295),
    ((65535, 0, 32768), 196027215923492, 246290604621823),
    ((1, 2, 3), 29, 36),
]


@pytest.mark.parametrize("col, order", list(enumerate(CURVES, start=1)))
def test_golden_depth4(col, order):
    grid = np.array([row[0] for row in GOLDEN_DEPTH4])
    expected = [row[col] for row in GOLDEN_DEPTH4]
    assert encode(grid, order, depth=4).tolist() == expected
    back, batch = decode(np.array(expected), order, depth=4)
    assert back.tolist() == grid.tolist()
    assert batch.tolist() == [0] * len(expected)


def test_golden_depth16():
    grid = np.array([row[0] for row in GOLDEN_DEPTH16])
    assert morton_encode(grid, 16).tolist() == [row[1] for row in GOLDEN_DEPTH16]
    assert hilbert_encode(grid, 16).tolist() == [row[2] for row in GOLDEN_DEPTH16]
    assert encode(grid, "z", 16).tolist() == [row[1] for row in GOLDEN_DEPTH16]
    assert encode(grid, "hilbert", 16).tolist() == [row[2] for row in GOLDEN_DEPTH16]
    assert morton_decode(np.array([row[1] for row in GOLDEN_DEPTH16]), 16).tolist() == grid.tolist()
    assert hilbert_decode(np.array([row[2] for row in GOLDEN_DEPTH16]), 16).tolist() == grid.tolist()


def test_golden_batch_prefix():
    code = encode(np.array([[1, 2, 3]]), "z", depth=16, batch=np.array([3]))
    assert code.tolist() == [844424930131997] == [3 << 48 | 29]
    grid, batch = decode(code, "z", depth=16)
    assert grid.tolist() == [[1, 2, 3]] and batch.tolist() == [3]


def test_references_reproduce_golden_values():
    """The test references themselves are pinned, so they can judge the kernels."""
    for coord, z, _, h, _ in GOLDEN_DEPTH4:
        assert morton_ref(coord, 4) == z and hilbert_ref(coord, 4) == h
    for coord, z, h in GOLDEN_DEPTH16:
        assert morton_ref(coord, 16) == z and hilbert_ref(coord, 16) == h


def test_hilbert_state_machine_size():
    enc, dec = hilbert_tables()
    assert enc.shape == dec.shape == (48 * 512,)  # 6 axis permutations x 8 flips x... 48 reachable states


@pytest.mark.parametrize("depth", range(1, 6))
@pytest.mark.parametrize("order", ORDERS)
def test_full_cube_bijective(depth, order):
    cube = full_cube(depth)
    codes = encode(cube, order, depth)
    assert np.array_equal(np.sort(codes), np.arange(8**depth))
    back, batch = decode(codes, order, depth)
    assert np.array_equal(back, cube)
    assert not batch.any()
    # the decode side is a bijection too: every code decodes to a distinct in-range cell
    cells, _ = decode(np.arange(8**depth), order, depth)
    assert np.array_equal(encode(cells, order, depth), np.arange(8**depth))


@pytest.mark.parametrize("depth", range(1, 4))
@pytest.mark.parametrize("order", ORDERS)
def test_full_cube_matches_reference(depth, order):
    cube = full_cube(depth)
    assert np.array_equal(encode(cube, order, depth), encode_ref(cube, order, depth))


@st.composite
def grids(draw, max_rows=24):
    depth = draw(st.integers(1, MAX_DEPTH))
    n = draw(st.integers(1, max_rows))
    coords = st.integers(0, (1 << depth) - 1)
    rows = draw(st.lists(st.tuples(coords, coords, coords), min_size=n, max_size=n))
    return np.array(rows, dtype=np.int64), depth


@settings(deadline=None, max_examples=80)
@given(grids(), st.sampled_from(ORDERS))
def test_random_grids_match_reference_and_round_trip(gd, order):
    grid, depth = gd
    codes = encode(grid, order, depth)
    assert codes.dtype == np.int64
    assert np.array_equal(codes, encode_ref(grid, order, depth))
    assert codes.min() >= 0 and codes.max() < 8**depth
    back, batch = decode(codes, order, depth)
    assert np.array_equal(back, grid) and not batch.any()


@pytest.mark.parametrize("depth", range(1, MAX_DEPTH + 1))
@pytest.mark.parametrize("order", ORDERS)
def test_every_depth_round_trip_and_injective(depth, order):
    rng = np.random.default_rng(depth)
    grid = rng.integers(0, 1 << depth, size=(2000, 3))
    grid[:8] = [[0, 0, 0], [(1 << depth) - 1] * 3, [(1 << depth) - 1, 0, 0], [0, (1 << depth) - 1, 0],
                [0, 0, (1 << depth) - 1], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    codes = encode(grid, order, depth)
    assert codes.min() >= 0 and codes.max() < 8**depth
    back, _ = decode(codes, order, depth)
    assert np.array_equal(back, grid)
    distinct_cells = len(np.unique(grid, axis=0))
    assert len(np.unique(codes)) == distinct_cells
    # decode of random codes, then encode, gives the codes back (bijective on [0, 8**depth))
    some = rng.integers(0, 8**depth if depth < 21 else np.iinfo(np.int64).max, size=500)
    cells, _ = decode(some, order, depth)
    assert cells.min() >= 0 and cells.max() < (1 << depth)
    assert np.array_equal(encode(cells, order, depth), some)


@pytest.mark.parametrize("depth", range(1, MAX_DEPTH + 1, 4))
def test_every_depth_hilbert_matches_reference(depth):
    rng = np.random.default_rng(100 + depth)
    grid = rng.integers(0, 1 << depth, size=(40, 3))
    assert np.array_equal(hilbert_encode(grid, depth), encode_ref(grid, "hilbert", depth))
    assert np.array_equal(morton_encode(grid, depth), encode_ref(grid, "z", depth))


def test_max_depth_extremes():
    top = (1 << MAX_DEPTH) - 1
    grid = np.array([[top, top, top]])
    assert morton_encode(grid, MAX_DEPTH).tolist() == [(1 << 63) - 1]
    h = hilbert_encode(grid, MAX_DEPTH)
    assert 0 <= int(h[0]) < (1 << 63)
    assert hilbert_decode(h, MAX_DEPTH).tolist() == grid.tolist()


@pytest.mark.parametrize("depth", range(1, 6))
@pytest.mark.parametrize("order", ("hilbert", "hilbert-trans"))
def test_hilbert_consecutive_codes_are_face_neighbours(depth, order):
    cells, _ = decode(np.arange(8**depth), order, depth)
    steps = np.abs(np.diff(cells, axis=0)).sum(axis=1)
    assert (steps == 1).all()


def test_hilbert_depends_on_depth_but_starts_at_origin():
    for depth in range(1, 8):
        cells = hilbert_decode(np.array([0, 8**depth - 1]), depth)
        assert cells[0].tolist() == [0, 0, 0]
        assert np.abs(cells[1] - cells[0]).sum() == (1 << depth) - 1  # ends on a cube edge neighbour of 0


@pytest.mark.parametrize("order", ("z", "z-trans"))
@pytest.mark.parametrize("block", (1, 2))
def test_z_aligned_blocks_are_consecutive(order, block):
    depth = 4
    side = 1 << block  # 2x2x2 and 4x4x4 blocks
    cube = full_cube(depth)
    codes = encode(cube, order, depth)
    block_id = (cube[:, 0] // side) * 64 + (cube[:, 1] // side) * 8 + cube[:, 2] // side
    for b in np.unique(block_id):
        c = np.sort(codes[block_id == b])
        assert c[0] % side**3 == 0
        assert np.array_equal(c, c[0] + np.arange(side**3))


def test_z_mean_and_max_step_on_cube():
    cells, _ = decode(np.arange(16**3), "z", 4)
    steps = np.abs(np.diff(cells, axis=0)).sum(axis=1)
    assert steps.max() == 31 and 1.9 < steps.mean() < 2.1


@settings(deadline=None, max_examples=40)
@given(grids(), st.sampled_from(("z", "hilbert")))
def test_trans_equals_swapped_columns(gd, base):
    grid, depth = gd
    swapped = np.ascontiguousarray(grid[:, [1, 0, 2]])
    assert np.array_equal(encode(grid, base + "-trans", depth), encode(swapped, base, depth))
    back, _ = decode(encode(grid, base + "-trans", depth), base + "-trans", depth)
    assert np.array_equal(back, grid)


@settings(deadline=None, max_examples=40)
@given(grids(), st.sampled_from(("xyz", "xzy", "yxz", "yzx", "zxy", "zyx")))
def test_axis_orders_are_lexicographic(gd, order):
    grid, depth = gd
    cols = ["xyz".index(ch) for ch in order]
    a, b, c = (grid[:, j] for j in cols)
    assert np.array_equal(encode(grid, order, depth), (a << 2 * depth) | (b << depth) | c)
    lex = np.lexsort((c, b, a))  # last key is primary
    codes = encode(grid, order, depth)
    assert np.array_equal(codes[lex], np.sort(codes))


def test_axis_order_xyz_formula():
    assert encode(np.array([[1, 2, 3]]), "xyz", depth=4).tolist() == [1 << 8 | 2 << 4 | 3]
    assert encode(np.array([[1, 2, 3]]), "yxz", depth=4).tolist() == [2 << 8 | 1 << 4 | 3]
    assert encode(np.array([[1, 2, 3]]), "zxy", depth=4).tolist() == [3 << 8 | 1 << 4 | 2]


@pytest.mark.parametrize("order", ORDERS)
def test_results_do_not_depend_on_thread_count(order):
    rng = np.random.default_rng(7)
    grid = rng.integers(0, 1 << 16, size=(50_000, 3))
    batch = np.sort(rng.integers(0, 5, size=50_000))
    with num_threads(1):
        one = encode(grid, order, 16, batch=batch)
        back1 = decode(one, order, 16)
    two = encode(grid, order, 16, batch=batch)
    back2 = decode(two, order, 16)
    assert np.array_equal(one, two)
    assert all(np.array_equal(a, b) for a, b in zip(back1, back2))


@settings(deadline=None, max_examples=60)
@given(
    st.lists(st.integers(0, (1 << 62) - 1), min_size=0, max_size=300),
    st.integers(0, 62),
)
def test_radix_argsort_is_stable_argsort(values, top_bits):
    keys = np.array(values, dtype=np.int64) >> (62 - top_bits)  # few bits -> many ties
    bits = max(int(keys.max()).bit_length() if keys.size else 0, 1)
    ref = np.argsort(keys, kind="stable")
    assert np.array_equal(stable_argsort_kernel(keys, bits), ref)
    # the packed np.sort path, with budgets that leave 0..12 low bits to resolve within runs (or fall back)
    for budget in (63, bits + 9, bits + 4, 12):
        assert np.array_equal(stable_argsort(keys, budget=budget), ref)


@pytest.mark.parametrize("kind", ("ties", "uniform", "long-runs"))
def test_argsorts_large(kind):
    rng = np.random.default_rng(3)
    if kind == "ties":
        keys = rng.integers(0, 1 << 10, size=300_000) << 38
    elif kind == "uniform":
        keys = rng.integers(0, 1 << 50, size=300_000)
    else:  # long runs of equal high bits with distinct low bits: the counting-sort branch
        keys = (rng.integers(0, 4, size=300_000) << 50) | rng.integers(0, 1 << 12, size=300_000)
    ref = np.argsort(keys, kind="stable")
    assert np.array_equal(stable_argsort_kernel(keys, 52), ref)
    assert np.array_equal(stable_argsort(keys), ref)
    assert np.array_equal(stable_argsort(keys, budget=52), ref)


@pytest.mark.parametrize("kind", ("uniform48", "few-values", "clustered", "nested-pairs", "all-equal", "descending"))
def test_msd_argsort_matches_stable_argsort(kind):
    """The default path of stable_argsort (MSD radix on packed keys) on distributions that take each branch."""
    rng = np.random.default_rng(11)
    n = 200_000
    if kind == "uniform48":
        keys = rng.integers(0, 1 << 48, size=n)
    elif kind == "few-values":
        keys = rng.integers(0, 5, size=n) << 40
    elif kind == "clustered":  # big buckets after the top digit and after the next ones: the recursion
        keys = (rng.integers(0, 3, size=n) << 45) | (rng.integers(0, 7, size=n) << 30) | rng.integers(0, 1 << 12, size=n)
    elif kind == "nested-pairs":
        keys = (rng.integers(0, 2, size=n) << 40) | (rng.integers(0, 2, size=n) << 20) | rng.integers(0, 3, size=n)
    elif kind == "all-equal":
        keys = np.full(n, 123456789, dtype=np.int64)
    else:
        keys = np.arange(n, dtype=np.int64)[::-1].copy()
    ref = np.argsort(keys, kind="stable")
    assert np.array_equal(stable_argsort(keys), ref)
    scratch, out = (np.full(n, -7, dtype=np.int64) for _ in range(2))
    assert np.array_equal(stable_argsort(keys, out=out, scratch=scratch), ref)
    bits = max(1, int(keys.max()).bit_length())
    for bound in (bits, bits + 3):  # a known bound on the bit length, exact or not
        assert np.array_equal(stable_argsort(keys, bits=bound), ref)
