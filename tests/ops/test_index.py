"""KDTree: a reusable index with the semantics of knn/radius_neighbors, and ICP's tracked matching."""

import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcreg._numba import num_threads
from pcreg.geometry import apply_transform, axis_angle_to_rotation, make_transform, random_transform
from pcreg.ops import KDTree, Neighbors, grid_subsample, knn, radius_neighbors

from ._reference import knn_ref, radius_ref, read_lidar, split_lengths

TWO = min(2, numba.config.NUMBA_NUM_THREADS)


def _cloud(rng, n, spread=1.0):
    return rng.normal(0, spread, (n, 3)) + rng.uniform(-10, 10, 3)


# ---------------------------------------------------------------- knn / radius through the tree


@settings(deadline=None, max_examples=30)
@given(
    nq=st.integers(1, 100),
    ns=st.integers(1, 100),
    k=st.integers(1, 30),
    seed=st.integers(0, 2**32 - 1),
    dup=st.booleans(),
    max_distance=st.one_of(st.none(), st.floats(0.0, 3.0)),
)
def test_knn_matches_brute_force(nq, ns, k, seed, dup, max_distance):
    rng = np.random.default_rng(seed)
    sup = _cloud(rng, ns)
    if dup:
        sup = np.round(sup, 0)  # exact duplicates and distance ties
    qry = _cloud(rng, nq, 2.0)
    tree = KDTree(sup)
    idx, dist = tree.knn(qry, k, max_distance=max_distance)
    ref_i, ref_d2 = knn_ref(qry, sup, k)
    if max_distance is not None:
        far = ref_d2 > max_distance * max_distance
        ref_i[far], ref_d2[far] = ns, np.inf
    np.testing.assert_array_equal(idx, ref_i)
    np.testing.assert_array_equal(dist, np.sqrt(ref_d2))
    if max_distance is None:
        free = knn(qry, sup, k)
        np.testing.assert_array_equal(idx, free.indices)
        np.testing.assert_array_equal(dist, free.distances)


@settings(deadline=None, max_examples=20)
@given(seed=st.integers(0, 2**32 - 1), parts=st.integers(1, 5), k=st.integers(1, 12))
def test_packed_batches(seed, parts, k):
    rng = np.random.default_rng(seed)
    sup, qry = _cloud(rng, 200), _cloud(rng, 80)
    sl, ql = split_lengths(200, parts, rng), split_lengths(80, parts, rng)
    tree = KDTree(sup, lengths=sl)
    assert tree.num_clouds == parts and len(tree) == 200
    np.testing.assert_array_equal(tree.lengths, sl)
    idx, dist = tree.knn(qry, k, query_lengths=ql)
    ref_i, ref_d2 = knn_ref(qry, sup, k, ql, sl)
    np.testing.assert_array_equal(idx, ref_i)
    np.testing.assert_allclose(dist, np.sqrt(ref_d2), rtol=0, atol=0)
    nb = tree.radius_neighbors(qry, 1.0, None, query_lengths=ql, return_distances=True)
    ref_i, ref_d2 = radius_ref(qry, sup, 1.0, None, ql, sl)
    np.testing.assert_array_equal(nb.indices, ref_i)
    np.testing.assert_array_equal(nb.distances, np.sqrt(ref_d2))


@pytest.mark.parametrize("k", [1, 7, 32, None])
def test_radius_neighbors_equals_the_grid_function(k):
    pts = grid_subsample(read_lidar(), 0.15).points
    tgt = grid_subsample(read_lidar("target"), 0.15).points
    tree = KDTree(tgt)
    ours = tree.radius_neighbors(pts, 0.45, k, return_distances=True)
    ref = radius_neighbors(pts, tgt, 0.45, k, return_distances=True)
    np.testing.assert_array_equal(ours.indices, ref.indices)
    np.testing.assert_array_equal(ours.distances, ref.distances)
    np.testing.assert_array_equal(tree.radius_neighbors(pts, 0.45, k), ref.indices)


def test_radius_boundary_inclusive_and_empty():
    tree = KDTree(np.array([[0.5, 0, 0], [0.0, 0, 0.75]]))
    np.testing.assert_array_equal(tree.radius_neighbors(np.zeros((1, 3)), 0.5, 2), [[0, 2]])
    np.testing.assert_array_equal(tree.knn(np.zeros((1, 3)), 2, max_distance=0.5).indices, [[0, 2]])
    empty = tree.radius_neighbors(np.full((3, 3), 100.0), 0.5, None, return_distances=True)
    assert empty.indices.shape == (3, 0) and empty.distances.shape == (3, 0)
    assert tree.radius_neighbors(np.full((3, 3), 100.0), 0.5, None).dtype == np.int64


