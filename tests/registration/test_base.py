"""The estimator contract every Registrator follows (scikit-learn style), on ICPRegistrator and a toy."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from pcreg._numba import num_threads
from pcreg.exceptions import NotFittedError
from pcreg.geometry import apply_transform, random_transform
from pcreg.registration import (
    BaseRegistrator,
    ICPRegistrator,
    RegistrationPipeline,
    RegistrationResult,
    as_points,
    load,
)

sklearn_base = pytest.importorskip("sklearn.base")


class ShiftRegistrator(BaseRegistrator):
    """A toy learned method: learns the mean translation of its training pairs."""

    _requires_fit = True

    def __init__(self, *, scale: float = 1.0, verbose: int = 0):
        self.scale = scale
        self.verbose = verbose

    def _validate_params(self):
        if self.scale <= 0:
            raise ValueError(f"scale must be > 0, got {self.scale}")

    def _fit(self, pairs):
        ts = [p.T_target_source[:3, 3] for p in pairs]
        self.shift_ = self.scale * np.mean(ts, axis=0)

    def _register(self, source, target, init):
        T = np.eye(4)
        T[:3, 3] = self.shift_
        return RegistrationResult(T, fitness=1.0, inlier_rmse=0.0, info={"timings": {"shift": 0.0}})

    def _save_state(self, folder):
        np.save(folder / "shift.npy", self.shift_)

    def _load_state(self, folder):
        self.shift_ = np.load(folder / "shift.npy", allow_pickle=False)


@pytest.fixture(scope="module")
def small_pair(lidar_pair):
    from pcreg.data import RegistrationPair
    from pcreg.ops import grid_subsample

    return RegistrationPair(grid_subsample(lidar_pair.source, 0.3).points, grid_subsample(lidar_pair.target, 0.3).points,
                            lidar_pair.T_target_source, name="small")


def _registrators():
    return [
        ICPRegistrator(voxel_size=0.5, max_iterations=30),
        ShiftRegistrator(scale=2.0),
        RegistrationPipeline([("a", ICPRegistrator(voxel_size=0.5)), ("b", ICPRegistrator(max_correspondence_distance=0.3))]),
    ]


@pytest.mark.parametrize("reg", _registrators(), ids=lambda r: type(r).__name__)
def test_sklearn_clone_and_params(reg):
    cloned = sklearn_base.clone(reg)
    assert type(cloned) is type(reg) and cloned is not reg
    assert repr(cloned) == repr(reg)
    shallow = reg.get_params(deep=False)
    assert set(shallow) == set(type(reg)._get_param_names()) or isinstance(reg, RegistrationPipeline)
    assert reg.set_params(**shallow) is reg


def test_init_stores_parameters_as_given():
    reg = ICPRegistrator(voxel_size=-1.0, method="nonsense")  # no validation in __init__
    assert reg.voxel_size == -1.0 and reg.method == "nonsense"
    with pytest.raises(ValueError, match="voxel_size must be > 0"):
        reg.fit()
    with pytest.raises(ValueError, match="method must be one of 'point_to_plane', 'point_to_point'; got 'nonsense'"):
        reg.set_params(voxel_size=0.1).fit()


def test_set_params_nested_and_unknown():
    pipe = RegistrationPipeline([("coarse", ICPRegistrator(voxel_size=0.5)), ("fine", ICPRegistrator(voxel_size=0.1))])
    pipe.set_params(fine__max_iterations=7, coarse__method="point_to_point")
    assert pipe.named_steps["fine"].max_iterations == 7
    assert pipe.get_params()["coarse__method"] == "point_to_point"
    with pytest.raises(ValueError, match="invalid parameter 'voxel' for ICPRegistrator; valid parameters are: .*voxel_size"):
        ICPRegistrator().set_params(voxel=1.0)
    with pytest.raises(ValueError, match="invalid parameter 'nope'"):
        pipe.set_params(fine__nope=1)
    replacement = ICPRegistrator(voxel_size=0.2)
    pipe.set_params(fine=replacement)
    assert pipe.named_steps["fine"] is replacement


def test_not_fitted_error_and_fit_returns_self(small_pair):
    reg = ShiftRegistrator()
    with pytest.raises(NotFittedError, match="not fitted yet"):
        reg.predict(small_pair.source, small_pair.target)
    assert issubclass(NotFittedError, ValueError) and issubclass(NotFittedError, AttributeError)
    assert reg.fit([small_pair]) is reg
    np.testing.assert_allclose(reg.predict(small_pair.source, small_pair.target)[:3, 3], small_pair.T_target_source[:3, 3])
    assert ICPRegistrator(voxel_size=0.5).fit() is not None  # classical: fit only validates


def test_register_result_is_frozen_and_timed(small_pair):
    result = ICPRegistrator(voxel_size=0.5, max_correspondence_distance=1.0).register(small_pair.source, small_pair.target)
    assert result.transformation.dtype == np.float64 and result.transformation.shape == (4, 4)
    with pytest.raises(dataclasses.FrozenInstanceError):
        result.fitness = 0.0
    with pytest.raises(ValueError):
        result.transformation[0, 0] = 2.0
    with pytest.raises(TypeError):
        result.info["x"] = 1
    assert {"downsample", "icp", "total"} <= set(result.info["timings"])
    assert result.correspondences.dtype == np.int64 and result.correspondences.shape[1] == 2
    assert result.correspondences[:, 0].max() < len(small_pair.source)
    assert 0 < result.fitness <= 1


def test_inputs_numpy_torch_open3d_and_path(small_pair, tmp_path):
    import open3d as o3d

    reg = ICPRegistrator(voxel_size=0.5, max_correspondence_distance=1.0)
    expected = reg.predict(small_pair.source, small_pair.target)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(small_pair.target))
    np.save(tmp_path / "source.npy", small_pair.source)
    for src, tgt in [
        (torch.from_numpy(small_pair.source).float(), pc),
        (tmp_path / "source.npy", small_pair.target.tolist()),
    ]:
        np.testing.assert_allclose(reg.predict(src, tgt), expected, atol=1e-4)


def test_predict_many_and_score(small_pair):
    reg = ICPRegistrator(voxel_size=0.5, max_correspondence_distance=1.0, verbose=1)
    Ts = reg.predict_many([small_pair, (small_pair.source, small_pair.target)])
    assert Ts.shape == (2, 4, 4)
    np.testing.assert_allclose(Ts[0], Ts[1])
    assert reg.score([small_pair]) == 1.0
    assert reg.score([small_pair], rre_threshold=1e-6, rte_threshold=1e-6) == 0.0
    assert reg.score([small_pair], protocol="kitti") == 1.0
    assert reg.score([small_pair], rre_threshold=1e-6) == 0.0  # only a rotation condition
    assert reg.score([small_pair], protocol="kitti", rte_threshold=1e-6) == 0.0  # a protocol, one threshold tightened
    with pytest.raises(ValueError, match=r"pairs\[0\] has no ground truth"):
        reg.score([(small_pair.source, small_pair.target)])
    with pytest.raises(TypeError, match=r"pairs\[0\] must be a RegistrationPair"):
        reg.predict_many([small_pair.source])


def test_equivariance_of_a_registrator(small_pair):
    """Moving the source by A changes the estimate to T A^-1 (up to the solver's tolerance)."""
    reg = ICPRegistrator(voxel_size=0.5, max_correspondence_distance=1.0)
    A = random_transform(np.random.default_rng(3), max_angle=2.0, max_translation=0.1)
    T = reg.predict(small_pair.source, small_pair.target)
    T_moved = reg.predict(apply_transform(small_pair.source, A), small_pair.target, )
    from pcreg.metrics import rotation_error, translation_error

    assert rotation_error(T_moved @ A, T) < 0.5 and translation_error(T_moved @ A, T) < 0.1


@pytest.mark.parametrize("reg", _registrators(), ids=lambda r: type(r).__name__)
def test_save_load_round_trip(reg, small_pair, tmp_path):
    if reg._requires_fit:
        reg.fit([small_pair])
    folder = reg.save(tmp_path / "model")
    config = json.loads((folder / "config.json").read_text())
    assert config["class"] == f"{type(reg).__module__}.{type(reg).__qualname__}" and "pcreg_version" in config
    loaded = load(folder)
    assert repr(loaded) == repr(reg)
    np.testing.assert_allclose(loaded.predict(small_pair.source, small_pair.target),
                               reg.predict(small_pair.source, small_pair.target), atol=1e-9)
    reg.save(folder)  # overwriting an existing folder is atomic and works
    assert type(reg).load(folder).get_params(deep=False).keys() == reg.get_params(deep=False).keys()


def test_load_refuses_foreign_classes_and_bad_folders(tmp_path):
    (tmp_path / "evil").mkdir()
    (tmp_path / "evil" / "config.json").write_text(json.dumps({"class": "os.system", "params": {}}))
    with pytest.raises(ValueError, match="not a registered Registrator"):
        load(tmp_path / "evil")
    (tmp_path / "evil" / "config.json").write_text(json.dumps({"class": "pcreg.geometry.compose", "params": {}}))
    with pytest.raises(ValueError, match="not a pcreg Registrator"):
        load(tmp_path / "evil")
    with pytest.raises(FileNotFoundError, match="has no config.json"):
        load(tmp_path / "nothing")
    ICPRegistrator(voxel_size=0.1).save(tmp_path / "icp")
    with pytest.raises(TypeError, match="holds a ICPRegistrator, not a RegistrationPipeline"):
        RegistrationPipeline.load(tmp_path / "icp")
    with pytest.raises(TypeError, match="cannot be saved to config.json"):
        ICPRegistrator(voxel_size=np.random.default_rng(0)).save(tmp_path / "bad")


@pytest.mark.parametrize(
    "source, init, exc, match",
    [
        (np.zeros((3, 50)), None, ValueError, "source must have shape .*transposed"),
        (np.full((50, 3), np.nan), None, ValueError, "source contains 150 NaN"),
        (np.zeros((0, 3)), None, ValueError, "source has no points"),
        (np.zeros((50, 3), dtype=complex), None, TypeError, "source must be real-valued"),
        ("missing.ply", None, FileNotFoundError, "does not exist"),
        (object(), None, TypeError, "source"),
        (None, np.diag([1.0, 1, -1, 1]), ValueError, "init must be a rigid transform.*reflection"),
        (None, np.eye(3), ValueError, r"init must have shape \(4, 4\)"),
    ],
)
def test_register_bad_inputs(small_pair, source, init, exc, match):
    reg = ICPRegistrator(voxel_size=0.5)
    with pytest.raises(exc, match=match):
        reg.register(small_pair.source if source is None else source, small_pair.target, init=init)


def test_pipeline_validation():
    with pytest.raises(ValueError, match="non-empty list"):
        RegistrationPipeline([]).fit()
    with pytest.raises(TypeError, match=r"steps\[0\] \('x'\) must hold a pcreg Registrator"):
        RegistrationPipeline([("x", 3)]).fit()
    with pytest.raises(ValueError, match="unique"):
        RegistrationPipeline([("x", ICPRegistrator(voxel_size=1.0)), ("x", ICPRegistrator(voxel_size=1.0))]).fit()
    with pytest.raises(ValueError, match="must not contain '__'"):
        RegistrationPipeline([("a__b", ICPRegistrator(voxel_size=1.0))]).fit()


def test_pipeline_passes_each_result_on(small_pair):
    pipe = RegistrationPipeline([("coarse", ICPRegistrator(voxel_size=0.6, max_correspondence_distance=1.5)),
                                 ("fine", ICPRegistrator(voxel_size=0.3))])
    result = pipe.register(small_pair.source, small_pair.target)
    assert set(result.info["steps"]) == {"coarse", "fine"}
    assert {"coarse", "fine", "total"} <= set(result.info["timings"])
    fine_alone = ICPRegistrator(voxel_size=0.3).register(
        small_pair.source, small_pair.target, init=result.info["steps"]["coarse"].transformation)
    np.testing.assert_allclose(result.transformation, fine_alone.transformation, atol=1e-12)


def test_as_points_messages():
    with pytest.raises(ValueError, match="cloud has only 2 point"):
        as_points(np.zeros((2, 3)), "cloud", min_points=3)


@pytest.mark.filterwarnings("ignore::pcreg.exceptions.ConvergenceWarning")
def test_predict_many_on_two_processes_equals_the_loop(lidar_pair):
    import numba

    from pcreg.data import ScanPairs
    from pcreg.registration import FPFHRansacRegistrator

    pairs = list(ScanPairs(lidar_pair.target[::4], num_pairs=3, random_state=0))
    reg = FPFHRansacRegistrator(voxel_size=0.4, random_state=0)
    with num_threads(1):  # the workers run on one thread
        loop = reg.predict_many(pairs)
    np.testing.assert_array_equal(reg.predict_many(pairs, n_jobs=2), loop)
    assert numba.get_num_threads() >= 1  # this process's threads are untouched


def test_the_workers_forkserver_preload_starts_no_thread():
    """The forkserver imports ``_forkserver`` before forking every worker: it must leave numba's threading
    layer unlaunched (a fork after OpenMP threads start can hang) and its CPU target set up."""
    import subprocess
    import sys

    probe = ("import numba.core.registry as r, numba.np.ufunc.parallel as p\n"
             "before = '_toplevel_target_context' in vars(r.cpu_target)\n"
             "import pcreg.registration._forkserver\n"
             "print(before, '_toplevel_target_context' in vars(r.cpu_target), p._is_initialized)")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "True", "False"]  # target: not set up, then set up; no threads


@pytest.mark.parametrize("n_jobs, match", [(0, "n_jobs must be None, -1"), (-2, "n_jobs must be None, -1"),
                                           (1.5, "n_jobs must be None, -1"), (True, "n_jobs must be None, -1")])
def test_predict_many_bad_n_jobs(small_pair, n_jobs, match):
    with pytest.raises(ValueError, match=match):
        ICPRegistrator(voxel_size=0.1).predict_many([small_pair], n_jobs=n_jobs)


def test_predict_many_in_parallel_refuses_a_generator_seed(small_pair):
    from pcreg.registration import FPFHRansacRegistrator

    reg = FPFHRansacRegistrator(voxel_size=0.1, random_state=np.random.default_rng(0))
    with pytest.raises(ValueError, match="random_state is a numpy Generator"):
        reg.predict_many([small_pair, small_pair], n_jobs=2)
