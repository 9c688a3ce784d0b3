"""radius_neighbors' internal strategies (uniform-grid gather, ring search on grids of edge r and r / 2) agree."""

import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from pcreg._numba import num_threads
from pcreg.ops import grid_subsample, radius_neighbors
from pcreg.ops import neighbors as N

from ._reference import radius_ref, read_lidar, split_lengths

TWO = min(2, numba.config.NUMBA_NUM_THREADS)


def _rows(qry, sup, r, k, strategy, ql=None, sl=None, by_index=False):
    ql = np.array([len(qry)]) if ql is None else np.asarray(ql, np.int64)
    sl = np.array([len(sup)]) if sl is None else np.asarray(sl, np.int64)
    return N._radius_arrays(qry, sup, ql, sl, r, k, by_index, strategy)


def _assert_all_strategies(qry, sup, r, k, ql=None, sl=None):
    ref_i, ref_d2 = radius_ref(qry, sup, r, k, ql, sl)
    for strategy in N.STRATEGIES:
        idx, d2 = _rows(qry, sup, r, k, strategy, ql, sl)
        np.testing.assert_array_equal(idx, ref_i, err_msg=strategy)
        np.testing.assert_array_equal(d2, ref_d2, err_msg=strategy)


@settings(deadline=None, max_examples=40)
@given(
    nq=st.integers(1, 120),
    ns=st.integers(1, 400),
    seed=st.integers(0, 2**32 - 1),
    radius=st.floats(0.05, 2.0),
    k=st.integers(1, 40),
    kind=st.sampled_from(["normal", "lattice", "duplicates", "plane"]),
)
def test_strategies_match_brute_force(nq, ns, seed, radius, k, kind):
    rng = np.random.default_rng(seed)
    sup = rng.normal(0, 1.0, (ns, 3)) + rng.uniform(-10, 10, 3)
    if kind == "lattice":  # many supports at equal distances and at exactly the radius
        sup, radius = np.round(sup * 3) / 3, round(radius * 3) / 3 + 1 / 3
    elif kind == "duplicates":  # ties broken by index
        sup = sup[rng.integers(0, max(1, ns // 8), ns)]
    elif kind == "plane":  # a dense surface: many more supports in the radius than K
        sup[:, 2] = 0.0
    qry = sup[rng.integers(0, ns, nq)] + rng.normal(0, 0.2, (nq, 3)) * (kind != "lattice")
    _assert_all_strategies(qry, sup, radius, k)


@settings(deadline=None, max_examples=15)
@given(seed=st.integers(0, 2**32 - 1), parts=st.integers(1, 4), n=st.integers(1, 600), k=st.integers(1, 24))
def test_strategies_packed_batches(seed, parts, n, k):
    rng = np.random.default_rng(seed)
    sl = split_lengths(n, parts, rng)
    ql = split_lengths(n // 2 + 1, parts, rng)
    sup = rng.uniform(0, 2, (n, 3))  # clouds overlap in space: only lengths separate them
    qry = rng.uniform(0, 2, (int(ql.sum()), 3))
    _assert_all_strategies(qry, sup, 0.6, k, ql, sl)


def test_crowded_cells_grow_buffers_and_large_k():
    # thousands of supports in one cell (beyond the 256-entry buffers), K above the rank-sort limit, ties
    rng = np.random.default_rng(5)
    sup = np.concatenate([rng.uniform(0, 0.3, (3000, 3)), np.zeros((50, 3)), rng.uniform(0, 3, (500, 3))])
    qry = np.concatenate([sup[:40], np.zeros((3, 3)), rng.uniform(0, 3, (40, 3))])
    for k in (1, 8, 33, 100, 300):
        _assert_all_strategies(qry, sup, 0.4, k)


def test_dense_scan_picks_the_ring_search_and_matches_ckdtree():
    pts = grid_subsample(read_lidar(), 0.05).points
    r, k = 0.6, 16  # ~hundreds of supports within the radius, 16 kept
    sl = np.array([len(pts)])
    g = N._build_grid(pts, sl, r)
    assert N._choose_strategy(g, N._group(pts, sl, g), len(pts), len(pts), k) != "gather"
    idx, dist = radius_neighbors(pts, pts, r, k, return_distances=True)
    d, i = cKDTree(pts).query(pts, k=k, distance_upper_bound=r)
    np.testing.assert_allclose(dist, d, rtol=1e-12)
    found = np.isfinite(d)
    assert (np.isinf(dist) == ~found).all() and (idx[~found] == len(pts)).all()
    for strategy in N.STRATEGIES:
        i2, d2 = _rows(pts, pts, r, k, strategy)
        np.testing.assert_array_equal(i2, idx)
        np.testing.assert_array_equal(np.sqrt(d2), dist)


def test_strategy_choice_follows_the_expected_count():
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(0, 10, (20000, 2)), np.zeros(20000)]  # 200 points per unit area
    sl = np.array([len(plane)])

    def choice(r, k, queries=plane):
        g = N._build_grid(plane, sl, r)
        ql = np.array([len(queries)])
        return N._choose_strategy(g, N._group(queries, ql, g), len(plane), len(queries), k)

    assert choice(0.15, 32) == "gather"  # ~14 in the radius
    assert choice(0.3, 32) == "rings"  # ~57
    assert choice(0.5, 32) == "rings2"  # ~157
    assert choice(0.5, 32, plane[:500]) == "rings"  # sparse queries: the 125 lookups of r / 2 cells do not pay
    assert choice(0.5, 200) == "gather"


def test_ring_search_does_not_depend_on_threads():
    pts = grid_subsample(read_lidar(), 0.05).points
    for strategy in ("rings", "rings2"):
        outs = []
        for threads in (1, TWO, TWO):
            with num_threads(threads):
                outs.append(_rows(pts, pts, 0.6, 20, strategy))
        for idx, d2 in outs[1:]:
            np.testing.assert_array_equal(idx, outs[0][0])
            np.testing.assert_array_equal(d2, outs[0][1])


def test_ring_offsets_and_bad_strategy():
    off, end = N._ring_offsets(1)
    assert off.shape == (27, 3) and end.tolist() == [1, 27] and (off[0] == 0).all()
    off, end = N._ring_offsets(2)
    assert end.tolist() == [1, 27, 125] and (np.abs(off).max(axis=1) == np.repeat([0, 1, 2], [1, 26, 98])).all()
    off, end = N._ring_offsets(3)  # corners (3, 3, 3) are more than 3 cells away: dropped
    assert end[-1] == 343 - 8 and not (np.abs(off) == 3).all(axis=1).any()
    p = np.zeros((2, 3))
    with pytest.raises(ValueError, match="strategy"):
        _rows(p, p, 1.0, 2, "heap")
    # order="index" always gathers (the first K by index need every support in the radius)
    np.testing.assert_array_equal(_rows(p, p, 1.0, 2, "rings2", by_index=True)[0], [[0, 1], [0, 1]])