def test_built_once_queried_many_times_and_independent_of_the_input():
    rng = np.random.default_rng(0)
    sup = _cloud(rng, 500)
    queries = [_cloud(rng, 50), _cloud(rng, 70)]
    ref = [knn(q, sup, 3) for q in queries]
    tree = KDTree(sup)
    kept = sup.copy()
    sup[:] = 0.0  # the tree holds its own copy
    for q, r in zip(queries * 2, ref * 2):
        idx, dist = tree.knn(q, 3)
        np.testing.assert_array_equal(idx, r.indices)
        np.testing.assert_array_equal(dist, r.distances)
    # the ICP matching reads the indexed points too
    n = len(kept)
    state = (np.empty_like(kept), np.full(n, -1), np.empty(n), np.empty_like(kept), np.empty((n, 2), np.int64),
             np.full(n, -1.0))
    for _ in range(2):
        tree._track_nearest(kept, np.eye(4), 0.01, 0.02, *state)
        np.testing.assert_array_equal(state[1], np.arange(n))


def test_read_only_repr_and_dtypes():
    tree = KDTree(np.arange(12, dtype=np.float32).reshape(4, 3))
    assert repr(tree) == "KDTree(num_points=4, num_clouds=1, dtype=float32)"
    with pytest.raises(AttributeError, match="read-only"):
        tree.depth = 3
    with pytest.raises(AttributeError, match="read-only"):
        tree._tree = None
    out = tree.knn(np.zeros((2, 3), dtype=np.float32), 2)
    assert isinstance(out, Neighbors)
    assert out.indices.dtype == np.int64 and out.distances.dtype == np.float32
    assert tree.knn(np.zeros((2, 3)), 2).distances.dtype == np.float64  # promoted like knn
    lengths = tree.lengths
    lengths[0] = 99
    np.testing.assert_array_equal(tree.lengths, [4])


def test_thread_count_does_not_change_the_output():
    pts = grid_subsample(read_lidar(), 0.1).points
    tree = KDTree(pts)
    outs = []
    for threads in (1, TWO):
        with num_threads(threads):
            outs.append((tree.knn(pts, 8), tree.knn(pts, 1, max_distance=0.2), tree.radius_neighbors(pts, 0.3, None)))
    for a, b in zip(outs[0][0] + outs[0][1] + (outs[0][2],), outs[1][0] + outs[1][1] + (outs[1][2],)):
        np.testing.assert_array_equal(a, b)


def test_torch_in_torch_out_and_devices():
    torch = pytest.importorskip("torch")
    sup = torch.rand(200, 3, dtype=torch.float32)
    qry = torch.rand(50, 3, dtype=torch.float32)
    tree = KDTree(sup, lengths=torch.tensor([100, 100]))
    idx, dist = tree.knn(qry, 4, query_lengths=torch.tensor([20, 30]))
    assert isinstance(idx, torch.Tensor) and idx.dtype == torch.int64 and dist.dtype == torch.float32
    ref = knn(qry, sup, 4, query_lengths=[20, 30], support_lengths=[100, 100])
    np.testing.assert_array_equal(idx.numpy(), ref.indices.numpy())
    np.testing.assert_array_equal(dist.numpy(), ref.distances.numpy())
    # numpy queries on a tree of CPU tensors: CPU is one device, numpy out
    assert isinstance(KDTree(sup).knn(qry.numpy(), 1).indices, np.ndarray)
    meta = torch.empty((4, 3), device="meta")
    with pytest.raises(ValueError, match="queries on meta, supports on cpu"):
        KDTree(sup).knn(meta, 1)


_P = np.random.default_rng(0).uniform(0, 1, (10, 3))


@pytest.mark.parametrize(
    ("call", "error", "match"),
    [
        (lambda: KDTree(_P.T), ValueError, "points must have shape .* looks transposed"),
        (lambda: KDTree(_P[:0]), ValueError, "points has no points"),
        (lambda: KDTree(_P, lengths=[5, 4]), ValueError, "lengths must sum"),
        (lambda: KDTree(np.array([["a", "b", "c"]])), TypeError, "points must hold numbers"),
        (lambda: KDTree(_P).knn(_P, 0), ValueError, "k must be >= 1"),
        (lambda: KDTree(_P).knn(_P, 2.5), TypeError, "k must be an integer"),
        (lambda: KDTree(_P).knn(_P, 1, max_distance=-1.0), ValueError, "max_distance must be >= 0"),
        (lambda: KDTree(_P).knn(_P[:, :2], 1), ValueError, r"queries must have shape \(N, 3\)"),
        (lambda: KDTree(_P).knn(np.r_[_P, [[np.nan, 0, 0]]], 1), ValueError, "queries contains 1 NaN"),
        (lambda: KDTree(_P).knn(_P, 1, query_lengths=[10]), ValueError, "built for one cloud"),
        (lambda: KDTree(_P, lengths=[5, 5]).knn(_P, 1), ValueError, "built with lengths .2 packed clouds"),
        (lambda: KDTree(_P, lengths=[5, 5]).knn(_P, 1, query_lengths=[10]), ValueError, "tree's 2 clouds"),
        (lambda: KDTree(_P, lengths=[5, 5]).knn(_P, 1, query_lengths=[6, 5]), ValueError, "query_lengths must sum"),
        (lambda: KDTree(_P).radius_neighbors(_P, 0.0, 4), ValueError, "radius must be > 0"),
        (lambda: KDTree(_P).radius_neighbors(_P, 0.1, 0), ValueError, "max_neighbors must be >= 1"),
        (lambda: KDTree(_P).radius_neighbors(_P, 0.1, 4, return_distances="no"), TypeError,
         "return_distances must be True or False"),
    ],
)
def test_bad_inputs(call, error, match):
    with pytest.raises(error, match=match):
        call()


