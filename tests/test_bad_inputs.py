"""The bad-input battery: every public function that takes points gets NaN, inf, empty, wrong shape,
transposed, wrong dtype, non-arrays and tensors on another device, and must answer with a clear
ValueError/TypeError that names the offending argument (never a crash inside numba or torch)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import tempfile
from pathlib import Path

from pcreg import data, features, geometry, io, metrics, ops, registration, serialization, solvers, viz

RNG = np.random.default_rng(0)
PTS = RNG.normal(size=(64, 3))
T = geometry.random_transform(np.random.default_rng(1), max_angle=20, max_translation=0.5)
TGT = geometry.apply_transform(PTS, T)
CORR = np.stack([np.arange(64), np.arange(64)], axis=1)
OUT = Path(tempfile.gettempdir()) / "pcreg-bad-inputs"  # nothing may be written there: errors come first
ICP = registration.ICPRegistrator(voxel_size=0.2)
FPFH = registration.FPFHRansacRegistrator(voxel_size=0.2)
MTPCR_MODEL = __import__("pcreg.models", fromlist=["MTPCR"]).MTPCR("cpu-small")

# (label, function of the bad array, name of the argument it lands in, fewest points accepted)
CASES = [
    ("serialize", lambda x: serialization.serialize(x, grid_size=0.1), "points", 1),
    ("quantize", lambda x: serialization.quantize(x, grid_size=0.1), "points", 1),
    ("grid_subsample", lambda x: ops.grid_subsample(x, 0.1), "points", 1),
    ("radius_neighbors.queries", lambda x: ops.radius_neighbors(x, PTS, 0.5, 8), "queries", 1),
    ("radius_neighbors.supports", lambda x: ops.radius_neighbors(PTS, x, 0.5, 8), "supports", 1),
    ("knn.queries", lambda x: ops.knn(x, PTS, 4), "queries", 1),
    ("knn.supports", lambda x: ops.knn(PTS, x, 4), "supports", 1),
    ("estimate_normals", lambda x: ops.estimate_normals(x, k=8), "points", 1),
    ("calibrate_neighbor_limits", lambda x: ops.calibrate_neighbor_limits([x], 0.1, 2), "clouds", 1),
    ("apply_transform", lambda x: geometry.apply_transform(x, T), "points", 1),
    ("kabsch.source", lambda x: solvers.kabsch(x, TGT), "source", 3),
    ("kabsch.target", lambda x: solvers.kabsch(PTS, x), "target", 3),
    ("ransac.source", lambda x: solvers.ransac(x, TGT, CORR, distance_threshold=0.1), "source", 3),
    ("ransac.target", lambda x: solvers.ransac(PTS, x, CORR, distance_threshold=0.1), "target", 3),
    ("icp.source", lambda x: solvers.icp(x, TGT, max_correspondence_distance=0.5), "source", 1),
    ("icp.target", lambda x: solvers.icp(PTS, x, max_correspondence_distance=0.5), "target", 1),
    ("rmse", lambda x: metrics.rmse(x, T, np.eye(4)), "source", 1),
    ("inlier_ratio.source", lambda x: metrics.inlier_ratio(x, TGT, T), "source_points", 1),
    ("inlier_ratio.target", lambda x: metrics.inlier_ratio(PTS, x, T), "target_points", 1),
    ("patch_inlier_ratio", lambda x: metrics.patch_inlier_ratio(x, TGT, T), "source", 1),
    ("overlap_ratio", lambda x: data.overlap_ratio(x, TGT, T, 0.1), "source", 1),
    ("compute_fpfh", lambda x: features.compute_fpfh(x, radius=0.5), "points", 1),
    ("write_points", lambda x: io.write_points(OUT / "cloud.ply", x), "points", 1),
    ("render_registration.source", lambda x: viz.render_registration(x, TGT, T, OUT / "a.png"), "source", 1),
    ("render_registration.target", lambda x: viz.render_registration(PTS, x, T, OUT / "a.png"), "target", 1),
    ("render_serialization", lambda x: viz.render_serialization(x, OUT / "b.png"), "points", 1),
    ("ICPRegistrator.register.source", lambda x: ICP.register(x, TGT), "source", 1),
    ("ICPRegistrator.register.target", lambda x: ICP.register(PTS, x), "target", 1),
    ("FPFHRansacRegistrator.register.source", lambda x: FPFH.register(x, TGT), "source", 1),
    ("FPFHRansacRegistrator.register.target", lambda x: FPFH.register(PTS, x), "target", 1),
    ("RegistrationPair.source", lambda x: data.RegistrationPair(x, TGT), "source", 1),
    ("MTPCR.preprocess.source", lambda x: MTPCR_MODEL.preprocess(x, TGT), "source", 16),
    ("MTPCR.preprocess.target", lambda x: MTPCR_MODEL.preprocess(PTS, x), "target", 16),
]


def _bad_inputs():
    nan = PTS.copy()
    nan[5, 1] = np.nan
    inf = PTS.copy()
    inf[7, 2] = np.inf
    return [
        ("nan", nan, ValueError, "NaN"),
        ("inf", inf, ValueError, "infinite"),
        ("nan-tensor", torch.from_numpy(nan), ValueError, "NaN"),
        ("empty", np.zeros((0, 3)), ValueError, "no points|empty|at least|one row per"),
        ("wrong-shape", PTS[:, :2], ValueError, r"shape"),
        ("transposed", PTS.T.copy(), ValueError, "transposed"),
        ("complex", PTS.astype(complex), TypeError, "real|float|numeric|dtype"),
        ("strings", np.array([["a", "b", "c"]] * 8), TypeError, "number|dtype"),
        ("not-an-array", "cloud.ply", TypeError, "array|tensor"),
        ("none", None, TypeError, "array|tensor|None"),
    ]


@pytest.mark.parametrize("label, fn, argname, _min", CASES, ids=[c[0] for c in CASES])
@pytest.mark.parametrize("kind, bad, exc, pattern", _bad_inputs(), ids=[b[0] for b in _bad_inputs()])
def test_bad_points_raise_clear_errors(label, fn, argname, _min, kind, bad, exc, pattern):
    if kind == "not-an-array" and label.startswith(("ICPRegistrator", "FPFHRansacRegistrator")):
        exc, pattern = FileNotFoundError, "does not exist"  # estimators read a str as a file path
    with pytest.raises(exc) as info:
        fn(bad)
    message = str(info.value)
    assert argname in message, f"{label}: message does not name {argname!r}: {message}"
    import re

    assert re.search(pattern, message, re.I), f"{label}: unexpected message for {kind}: {message}"
    assert not OUT.exists() or not any(OUT.iterdir()), f"{label} wrote a file despite bad input"


@pytest.mark.parametrize("label, fn, argname, min_points", [c for c in CASES if c[3] > 1], ids=[c[0] for c in CASES if c[3] > 1])
def test_too_few_points(label, fn, argname, min_points):
    with pytest.raises(ValueError, match=argname):
        fn(PTS[: min_points - 1])


PAIR_CASES = [
    ("radius_neighbors", lambda a, b: ops.radius_neighbors(a, b, 0.5, 8)),
    ("knn", lambda a, b: ops.knn(a, b, 4)),
    ("kabsch", lambda a, b: solvers.kabsch(a, b)),
    ("icp", lambda a, b: solvers.icp(a, b, max_correspondence_distance=0.5)),
]


@pytest.mark.parametrize("label, fn", PAIR_CASES, ids=[c[0] for c in PAIR_CASES])
def test_tensors_on_different_devices(label, fn):
    """A CPU tensor beside one on another device: the 'meta' device stands in when there is no GPU."""
    other = "cuda" if torch.cuda.is_available() else "meta"
    a = torch.from_numpy(PTS)
    b = torch.from_numpy(TGT).to(other)
    with pytest.raises(ValueError, match="device"):
        fn(a, b)
