"""Plain numpy/scipy references for the fast paths of pcreg.ops (kept simple on purpose)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

LIDAR = Path(__file__).resolve().parents[2] / "pcreg" / "data" / "samples" / "lidar_pair"


def read_lidar(which: str = "source") -> np.ndarray:
    """The real LiDAR frame, read with Open3D (float64, metres)."""
    import open3d as o3d

    return np.asarray(o3d.io.read_point_cloud(str(LIDAR / f"{which}.ply")).points, dtype=np.float64)


def split_lengths(n: int, parts: int, rng: np.random.Generator) -> np.ndarray:
    """Random non-negative cloud sizes summing to n."""
    cuts = np.sort(rng.integers(0, n + 1, parts - 1))
    return np.diff(np.r_[0, cuts, n]).astype(np.int64)


def offsets(lengths: np.ndarray) -> np.ndarray:
    return np.r_[0, np.cumsum(lengths)].astype(np.int64)


def grid_subsample_ref(points: np.ndarray, voxel: float, lengths: np.ndarray | None = None):
    """np.unique groupby: barycentres in first-occurrence order, per-cloud lengths, inverse."""
    points = np.asarray(points, dtype=np.float64)
    lengths = np.array([len(points)]) if lengths is None else np.asarray(lengths)
    cloud = np.repeat(np.arange(len(lengths)), lengths)
    origin = np.zeros((len(lengths), 3))
    for b, (s, e) in enumerate(zip(offsets(lengths)[:-1], offsets(lengths)[1:])):
        if e > s:
            origin[b] = points[s:e].min(axis=0)
    keys = np.floor((points - origin[cloud]) / voxel).astype(np.int64)
    keys = np.c_[cloud, keys]
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    inverse = rank[inverse]
    m = len(first)
    sums = np.zeros((m, 3))
    np.add.at(sums, inverse, points)
    counts = np.bincount(inverse, minlength=m)
    out_lengths = np.bincount(cloud[np.sort(first)], minlength=len(lengths))
    return sums / counts[:, None], out_lengths, inverse


def sort_rows(idx_lists, d2_lists, k, pad):
    """Rows of (index, squared distance) lists sorted by (d2, index), truncated/padded to k."""
    n = len(idx_lists)
    out_i = np.full((n, k), pad, dtype=np.int64)
    out_d = np.full((n, k), np.inf)
    for i, (ii, dd) in enumerate(zip(idx_lists, d2_lists)):
        ii = np.asarray(ii, dtype=np.int64)
        dd = np.asarray(dd, dtype=np.float64)
        o = np.lexsort((ii, dd))[:k]
        out_i[i, : len(o)] = ii[o]
        out_d[i, : len(o)] = dd[o]
    return out_i, out_d


def _d2(q, s):
    e = q[None, :] - s
    return e[:, 0] * e[:, 0] + e[:, 1] * e[:, 1] + e[:, 2] * e[:, 2]


def _per_query_d2(queries, supports, ql, sl):
    """For each query in order: (offset of its cloud's supports, d2 to each of them)."""
    ql = np.array([len(queries)]) if ql is None else np.asarray(ql)
    sl = np.array([len(supports)]) if sl is None else np.asarray(sl)
    qo, so = offsets(ql), offsets(sl)
    for b in range(len(ql)):
        sup = supports[so[b] : so[b + 1]]
        for q in queries[qo[b] : qo[b + 1]]:
            yield so[b], _d2(q, sup)


def radius_ref(queries, supports, radius, k, ql=None, sl=None):
    """Brute force per query: supports of the same cloud with d <= radius, (d2, index) order."""
    idx_lists, d2_lists = [], []
    for start, d2 in _per_query_d2(queries, supports, ql, sl):
        keep = np.flatnonzero(d2 <= radius * radius)
        idx_lists.append(keep + start)
        d2_lists.append(d2[keep])
    if k is None:
        k = max((len(i) for i in idx_lists), default=0)
    return sort_rows(idx_lists, d2_lists, k, len(supports))


def knn_ref(queries, supports, k, ql=None, sl=None):
    """Brute force k nearest by (d2, index) within each cloud."""
    idx_lists, d2_lists = [], []
    for start, d2 in _per_query_d2(queries, supports, ql, sl):
        idx_lists.append(np.arange(len(d2)) + start)
        d2_lists.append(d2)
    return sort_rows(idx_lists, d2_lists, k, len(supports))


def normals_ref(points, k):
    """PCA normals with np.linalg.eigh on the k nearest (by cKDTree), unoriented."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(points).query(points, k=min(k, len(points)))
    idx = idx.reshape(len(points), -1)
    nb = points[idx]
    c = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", c, c)
    w, v = np.linalg.eigh(cov)
    return v[:, :, 0], w
