"""MT-PCR assembled: shapes of every intermediate, ablation switches, config round trip, a few training steps."""

import json

import numpy as np
import pytest
import torch

from pcreg.data import load_lidar_pair
from pcreg.geometry import apply_transform, random_transform
from pcreg.models import PRESETS, MTPCR, MTPCRConfig, MTPCRInputs, MTPCROutput
from pcreg.models.config import KEYPOINT_NODE_RADIUS_3DMATCH, KEYPOINT_NODE_RADIUS_KITTI

SMALL = dict(backbone__max_points=1500, coarse__num_blocks=2, coarse__orders=("z", "z"))


def _toy_pair(seed=0, n=2500, scale=20.0):
    """A LiDAR-scale cloud (ground, walls, boxes) and its rigidly moved copy with fresh sampling."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-scale, scale, (n, 2)), rng.normal(0, 0.02, n)]
    wall = np.c_[rng.uniform(-scale, scale, n // 2), np.full(n // 2, scale * 0.6), rng.uniform(0, 5, n // 2)]
    box = rng.uniform([-4, -4, 0], [3, 2, 3], (n // 2, 3))
    pts = np.concatenate([ground, wall, box])
    T = random_transform(max_angle=20.0, max_translation=2.0, rng=seed)
    src = pts[rng.permutation(len(pts))[: int(0.9 * len(pts))]]
    tgt = apply_transform(pts[rng.permutation(len(pts))[: int(0.9 * len(pts))]], T)
    return src, tgt, T


@pytest.fixture(scope="module")
def lidar_output():
    torch.manual_seed(0)
    pair = load_lidar_pair()
    model = MTPCR(MTPCRConfig.preset("cpu-small", backbone__max_points=3000)).eval()
    with torch.no_grad():
        inputs = model.preprocess(pair.source, pair.target)
        return inputs, model(inputs)


def test_forward_on_the_lidar_pair_returns_every_intermediate(lidar_output):
    inputs, out = lidar_output
    assert isinstance(inputs, MTPCRInputs) and isinstance(out, MTPCROutput)
    n, m = len(out.target_nodes), len(out.source_nodes)
    assert out.transform.shape == (4, 4) and out.initial_transform.shape == (4, 4)
    R = out.transform[:3, :3].double()
    assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-5)
    assert abs(float(torch.linalg.det(R)) - 1) < 1e-5
    assert out.coarse_scores.shape == (n, m)
    assert len(out.spot_scores) == 3 and all(s.shape == (n, m) for s in out.spot_scores)
    assert out.target_compatibility.shape == (n, 3) and out.source_compatibility.shape == (m, 3)
    assert out.target_overlap.shape == (n,) and out.source_overlap.shape == (m,)
    c = out.coarse_correspondences
    assert c.dtype == torch.long and c.ndim == 2 and c.shape[1] == 2 and c.shape[0] > 0
    assert int(c[:, 0].max()) < n and int(c[:, 1].max()) < m
    assert len(set(c[:, 0].tolist())) == len(c)  # mutual nearest: one partner each
    assert out.target_keypoints.shape == (n, 3) and out.target_sigma.shape == (n,)
    assert bool((out.target_sigma > 0).all()) and bool((out.source_sigma > 0).all())
    assert out.source_descriptors.shape[0] == m
    k = len(out.keypoint_indices)
    p = out.candidate_points.shape[1]
    assert out.anchor_points.shape == (k, 3) and out.candidate_points.shape == (k, p, 3)
    assert out.candidate_mask.shape == (k, p) and out.matching_logits.shape == (k, p)
    assert out.virtual_points.shape == (k, 3) and out.inlier_weights.shape == (k,)
    assert bool(((out.inlier_weights > 0) & (out.inlier_weights < 1)).all())
    d = len(out.dense_source)
    assert out.dense_target.shape == (d, 3) and out.dense_weights.shape == (d,)
    assert torch.equal(out.dense_source, out.source_dense)
    for name in ("transform", "coarse_scores", "target_keypoints", "virtual_points", "dense_target"):
        assert torch.isfinite(getattr(out, name)).all(), name
    # levels are nested: nodes are coarser than the dense points, superpoints coarser still
    assert len(out.target_superpoints) < n < len(out.target_dense)
    assert inputs.target_nodes.shape == (n, 3)


def test_virtual_points_lie_in_the_hull_of_their_candidates(lidar_output):
    _, out = lidar_output
    lo = out.candidate_points.min(1).values - 1e-4
    hi = out.candidate_points.max(1).values + 1e-4
    assert bool(((out.virtual_points >= lo) & (out.virtual_points <= hi)).all())


def test_forward_is_deterministic():
    src, tgt, _ = _toy_pair()
    torch.manual_seed(1)
    model = MTPCR(MTPCRConfig.preset("cpu-small", **SMALL)).eval()
    with torch.no_grad():
        a = model(model.preprocess(src, tgt))
        b = model(model.preprocess(src, tgt))
    assert torch.equal(a.transform, b.transform)
    assert torch.equal(a.coarse_correspondences, b.coarse_correspondences)


@pytest.mark.parametrize("changes", [
    dict(coarse__block="hybrid", coarse__cross_attention="linear"),
    dict(coarse__block="mamba"),
    dict(coarse__block="transformer"),
    dict(coarse__block="geometric"),
    dict(coarse__orders=("hilbert", "xyz")),
    dict(coarse__orders=("z-trans", "hilbert-trans"), coarse__order_indicator=True),
    dict(coarse__depth=10, coarse__grid_size=None),
    dict(coarse__seed_criterion="below", coarse__use_overlap_head=False),
    dict(inference__pose="svd", keypoints__detach_filter_inputs=True),
    dict(inference__pose="ransac", fine__compose="refine", fine__svd_eps=1e-5),
])
def test_ablation_switches_build_and_run(changes):
    src, tgt, _ = _toy_pair(seed=2, n=1500)
    torch.manual_seed(0)
    model = MTPCR(MTPCRConfig.preset("cpu-small", **{**SMALL, "backbone__max_points": 1000, **changes})).eval()
    with torch.no_grad():
        out = model(model.preprocess(src, tgt))
    assert out.transform.shape == (4, 4) and torch.isfinite(out.transform).all()
    assert (out.target_overlap is None) == (not model.config.coarse.use_overlap_head)


def test_order_indicator_and_orders_reach_the_mamba_layers():
    model = MTPCR(MTPCRConfig.preset("cpu-small", coarse__orders=("z", "hilbert", "xyz"),
                                   coarse__order_indicator=True))
    encoders = [blk.self_stage for blk in model.coarse.superpoint_stack.blocks]
    assert [e.orders for e in encoders] == [("z",), ("hilbert",), ("xyz",)]
    assert all(e.order_indicator for e in encoders)
    plain = MTPCR("cpu-small")
    assert not any(b.self_stage.order_indicator for b in plain.coarse.superpoint_stack.blocks)


def test_presets_match_the_method():
    d3, kitti = PRESETS["pcreg-3dmatch"], PRESETS["pcreg-kitti"]
    assert d3.backbone.voxel_size == 0.025 and kitti.backbone.voxel_size == 0.3
    assert d3.keypoints.node_radius == pytest.approx(0.316, abs=1e-3) == KEYPOINT_NODE_RADIUS_3DMATCH
    assert kitti.keypoints.node_radius == pytest.approx(1.342, abs=1e-3) == KEYPOINT_NODE_RADIUS_KITTI
    assert (d3.coarse.sigma_c, kitti.coarse.sigma_c, d3.keypoints.patch_k, kitti.keypoints.patch_k) == (0.15, 1.8, 16, 24)
    assert (d3.fine.local_matching_radius, kitti.fine.local_matching_radius) == (0.15, 0.75)
    assert d3.coarse.use_overlap_head and not kitti.coarse.use_overlap_head
    c = d3.coarse
    assert c.orders == ("z", "z", "z") and not c.order_indicator and c.block == "hybrid"
    assert (c.d_model, c.num_heads, c.num_blocks, c.num_seeds, c.spot_k) == (128, 4, 3, 48, 12)


def test_full_size_presets_build():
    for name in ("pcreg-3dmatch", "pcreg-kitti"):
        model = MTPCR(name)
        assert model.backbone.widths[-1] == (1024 if name == "pcreg-3dmatch" else 2048)


def test_config_json_round_trip():
    cfg = MTPCRConfig.preset("cpu-small", coarse__orders=("z", "hilbert", "z"))
    again = MTPCRConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg


@pytest.mark.parametrize("changes, match", [
    (dict(coarse__block="attention"), "block"),
    (dict(coarse__orders=("zz",)), "orders"),
    (dict(coarse__cross_attention="sparse"), "cross_attention"),
    (dict(coarse__d_model=30), "num_heads"),
    (dict(fine__local_matching_radius=0.0), "local_matching_radius"),
    (dict(coarse__seed_criterion="middle"), "seed_criterion"),
    (dict(backbone__max_points=3), "max_points"),
    (dict(inference__num_hypotheses=0), "num_hypotheses"),
    (dict(inference__hypothesis_neighbors=2), "hypothesis_neighbors"),
    (dict(inference__pose="icp"), "pose"),
    (dict(fine__compose="after"), "compose"),
    (dict(bogus=1), "bogus"),
    (dict(coarse__bogus=1), "bogus"),
])
def test_bad_configs_name_the_field(changes, match):
    with pytest.raises(ValueError, match=match):
        MTPCRConfig.preset("cpu-small", **changes)


@pytest.mark.parametrize("field", ["order_indicator", "use_overlap_head"])
def test_config_flags_must_be_bool(field):
    with pytest.raises(TypeError, match=f"{field} must be True or False"):
        MTPCRConfig.preset("cpu-small", **{f"coarse__{field}": "no"})
    assert getattr(MTPCRConfig.preset("cpu-small", **{f"coarse__{field}": np.bool_(False)}).coarse, field) is False


def test_bad_inputs():
    model = MTPCR(MTPCRConfig.preset("cpu-small", **SMALL))
    with pytest.raises(ValueError, match="unknown MT-PCR preset"):
        MTPCR("modelnet")
    with pytest.raises(TypeError, match="preprocess"):
        model((np.zeros((10, 3)), np.zeros((10, 3))))
    with pytest.raises(ValueError, match="source"):
        model.preprocess(np.full((100, 3), np.nan), np.zeros((100, 3)))
    with pytest.raises(ValueError, match="too small"):
        model.preprocess(np.random.default_rng(0).uniform(0, 0.5, (100, 3)), np.random.default_rng(1).uniform(0, 0.5, (100, 3)))
    src, tgt, _ = _toy_pair(n=1500)
    inputs = model.preprocess(src, tgt)
    with pytest.raises(ValueError, match="coarse_mask"):
        model(inputs, coarse_mask=torch.ones(3, 3, dtype=torch.bool))


def test_teacher_forcing_keeps_only_true_coarse_pairs():
    src, tgt, T = _toy_pair(seed=3, n=2000)
    torch.manual_seed(0)
    model = MTPCR(MTPCRConfig.preset("cpu-small", **SMALL)).eval()
    inputs = model.preprocess(src, tgt)
    mask = model.teacher_mask(inputs, T, sigma_r=1.2, threshold=0.2)
    assert mask.shape == (len(inputs.target_nodes), len(inputs.source_nodes)) and bool(mask.any())
    with torch.no_grad():
        out = model(inputs, coarse_mask=mask)
    c = out.coarse_correspondences
    assert c.shape[0] > 0 and bool(mask[c[:, 0], c[:, 1]].all())


def test_a_few_training_steps_decrease_the_loss_on_a_pair():
    from pcreg.losses import MTPCRLoss

    src, tgt, T = _toy_pair(seed=4, n=2000)
    torch.manual_seed(0)
    model = MTPCR(MTPCRConfig.preset("cpu-small", **SMALL))
    criterion = MTPCRLoss("cpu-small")
    inputs = model.preprocess(src, tgt)
    mask = model.teacher_mask(inputs, T, sigma_r=criterion.config.sigma_r, threshold=0.2)
    T_t = torch.as_tensor(T, dtype=torch.float32)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(6):
        out = model(inputs, coarse_mask=mask)
        terms = criterion(out, T_t, pose=False)
        opt.zero_grad()
        terms["total"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.5)
        opt.step()
        losses.append(float(terms["total"].detach()))
    assert all(np.isfinite(losses))
    assert losses[-1] < losses[0], losses


def test_forward_on_a_synthetic_scene_pair():
    from pcreg.data import RandomScale, SyntheticScenes

    pair = SyntheticScenes(1, random_state=0)[0]
    cfg = MTPCRConfig.preset("cpu-small", **SMALL)
    # the scenes are in metres at 2.5 cm voxels; cpu-small works on KITTI's 0.3 m geometry
    pair = RandomScale(cfg.voxel_size / 0.025, cfg.voxel_size / 0.025)(pair, np.random.default_rng(0))
    torch.manual_seed(0)
    model = MTPCR(cfg).eval()
    with torch.no_grad():
        inputs = model.preprocess(pair.source, pair.target)
        out = model(inputs)
    assert out.transform.shape == (4, 4) and torch.isfinite(out.transform).all()
    assert out.coarse_correspondences.shape[0] > 0
    assert out.target_sigma.shape == (len(out.target_nodes),)
    assert out.inlier_weights.shape == (len(out.keypoint_indices),)
    mask = model.teacher_mask(inputs, pair.T_target_source, sigma_r=1.2, threshold=0.2)
    assert bool(mask.any())  # the pair overlaps: true node pairs exist for the losses


def test_pose_hypotheses_choose_the_initial_pose_at_inference_only():
    """"svd" keeps CAST's weighted SVD; "hypotheses" picks one of local_hypotheses' candidates, in eval mode only."""
    from pcreg.models.mtpcr import _weighted_svd
    from pcreg.solvers import local_hypotheses

    src, tgt, _ = _toy_pair(seed=4)
    torch.manual_seed(0)
    model = MTPCR(MTPCRConfig.preset("cpu-small", **SMALL)).eval()
    inputs = model.preprocess(src, tgt)
    with torch.no_grad():
        out = model(inputs)
        model.config = model.config.replace(inference__pose="svd")
        plain = model(inputs)
    cfg = model.config
    svd = _weighted_svd(plain.virtual_points, plain.anchor_points, plain.inlier_weights)
    assert torch.allclose(plain.initial_transform, svd)
    cands = local_hypotheses(out.virtual_points, out.anchor_points, out.inlier_weights,
                             inlier_threshold=cfg.fine.local_matching_radius,
                             neighbors=cfg.inference.hypothesis_neighbors,
                             num_hypotheses=24).transformations
    assert min(float((out.initial_transform.double() - c).abs().max()) for c in cands) < 1e-5
    model.config = model.config.replace(inference__pose="hypotheses")
    model.train()
    trained = model(inputs)  # training mode: always the differentiable weighted SVD
    assert torch.allclose(trained.initial_transform,
                          _weighted_svd(trained.virtual_points, trained.anchor_points, trained.inlier_weights))


def test_training_fields_leave_out_inference_only_fields():
    cfg = MTPCRConfig.preset("cpu-small")
    fields = cfg.training_fields()
    assert set(cfg.to_dict()) - set(fields) == set(MTPCRConfig.INFERENCE_SECTIONS)
    assert cfg.replace(inference__pose="svd").training_fields() == fields
    assert cfg.replace(fine__k=4).training_fields() != fields


# -- RANSAC at inference: over the coarse or the keypoint correspondences, filtering or giving the pose ------

RANSAC_OPTIONS = [(c, m) for c in ("coarse", "keypoints") for m in ("filter", "pose")]
# an untrained network's correspondences are rough: a threshold the toy pair's RANSAC finds a pose with
RANSAC_TOY = dict(inference__pose="ransac", inference__ransac_threshold=5.0, inference__ransac_filter=5.0,
                  inference__ransac_iterations=2000)


@pytest.fixture(scope="module")
def ransac_model():
    src, tgt, _ = _toy_pair(seed=2, n=1500)
    torch.manual_seed(0)
    model = MTPCR(MTPCRConfig.preset("cpu-small", **{**SMALL, "backbone__max_points": 1000}, **RANSAC_TOY))
    return model, model.preprocess(src, tgt)


def _ransac_pose_of(model, out):
    """The RANSAC pose the forward pass saw (from its unfiltered inlier weights)."""
    if model.config.inference.ransac_correspondences == "coarse":
        return model._coarse_ransac(out.coarse_correspondences, out.coarse_scores, out.target_nodes, out.source_nodes)
    return model._keypoint_ransac(out.virtual_points, out.anchor_points, torch.sigmoid(out.inlier_logits))


@pytest.mark.parametrize("correspondences, mode", RANSAC_OPTIONS)
def test_ransac_options_run_in_eval_mode_and_are_deterministic(ransac_model, correspondences, mode):
    """"filter": weight 0 beyond ransac_filter under RANSAC's pose, then the SVD; "pose": RANSAC's pose itself."""
    from pcreg.models.mtpcr import _apply, _weighted_svd

    model, inputs = ransac_model
    model.config = model.config.replace(inference__ransac_correspondences=correspondences,
                                        inference__ransac_mode=mode)
    model.eval()
    with torch.no_grad():
        a, b = model(inputs), model(inputs)
        T_r = _ransac_pose_of(model, a)
    for name in ("transform", "initial_transform", "inlier_weights"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert a.converged and torch.isfinite(a.transform).all()
    assert T_r is not None  # the option took effect: RANSAC found a pose on this pair
    predicted = torch.sigmoid(a.inlier_logits)
    if mode == "pose":
        assert torch.equal(a.initial_transform, T_r.to(a.initial_transform.dtype))
        assert torch.equal(a.inlier_weights, predicted)  # the weights stay as predicted
    else:
        far = (a.anchor_points - _apply(T_r, a.virtual_points)).norm(dim=1) >= (
            model.config.inference.ransac_filter * model.config.backbone.voxel_size)
        assert bool(far.any()) and not bool(far.all())
        assert torch.equal(a.inlier_weights == 0, far)
        assert torch.equal(a.inlier_weights[~far], predicted[~far])
        svd = _weighted_svd(a.virtual_points, a.anchor_points, a.inlier_weights)
        assert torch.allclose(a.initial_transform, svd)


def test_ransac_options_never_change_a_training_step(ransac_model):
    """Train mode: every RANSAC option gives the single SVD's outputs (and, for one, its gradients)."""
    model, inputs = ransac_model
    model.train()

    def step(changes, backward):
        model.config = model.config.replace(**{**RANSAC_TOY, **changes})
        model.zero_grad()
        with torch.set_grad_enabled(backward):
            out = model(inputs)
        if not backward:
            return out, None
        (out.transform.sum() + out.inlier_logits.sum()).backward()
        return out, {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}

    try:
        ref, ref_grads = step(dict(inference__pose="svd"), True)
        for c, m in RANSAC_OPTIONS:
            out, grads = step(dict(inference__ransac_correspondences=c, inference__ransac_mode=m),
                              (c, m) == ("keypoints", "pose"))
            for name in ("transform", "initial_transform", "inlier_weights"):
                assert torch.equal(getattr(out, name), getattr(ref, name)), (c, m, name)
            if grads is not None:
                assert ref_grads and grads.keys() == ref_grads.keys()
                # the CPU backward itself differs in the last bits from run to run (about 1e-6 here, same config)
                assert all(torch.allclose(grads[n], ref_grads[n], rtol=1e-4, atol=1e-5) for n in grads)
    finally:
        model.eval()
    cfg = model.config
    assert cfg.replace(inference__ransac_mode="filter").training_fields() == cfg.training_fields()


