import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from pcreg._numba import num_threads
from pcreg.ops import Neighbors, grid_subsample, knn, radius_neighbors

from ._reference import knn_ref, radius_ref, read_lidar, sort_rows, split_lengths

TWO = min(2, numba.config.NUMBA_NUM_THREADS)  # a second numba thread, where the machine has one


def _cloud(rng, n, spread=1.0):
    return rng.normal(0, spread, (n, 3)) + rng.uniform(-10, 10, 3)


# ---------------------------------------------------------------- radius_neighbors


@settings(deadline=None, max_examples=30)
@given(
    nq=st.integers(1, 150),
    ns=st.integers(1, 150),
    seed=st.integers(0, 2**32 - 1),
    radius=st.floats(0.05, 1.5),
    k=st.one_of(st.none(), st.integers(1, 40)),
)
def test_radius_matches_brute_force(nq, ns, seed, radius, k):
    rng = np.random.default_rng(seed)
    sup = _cloud(rng, ns)
    qry = sup[rng.integers(0, ns, nq)] + rng.normal(0, 0.3, (nq, 3))
    idx, dist = radius_neighbors(qry, sup, radius, k, return_distances=True)
    ref_i, ref_d2 = radius_ref(qry, sup, radius, k)
    np.testing.assert_array_equal(idx, ref_i)
    np.testing.assert_array_equal(dist, np.sqrt(ref_d2))


