"""MTPCRRegistrator: the estimator contract, persistence, unit scaling, (unsupervised) training at toy scale."""

from __future__ import annotations

import json

from pathlib import Path

import numpy as np
import pytest

from pcreg.exceptions import NotFittedError
from pcreg.metrics import rotation_error, translation_error
from pcreg.registration import MTPCRRegistrator, load
from pcreg.registration.learned import PRETRAINED, WEIGHTS_NAME, _weights_folder

# Same toy network as tests/training/_toy.py: a thin KPConv-FPN, 400 points, one coarse block.
TOY_BACKBONE = dict(num_stages=4, input_dim=1, init_dim=8, output_dim=16, kernel_size=15, group_norm=4,
                    voxel_size=0.3, radius_multiplier=3.0, sigma_multiplier=2.0, neighbor_limits=[10, 10, 10, 10])
TOY_CONFIG = {"preset": "cpu-small", "backbone": {**TOY_BACKBONE, "max_points": 400},
              "coarse": {"num_blocks": 1, "orders": ["z"]}}
TOY_RECIPE = {"preset": "cpu-small", "epochs": 1, "lr": 1e-3}
VOXEL = 0.025


@pytest.fixture(autouse=True)
def _one_torch_thread():
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)  # busy shared cores: several threads oversubscribe them
    yield
    torch.set_num_threads(before)


def toy(**params) -> MTPCRRegistrator:
    recipe = {**TOY_RECIPE, **params.pop("recipe", {})}
    kw = dict(config=TOY_CONFIG, recipe=recipe, voxel_size=VOXEL, device="cpu", verbose=0, random_state=0)
    kw.update(params)
    return MTPCRRegistrator(**kw)


def weights_of(reg) -> dict:
    return {k: v.detach().clone() for k, v in reg.model_.state_dict().items()}


def same_weights(a: dict, b: dict) -> bool:
    import torch

    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def pairs():
    from pcreg.data import SyntheticScenes

    scenes = SyntheticScenes(3, voxel_size=VOXEL, max_rotation=30.0, image_size=(64, 48), random_state=0)
    return [scenes[i] for i in range(3)]


@pytest.fixture(scope="module")
def fitted(pairs):
    import torch

    torch.set_num_threads(1)
    return toy(recipe={"max_steps_per_epoch": 2, "pretrain_epochs": 0}).fit(pairs)


@pytest.fixture(scope="module")
def saved(fitted, tmp_path_factory):
    return fitted.save(tmp_path_factory.mktemp("reg") / "mtpcr")


def test_clone_and_params():
    from sklearn.base import clone

    reg = toy(recipe={"epochs": 3})
    params = reg.get_params()
    assert params["recipe"]["epochs"] == 3 and params["config"] == TOY_CONFIG and params["voxel_size"] == VOXEL
    twin = clone(reg)
    assert twin is not reg and twin.get_params() == params
    assert twin.set_params(recipe__lr=2e-4, max_time=5.0) is twin and twin.recipe.lr == 2e-4
    assert reg.recipe["lr"] == 1e-3  # the original is untouched
    with pytest.raises(ValueError, match="invalid parameter 'nope'"):
        reg.set_params(nope=1)
    assert "'epochs': 3" in repr(reg)


def test_nested_params_reach_into_the_trees():
    from sklearn.base import clone

    from pcreg.models import MTPCRConfig
    from pcreg.training import TrainingRecipe

    reg = MTPCRRegistrator()  # preset names: expanded to their trees by a nested set_params
    reg.set_params(config__coarse__num_seeds=32, recipe__epochs=2)
    assert isinstance(reg.config, MTPCRConfig) and reg.config.coarse.num_seeds == 32
    assert reg.config.replace(coarse__num_seeds=48) == MTPCRConfig.preset("cpu-small")
    assert reg.recipe == TrainingRecipe.preset("cpu-small", epochs=2)
    deep = reg.get_params()
    assert deep["config__coarse__num_seeds"] == 32 and deep["recipe__epochs"] == 2
    twin = clone(reg)
    assert twin.config is reg.config and twin.get_params() == reg.get_params()
    with pytest.raises(ValueError, match="unknown CoarseConfig field 'bogus'"):
        reg.set_params(config__coarse__bogus=1)
    assert MTPCRRegistrator("3dmatch")._training_recipe() == TrainingRecipe.preset("3dmatch")