# ---------------------------------------------------------------- ICP's tracked matching


def _track_run(tree, src, transforms, bound):
    n = len(src)
    state = dict(moved=np.empty_like(src), idx=np.empty(n, np.int64), dist=np.empty(n),
                 anchor=np.empty_like(src), cand=np.empty((n, 2), np.int64), gap=np.full(n, -1.0))
    outs = []
    for T in transforms:
        tree._track_nearest(src, T, bound * bound, (1.5 * bound) ** 2, state["moved"], state["idx"], state["dist"],
                            state["anchor"], state["cand"], state["gap"])
        skipped = int((state["anchor"] != state["moved"]).any(axis=1).sum())
        outs.append((state["moved"].copy(), state["idx"].copy(), state["dist"].copy(), skipped))
    return outs


@pytest.mark.parametrize("rounded", [False, True])
def test_tracked_matching_equals_a_fresh_search_every_time(rounded):
    rng = np.random.default_rng(3)
    tgt = rng.uniform(-1, 1, (3000, 3)) * [3.0, 3.0, 0.3]
    if rounded:
        tgt = np.round(tgt, 1)  # duplicates and equal distances everywhere: ties by index
    src = np.r_[tgt[:1500] + rng.normal(0, 0.02, (1500, 3)), rng.uniform(5, 8, (200, 3))]  # 200 far outliers
    if rounded:
        src = np.round(src, 2)
    # small steps, as ICP makes them, a jump, then steps converging to a fixed pose
    steps = [make_transform(axis_angle_to_rotation([0.0, 0.0, 0.002 * i]), [0.003 * i, -0.002 * i, 0.0])
             for i in range(8)]
    jump = random_transform(rng=1, max_angle=3.0, max_translation=0.2)
    steps += [jump @ make_transform(axis_angle_to_rotation([0.0, 0.001 * i, 0.0]), [0.0, 0.0, 0.002 * i])
              for i in range(7)]
    tree = KDTree(tgt)
    bound = 0.12
    outs = _track_run(tree, src, steps, bound)
    for T, (moved, idx, dist, _) in zip(steps, outs):
        np.testing.assert_allclose(moved, apply_transform(src, T), rtol=0, atol=1e-12)
        ref = tree.knn(moved, 1, max_distance=bound)
        np.testing.assert_array_equal(idx, ref.indices[:, 0])
        np.testing.assert_array_equal(dist, ref.distances[:, 0])
    skipped = [o[3] for o in outs]
    assert skipped[0] == 0 and min(skipped[1:8]) > 0.5 * len(src) and skipped[-1] > 0.8 * len(src)
    assert skipped[8] < 0.2 * len(src)  # after the jump most points are searched again
    with num_threads(TWO):
        again = _track_run(tree, src, steps, bound)
    for (m, i, d, _), (m2, i2, d2, _) in zip(outs, again):
        np.testing.assert_array_equal(i, i2)
        np.testing.assert_array_equal(d, d2)


def test_tracked_matching_at_the_bound_and_with_coincident_targets():
    # targets exactly at the bound and a duplicated target: answers at the boundary stay exact
    tgt = np.array([[1.0, 0, 0], [1.0, 0, 0], [0.0, 2.0, 0], [-1.0, 0, 0]])
    src = np.zeros((1, 3))
    tree = KDTree(tgt)
    moves = [np.eye(4)] + [make_transform(np.eye(3), [0.0, 0.0, 1e-7 * i]) for i in range(1, 4)]
    for bound in (1.0, 1.0 - 1e-9, 2.0):
        for moved, idx, dist, _ in _track_run(tree, src, moves, bound):
            ref = tree.knn(moved, 1, max_distance=bound)
            assert idx[0] == ref.indices[0, 0] and dist[0] == ref.distances[0, 0]
