"""Classical Registrators on the real LiDAR pair: FPFHRansacRegistrator (both engines) and ICPRegistrator.

The estimator contract itself (frozen results, input kinds, predict_many/score, ...) is tested in
test_base.py; here: accuracy on a real pair under a large motion, parameters, persistence, determinism,
failure reporting and the messages of bad inputs.
"""

from __future__ import annotations

import json
import warnings

import numba
import numpy as np
import pytest

from pcreg._numba import num_threads
from pcreg.exceptions import ConvergenceWarning
from pcreg.geometry import apply_transform, invert_transform, random_transform
from pcreg.metrics import rotation_error, translation_error
from pcreg.ops import downsample
from pcreg.registration import ICPRegistrator, RegistrationPipeline, load
from pcreg.registration.classical import FPFHRansacRegistrator

sklearn_base = pytest.importorskip("sklearn.base")

VOXEL = 1.0  # metres: about 1.1k points per LiDAR frame after downsampling
ENGINES = ("pcreg", "open3d")


@pytest.fixture(scope="module")
def moved_pair(lidar_pair):
    """The LiDAR pair with its source moved by a large random motion (175 degrees, 20 m)."""
    motion = random_transform(rng=7, max_angle=180.0, max_translation=20.0)
    motion = _with_angle(motion, 175.0)
    source = apply_transform(lidar_pair.source, motion)
    return source, lidar_pair.target, lidar_pair.T_target_source @ invert_transform(motion)


def _with_angle(T, degrees):
    from pcreg.geometry import axis_angle_to_rotation, rotation_to_axis_angle

    axis = rotation_to_axis_angle(T[:3, :3])
    out = T.copy()
    out[:3, :3] = axis_angle_to_rotation(axis / np.linalg.norm(axis) * np.deg2rad(degrees))
    return out


def _errors(T, gt):
    return float(rotation_error(T, gt)), float(translation_error(T, gt))


@pytest.fixture(scope="module")
def results(moved_pair):
    source, target, _ = moved_pair
    return {e: FPFHRansacRegistrator(VOXEL, engine=e, random_state=0).register(source, target) for e in ENGINES}


# -------------------------------------------------------------------------------------------------------
# accuracy on the real pair
# -------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("engine", ENGINES)
def test_fpfh_ransac_recovers_a_large_motion(results, moved_pair, engine):
    res = results[engine]
    rre, rte = _errors(res.transformation, moved_pair[2])
    assert res.converged
    assert rre < 2.0 and rte < 0.3, (rre, rte)
    assert 0.5 < res.fitness <= 1.0 and 0 < res.inlier_rmse < VOXEL
    assert res.info["engine"] == engine and res.info["voxel_size"] == VOXEL
    assert set(res.info["timings"]) == {"downsample", "normals", "features", "matching", "ransac", "icp", "total"}
    assert all(v >= 0 for v in res.info["timings"].values())
    assert res.info["ransac_inliers"] >= 3
    assert np.asarray(res.info["ransac_transformation"]).shape == (4, 4)


@pytest.mark.parametrize("engine", ENGINES)
def test_correspondences_index_the_input_clouds(results, moved_pair, engine):
    source, target, gt = moved_pair
    corr = results[engine].correspondences
    assert corr.dtype == np.int64 and corr.shape[1] == 2 and len(corr) > 100
    assert corr[:, 0].max() < len(source) and corr[:, 1].max() < len(target)
    # representatives are first input points of their voxels: under the truth, pairs lie a few voxels apart
    d = np.linalg.norm(apply_transform(source[corr[:, 0]], gt) - target[corr[:, 1]], axis=1)
    assert np.median(d) < 2 * VOXEL
    _, ids = downsample(source, VOXEL)
    assert np.isin(corr[:, 0], ids).all()


def test_ransac_alone_is_coarser_and_icp_refines(moved_pair):
    source, target, gt = moved_pair
    coarse = FPFHRansacRegistrator(VOXEL, refine=None, random_state=0).register(source, target)
    assert coarse.converged and coarse.info["timings"]["icp"] == 0.0
    rre, rte = _errors(coarse.transformation, gt)
    assert rre < 5.0 and rte < 1.5
    np.testing.assert_array_equal(coarse.transformation, coarse.info["ransac_transformation"])