def _clean_correspondences(n=200, outliers=0.5, seed=0):
    rng = np.random.default_rng(seed)
    virtual = rng.uniform(-10.0, 10.0, (n, 3))
    T = random_transform(max_angle=60.0, max_translation=5.0, rng=seed)
    anchors = apply_transform(virtual, T)
    bad = rng.permutation(n)[: int(outliers * n)]
    anchors[bad] = rng.uniform(-15.0, 15.0, (len(bad), 3))
    weights = rng.uniform(0.05, 1.0, n)
    return torch.from_numpy(virtual).float(), torch.from_numpy(anchors).float(), torch.from_numpy(weights).float(), \
        T, np.setdiff1d(np.arange(n), bad)


@pytest.mark.parametrize("mode", ["filter", "pose"])
def test_keypoint_ransac_recovers_a_known_pose_on_clean_correspondences(mode):
    virtual, anchors, weights, T, _ = _clean_correspondences()
    model = MTPCR(MTPCRConfig.preset("cpu-small", **SMALL, inference__pose="ransac",
                                     inference__ransac_correspondences="keypoints", inference__ransac_mode=mode,
                                     inference__ransac_threshold=0.05 / 0.3))
    T_r = model._keypoint_ransac(virtual, anchors, weights)
    assert T_r is not None and T_r.dtype == virtual.dtype
    assert np.allclose(T_r.double().numpy(), T, atol=1e-4)
    assert torch.equal(T_r, model._keypoint_ransac(virtual, anchors, weights))  # seeded: the same pose again


