"""quantize / serialize / batch prefix, array kinds, determinism, locality and every error message."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import pcreg.serialization as ser
from pcreg.serialization import (
    ORDERS,
    Quantization,
    Serialization,
    decode,
    encode,
    hilbert_decode,
    hilbert_encode,
    morton_decode,
    morton_encode,
    quantize,
    serialize,
)

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def clustered_cloud(n=20_000, seed=0):
    """Points on a few noisy spheres and planes: a surface-like cloud."""
    rng = np.random.default_rng(seed)
    parts = []
    for _ in range(4):
        d = rng.normal(size=(n // 8, 3))
        parts.append(rng.uniform(-5, 5, 3) + rng.uniform(0.5, 2) * d / np.linalg.norm(d, axis=1, keepdims=True))
        uv = rng.uniform(-3, 3, size=(n // 8, 2))
        parts.append(np.c_[uv, 0.01 * rng.normal(size=n // 8)] @ np.linalg.qr(rng.normal(size=(3, 3)))[0])
    return np.concatenate(parts)


# ---------------------------------------------------------------------------------------------------------
# public surface
# ---------------------------------------------------------------------------------------------------------


def test_all_names_exported():
    for name in ser.__all__:
        assert hasattr(ser, name)
    assert set(ser.__all__) >= {
        "morton_encode", "morton_decode", "hilbert_encode", "hilbert_decode",
        "encode", "decode", "quantize", "serialize", "Serialization", "Quantization", "ORDERS", "MAX_DEPTH",
    }
    assert ORDERS[:4] == ("z", "z-trans", "hilbert", "hilbert-trans")
    assert {"xyz", "yxz", "zxy"} <= set(ORDERS)


def test_import_does_not_import_torch():
    code = "import sys, pcreg.serialization as s; s.serialize(__import__('numpy').zeros((4, 3)), depth=2); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# ---------------------------------------------------------------------------------------------------------
# quantize
# ---------------------------------------------------------------------------------------------------------


def test_quantize_formula_and_auto_depth():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-3, 7, size=(5000, 3))
    q = quantize(pts, grid_size=0.05)
    assert isinstance(q, Quantization)
    expected = np.floor((pts - pts.min(axis=0)) / 0.05).astype(np.int64)
    assert np.array_equal(q.grid, expected) and q.grid.dtype == np.int64
    assert q.depth == max(1, int(expected.max()).bit_length())
    assert q.grid_size == 0.05
    assert np.array_equal(q.origin, pts.min(axis=0))


def test_quantize_depth_one_minimum():
    q = quantize(np.zeros((3, 3)), grid_size=1.0)
    assert q.depth == 1 and not q.grid.any()


@pytest.mark.parametrize("depth", (1, 4, 16, 21))
def test_quantize_fit_extent(depth):
    rng = np.random.default_rng(depth)
    pts = rng.normal(size=(3000, 3)) * [10, 1, 0.1]
    q = quantize(pts, grid_size=None, depth=depth)
    extent = (pts.max(axis=0) - pts.min(axis=0)).max()
    assert q.grid_size == pytest.approx(extent / (2**depth - 1))
    assert q.depth == depth
    assert q.grid.min() == 0
    # the widest axis fills the cube (its maximum lands on the last cell's lower face, up to rounding)
    assert 2**depth - 2 <= q.grid.max() <= 2**depth - 1


def test_quantize_degenerate_extent():
    q = quantize(np.ones((5, 3)), depth=8)
    assert q.grid_size == 1.0 and not q.grid.any()


def test_quantize_per_batch_origin():
    rng = np.random.default_rng(1)
    a = rng.uniform(0, 1, size=(100, 3))
    b = rng.uniform(100, 101, size=(80, 3))
    batch = np.r_[np.zeros(100, int), np.full(80, 2)]  # id 1 absent
    q = quantize(np.concatenate([a, b]), grid_size=0.1, batch=batch)
    assert q.origin.shape == (3, 3)
    assert np.array_equal(q.origin[0], a.min(axis=0)) and np.array_equal(q.origin[2], b.min(axis=0))
    assert np.isnan(q.origin[1]).all()
    assert np.array_equal(q.grid[:100], np.floor((a - a.min(0)) / 0.1).astype(np.int64))
    assert np.array_equal(q.grid[100:], np.floor((b - b.min(0)) / 0.1).astype(np.int64))
    assert q.depth == 4  # both clouds start at 0; far apart clouds do not blow up the depth


def test_quantize_accepts_float32_and_ints():
    pts = np.arange(12, dtype=np.float32).reshape(4, 3)
    assert quantize(pts, grid_size=1.0).grid.tolist() == [[0, 0, 0], [3, 3, 3], [6, 6, 6], [9, 9, 9]]
    assert quantize(pts.astype(int), grid_size=3.0).grid[-1].tolist() == [3, 3, 3]


# ---------------------------------------------------------------------------------------------------------
# serialize
# ---------------------------------------------------------------------------------------------------------


def check_permutations(s, x):
    k, n = s.codes.shape
    for i in range(k):
        order, inverse = s.order[i], s.inverse[i]
        assert np.array_equal(np.sort(order), np.arange(n))  # a permutation
        assert np.array_equal(inverse[order], np.arange(n))
        assert np.array_equal(x[order][inverse], x)
        assert (np.diff(s.codes[i][order]) >= 0).all()  # sorted by code
        ties = np.diff(s.codes[i][order]) == 0
        assert (np.diff(order)[ties] > 0).all()  # stable: ties kept in input order


def test_serialize_single_and_many_orders():
    pts = clustered_cloud(4000)
    s1 = serialize(pts, "hilbert", depth=10)
    assert isinstance(s1, Serialization)
    assert s1.codes.shape == s1.order.shape == s1.inverse.shape == (1, 4000)
    assert s1.orders == ("hilbert",) and s1.depth == 10
    s = serialize(pts, list(ORDERS), depth=10)
    assert s.orders == ORDERS and s.codes.shape == (len(ORDERS), 4000)
    check_permutations(s, pts)
    grid = quantize(pts, depth=10).grid
    for i, name in enumerate(ORDERS):
        assert np.array_equal(s.codes[i], encode(grid, name, 10))
    assert np.array_equal(s.codes[2], s1.codes[0])
    assert "Serialization(" in repr(s)


@settings(deadline=None, max_examples=40)
@given(
    st.integers(1, 300),
    st.integers(0, 2**32 - 1),
    st.sampled_from(ORDERS),
    st.one_of(st.none(), st.floats(0.01, 2.0)),
)
def test_serialize_permutation_properties(n, seed, order, grid_size):
    rng = np.random.default_rng(seed)
    pts = np.round(rng.normal(size=(n, 3)), 1)  # rounding makes duplicate cells (ties)
    s = serialize(pts, order, grid_size=grid_size, depth=None if grid_size else 6)
    check_permutations(s, pts)


@settings(deadline=None, max_examples=60)
@given(st.integers(1, 500), st.integers(0, 2**32 - 1), st.integers(1, 21), st.floats(1e-3, 1e6))
def test_serialize_z_equals_encode_of_quantize(n, seed, depth, scale):
    # 'z' without a batch encodes straight from the points (never materialising the grid): its cells must be
    # the grid's, bit for bit, up to depth 21 and for points on the extent's faces
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 3)) * scale
    pts[rng.integers(0, n, size=max(1, n // 10))] = pts.max(axis=0)  # points at the top corner
    s = serialize(pts, "z", depth=depth)
    assert np.array_equal(s.codes[0], encode(quantize(pts, depth=depth).grid, "z", depth))


def test_serialize_duplicates_are_stable():
    pts = np.zeros((10, 3))
    s = serialize(pts, ("z", "hilbert"), depth=3)
    assert s.order.tolist() == [list(range(10))] * 2


def test_serialize_grid_size_default_and_depth_none():
    pts = clustered_cloud(2000)
    s = serialize(pts, "z", grid_size=0.05, depth=None)
    assert s.depth == quantize(pts, grid_size=0.05).depth and s.grid_size == 0.05
    s = serialize(pts)
    assert s.depth == 16 and s.grid_size == pytest.approx(np.ptp(pts, axis=0).max() / (2**16 - 1))


def test_serialize_deterministic():
    pts = clustered_cloud(5000, seed=3)
    batch = np.repeat([0, 1], 2500)
    a = serialize(pts, ("z", "hilbert-trans"), depth=12, batch=batch)
    b = serialize(pts.copy(), ("z", "hilbert-trans"), depth=12, batch=batch.copy())
    for f in ("codes", "order", "inverse"):
        assert np.array_equal(getattr(a, f), getattr(b, f))


# ---------------------------------------------------------------------------------------------------------
# batch prefix
# ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("order", ORDERS)
def test_batch_prefix_contiguity_and_decode(order):
    rng = np.random.default_rng(5)
    depth = 10
    grid = rng.integers(0, 1 << depth, size=(3000, 3))
    batch = rng.integers(0, 6, size=3000)
    codes = encode(grid, order, depth, batch=batch)
    assert np.array_equal(codes, encode(grid, order, depth) | (batch << 3 * depth))
    for b in range(5):
        assert codes[batch == b].max() < codes[batch == b + 1].min()
    g, bb = decode(codes, order, depth)
    assert np.array_equal(g, grid) and np.array_equal(bb, batch)


def test_serialize_keeps_clouds_contiguous():
    rng = np.random.default_rng(6)
    clouds = [clustered_cloud(1000, seed=i) + rng.uniform(-50, 50, 3) for i in range(4)]
    pts = np.concatenate(clouds)
    batch = np.repeat(np.arange(4), 1000)
    perm = rng.permutation(4000)  # interleave the clouds in the input
    s = serialize(pts[perm], ("hilbert", "z-trans"), depth=12, batch=batch[perm])
    check_permutations(s, pts[perm])
    for i in range(2):
        assert np.array_equal(batch[perm][s.order[i]], np.repeat(np.arange(4), 1000))
        _, b = decode(s.codes[i], s.orders[i], 12)
        assert np.array_equal(b, batch[perm])
    # each cloud is quantized from its own minimum: same result as serializing it alone
    alone = serialize(clouds[2], "hilbert", grid_size=s.grid_size, depth=12)
    mine = s.codes[0][batch[perm] == 2] & ((1 << 36) - 1)
    assert np.array_equal(np.sort(mine), np.sort(alone.codes[0]))


def test_batch_budget_limit():
    grid = np.zeros((2, 3), dtype=np.int64)
    encode(grid, "z", depth=20, batch=np.array([0, 7]))  # 60 + 3 bits = 63: fits
    with pytest.raises(ValueError, match=r"batch prefix does not fit.*3\*20 \+ 4 = 64 > 63.*lower depth to 19"):
        encode(grid, "z", depth=20, batch=np.array([0, 8]))
    with pytest.raises(ValueError, match="batch prefix does not fit"):
        serialize(np.random.default_rng(0).random((2, 3)), depth=21, batch=np.array([0, 1]))


# ---------------------------------------------------------------------------------------------------------
# array kinds
# ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("device", DEVICES)
def test_torch_in_torch_out(device):
    rng = np.random.default_rng(0)
    grid_np = rng.integers(0, 1 << 12, size=(500, 3))
    grid = torch.from_numpy(grid_np).to(device)
    for enc, dec in ((morton_encode, morton_decode), (hilbert_encode, hilbert_decode)):
        codes = enc(grid, 12)
        assert isinstance(codes, torch.Tensor) and codes.dtype == torch.int64 and codes.device == grid.device
        back = dec(codes, 12)
        assert isinstance(back, torch.Tensor) and back.device == grid.device and torch.equal(back, grid)
    for order in ORDERS:
        codes = encode(grid.int(), order, 12, batch=torch.ones(500, dtype=torch.int64, device=device))
        assert codes.dtype == torch.int64 and codes.device == grid.device
        assert np.array_equal(codes.cpu().numpy(), encode(grid_np, order, 12, batch=np.ones(500, int)))
        g, b = decode(codes, order, 12)
        assert g.device == grid.device and b.device == grid.device and torch.equal(g, grid) and (b == 1).all()
    pts = torch.tensor(clustered_cloud(1000), device=device, dtype=torch.float32, requires_grad=True)
    q = quantize(pts, grid_size=0.1)
    assert q.grid.dtype == torch.int64 and q.grid.device == pts.device and q.origin.device == pts.device
    s = serialize(pts, ("z", "hilbert"), depth=10)
    for f in ("codes", "order", "inverse"):
        t = getattr(s, f)
        assert isinstance(t, torch.Tensor) and t.dtype == torch.int64 and t.device == pts.device
    ref = serialize(pts.detach().cpu().numpy(), ("z", "hilbert"), depth=10)
    assert np.array_equal(s.order.cpu().numpy(), ref.order)
    x = pts.detach()
    assert torch.equal(x[s.order[1]][s.inverse[1]], x)


def test_numpy_in_numpy_out():
    grid = np.array([[1, 2, 3]], dtype=np.int32)
    for fn in (morton_encode, hilbert_encode):
        out = fn(grid, 4)
        assert isinstance(out, np.ndarray) and out.dtype == np.int64
    g, b = decode(np.array([5]), "z", 4)
    assert isinstance(g, np.ndarray) and g.dtype == np.int64 and b.dtype == np.int64
    assert isinstance(encode([[1, 2, 3]], "z", 4), np.ndarray)  # nested lists work too
    s = serialize(np.random.default_rng(0).random((10, 3)), depth=3)
    assert all(isinstance(getattr(s, f), np.ndarray) for f in ("codes", "order", "inverse"))


def test_empty_grid():
    out = encode(np.zeros((0, 3), dtype=np.int64), "hilbert", 8)
    assert out.shape == (0,)
    g, b = decode(out, "hilbert", 8)
    assert g.shape == (0, 3) and b.shape == (0,)


# ---------------------------------------------------------------------------------------------------------
# locality
# ---------------------------------------------------------------------------------------------------------


def mean_step(x, order):
    return np.linalg.norm(np.diff(x[order], axis=0), axis=1).mean()


@pytest.mark.parametrize("source", ("lidar", "clustered"))
def test_locality_hilbert_z_random(source):
    if source == "lidar":
        from pcreg.data import load_lidar_pair

        pts = load_lidar_pair().source
    else:
        pts = clustered_cloud(20_000)
    s = serialize(pts, ("hilbert", "z", "xyz"), grid_size=0.05, depth=None)
    hil, z, axis = (mean_step(pts, o) for o in s.order)
    rnd = mean_step(pts, np.random.default_rng(0).permutation(len(pts)))
    assert hil < z < rnd
    assert z < axis
    assert z < 0.2 * rnd


# ---------------------------------------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------------------------------------

GRID = np.array([[1, 2, 3], [4, 5, 6]])
PTS = np.random.default_rng(0).random((10, 3))


@pytest.mark.parametrize(
    "call, exc, match",
    [
        (lambda: encode(GRID.astype(float), "z", 4), TypeError, "grid must be an integer array"),
        (lambda: morton_encode(GRID * 0.5, 4), TypeError, "grid must be an integer array"),
        (lambda: encode(-GRID, "z", 4), ValueError, "grid must be non-negative.*shift it"),
        (lambda: hilbert_encode(GRID * 4, 4), ValueError, r"grid coordinates must be < 2\*\*depth = 16.*increase depth to at least 5"),
        (lambda: encode(GRID.T, "z", 4), ValueError, "grid must have shape.*looks transposed"),
        (lambda: encode(GRID, "z", 22), ValueError, "depth must be <= 21.*coarser grid_size"),
        (lambda: encode(GRID, "z", 0), ValueError, "depth must be >= 1"),
        (lambda: encode(GRID, "z", 4.0), TypeError, "depth must be an integer.*int from 1 to 21"),
        (lambda: morton_encode(GRID, None), TypeError, "depth must be an integer"),
        (lambda: hilbert_decode(np.array([1]), 30), ValueError, "depth must be <= 21"),
        (lambda: encode(GRID, "peano", 4), ValueError, "order must be one of 'z', 'z-trans', 'hilbert', 'hilbert-trans'.*got 'peano'"),
        (lambda: decode(np.array([1]), "Z", 4), ValueError, "order must be one of"),
        (lambda: encode(GRID, ["z"], 4), TypeError, "order must be a str"),
        (lambda: serialize(PTS, ("z", "snake"), depth=4), ValueError, r"order\[1\] must be one of"),
        (lambda: serialize(PTS, (), depth=4), ValueError, "order must name at least one order"),
        (lambda: serialize(PTS, 3, depth=4), TypeError, "order must be a str or a list"),
        (lambda: encode(GRID, "z", 4, batch=np.array([0.0, 1.0])), TypeError, "batch must be an integer array"),
        (lambda: encode(GRID, "z", 4, batch=np.array([0, -1])), ValueError, "batch must be non-negative"),
        (lambda: encode(GRID, "z", 4, batch=np.array([0, 1, 2])), ValueError, r"batch must be a per-point cloud index of shape \(2,\)"),
        (lambda: encode(GRID, "z", 16, batch=np.array([0, 1 << 20])), ValueError, "batch prefix does not fit.*lower depth to 14"),
        (lambda: decode(np.array([-1]), "z", 4), ValueError, "codes must be non-negative"),
        (lambda: decode(np.array([1.5]), "z", 4), TypeError, "codes must be an integer array"),
        (lambda: decode(np.zeros((2, 2), int), "z", 4), ValueError, "codes must have 1 dimension"),
        (lambda: morton_decode(np.array([1 << 12]), 4), ValueError, r"codes must be < 8\*\*depth = 4096.*decode\(codes, 'z', depth\)"),
        (lambda: hilbert_decode(np.array([5000]), 4), ValueError, r"codes must be < 8\*\*depth.*'hilbert'"),
        (lambda: quantize(np.array([[0.0, np.nan, 0.0]]), 0.1), ValueError, "points contains 1 NaN"),
        (lambda: serialize(np.array([[np.inf, 0.0, 0.0], [0, 0, 0]])), ValueError, "points contains 1 NaN or infinite"),
        (lambda: quantize(PTS.T, 0.1), ValueError, "points must have shape.*looks transposed"),
        (lambda: quantize(PTS, 0.0), ValueError, "grid_size must be > 0"),
        (lambda: quantize(PTS, "0.1"), TypeError, "grid_size must be a real number"),
        (lambda: quantize(PTS), ValueError, "grid_size and depth are both None.*pass grid_size"),
        (lambda: quantize(PTS * 100, 0.1, depth=8), ValueError, r"grid_size=0.1 puts the points in cells up to index .*depth=8; increase depth to 10, use grid_size >= 0.39"),
        (lambda: quantize(PTS, 1e-9), ValueError, "needs depth 30 > 21; use grid_size >= "),
        (lambda: quantize(PTS, 1e-30), ValueError, "> 21; use grid_size >= "),
        (lambda: serialize(PTS, grid_size=1e-3, depth=4), ValueError, "increase depth to 10"),
        (lambda: quantize(PTS, 0.1, batch=np.arange(9)), ValueError, r"batch must be a per-point cloud index of shape \(10,\)"),
        (lambda: quantize(PTS, 0.1, batch=np.full(10, 10**9)), ValueError, "batch ids go up to 1000000000 for only 10 points; renumber"),
        (lambda: serialize("cloud.ply"), TypeError, "points must be a numpy array or a torch tensor"),
    ],
)
def test_errors(call, exc, match):
    with pytest.raises(exc, match=match):
        call()


# ---------------------------------------------------------------------------------------------------------
# cell_alignment="world" (MT-PCR's serializer) against a brute-force reference
# ---------------------------------------------------------------------------------------------------------


def world_cells_ref(points, grid_size):
    """floor(p / g) per coordinate, in the points' own precision, minus the per-axis minimum (plain loops)."""
    pts = np.asarray(points)
    g = pts.dtype.type(grid_size) if pts.dtype == np.float32 else float(grid_size)
    cells = [[int(np.floor(pts.dtype.type(c) / g)) for c in p] for p in pts]
    low = [min(c[j] for c in cells) for j in range(3)]
    return np.array([[c[j] - low[j] for j in range(3)] for c in cells], dtype=np.int64)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_quantize_world_alignment_brute_force(dtype):
    rng = np.random.default_rng(11)
    pts = (rng.uniform(-1.3, 2.1, size=(400, 3))).astype(dtype)
    pts[:5] = np.round(pts[:5] / 0.02) * 0.02  # points on (or next to) grid lines
    q = quantize(pts, grid_size=0.02, cell_alignment="world")
    ref = world_cells_ref(pts, 0.02)
    assert np.array_equal(q.grid, ref) and q.depth == max(1, int(ref.max()).bit_length())
    low = np.floor(pts.astype(np.float64).min(0) / 0.02)
    assert np.allclose(q.origin, low * 0.02, atol=0.02)
    assert not np.array_equal(quantize(pts, grid_size=0.02).grid, q.grid)  # "cloud" is another grid
    # torch float32 computes floor(p / g) in float32, as torch does it
    if dtype == np.float32:
        t = torch.from_numpy(pts)
        tq = quantize(t, grid_size=0.02, cell_alignment="world")
        cells = torch.floor(t / 0.02).long()
        assert torch.equal(tq.grid, cells - cells.min(0).values)