def test_pipeline_with_icp_fine_step(moved_pair):
    source, target, gt = moved_pair
    pipe = RegistrationPipeline([
        ("coarse", FPFHRansacRegistrator(VOXEL, refine=None, random_state=0)),
        ("fine", ICPRegistrator(voxel_size=0.25, max_correspondence_distance=1.0)),
    ])
    res = pipe.register(source, target)
    rre, rte = _errors(res.transformation, gt)
    assert res.converged and rre < 2.0 and rte < 0.3, (rre, rte)
    assert set(res.info["steps"]) == {"coarse", "fine"}


def test_icp_registrator_on_the_real_pair(lidar_pair):
    res = ICPRegistrator(voxel_size=0.25, max_correspondence_distance=1.0).register(lidar_pair.source,
                                                                                      lidar_pair.target)
    rre, rte = _errors(res.transformation, lidar_pair.T_target_source)
    assert res.converged and rre < 2.0 and rte < 0.3, (rre, rte)
    assert res.correspondences[:, 0].max() < len(lidar_pair.source)


def test_init_is_composed(moved_pair, results):
    source, target, gt = moved_pair
    init = random_transform(rng=11)
    res = FPFHRansacRegistrator(VOXEL, random_state=0).register(apply_transform(source, invert_transform(init)),
                                                                 target, init=init)
    rre, rte = _errors(res.transformation @ invert_transform(init), gt)
    assert rre < 2.0 and rte < 0.3


def test_auto_voxel_size_is_the_default_and_registers(moved_pair):
    from pcreg.ops import estimate_voxel_size

    source, target, gt = moved_pair
    res = FPFHRansacRegistrator(random_state=0).register(source, target)
    assert FPFHRansacRegistrator().voxel_size == "auto"
    assert res.info["voxel_size"] == estimate_voxel_size(source, target)
    rre, rte = _errors(res.transformation, gt)
    assert res.converged and rre < 2.0 and rte < 0.3, (rre, rte)
    # in millimetres, the same registration: the estimate follows the unit
    res_mm = FPFHRansacRegistrator(random_state=0).register(source * 1000, target * 1000)
    assert res_mm.info["voxel_size"] == pytest.approx(1000 * res.info["voxel_size"], rel=0.02)
    rre_mm, _ = _errors(res_mm.transformation, gt)
    assert rre_mm < 2.0


def test_icp_auto_voxel_size_reports_it(moved_pair):
    source, target, gt = moved_pair
    res = ICPRegistrator(voxel_size="auto").register(source, target, init=gt)
    assert res.info["voxel_size"] > 0 and res.converged


@pytest.mark.parametrize("reg, match", [
    (lambda: FPFHRansacRegistrator(voxel_size=None), "voxel_size must be a positive number or 'auto', got None"),
    (lambda: FPFHRansacRegistrator(voxel_size="automatic"), "voxel_size must be a positive number or 'auto', got 'automatic'"),
    (lambda: ICPRegistrator(voxel_size="big"), "voxel_size must be a positive number, 'auto' or None"),
    (lambda: ICPRegistrator(voxel_size=-1.0), "voxel_size"),
])
def test_bad_voxel_size_is_named(reg, match, moved_pair):
    with pytest.raises(ValueError, match=match):
        reg().register(moved_pair[0], moved_pair[1])


# -------------------------------------------------------------------------------------------------------
# determinism and failure
# -------------------------------------------------------------------------------------------------------


def test_deterministic_with_random_state(moved_pair, results):
    source, target, _ = moved_pair
    reg = FPFHRansacRegistrator(VOXEL, random_state=0)
    again = reg.register(source, target)
    np.testing.assert_array_equal(again.transformation, results["pcreg"].transformation)
    np.testing.assert_array_equal(again.correspondences, results["pcreg"].correspondences)
    if numba.config.NUMBA_NUM_THREADS >= 2:
        with num_threads(1):
            single = reg.register(source, target)
        np.testing.assert_array_equal(single.transformation, again.transformation)
        np.testing.assert_array_equal(single.correspondences, again.correspondences)
    other = FPFHRansacRegistrator(VOXEL, refine=None, random_state=5)
    assert other.register(source, target).info["ransac_iterations"] >= 1
    gen = FPFHRansacRegistrator(VOXEL, refine=None, random_state=np.random.default_rng(3))
    assert gen.register(source, target).converged