def test_keypoint_ransac_samples_the_correspondences_of_highest_weight():
    """ransac_top_k by inlier weight: 90 % outliers are harmless when the inliers weigh most, and weight 0 is out."""
    virtual, anchors, _, T, good = _clean_correspondences(n=400, outliers=0.9, seed=1)
    weights = torch.full((400,), 0.1)
    weights[good] = 0.9
    model = MTPCR(MTPCRConfig.preset("cpu-small", **SMALL, inference__pose="ransac",
                                     inference__ransac_correspondences="keypoints", inference__ransac_mode="pose",
                                     inference__ransac_threshold=0.05 / 0.3, inference__ransac_top_k=len(good),
                                     inference__ransac_iterations=50))
    T_r = model._keypoint_ransac(virtual, anchors, weights)
    assert T_r is not None and np.allclose(T_r.double().numpy(), T, atol=1e-4)
    only_good = torch.zeros(400)
    only_good[good] = 0.5
    model.config = model.config.replace(inference__ransac_top_k=250)  # more than the positive weights
    T_r = model._keypoint_ransac(virtual, anchors, only_good)
    assert T_r is not None and np.allclose(T_r.double().numpy(), T, atol=1e-4)
    assert model._keypoint_ransac(virtual[:2], anchors[:2], weights[:2]) is None  # too few pairs: no pose


@pytest.mark.parametrize("changes, match", [
    (dict(inference__ransac_correspondences="nodes"), "InferenceConfig.ransac_correspondences.*'coarse', 'keypoints'"),
    (dict(inference__ransac_correspondences=None), "ransac_correspondences"),
    (dict(inference__ransac_mode="refine"), "InferenceConfig.ransac_mode.*'filter', 'pose'"),
    (dict(inference__ransac_mode=True), "ransac_mode"),
])
def test_bad_ransac_options_are_named_errors(changes, match):
    from pcreg.models.config import InferenceConfig

    with pytest.raises(ValueError, match=match):
        MTPCRConfig.preset("cpu-small", **changes)
    with pytest.raises(ValueError, match=match):
        InferenceConfig(**{k.split("__")[1]: v for k, v in changes.items()})


def test_ransac_defaults_are_the_authors():
    for name in ("3dmatch", "cast-3dmatch", "cpu-small"):
        inf = MTPCRConfig.preset(name).inference
        assert (inf.ransac_correspondences, inf.ransac_mode) == ("coarse", "filter")
    cfg = MTPCRConfig.preset("cpu-small", inference__ransac_correspondences="keypoints", inference__ransac_mode="pose")
    assert MTPCRConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