def test_serialize_world_alignment_brute_force():
    from ._reference import encode_ref  # the plain serializer of this folder

    rng = np.random.default_rng(12)
    pts = rng.uniform(0.013, 0.9, size=(300, 3))
    s = serialize(pts, ("z", "hilbert"), grid_size=0.02, depth=None, cell_alignment="world")
    grid = world_cells_ref(pts, 0.02)
    for i, name in enumerate(("z", "hilbert")):
        codes = encode_ref(grid, name, s.depth)
        assert np.array_equal(s.codes[i], codes)
        assert np.array_equal(s.order[i], np.array(sorted(range(len(codes)), key=lambda j: codes[j])))
    check_permutations(s, pts)
    # "z" codes do not depend on the depth once the cells fit
    s16 = serialize(pts, "z", grid_size=0.02, depth=16, cell_alignment="world")
    assert np.array_equal(s16.codes[0], s.codes[0])
    # the default is unchanged
    assert np.array_equal(serialize(pts, "z", grid_size=0.02).codes, serialize(pts, "z", grid_size=0.02, cell_alignment="cloud").codes)


def test_world_alignment_batch_and_translation():
    rng = np.random.default_rng(13)
    a, b = rng.uniform(0, 1, size=(50, 3)), rng.uniform(100, 101, size=(40, 3))
    batch = np.r_[np.zeros(50, int), np.full(40, 2)]
    q = quantize(np.concatenate([a, b]), grid_size=0.1, batch=batch, cell_alignment="world")
    assert np.array_equal(q.grid[:50], world_cells_ref(a, 0.1)) and np.array_equal(q.grid[50:], world_cells_ref(b, 0.1))
    assert np.isnan(q.origin[1]).all() and q.origin.shape == (3, 3)
    # moving a cloud by a multiple of the grid leaves its world cells unchanged
    assert np.array_equal(quantize(a + 0.5, grid_size=0.25, cell_alignment="world").grid,
                          quantize(a, grid_size=0.25, cell_alignment="world").grid)


@pytest.mark.parametrize(
    "call, exc, match",
    [
        (lambda: quantize(PTS, 0.1, cell_alignment="grid"), ValueError, "cell_alignment must be one of 'cloud', 'world'"),
        (lambda: serialize(PTS, cell_alignment=None), TypeError, "cell_alignment must be a str"),
        (lambda: quantize(PTS, depth=4, cell_alignment="world"), ValueError, "cell_alignment='world' .* needs one; pass grid_size"),
        (lambda: quantize(PTS * 1e30, 1e-30, cell_alignment="world"), ValueError, "beyond int64"),
        (lambda: serialize(PTS * 100, grid_size=0.1, depth=8, cell_alignment="world"), ValueError, "depth=8; increase depth"),
    ],
)
def test_world_alignment_errors(call, exc, match):
    with pytest.raises(exc, match=match):
        call()