def test_open3d_engine_seeded(moved_pair):
    source, target, _ = moved_pair
    reg = FPFHRansacRegistrator(VOXEL, engine="open3d", refine=None, random_state=1)
    a, b = reg.register(source, target), reg.register(source, target)
    assert a.converged and b.converged
    assert _errors(a.transformation, b.transformation)[0] < 2.0  # Open3D's parallel RANSAC: close, not bitwise


@pytest.mark.parametrize("engine", ENGINES)
def test_failure_is_reported_not_hidden(engine):
    rng = np.random.default_rng(0)
    source, target = rng.uniform(0, 10, (400, 3)), rng.uniform(0, 10, (400, 3))
    reg = FPFHRansacRegistrator(0.5, engine=engine, distance_threshold=1e-9, max_iterations=2000, random_state=0)
    with pytest.warns(ConvergenceWarning, match="failed.*converged=False.*voxel_size"):
        res = reg.register(source, target)
    assert not res.converged and res.fitness == 0.0 and res.inlier_rmse == np.inf
    np.testing.assert_array_equal(res.transformation, np.eye(4))
    assert res.correspondences.shape == (0, 2)
    init = random_transform(rng=1)
    with pytest.warns(ConvergenceWarning):
        np.testing.assert_allclose(reg.register(source, target, init=init).transformation, init)


def test_too_few_points_after_downsampling():
    pts = np.random.default_rng(0).uniform(0, 1, (100, 3))
    with pytest.raises(ValueError, match="source has only 1 point.*voxel_size=10.*lower voxel_size"):
        FPFHRansacRegistrator(10.0).register(pts, pts)


# -------------------------------------------------------------------------------------------------------
# parameters and persistence
# -------------------------------------------------------------------------------------------------------


def test_clone_and_params():
    reg = FPFHRansacRegistrator(0.3, engine="open3d", mutual=False, refine=None, random_state=4)
    cloned = sklearn_base.clone(reg)
    assert type(cloned) is FPFHRansacRegistrator and cloned is not reg
    assert cloned.get_params() == reg.get_params()
    assert repr(cloned) == ("FPFHRansacRegistrator(engine='open3d', mutual=False, random_state=4, refine=None, "
                            "voxel_size=0.3)")
    params = reg.get_params()
    assert params["voxel_size"] == 0.3 and params["normal_radius"] is None and params["max_iterations"] == 100_000
    assert reg.set_params(voxel_size=0.2, icp_distance=0.1) is reg
    assert (reg.voxel_size, reg.icp_distance) == (0.2, 0.1)
    with pytest.raises(ValueError, match="invalid parameter 'voxel'.*valid parameters are: .*voxel_size"):
        reg.set_params(voxel=1.0)


def test_nested_params_in_a_pipeline():
    pipe = RegistrationPipeline([("coarse", FPFHRansacRegistrator(VOXEL, random_state=0)),
                                 ("fine", ICPRegistrator(voxel_size=0.25))])
    params = pipe.get_params()
    assert params["coarse__voxel_size"] == VOXEL and params["fine__method"] == "point_to_plane"
    pipe.set_params(coarse__engine="open3d", fine__max_iterations=10, coarse__distance_threshold=2.0)
    coarse = pipe.named_steps["coarse"]
    assert coarse.engine == "open3d" and coarse.distance_threshold == 2.0
    assert pipe.named_steps["fine"].max_iterations == 10
    cloned = sklearn_base.clone(pipe)
    assert cloned.get_params()["coarse__engine"] == "open3d"
    assert cloned.named_steps["coarse"] is not coarse


def test_save_load_round_trip(tmp_path, moved_pair, results):
    source, target, _ = moved_pair
    reg = FPFHRansacRegistrator(VOXEL, random_state=0)
    folder = reg.save(tmp_path / "fpfh")
    config = json.loads((folder / "config.json").read_text())
    assert config["class"] == "pcreg.registration.classical.FPFHRansacRegistrator"
    assert config["params"]["voxel_size"] == VOXEL and config["params"]["engine"] == "pcreg"
    loaded = load(folder)
    assert isinstance(loaded, FPFHRansacRegistrator) and loaded.get_params() == reg.get_params()
    np.testing.assert_array_equal(loaded.predict(source, target), results["pcreg"].transformation)

    pipe = RegistrationPipeline([("coarse", FPFHRansacRegistrator(VOXEL, refine=None, random_state=0)),
                                 ("fine", ICPRegistrator(voxel_size=0.5, max_correspondence_distance=1.0))])
    back = load(pipe.save(tmp_path / "pipe"))
    assert back.get_params()["coarse__refine"] is None
    np.testing.assert_array_equal(back.predict(source, target), pipe.predict(source, target))