def test_a_saved_folder_of_the_flat_format_still_loads(tmp_path):
    """config.json of an earlier release: a flat config dict and the training parameters beside it."""
    import json
    import shutil

    from pcreg.models import MTPCRConfig
    from pcreg.training import TrainingRecipe

    shipped = _weights_folder() / PRETRAINED["cpu-small"]
    (tmp_path / "old").mkdir()
    shutil.copy(shipped / WEIGHTS_NAME, tmp_path / "old" / WEIGHTS_NAME)
    flat = {"angle_k": 3, "backbone": {"__dict__": {"group_norm": 8, "init_dim": 16, "input_dim": 1,
            "kernel_size": 15, "neighbor_limits": [24, 24, 24, 24], "num_stages": 4, "output_dim": 32,
            "radius_multiplier": 3.0, "sigma_multiplier": 2.0, "voxel_size": 0.3}}, "coarse_dim": 64,
            "descriptor_dim": 32, "detector_k": 16, "filter_layers": 2, "filter_sigma": 1.0, "fine_descriptor_dim": 16,
            "group_norm": 8, "hidden_dim": 64, "keypoint_embed_dim": 32, "keypoint_node_radius": 1.3416407864998738,
            "local_matching_radius": 0.75, "loss": "cpu-small", "max_points": 4000, "overlap_threshold": 0.2,
            "pretrain_feat_epochs": 1, "sigma_c": 1.8, "sigma_d": 4.8}
    params = {"augmentation": None, "checkpoint_dir": None, "checkpoint_every": 100, "config": {"__dict__": flat},
              "device": "auto", "epochs": 7, "grad_clip": 0.5, "lr": 5e-05, "lr_gamma": 0.8, "lr_step": 2,
              "max_steps_per_epoch": 768, "max_time": None, "pretrain_epochs": 0, "random_state": 0, "verbose": 0,
              "voxel_size": None, "weight_decay": 0.0001, "weights": None}
    (tmp_path / "old" / "config.json").write_text(json.dumps({"class": "pcreg.registration.learned.MTPCRRegistrator",
                                                              "params": params}))
    reg = load(tmp_path / "old")
    assert reg.config == MTPCRConfig.preset("cpu-small")
    assert reg.recipe == TrainingRecipe(epochs=7, lr=5e-5, lr_gamma=0.8, lr_step=2, max_steps_per_epoch=768,
                                        pretrain_epochs=0, overlap_threshold=0.2, loss="cpu-small")
    back = load(reg.save(tmp_path / "new"))
    assert back.get_params() == reg.get_params()


def test_unfitted_raises(pairs, tmp_path):
    reg = toy()
    with pytest.raises(NotFittedError):
        reg.predict(pairs[0].source, pairs[0].target)
    with pytest.raises(NotFittedError):
        reg.save(tmp_path / "x")
    with pytest.raises(NotFittedError):
        reg.warm_up()
    assert not (tmp_path / "x").exists()


def test_fit_then_predict(fitted, pairs):
    assert len(fitted.history_) == 1 and fitted.history_[0]["steps"] == 2.0
    assert not fitted.model_.training
    p = pairs[0]
    result = fitted.register(p.source, p.target)
    T = result.transformation
    assert T.shape == (4, 4) and T.dtype == np.float64
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)
    assert 0.0 <= result.fitness <= 1.0 and {"preprocess", "network", "total"} <= set(result.info["timings"])
    kc = result.info["keypoint_correspondences"]
    assert kc["source"].shape == kc["target"].shape and kc["weights"].shape == (len(kc["source"]),)
    assert fitted.predict_many(pairs[:2]).shape == (2, 4, 4)
    np.testing.assert_array_equal(fitted.predict(p.source, p.target), T)  # deterministic


def test_clone_of_fitted_is_unfitted(fitted):
    from sklearn.base import clone

    with pytest.raises(NotFittedError):
        clone(fitted).predict(np.zeros((50, 3)), np.zeros((50, 3)))


def test_save_load_round_trip(fitted, saved, pairs):
    assert (saved / WEIGHTS_NAME).is_file() and (saved / "config.json").is_file()
    back = load(saved)
    assert isinstance(back, MTPCRRegistrator) and back.get_params() == fitted.get_params()
    assert same_weights(weights_of(back), weights_of(fitted))
    p = pairs[1]
    np.testing.assert_array_equal(back.predict(p.source, p.target), fitted.predict(p.source, p.target))
    assert isinstance(MTPCRRegistrator.load(saved), MTPCRRegistrator)