@settings(deadline=None, max_examples=20)
@given(seed=st.integers(0, 2**32 - 1), parts=st.integers(1, 4), n=st.integers(1, 200))
def test_radius_packed_batches_match_brute_force(seed, parts, n):
    rng = np.random.default_rng(seed)
    sl = split_lengths(n, parts, rng)
    ql = split_lengths(n // 2 + 1, parts, rng)
    sup = rng.uniform(0, 2, (n, 3))  # clouds overlap in space: only lengths separate them
    qry = rng.uniform(0, 2, (int(ql.sum()), 3))
    idx = radius_neighbors(qry, sup, 0.5, 16, query_lengths=ql, support_lengths=sl)
    np.testing.assert_array_equal(idx, radius_ref(qry, sup, 0.5, 16, ql, sl)[0])


def test_radius_two_clouds_never_mix():
    rng = np.random.default_rng(3)
    a, b = rng.uniform(0, 1, (300, 3)), rng.uniform(0, 1, (250, 3))
    sup = np.concatenate([a, b])
    idx = radius_neighbors(sup, sup, 0.2, 24, query_lengths=[300, 250], support_lengths=[300, 250])
    pad = len(sup)
    top, bottom = idx[:300], idx[300:]
    assert (((top >= 0) & (top < 300)) | (top == pad)).all()
    assert (((bottom >= 300) & (bottom < pad)) | (bottom == pad)).all()
    np.testing.assert_array_equal(top, np.where(top == pad, pad, radius_neighbors(a, a, 0.2, 24)))
    alone_b = radius_neighbors(b, b, 0.2, 24)
    np.testing.assert_array_equal(bottom, np.where(alone_b == len(b), pad, alone_b + 300))


def test_radius_real_scan_against_ckdtree():
    pts = grid_subsample(read_lidar(), 0.08).points  # KPConv-like level: ~0.2 m radius, tens of neighbours
    tgt = grid_subsample(read_lidar("target"), 0.08).points
    r, k = 0.2, 32
    idx, dist = radius_neighbors(pts, tgt, r, k, return_distances=True)
    d_ref, i_ref = cKDTree(tgt).query(pts, k=k, distance_upper_bound=r * (1 + 1e-12))
    i_ref = np.where(np.isinf(d_ref), len(tgt), i_ref)
    np.testing.assert_array_equal(idx, i_ref)
    np.testing.assert_allclose(dist, d_ref, rtol=1e-12)
    assert 5 < (idx < len(tgt)).sum(axis=1).mean() < 32


def test_radius_empty_neighbourhoods_and_shadow_padding():
    sup = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    qry = np.array([[0.0, 0, 0.1], [100.0, 100.0, 100.0], [-1e12, 5e11, 3.0]])
    idx, dist = radius_neighbors(qry, sup, 0.5, 4, return_distances=True)
    np.testing.assert_array_equal(idx, [[0, 2, 2, 2], [2, 2, 2, 2], [2, 2, 2, 2]])
    assert np.isinf(dist[1:]).all() and np.isinf(dist[0, 1:]).all()
    assert radius_neighbors(qry[1:], sup, 0.5, None).shape == (2, 0)  # no neighbours at all: K = 0


def test_radius_duplicates_ties_by_index_and_truncation():
    sup = np.repeat([[0.0, 0.0, 0.0]], 50, axis=0)
    sup[::7] += 0.01  # some slightly farther
    idx, dist = radius_neighbors(np.zeros((1, 3)), sup, 0.1, 10, return_distances=True)
    close = np.flatnonzero(np.arange(50) % 7 != 0)[:10]
    np.testing.assert_array_equal(idx[0], close)
    np.testing.assert_array_equal(dist[0], 0.0)
    full = radius_neighbors(np.zeros((1, 3)), sup, 0.1, None)
    assert full.shape == (1, 50)
    rest = np.flatnonzero(np.arange(50) % 7 != 0)[10:]
    np.testing.assert_array_equal(full[0], np.r_[close, rest, np.arange(0, 50, 7)])


def test_radius_large_neighbourhoods_and_boundary_inclusive():
    rng = np.random.default_rng(5)
    sup = rng.uniform(-1, 1, (3000, 3))
    idx = radius_neighbors(sup[:50], sup, 0.6, None)
    assert idx.shape[1] > 64  # exercises the sort used for large neighbourhoods
    np.testing.assert_array_equal(idx, radius_ref(sup[:50], sup, 0.6, None)[0])
    # a support at exactly the radius counts
    on = radius_neighbors(np.zeros((1, 3)), np.array([[0.5, 0, 0], [0.0, 0, 0.75]]), 0.5, 2)
    np.testing.assert_array_equal(on, [[0, 2]])


def test_radius_max_neighbors_none_is_max_count():
    rng = np.random.default_rng(6)
    sup = rng.uniform(0, 1, (400, 3))
    full = radius_neighbors(sup, sup, 0.15, None)
    counts = np.array([len(v) for v in cKDTree(sup).query_ball_point(sup, 0.15)])
    assert full.shape[1] == counts.max()
    np.testing.assert_array_equal((full < len(sup)).sum(axis=1), counts)


# ---------------------------------------------------------------- radius_neighbors(order="index")


def ball_query_ref(queries, supports, radius, k, ql=None, sl=None):
    """pytorch3d ``ball_query`` + the authors' packing, by plain loops: for each query, walk the supports of its
    cloud in index order and keep those with squared distance < radius**2 until k are kept; pad with
    len(supports) (distance inf). k=None: the largest count."""
    ql = np.array([len(queries)]) if ql is None else np.asarray(ql)
    sl = np.array([len(supports)]) if sl is None else np.asarray(sl)
    qo, so = np.r_[0, np.cumsum(ql)], np.r_[0, np.cumsum(sl)]
    rows = []
    for b in range(len(ql)):
        for q in queries[qo[b]:qo[b + 1]]:
            row = []
            for j in range(so[b], so[b + 1]):
                e = q - supports[j]
                d2 = e[0] * e[0] + e[1] * e[1] + e[2] * e[2]
                if d2 < radius * radius:
                    row.append((j, d2))
                    if k is not None and len(row) == k:
                        break
            rows.append(row)
    if k is None:
        k = max((len(r) for r in rows), default=0)
    idx = np.full((len(queries), k), len(supports), dtype=np.int64)
    dist = np.full((len(queries), k), np.inf)
    for i, row in enumerate(rows):
        for c, (j, d2) in enumerate(row):
            idx[i, c], dist[i, c] = j, np.sqrt(d2)
    return idx, dist


@settings(deadline=None, max_examples=30)
@given(
    nq=st.integers(1, 120),
    ns=st.integers(1, 120),
    seed=st.integers(0, 2**32 - 1),
    radius=st.floats(0.05, 1.5),
    k=st.one_of(st.none(), st.integers(1, 40)),
    grid=st.booleans(),
)
def test_radius_index_order_matches_ball_query(nq, ns, seed, radius, k, grid):
    rng = np.random.default_rng(seed)
    sup = _cloud(rng, ns)
    qry = sup[rng.integers(0, ns, nq)] + rng.normal(0, 0.3, (nq, 3))
    if grid:  # points on a lattice: many supports at exactly the radius (excluded: strict comparison)
        sup, qry, radius = np.round(sup * 2), np.round(qry * 2), float(round(radius * 4)) + 1.0
    idx, dist = radius_neighbors(qry, sup, radius, k, return_distances=True, order="index")
    ref_i, ref_d = ball_query_ref(qry, sup, radius, k)
    np.testing.assert_array_equal(idx, ref_i)
    np.testing.assert_array_equal(dist, ref_d)


@settings(deadline=None, max_examples=20)
@given(seed=st.integers(0, 2**32 - 1), parts=st.integers(1, 4), n=st.integers(1, 200), k=st.integers(1, 24))
def test_radius_index_order_packed_batches(seed, parts, n, k):
    rng = np.random.default_rng(seed)
    sl = split_lengths(n, parts, rng)  # zeros allowed: a cloud without supports gets padding rows
    ql = split_lengths(n // 2 + 1, parts, rng)
    sup = rng.uniform(0, 2, (n, 3))  # clouds overlap in space: only lengths separate them
    qry = rng.uniform(0, 2, (int(ql.sum()), 3))
    idx = radius_neighbors(qry, sup, 0.6, k, query_lengths=ql, support_lengths=sl, order="index")
    np.testing.assert_array_equal(idx, ball_query_ref(qry, sup, 0.6, k, ql, sl)[0])
    # every row: valid entries first, increasing, inside the query's cloud; then only padding
    so, qo = np.r_[0, np.cumsum(sl)], np.r_[0, np.cumsum(ql)]
    for b in range(parts):
        rows = idx[qo[b]:qo[b + 1]]
        valid = rows < n
        assert (np.diff(valid.astype(int), axis=1) <= 0).all()
        assert ((rows >= so[b]) & (rows < so[b + 1]) | ~valid).all()
        v = np.where(valid, rows, np.iinfo(np.int64).max)
        assert (np.diff(v, axis=1)[valid[:, 1:]] > 0).all()


def test_radius_index_order_first_k_not_nearest_and_self_counted():
    sup = np.array([[0.4, 0, 0], [0.3, 0, 0], [0.0, 0, 0], [0.5, 0, 0], [0.1, 0, 0]])
    q = np.zeros((1, 3))
    np.testing.assert_array_equal(radius_neighbors(q, sup, 0.5, 2), [[2, 4]])  # the 2 nearest
    np.testing.assert_array_equal(radius_neighbors(q, sup, 0.5, 2, order="index"), [[0, 1]])  # the first 2
    # strict radius: the support at exactly 0.5 is out (it is in for "nearest"); the query itself counts
    np.testing.assert_array_equal(radius_neighbors(q, sup, 0.5, None, order="index"), [[0, 1, 2, 4]])
    np.testing.assert_array_equal(radius_neighbors(q, sup, 0.5, None), [[2, 4, 1, 0, 3]])
    idx, dist = radius_neighbors(sup, sup, 0.25, 4, order="index", return_distances=True)
    np.testing.assert_array_equal(idx, [[0, 1, 3, 5], [0, 1, 3, 4], [2, 4, 5, 5], [0, 1, 3, 5], [1, 2, 4, 5]])
    np.testing.assert_allclose(dist[1, :2], [0.1, 0.0], atol=1e-15)
    assert np.isinf(dist[2, 2:]).all() and dist[2, 1] == pytest.approx(0.1)


def test_radius_index_order_large_neighbourhoods_and_threads():
    rng = np.random.default_rng(8)
    sup = rng.uniform(-1, 1, (2500, 3))
    idx = radius_neighbors(sup[:40], sup, 0.7, None, order="index")
    assert idx.shape[1] > 64  # the argsort path
    np.testing.assert_array_equal(idx, ball_query_ref(sup[:40], sup, 0.7, None)[0])
    capped = radius_neighbors(sup[:40], sup, 0.7, 30, order="index")
    np.testing.assert_array_equal(capped, idx[:, :30])
    pts = grid_subsample(read_lidar(), 0.1).points
    outs = []
    for threads in (1, TWO):
        with num_threads(threads):
            outs.append(radius_neighbors(pts, pts, 0.3, 20, order="index", return_distances=True))
    for a, b in zip(outs[0], outs[1]):
        np.testing.assert_array_equal(a, b)


def test_radius_index_order_torch_and_bad_order():
    torch = pytest.importorskip("torch")
    sup = torch.rand(200, 3, dtype=torch.float32, generator=torch.Generator().manual_seed(0))
    idx, dist = radius_neighbors(sup[:30], sup, 0.3, 8, order="index", return_distances=True)
    assert idx.dtype == torch.int64 and dist.dtype == torch.float32
    np.testing.assert_array_equal(idx.numpy(), ball_query_ref(sup[:30].double().numpy(), sup.double().numpy(),
                                                              0.3, 8)[0])
    with pytest.raises(ValueError, match="order must be one of"):
        radius_neighbors(_P, _P, 0.2, 4, order="first")


# ---------------------------------------------------------------- knn


@settings(deadline=None, max_examples=30)
@given(
    nq=st.integers(1, 120),
    ns=st.integers(1, 120),
    k=st.integers(1, 40),
    seed=st.integers(0, 2**32 - 1),
    dup=st.booleans(),
)
def test_knn_matches_brute_force(nq, ns, k, seed, dup):
    rng = np.random.default_rng(seed)
    sup = _cloud(rng, ns)
    if dup:
        sup = np.round(sup, 0)  # many exact duplicates and distance ties
    qry = _cloud(rng, nq, 2.0)
    idx, dist = knn(qry, sup, k)
    ref_i, ref_d2 = knn_ref(qry, sup, k)
    np.testing.assert_array_equal(idx, ref_i)
    np.testing.assert_array_equal(dist, np.sqrt(ref_d2))


@settings(deadline=None, max_examples=20)
@given(seed=st.integers(0, 2**32 - 1), parts=st.integers(1, 4), k=st.integers(1, 12))
def test_knn_packed_batches(seed, parts, k):
    rng = np.random.default_rng(seed)
    sl = split_lengths(120, parts, rng)
    ql = split_lengths(60, parts, rng)
    sup, qry = rng.uniform(0, 1, (120, 3)), rng.uniform(0, 1, (60, 3))
    idx, dist = knn(qry, sup, k, query_lengths=ql, support_lengths=sl)
    ref_i, ref_d2 = knn_ref(qry, sup, k, ql, sl)
    np.testing.assert_array_equal(idx, ref_i)
    np.testing.assert_array_equal(dist, np.sqrt(ref_d2))


def test_knn_real_scan_against_ckdtree():
    src, tgt = read_lidar("source"), read_lidar("target")
    qry = src[::7]
    idx, dist = knn(qry, tgt, 8)
    d_ref, i_ref = cKDTree(tgt).query(qry, k=8)
    np.testing.assert_allclose(dist, d_ref, rtol=1e-12)
    # rows may differ only where scipy breaks distance ties differently (the scan has duplicate points):
    # there ours must be the brute-force (distance, index) order
    bad = np.flatnonzero(~(idx == i_ref).all(axis=1))
    cands = cKDTree(tgt).query_ball_point(qry[bad], dist[bad, -1] * (1 + 1e-9))
    d2 = [((tgt[c] - q) ** 2).sum(axis=1) for c, q in zip(cands, qry[bad])]
    np.testing.assert_array_equal(idx[bad], sort_rows(cands, d2, 8, len(tgt))[0])
    assert isinstance(knn(qry[:3], tgt, 1), Neighbors)


def test_knn_k_larger_than_cloud_pads_with_inf():
    sup = np.array([[0.0, 0, 0], [2.0, 0, 0], [5.0, 0, 0]])
    idx, dist = knn(np.array([[1.9, 0, 0], [0.0, 0, 0]]), sup, 5, query_lengths=[1, 1], support_lengths=[2, 1])
    np.testing.assert_array_equal(idx, [[1, 0, 3, 3, 3], [2, 3, 3, 3, 3]])
    np.testing.assert_allclose(dist[0, :2], [0.1, 1.9])
    assert dist[1, 0] == 5.0 and np.isinf(dist[0, 2:]).all() and np.isinf(dist[1, 1:]).all()
    # a cloud with no supports: all padding
    idx, _ = knn(np.zeros((2, 3)), sup, 2, query_lengths=[1, 1], support_lengths=[0, 3])
    np.testing.assert_array_equal(idx, [[3, 3], [0, 1]])


def test_knn_dtypes():
    rng = np.random.default_rng(0)
    sup = rng.uniform(0, 1, (50, 3))
    assert knn(sup, sup, 3).distances.dtype == np.float64
    assert knn(sup.astype(np.float32), sup.astype(np.float32), 3).distances.dtype == np.float32
    assert knn(sup, sup, 3).indices.dtype == np.int64
    assert knn((sup * 10).astype(np.int64), (sup * 10).astype(np.int64), 3).distances.dtype == np.float64


# ---------------------------------------------------------------- shared


def test_thread_count_and_repeat_give_identical_output():
    pts = grid_subsample(read_lidar(), 0.1).points
    outs = []
    for threads in (1, TWO, TWO):
        with num_threads(threads):
            outs.append((radius_neighbors(pts, pts, 0.3, 20, return_distances=True), knn(pts, pts, 10)))
    for (r, k) in outs[1:]:
        for a, b in zip(r + k, outs[0][0] + outs[0][1]):
            np.testing.assert_array_equal(a, b)


def test_torch_in_torch_out():
    torch = pytest.importorskip("torch")
    sup = torch.rand(200, 3, dtype=torch.float32)
    qry = torch.rand(50, 3, dtype=torch.float32)
    idx, dist = radius_neighbors(qry, sup, 0.3, 8, return_distances=True)
    assert idx.dtype == torch.int64 and idx.device == qry.device and dist.dtype == torch.float32
    np.testing.assert_array_equal(idx.numpy(), radius_neighbors(qry.numpy(), sup.numpy(), 0.3, 8))
    idx, dist = knn(qry, sup, 4, query_lengths=torch.tensor([20, 30]), support_lengths=torch.tensor([100, 100]))
    assert isinstance(idx, torch.Tensor) and idx.dtype == torch.int64 and dist.dtype == torch.float32
    ref = knn(qry.numpy(), sup.numpy(), 4, query_lengths=[20, 30], support_lengths=[100, 100])
    np.testing.assert_array_equal(idx.numpy(), ref.indices)
    assert torch.is_tensor(radius_neighbors(qry.double(), sup.double(), 0.3, None))
    bf = knn(qry.bfloat16(), sup.bfloat16(), 2)
    assert bf.distances.dtype == torch.bfloat16 and bf.indices.dtype == torch.int64


def test_different_devices_raise():
    torch = pytest.importorskip("torch")
    meta = torch.empty((4, 3), device="meta")
    with pytest.raises(ValueError, match="queries on cpu, supports on meta"):
        knn(np.zeros((4, 3)), meta, 1)
    with pytest.raises(ValueError, match="one device"):
        radius_neighbors(torch.zeros(4, 3), meta, 0.1, 4)


_P = np.random.default_rng(0).uniform(0, 1, (10, 3))


@pytest.mark.parametrize("fn", ["radius", "knn"])
@pytest.mark.parametrize(
    ("args", "kwargs", "error", "match"),
    [
        ((_P.T, _P), {}, ValueError, "queries must have shape .* looks transposed"),
        ((_P, _P[:0]), {}, ValueError, "supports has no points"),
        ((np.r_[_P, [[np.inf, 0, 0]]], _P), {}, ValueError, "queries contains 1 NaN or infinite"),
        ((_P, _P), {"query_lengths": [5, 4], "support_lengths": [5, 5]}, ValueError, "query_lengths must sum"),
        ((_P, _P), {"query_lengths": [5, 5], "support_lengths": [10]}, ValueError, "same number of clouds"),
        ((_P, _P), {"query_lengths": [5, 5]}, ValueError, "pass support_lengths"),
        ((_P, _P), {"support_lengths": [-1, 11], "query_lengths": [5, 5]}, ValueError,
         "support_lengths must be non-negative"),
        ((_P[:, :2], _P), {}, ValueError, r"queries must have shape \(N, 3\)"),
    ],
)
def test_bad_inputs(fn, args, kwargs, error, match):
    with pytest.raises(error, match=match):
        if fn == "radius":
            radius_neighbors(*args, 0.2, 4, **kwargs)
        else:
            knn(*args, 4, **kwargs)


@pytest.mark.parametrize(
    ("call", "error", "match"),
    [
        (lambda: radius_neighbors(_P, _P, 0.0, 4), ValueError, "radius must be > 0"),
        (lambda: radius_neighbors(_P, _P, -1, 4), ValueError, "radius"),
        (lambda: radius_neighbors(_P, _P, 0.1, 0), ValueError, "max_neighbors must be >= 1"),
        (lambda: radius_neighbors(_P, _P, 0.1, 2.5), TypeError, "max_neighbors must be an integer"),
        (lambda: radius_neighbors(_P, _P, 1e-10, 4), ValueError, "radius=1e-10 is too small"),
        (lambda: radius_neighbors(_P, _P, 0.1, 4, return_distances=1), TypeError,
         "return_distances must be True or False"),
        (lambda: knn(_P, _P, 0), ValueError, "k must be >= 1"),
        (lambda: knn(_P, _P, None), TypeError, "k must be an integer"),
    ],
)
def test_bad_parameters(call, error, match):
    with pytest.raises(error, match=match):
        call()


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 300), st.integers(1, 300), st.booleans())
def test_random_data_against_ckdtree(seed, nq, ns, duplicates):
    """Random clouds (optionally with duplicated points and far-away queries) against scipy's cKDTree."""
    rng = np.random.default_rng(seed)
    sup = rng.uniform(0, 1, size=(ns, 3))
    if duplicates:
        sup = np.concatenate([sup, sup[: ns // 2]])
    qry = np.concatenate([rng.uniform(0, 1, size=(nq, 3)), [[5.0, 5.0, 5.0]]])  # the last one has no neighbour
    tree = cKDTree(sup)
    k = min(8, len(sup))
    d_ref, _ = tree.query(qry, k=k)
    idx, dist = knn(qry, sup, k)
    np.testing.assert_allclose(dist, np.atleast_2d(d_ref.T).T.reshape(dist.shape), rtol=1e-12, atol=1e-12)
    r = 0.2
    padded = radius_neighbors(qry, sup, r, None)
    ref = tree.query_ball_point(qry, r)
    for row, expected in zip(padded, ref):
        assert sorted(row[row < len(sup)].tolist()) == sorted(expected)
    assert (padded[-1] == len(sup)).all()