def test_generator_random_state_cannot_be_saved(tmp_path):
    with pytest.raises(TypeError, match="random_state.*pass an int"):
        FPFHRansacRegistrator(VOXEL, random_state=np.random.default_rng(0)).save(tmp_path / "x")


# -------------------------------------------------------------------------------------------------------
# bad inputs
# -------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "source, init, exc, match",
    [
        (np.zeros((3, 50)), None, ValueError, "source must have shape .*transposed"),
        (np.full((50, 3), np.nan), None, ValueError, "source contains 150 NaN"),
        (np.zeros((0, 3)), None, ValueError, "source has no points"),
        (np.array([["a", "b", "c"]] * 5), None, TypeError, "source must hold numbers"),
        (np.zeros((50, 3), dtype=complex), None, TypeError, "source must be real-valued"),
        (None, 2.0 * np.eye(4), ValueError, "init must be a rigid transform"),
        (None, np.diag([1.0, 1, -1, 1]), ValueError, "init must be a rigid transform.*reflection"),
    ],
)
def test_register_bad_inputs(lidar_pair, source, init, exc, match):
    reg = FPFHRansacRegistrator(VOXEL)
    with pytest.raises(exc, match=match):
        reg.register(lidar_pair.source if source is None else source, lidar_pair.target, init=init)


@pytest.mark.parametrize(
    "params, exc, match",
    [
        ({"engine": "sklearn"}, ValueError, "engine must be one of 'pcreg', 'open3d'; got 'sklearn'"),
        ({"voxel_size": -0.1}, ValueError, "voxel_size must be > 0"),
        ({"voxel_size": "1"}, ValueError, "voxel_size must be a positive number or 'auto', got '1'"),
        ({"refine": "gicp"}, ValueError, "refine must be one of 'icp', None; got 'gicp'"),
        ({"feature_radius": 0.0}, ValueError, "feature_radius must be > 0"),
        ({"normal_radius": -1.0}, ValueError, "normal_radius must be > 0"),
        ({"distance_threshold": np.inf}, ValueError, "distance_threshold must be finite"),
        ({"icp_distance": -2.0}, ValueError, "icp_distance must be > 0"),
        ({"normal_max_nn": 2}, ValueError, "normal_max_nn must be >= 3"),
        ({"feature_max_nn": 1.5}, TypeError, "feature_max_nn must be an integer"),
        ({"mutual": 1}, TypeError, "mutual must be True or False"),
        ({"max_iterations": 0}, ValueError, "max_iterations must be >= 1"),
        ({"confidence": 1.5}, ValueError, "confidence must be <= 1"),
        ({"edge_length_ratio": 0.0}, ValueError, "edge_length_ratio must be > 0"),
        ({"icp_max_iterations": 0}, ValueError, "icp_max_iterations must be >= 1"),
        ({"random_state": -1}, ValueError, "random_state must be a non-negative integer"),
        ({"random_state": "seed"}, TypeError, "random_state must be None"),
        ({"verbose": -1}, ValueError, "verbose must be >= 0"),
        ({"match_filter": 3}, TypeError, "match_filter must be None, a shipped filter name or a folder"),
        ({"match_filter": "fpfh-filter", "engine": "open3d"}, ValueError, "match_filter runs with pcreg's RANSAC"),
    ],
)
def test_bad_parameters(lidar_pair, params, exc, match):
    reg = FPFHRansacRegistrator(**{"voxel_size": VOXEL, **params})  # __init__ stores them as given
    assert all(getattr(reg, k) is v for k, v in params.items())
    with pytest.raises(exc, match=match):
        reg.fit()
    with pytest.raises(exc, match=match):
        reg.register(lidar_pair.source, lidar_pair.target)


def test_match_filter_option_registers_a_large_motion(moved_pair, results):
    source, target, gt = moved_pair
    reg = FPFHRansacRegistrator(VOXEL, match_filter="fpfh-filter", random_state=0)
    res = reg.register(source, target)
    rre, rte = _errors(res.transformation, gt)
    assert res.converged and rre < 2.0 and rte < 0.5
    info = res.info
    assert info["num_candidates"] <= 1000 and 20 <= info["num_matches"] <= info["num_candidates"]
    assert not info["mutual_applied"]
    again = FPFHRansacRegistrator(VOXEL, match_filter="fpfh-filter", random_state=0).register(source, target)
    assert np.array_equal(again.transformation, res.transformation)