@pytest.mark.parametrize("where", ["folder", "file"])
def test_fit_with_weights_and_no_data_just_loads(fitted, saved, where):
    reg = toy(weights=saved if where == "folder" else saved / WEIGHTS_NAME)
    assert reg.fit() is reg and reg.history_ == []
    assert same_weights(weights_of(reg), weights_of(fitted))


def test_fit_needs_data_or_weights(tmp_path):
    with pytest.raises(ValueError, match="fit\\(\\) needs training pairs, or weights="):
        toy().fit()
    with pytest.raises(FileNotFoundError, match="not found"):
        toy(weights=tmp_path / "missing.pt").fit()
    with pytest.raises(TypeError, match="weights must be a path"):
        toy(weights=3).fit()
    with pytest.raises(ValueError, match="pairs is empty"):
        toy().fit([])


def test_weights_of_another_config_raise(saved):
    other = {**TOY_CONFIG, "coarse": {**TOY_CONFIG["coarse"], "coarse_dim": 32}}
    with pytest.raises(ValueError, match="do not fit config"):
        toy(config=other, weights=saved).fit()


def test_from_pretrained_unknown_name():
    with pytest.raises(ValueError, match="unknown pretrained model 'nope'"):
        MTPCRRegistrator.from_pretrained("nope")


def test_from_pretrained_shipped(lidar_pair):
    folder = _weights_folder() / PRETRAINED["cpu-small"]
    if not (folder / WEIGHTS_NAME).is_file():
        with pytest.raises(FileNotFoundError, match="not installed"):
            MTPCRRegistrator.from_pretrained("cpu-small")
        pytest.skip("the shipped cpu-small weights are not in pcreg/weights yet")
    from sklearn.base import clone

    reg = MTPCRRegistrator.from_pretrained("cpu-small", verbose=0, device="cpu")
    from pcreg.models import MTPCRConfig

    assert reg.verbose == 0 and reg.weights == "cpu-small"
    assert reg._model_config() == MTPCRConfig.preset("cpu-small")  # shipped with the full configuration
    assert next(reg.model_.parameters()).device.type == "cpu"
    assert reg.predict(lidar_pair.source, lidar_pair.target).shape == (4, 4)
    assert same_weights(weights_of(clone(reg).fit()), weights_of(reg))  # the clone reloads the shipped weights


def test_from_pretrained_without_a_name_loads_the_recommended_weights():
    from pcreg.registration.learned import RECOMMENDED

    assert RECOMMENDED in PRETRAINED
    if not (_weights_folder() / PRETRAINED[RECOMMENDED] / WEIGHTS_NAME).is_file():
        pytest.skip("the shipped weights are not in pcreg/weights")
    reg = MTPCRRegistrator.from_pretrained(verbose=0)
    assert reg.weights == RECOMMENDED
    assert same_weights(weights_of(reg), weights_of(MTPCRRegistrator.from_pretrained(RECOMMENDED, verbose=0)))


def test_fit_unsupervised_changes_weights(saved, fitted, pairs):
    reg = toy(weights=saved, recipe={"pretrain_epochs": 0})
    assert reg.fit_unsupervised([pairs[0].target, pairs[1].target], num_pairs=1) is reg
    assert len(reg.history_) == 1 and reg.history_[0]["steps"] == 1.0
    assert not same_weights(weights_of(reg), weights_of(fitted))
    assert reg.predict(pairs[2].source, pairs[2].target).shape == (4, 4)


@pytest.mark.parametrize("param, value, exc", [
    ("device", "tpu", ValueError), ("device", 0, ValueError), ("recipe", {"augmentation": "strong"}, ValueError),
    ("voxel_size", -1.0, ValueError), ("voxel_size", "2cm", ValueError), ("recipe", {"epochs": -2}, ValueError),
    ("random_state", -1, ValueError), ("config", "tiny", ValueError), ("config", 3, TypeError),
    ("recipe", 3, TypeError),
])
def test_bad_params_name_themselves(pairs, param, value, exc):
    if param == "recipe":
        reg = toy(recipe=value) if isinstance(value, dict) else toy().set_params(recipe=value)
    else:
        reg = toy(**{param: value})
    match = "preset" if param == "config" and exc is ValueError else (
        f"TrainingRecipe.{next(iter(value))}" if isinstance(value, dict) else param)
    with pytest.raises(exc, match=match):
        reg.fit(pairs)


