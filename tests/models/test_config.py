"""The configuration tree: sections, nested parameters, presets, old flat files, one default per option."""

import inspect
import json
from pathlib import Path

import pytest

from pcreg.config import ConfigSection
from pcreg.models import PRESETS, MTPCRConfig
from pcreg.models.config import CoarseConfig, FineConfig, InferenceConfig, KeypointConfig, is_legacy_config, legacy_config
from pcreg.nn.backbone import BackboneConfig, KPConvFPN, build_pyramid
from pcreg.nn.coarse import SpotGuidedCoarseMatching

SHIPPED = Path(__file__).resolve().parents[2] / "pcreg" / "weights" / "cpu-small" / "config.json"


def test_sections_are_immutable_and_replace_returns_a_validated_copy():
    cfg = MTPCRConfig.preset("cpu-small")
    new = cfg.replace(coarse__num_seeds=32, fine__k=4)
    assert (new.coarse.num_seeds, new.fine.k) == (32, 4)
    assert cfg.coarse.num_seeds == 48 and cfg.fine.k == 6  # unchanged
    assert new.backbone is cfg.backbone and new.keypoints is cfg.keypoints  # untouched sections are shared
    with pytest.raises(Exception):
        cfg.coarse.num_seeds = 3  # frozen
    assert hash(cfg) == hash(MTPCRConfig.preset("cpu-small"))


def test_get_params_lists_nested_fields_and_set_params_is_replace():
    cfg = MTPCRConfig.preset("cpu-small")
    params = cfg.get_params()
    assert params["coarse__num_seeds"] == 48 and params["backbone__voxel_size"] == 0.3
    assert params["coarse"] is cfg.coarse
    assert set(cfg.get_params(deep=False)) == {"backbone", "coarse", "keypoints", "fine", "inference"}
    assert cfg.set_params(inference__pose="svd") == cfg.replace(inference__pose="svd")


def test_to_dict_is_json_and_from_dict_inverts_it_for_every_preset():
    for name, cfg in PRESETS.items():
        d = json.loads(json.dumps(cfg.to_dict()))
        assert MTPCRConfig.from_dict(d) == cfg, name


def test_from_dict_with_a_preset_base_and_overrides():
    cfg = MTPCRConfig.from_dict({"preset": "cpu-small", "coarse": {"num_blocks": 1, "orders": ["z"]},
                                 "fine__k": 4})
    assert cfg.coarse.num_blocks == 1 and cfg.coarse.orders == ("z",) and cfg.fine.k == 4
    assert cfg.keypoints == PRESETS["cpu-small"].keypoints
    with pytest.raises(ValueError, match="valid fields"):
        MTPCRConfig.from_dict({"preset": "cpu-small", "coarse": {"bogus": 1}})
    with pytest.raises(ValueError, match="unknown MT-PCR preset"):
        MTPCRConfig.from_dict({"preset": "modelnet"})


def test_the_shipped_flat_config_converts_to_the_cpu_small_tree():
    flat = json.loads(SHIPPED.read_text())["params"]["config"]["__dict__"]
    flat = {k: (v["__dict__"] if isinstance(v, dict) and "__dict__" in v else v) for k, v in flat.items()}
    assert is_legacy_config(flat) and not is_legacy_config(PRESETS["cpu-small"].to_dict())
    tree, recipe = legacy_config(flat)
    assert tree == PRESETS["cpu-small"]
    assert recipe == {"pretrain_epochs": 1, "overlap_threshold": 0.2, "loss": "cpu-small"}
    assert MTPCRConfig.from_dict(flat) == tree


def test_legacy_zero_hypotheses_means_the_single_svd():
    flat = {"backbone": "cpu-small", "pose_hypotheses": 0, "max_points": 4000}
    assert legacy_config(flat)[0].inference.pose == "svd"
    with pytest.raises(ValueError, match="unknown MTPCRConfig field"):
        legacy_config({"backbone": "cpu-small", "hidden_dim": 64, "no_such_field": 1})


def _defaults(fn) -> dict:
    return {k: p.default for k, p in inspect.signature(fn).parameters.items()
            if p.default is not inspect.Parameter.empty}


def test_coarse_section_fields_are_the_module_arguments_with_the_same_defaults():
    module = _defaults(SpotGuidedCoarseMatching.__init__)
    section = CoarseConfig().module_kwargs()
    assert set(section) <= set(module), sorted(set(section) - set(module))
    for name, value in section.items():
        expected = tuple(module[name]) if isinstance(module[name], list) else module[name]
        assert value == expected, f"{name}: section default {value!r}, module default {module[name]!r}"