def test_match_filter_folder_missing_is_named(tmp_path, lidar_pair):
    reg = FPFHRansacRegistrator(VOXEL, match_filter=str(tmp_path / "nowhere"))
    with pytest.raises(FileNotFoundError, match="neither a shipped name"):
        reg.register(lidar_pair.source, lidar_pair.target)


def test_icp_registrator_bad_method_lists_the_valid_ones():
    with pytest.raises(ValueError, match="method must be one of 'point_to_plane', 'point_to_point'; got 'p2p'"):
        ICPRegistrator(voxel_size=1.0, method="p2p").fit()
    with pytest.raises(ValueError, match="voxel_size must be > 0"):
        ICPRegistrator(voxel_size=-1.0).fit()


def test_inputs_of_every_kind(moved_pair, results):
    import open3d as o3d
    import torch

    source, target, _ = moved_pair
    reg = FPFHRansacRegistrator(VOXEL, random_state=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        T_torch = reg.predict(torch.from_numpy(source), torch.from_numpy(target))
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source))
        T_o3d = reg.predict(cloud, target)
    np.testing.assert_array_equal(T_torch, results["pcreg"].transformation)
    np.testing.assert_array_equal(T_o3d, results["pcreg"].transformation)


def test_benchmark_quick_smoke_run(capsys):
    import importlib.util
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    spec = importlib.util.spec_from_file_location("bench_classical", root / "benchmarks" / "bench_classical.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    if not all((bench.DATA / bench.SCANS[name]).is_file() for name in bench.QUICK_SCANS):
        pytest.skip(f"the real scans are not in {bench.DATA} (set PCREG_DATA)")
    report = root / "docs" / "benchmarks" / "classical.md"
    before = report.read_text() if report.is_file() else None
    body = bench.main(["--quick"])
    assert "| pcreg | 6 |" in body and "| Open3D | 6 |" in body and "| icp |" in body
    assert (report.read_text() if report.is_file() else None) == before  # --quick never rewrites the report


def test_describe_is_the_front_end_of_register(lidar_pair):
    """describe: the downsampled points, normals and FPFH that register matches, at a given or automatic voxel."""
    from pcreg.features import compute_fpfh

    reg = FPFHRansacRegistrator(voxel_size=VOXEL, normal_max_nn=20, feature_max_nn=50)
    d = reg.describe(lidar_pair.source)
    points, ids = downsample(lidar_pair.source, VOXEL)
    assert d.voxel_size == VOXEL and np.array_equal(d.points, points) and np.array_equal(d.indices, ids)
    cell = np.floor((np.asarray(lidar_pair.source)[d.indices] - np.asarray(lidar_pair.source).min(0)) / VOXEL)
    assert len(np.unique(cell, axis=0)) == len(d.points)  # one representative input point per voxel
    assert np.allclose(np.linalg.norm(d.normals, axis=1), 1.0)
    ref = compute_fpfh(points, radius=5.0 * VOXEL, max_nn=50, normal_radius=2.0 * VOXEL, normal_max_nn=20)
    assert np.array_equal(d.features, ref)  # the registrator's radii: 2 and 5 voxels
    coarse = reg.describe(lidar_pair.source, voxel_size=2 * VOXEL)  # the argument wins over the parameter
    assert coarse.voxel_size == 2 * VOXEL and len(coarse.points) < len(d.points)
    auto = FPFHRansacRegistrator().describe(lidar_pair.source)  # default "auto": the cloud's own estimate
    assert auto.voxel_size > 0 and auto.features.shape == (len(auto.points), 33)


def test_describe_bad_inputs():
    reg = FPFHRansacRegistrator(voxel_size=0.5)
    with pytest.raises(ValueError, match="voxel_size"):
        reg.describe(np.random.default_rng(0).random((100, 3)), voxel_size=-1.0)
    with pytest.raises(ValueError, match="cloud"):
        reg.describe(np.zeros((10, 2)))
    with pytest.raises(ValueError, match="cloud has only 1 point"):
        reg.describe(np.random.default_rng(0).random((50, 3)) * 0.01)