def test_cuda_device_without_cuda(pairs):
    import torch

    if torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    with pytest.raises(ValueError, match="device='cuda' but CUDA is not available"):
        toy(device="cuda").fit(pairs)


def test_voxel_size_scales_the_units(saved, pairs):
    """Data scaled by 10 with voxel_size scaled by 10: same rotation, 10x translation."""
    p = pairs[2]
    reg = load(saved)
    T = reg.predict(p.source, p.target)
    reg10 = load(saved).set_params(voxel_size=10 * VOXEL)
    T10 = reg10.predict(10 * p.source, 10 * p.target)
    np.testing.assert_allclose(T10[:3, :3], T[:3, :3], atol=1e-5)
    np.testing.assert_allclose(T10[:3, 3], 10 * T[:3, 3], atol=1e-4)


def test_path_parameters_are_saved_as_strings(saved, tmp_path):
    reg = toy(weights=saved, checkpoint_dir=tmp_path / "run").fit()
    back = load(reg.save(tmp_path / "copy"))
    assert back.weights == str(saved) and back.checkpoint_dir == str(tmp_path / "run")
    assert reg.weights == saved  # the estimator's own parameters are untouched


def test_a_pipeline_saves_its_learned_step(fitted, pairs, tmp_path):
    from pcreg.registration import ICPRegistrator, RegistrationPipeline

    pipe = RegistrationPipeline([("mtpcr", fitted), ("icp", ICPRegistrator(voxel_size=0.1))])
    folder = pipe.save(tmp_path / "pipe")
    assert (folder / "step-0" / WEIGHTS_NAME).is_file() and not (folder / "step-1").exists()
    back = load(folder)
    assert isinstance(back, RegistrationPipeline) and same_weights(weights_of(back.named_steps["mtpcr"]),
                                                                   weights_of(fitted))
    p = pairs[0]
    np.testing.assert_array_equal(back.predict(p.source, p.target), pipe.predict(p.source, p.target))
    unfitted = RegistrationPipeline([("mtpcr", toy()), ("icp", ICPRegistrator(voxel_size=0.1))])
    with pytest.raises(NotFittedError):
        unfitted.save(tmp_path / "unfitted")
    assert not (tmp_path / "unfitted").exists()


@pytest.mark.filterwarnings("ignore::pcreg.exceptions.ConvergenceWarning")
def test_voting_over_mtpcr_views_is_deterministic_and_saves_the_weights(fitted, pairs, tmp_path):
    from pcreg.registration import ICPRegistrator, VotingRegistrator

    vote = VotingRegistrator(fitted, ICPRegistrator(voxel_size=2 * VOXEL), axes="z")
    p = pairs[0]
    result = vote.register(p.source, p.target)
    assert [v["name"] for v in result.info["views"]] == ["given", "z+", "z-", "swap"]
    assert result.info["chosen"] in {"given", "z+", "z-", "swap"}
    back = load(vote.save(tmp_path / "vote"))
    assert same_weights(weights_of(back.registrator), weights_of(fitted))
    np.testing.assert_array_equal(back.predict(p.source, p.target), result.transformation)


def test_unreadable_weights_file(tmp_path):
    (tmp_path / "junk.pt").write_bytes(b"not torch")
    with pytest.raises(ValueError, match="not a readable weights file"):
        toy(weights=tmp_path / "junk.pt").fit()


def test_the_shipped_weights_give_the_demo_pose(lidar_pair):
    """The shipped cpu-small network on the bundled pair: RRE 0.31 deg, RTE 5.1 cm.

    Pinned to 1e-6: a change of the CPU kernels' rounding (e.g. float64 sums in the fused ones, or the scan's
    float32 exp) can move the discrete choices of the pipeline and so the pose; re-pin only after checking it
    is still right.
    """
    reg = MTPCRRegistrator.from_pretrained("cpu-small", verbose=0, device="cpu")
    expected = np.array([[9.9997562170029e-01, 6.9704139605165e-03, -3.8911943556741e-04, 4.4112268090248e-01],
                         [-6.9716284051538e-03, 9.9997055530548e-01, -3.2112887129188e-03, 1.3742692768574e-01],
                         [3.6672395071946e-04, 3.2139231916517e-03, 9.9999475479126e-01, -2.8100632131100e-02],
                         [0.0, 0.0, 0.0, 1.0]])
    T = reg.predict(lidar_pair.source, lidar_pair.target)
    assert rotation_error(T, lidar_pair.T_target_source) < 1.0
    assert translation_error(T, lidar_pair.T_target_source) < 0.1
    np.testing.assert_allclose(T, expected, atol=1e-6)