def test_backbone_section_builds_the_network_and_the_pyramid():
    cfg = PRESETS["cpu-small"].backbone
    assert set(cfg.model_kwargs()) <= set(inspect.signature(KPConvFPN.__init__).parameters)
    assert set(cfg.pyramid_kwargs()) <= set(inspect.signature(build_pyramid).parameters)
    assert isinstance(cfg, ConfigSection) and cfg.replace(voxel_size=0.1).init_radius == pytest.approx(0.3)


@pytest.mark.parametrize("section, field, value, match", [
    (CoarseConfig, "num_heads", 0, "num_heads"),
    (CoarseConfig, "group_norm", 7, "group_norm"),
    (KeypointConfig, "node_radius", -1.0, "node_radius"),
    (KeypointConfig, "detach_filter_inputs", "yes", "detach_filter_inputs"),
    (FineConfig, "svd_eps", -1e-5, "svd_eps"),
    (InferenceConfig, "pose", "best", "pose"),
    (InferenceConfig, "ransac_filter", 0.0, "ransac_filter"),
    (BackboneConfig, "max_points", 8, "max_points"),
])
def test_bad_fields_are_named(section, field, value, match):
    base = PRESETS["cpu-small"].backbone if section is BackboneConfig else section()
    with pytest.raises((ValueError, TypeError), match=match):
        base.replace(**{field: value})


def test_unknown_section_type_is_a_type_error():
    with pytest.raises(TypeError, match="coarse must be a CoarseConfig"):
        MTPCRConfig(PRESETS["cpu-small"].backbone, coarse=3)
    with pytest.raises(ValueError, match="unknown backbone preset"):
        MTPCRConfig("modelnet")


def test_keypoint_and_fine_sections_default_to_their_modules_defaults():
    """Where a section field is a module argument under another name, the defaults still agree."""
    from pcreg.nn.compatibility import CompatibilityGraphFilter
    from pcreg.nn.keypoints import KeypointDetector
    from pcreg.nn.matching import FineMatching, KeypointMatching

    kp, fine = KeypointConfig(), FineConfig()
    pairs = [
        (KeypointDetector, {"embed_dim": "embed_dim", "descriptor_dim": "descriptor_dim", "sigma_bias": "sigma_bias"}),
        (KeypointMatching, {"top_k": "top_k", "top_k_scope": "top_k_scope", "learnable": "learnable",
                            "feature_bias": "feature_bias"}),
        (CompatibilityGraphFilter, {"filter_layers": "num_layers", "filter_bias": "unary_bias",
                                    "detach_filter_inputs": "detach_points",
                                    "filter_sigma_parameter": "sigma_as_parameter"}),
    ]
    for module, names in pairs:
        defaults = _defaults(module.__init__)
        for field, arg in names.items():
            assert getattr(kp, field) == defaults[arg], f"{module.__name__}.{arg} vs KeypointConfig.{field}"
    defaults = _defaults(FineMatching.__init__)
    assert (fine.k, fine.prior_radius_sq) == (defaults["k"], defaults["prior_radius_sq"])


def test_the_authors_presets_differ_from_pcregs_only_in_named_options():
    authors, own = PRESETS["3dmatch"], PRESETS["pcreg-3dmatch"]
    assert authors.backbone.input_voxel_size == 0.02 and authors.voxel_size == 0.02
    assert authors.backbone.voxel_size == own.backbone.voxel_size == 0.025
    assert (authors.coarse.seed_criterion, own.coarse.seed_criterion) == ("below", "above")
    assert (authors.inference.pose, PRESETS["kitti"].inference.pose, own.inference.pose) == ("ransac", "svd",
                                                                                               "hypotheses")
    assert PRESETS["cast-3dmatch"].coarse.block == "geometric" and authors.coarse.block == "hybrid"
    assert PRESETS["cast-3dmatch"].voxel_size == 0.025  # CAST voxelizes its data at the model voxel
    numbers = ("num_blocks", "d_model", "num_heads", "num_seeds", "sigma_c", "spot_k", "coarse_dim")
    assert all(getattr(authors.coarse, n) == getattr(own.coarse, n) for n in numbers)
    from pcreg.training import RECIPES

    assert RECIPES["3dmatch"].epochs == 6 and RECIPES["3dmatch"].lr_step_iterations == 5000
    assert RECIPES["kitti"].epochs == 40 and RECIPES["kitti"].lr_step_iterations is None