def test_from_upstream_registers_a_pair_with_a_checkpoint_written_by_the_authors_code(tmp_path):
    """The fixture's checkpoint (written by the authors' network) as a fitted Registrator: register, save, load."""
    import json

    from pcreg.models import MTPCRConfig

    data = Path(__file__).resolve().parents[1] / "models" / "data"
    with np.load(data / "upstream_fixture.npz", allow_pickle=False) as z:
        config = MTPCRConfig.from_dict(json.loads(str(z["config_json"]))).replace(inference__pose="ransac")
        points = {side: z[f"pyramid/{side}/points/0"] for side in ("ref", "src")}
    reg = MTPCRRegistrator.from_upstream(data / "upstream_fixture.pth", config, device="cpu", verbose=0)
    assert reg.config is config and reg.config.inference.pose == "ransac"  # the authors' 3DMatch inference
    result = reg.register(points["src"], points["ref"])
    R = result.transformation[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    back = load(reg.save(tmp_path / "authors"))
    np.testing.assert_array_equal(back.predict(points["src"], points["ref"]), result.transformation)
    with pytest.raises(FileNotFoundError, match="no upstream checkpoint"):
        MTPCRRegistrator.from_upstream(tmp_path / "missing.pth.tar")
    with pytest.raises(ValueError, match="not upstream-exact"):
        MTPCRRegistrator.from_upstream(data / "upstream_fixture.pth", "cpu-small")


def test_inference_options_apply_to_a_fitted_registrator_without_a_refit(fitted, pairs):
    p = pairs[0]
    fitted.set_params(config__inference__pose="svd")
    try:
        assert fitted.register(p.source, p.target).transformation.shape == (4, 4)
        assert fitted.model_.config.inference.pose == "svd"
        fitted.set_params(config__fine__k=3)
        with pytest.raises(ValueError, match="outside its inference section"):
            fitted.predict(p.source, p.target)
    finally:
        fitted.set_params(config=TOY_CONFIG)
    assert fitted.model_.config.inference.pose == "svd"  # until the next call syncs it
    fitted.predict(p.source, p.target)
    assert fitted.model_.config.inference.pose == "hypotheses"


def test_the_first_registration_does_not_import_torch_dynamo():
    """pcreg's numba operators bypass torch.library.custom_op's dynamo guard, whose first call imports
    torch._dynamo (about 2 s of a cold start)."""
    import subprocess
    import sys

    code = ("import sys\nfrom pcreg.data import load_lidar_pair\nfrom pcreg.registration import MTPCRRegistrator\n"
            "p = load_lidar_pair()\nMTPCRRegistrator.from_pretrained(verbose=0).register(p.source, p.target)\n"
            "print(sorted(m for m in sys.modules if m.startswith('torch._dynamo')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_warm_up_leaves_the_first_registration_nothing_to_load_and_changes_no_result():
    """In a fresh process: after warm_up(), a registration of a real pair compiles or loads no numba kernel
    (every dispatcher of pcreg already holds the signatures it calls), and its pose is a fresh process's."""
    import subprocess
    import sys

    code = """
import json, sys
from numba.core.registry import CPUDispatcher
from pcreg.data import load_lidar_pair
from pcreg.registration import MTPCRRegistrator

def loaded():
    return sum(len(v.overloads) for m in list(sys.modules.values()) if getattr(m, "__name__", "").startswith("pcreg")
               for v in vars(m).values() if isinstance(v, CPUDispatcher))

p = load_lidar_pair()
reg = MTPCRRegistrator.from_pretrained(verbose=0, voxel_size=0.3)
if sys.argv[1] == "warm":
    assert reg.warm_up() is reg and reg.voxel_size == 0.3
before = loaded()
T = reg.register(p.source, p.target).transformation
print(json.dumps({"before": before, "after": loaded(), "T": T.tolist()}))
"""
    runs = {}
    for mode in ("warm", "cold"):
        out = subprocess.run([sys.executable, "-c", code, mode], capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        runs[mode] = json.loads(out.stdout.strip().splitlines()[-1])
    assert runs["warm"]["before"] > 0 and runs["warm"]["after"] == runs["warm"]["before"]
    assert runs["cold"]["after"] > runs["cold"]["before"]  # the check would see a load
    assert runs["warm"]["T"] == runs["cold"]["T"]
