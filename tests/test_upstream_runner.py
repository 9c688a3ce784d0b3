"""scripts/upstream_runner.py: the stand-ins against plain references, and (when a checkout is present) upstream runs.

The upstream tests need a checkout of an1iu/MT-PCR (``PCREG_UPSTREAM_MTPCR``, default /tmp/up/mtpcr) or of
RenlangHuang/CAST (``PCREG_UPSTREAM_CAST``, default /tmp/up/cast), plus einops and addict. They skip otherwise.
"""

from __future__ import annotations

import importlib.util
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
F = torch.nn.functional

ROOT = Path(__file__).resolve().parents[1]
MTPCR_DIR = Path(os.environ.get("PCREG_UPSTREAM_MTPCR", "/tmp/up/mtpcr"))
CAST_DIR = Path(os.environ.get("PCREG_UPSTREAM_CAST", "/tmp/up/cast"))


def _load_runner():
    spec = importlib.util.spec_from_file_location("upstream_runner", ROOT / "scripts" / "upstream_runner.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["upstream_runner"] = module
    spec.loader.exec_module(module)
    return module


ur = _load_runner()


def _needs(folder: Path, model_file: str):
    missing = [m for m in ("einops", "addict") if importlib.util.find_spec(m) is None]
    if not (folder / model_file).is_file():
        pytest.skip(f"no upstream checkout at {folder}")
    if missing:
        pytest.skip(f"upstream needs {missing} from PyPI")


# ------------------------------------------------------------------------------------------------- pytorch3d


def test_knn_points_matches_brute_force_with_lengths_and_padding():
    g = torch.Generator().manual_seed(0)
    p1 = torch.rand(2, 7, 3, generator=g, dtype=torch.float64)
    p2 = torch.rand(2, 5, 3, generator=g, dtype=torch.float64)
    lengths1, lengths2 = torch.tensor([7, 4]), torch.tensor([5, 2])
    out = ur.knn_points(p1, p2, lengths1, lengths2, K=3, return_nn=True)
    assert out.dists.shape == (2, 7, 3) and out.idx.dtype == torch.int64 and out.knn.shape == (2, 7, 3, 3)
    for b in range(2):
        d = ((p1[b, : lengths1[b], None] - p2[b, None, : lengths2[b]]) ** 2).sum(-1)
        k = min(3, int(lengths2[b]))
        ref_d, ref_i = torch.sort(d, dim=1, stable=True)
        assert torch.equal(out.idx[b, : lengths1[b], :k], ref_i[:, :k])
        torch.testing.assert_close(out.dists[b, : lengths1[b], :k], ref_d[:, :k], rtol=0, atol=1e-15)
        torch.testing.assert_close(out.knn[b, : lengths1[b], :k], p2[b][ref_i[:, :k]])
    # padding: zeros for missing neighbours (cloud 1 has 2 points) and for padded queries (cloud 1 has 4)
    assert (out.idx[1, :, 2] == 0).all() and (out.dists[1, :, 2] == 0).all() and (out.knn[1, :, 2] == 0).all()
    assert (out.idx[1, 4:] == 0).all() and (out.dists[1, 4:] == 0).all()
    # ties go to the lower index
    tie = ur.knn_points(torch.zeros(1, 1, 3), torch.tensor([[[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]]), K=2)
    assert tie.idx.tolist() == [[[0, 1]]]
    # L1 norm
    l1 = ur.knn_points(torch.zeros(1, 1, 3), torch.tensor([[[1.0, 1.0, 0], [1.5, 0, 0]]]), norm=1, K=1)
    assert l1.idx.item() == 1 and l1.dists.item() == 1.5


def test_knn_gather_masks_slots_beyond_lengths():
    x = torch.arange(12, dtype=torch.float64).reshape(1, 4, 3)
    idx = torch.tensor([[[3, 0, 1], [2, 2, 2]]])
    out = ur.knn_gather(x, idx)
    assert torch.equal(out[0, 0], x[0, [3, 0, 1]])
    masked = ur.knn_gather(x, idx, torch.tensor([2]))
    assert torch.equal(masked[..., :2, :], out[..., :2, :]) and (masked[..., 2, :] == 0).all()


def test_ball_query_takes_the_first_k_in_index_order_and_pads():
    q = torch.zeros(1, 2, 3, dtype=torch.float64)
    q[0, 1] = 10.0
    s = torch.tensor([[[0.9, 0, 0], [0.1, 0, 0], [5.0, 0, 0], [0.2, 0, 0], [0.3, 0, 0]]], dtype=torch.float64)
    out = ur.ball_query(q, s, K=2, radius=1.0)
    assert out.idx.tolist() == [[[0, 1], [-1, -1]]]  # the first two inside, not the two nearest
    torch.testing.assert_close(out.dists[0, 0], torch.tensor([0.81, 0.01], dtype=torch.float64))
    assert (out.dists[0, 1] == 0).all() and (out.knn[0, 1] == 0).all()
    torch.testing.assert_close(out.knn[0, 0], s[0, :2])
    wide = ur.ball_query(q, s, K=6, radius=1.0, return_nn=False)
    assert wide.idx[0, 0].tolist() == [0, 1, 3, 4, -1, -1] and wide.knn is None
    # lengths: only the first 2 support points of the cloud exist
    short = ur.ball_query(q, s, lengths2=torch.tensor([2]), K=4, radius=1.0)
    assert short.idx[0, 0].tolist() == [0, 1, -1, -1]


def test_ball_query_squares_the_radius_in_float32_like_pytorch3d():
    r32_sq = float(np.float32(0.9) * np.float32(0.9))  # 0.80999994...
    assert r32_sq < 0.81
    d2 = (r32_sq + 0.81) / 2  # inside the float64 ball, outside pytorch3d's
    s = torch.tensor([[[math.sqrt(d2), 0.0, 0.0]]], dtype=torch.float64)
    out = ur.ball_query(torch.zeros(1, 1, 3, dtype=torch.float64), s, K=1, radius=0.9)
    assert out.idx.item() == -1
    strict = ur.ball_query(torch.zeros(1, 1, 3), torch.tensor([[[0.5, 0.0, 0.0]]]), K=1, radius=0.5)
    assert strict.idx.item() == -1  # dist2 < radius2, strict


def test_packed_to_padded_and_back():
    packed = torch.arange(10, dtype=torch.float64).reshape(5, 2)
    first = torch.tensor([0, 3])
    padded = ur.packed_to_padded(packed, first, 3)
    assert padded.shape == (2, 3, 2) and torch.equal(padded[0], packed[:3])
    assert torch.equal(padded[1, :2], packed[3:]) and (padded[1, 2] == 0).all()
    assert torch.equal(ur.padded_to_packed(padded, first, 5), packed)
    assert ur.packed_to_padded(torch.arange(5.0), first, 3).tolist() == [[0, 1, 2], [3, 4, 0]]


# ------------------------------------------------------------------------------------------ MinkowskiEngine


def test_sparse_tensor_averages_voxels_in_first_occurrence_order():
    pts = torch.tensor([[0.31, 0.0, 0.0], [0.05, 0.0, 0.0], [0.39, 0.0, 0.0], [-0.01, 0.0, 0.0]],
                       dtype=torch.float64)
    coords = ur.batched_coordinates([pts / 0.1])
    assert coords.dtype == torch.int32 and coords[:, 1].tolist() == [3, 0, 3, -1]  # floor, not truncation
    st = ur.SparseTensor(features=pts, coordinates=coords,
                         quantization_mode=ur.SparseTensorQuantizationMode.UNWEIGHTED_AVERAGE)
    expected = torch.tensor([[0.35, 0, 0], [0.05, 0, 0], [-0.01, 0, 0]], dtype=torch.float64)
    torch.testing.assert_close(st.features, expected, rtol=0, atol=1e-16)
    assert [f.shape[0] for f in st.decomposed_features] == [3]
    two = ur.batched_coordinates([pts[:2] / 0.1, pts[2:] / 0.1])
    st2 = ur.SparseTensor(features=pts, coordinates=two,
                          quantization_mode=ur.SparseTensorQuantizationMode.UNWEIGHTED_AVERAGE)
    assert [f.shape[0] for f in st2.decomposed_features] == [2, 2]
    q, index = ur.sparse_quantize(np.array([[0.31, 0, 0], [0.05, 0, 0], [0.39, 0, 0]]), return_index=True,
                                  quantization_size=0.1)
    assert index.tolist() == [0, 1] and q[:, 0].tolist() == [3, 0]


# --------------------------------------------------------------------------------------------------- mamba


def _closed_form_scan(u, delta, A, B, C, D, z):
    """h_t = sum_{s<=t} exp(A * sum_{r=s+1..t} delta_r) * delta_s u_s B_s, by an (L, L) matrix per (b, d, n)."""
    cum = torch.cumsum(delta, dim=-1)  # (b, d, L)
    seg = cum[..., :, None] - cum[..., None, :]  # (b, d, t, s) = sum_{r=s+1..t}
    causal = torch.tril(torch.ones(u.shape[-1], u.shape[-1], dtype=torch.bool))
    decay = torch.exp(seg[..., None] * A[None, :, None, None, :]) * causal[..., None]  # (b, d, t, s, n)
    drive = (delta * u)[..., None] * B.transpose(1, 2)[:, None]  # (b, d, s, n)
    h = torch.einsum("bdtsn,bdsn->bdtn", decay, drive)
    y = torch.einsum("bdtn,btn->bdt", h, C.transpose(1, 2)) + u * D[:, None]
    return y * F.silu(z), h[..., -1, :]


def test_selective_scan_matches_closed_form_in_float64():
    g = torch.Generator().manual_seed(1)
    b, d, n, L = 2, 5, 4, 9
    u, dt_raw, z = (torch.randn(b, d, L, generator=g, dtype=torch.float64) for _ in range(3))
    A = -torch.rand(d, n, generator=g, dtype=torch.float64) - 0.5
    B, C = (torch.randn(b, n, L, generator=g, dtype=torch.float64) for _ in range(2))
    D = torch.randn(d, generator=g, dtype=torch.float64)
    bias = torch.randn(d, generator=g, dtype=torch.float64)
    out, last = ur.selective_scan_fn(u, dt_raw, A, B, C, D, z=z, delta_bias=bias, delta_softplus=True,
                                     return_last_state=True)
    ref, ref_last = _closed_form_scan(u, F.softplus(dt_raw + bias[:, None]), A, B, C, D, z)
    assert out.dtype == torch.float64
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(last, ref_last, rtol=1e-12, atol=1e-12)
    # grouped B/C (one group) and fp32 A/D/bias (upstream's .float() casts) promote to float64
    grouped = ur.selective_scan_fn(u, dt_raw, A.float(), B[:, None], C[:, None], D.float(), z=z,
                                   delta_bias=bias.float(), delta_softplus=True)
    assert grouped.dtype == torch.float64
    torch.testing.assert_close(grouped, ur.selective_scan_fn(u, dt_raw, A.float().double(), B, C, D.float().double(),
                                                             z=z, delta_bias=bias.float().double(),
                                                             delta_softplus=True), rtol=0, atol=0)


def test_mamba_inner_fn_is_the_unfused_block_and_conv_update_steps_agree():
    g = torch.Generator().manual_seed(2)
    b, d, n, r, L, w, dm = 1, 6, 4, 2, 7, 4, 3
    xz = torch.randn(b, 2 * d, L, generator=g, dtype=torch.float64)
    conv_w = torch.randn(d, 1, w, generator=g, dtype=torch.float64)
    conv_b = torch.randn(d, generator=g, dtype=torch.float64)
    x_proj = torch.randn(r + 2 * n, d, generator=g, dtype=torch.float64)
    dt_w = torch.randn(d, r, generator=g, dtype=torch.float64)
    out_w = torch.randn(dm, d, generator=g, dtype=torch.float64)
    A = -torch.arange(1, n + 1, dtype=torch.float64).repeat(d, 1)
    D, bias = torch.ones(d, dtype=torch.float64), torch.randn(d, generator=g, dtype=torch.float64)
    fused = ur.mamba_inner_fn(xz, conv_w, conv_b, x_proj, dt_w, out_w, None, A, None, None, D, delta_bias=bias)
    x, z = xz.chunk(2, dim=1)
    xc = F.silu(F.conv1d(x, conv_w, conv_b, padding=w - 1, groups=d)[..., :L])
    x_dbl = xc[0].t() @ x_proj.t()  # (L, r + 2n)
    delta = (dt_w @ x_dbl[:, :r].t())[None]
    Bm, Cm = x_dbl[:, r:r + n].t()[None], x_dbl[:, r + n:].t()[None]
    y = ur.selective_scan_fn(xc, delta, A, Bm, Cm, D, z=z, delta_bias=bias, delta_softplus=True)
    torch.testing.assert_close(fused, y.transpose(1, 2) @ out_w.t(), rtol=1e-13, atol=1e-13)
    state = torch.zeros(b, d, w, dtype=torch.float64)
    stepped = torch.stack([ur.causal_conv1d_update(x[..., t], state, conv_w[:, 0], conv_b, "silu")
                           for t in range(L)], dim=-1)
    torch.testing.assert_close(stepped, ur.causal_conv1d_fn(x, conv_w[:, 0], conv_b, activation="silu"))


def test_upstream_runtime_restores_every_patch():
    cuda, flt, default = torch.Tensor.cuda, torch.Tensor.float, torch.get_default_dtype()
    x = torch.zeros(2, dtype=torch.float64)
    with ur.upstream_runtime(torch.float64):
        assert x.cuda() is x and x.float() is x and torch.eye(2).dtype == torch.float64
        assert torch.nn.Linear(1, 1).cuda() is not None
    assert torch.Tensor.cuda is cuda and torch.Tensor.float is flt and torch.get_default_dtype() == default
    assert "cuda" not in vars(torch.Tensor) and x.float().dtype == torch.float32


# ------------------------------------------------------------------------------------------ upstream itself


@pytest.fixture(scope="module")
def mtpcr_run():
    _needs(MTPCR_DIR, "models/models/mtpcr.py")
    before = set(sys.modules)
    model, cfg = ur.build_upstream_model(MTPCR_DIR, "mtpcr", "3dmatch", width="reduced", seed=0)
    leaked = sorted(n for n in set(sys.modules) - before
                    if n.split(".")[0] in ("models", "pytorch3d", "MinkowskiEngine", "mamba_ssm", "causal_conv1d"))
    ref, src, T = ur.synthetic_pair("3dmatch", 800, seed=3)
    return model, cfg, (ref, src, T), ur.run_upstream(model, ref, src, T), leaked


def test_mtpcr_reduced_run_captures_every_stage(mtpcr_run):
    model, cfg, _, run, leaked = mtpcr_run
    assert leaked == [] and str(MTPCR_DIR.resolve()) not in sys.path
    assert cfg.model.hidden_dim == 32 and cfg.model.ransac is False and not model.training
    pyr = run.pyramid["ref"]
    assert len(pyr["points"]) == 4 and pyr["upsampling"][0] is None and pyr["neighbor_limits"] == [26, 21, 22, 25]
    assert [n.shape[1] for n in pyr["neighbors"]] == [26, 21, 22, 25]
    assert pyr["radii"] == [0.0625, 0.125, 0.25, 0.5] and pyr["voxel_sizes"][1:] == [0.05, 0.1, 0.2]
    n2, n3 = pyr["lengths"][2], pyr["lengths"][3]
    st = run.stages
    assert [f.shape[1] for f in st["backbone"]["ref"]["feats"]] == [256, 512, 1024]
    assert st["backbone"]["ref"]["keypoints"].shape == (n2, 3)
    blocks = st["coarse"]["blocks"]
    assert len(blocks) == 3 and blocks[0]["self"]["ref"].shape == (1, n3, 32)
    assert blocks[0]["up"]["ref"].shape == (1, n2, 32) and blocks[0]["down"]["ref"].shape == (1, n3, 32)
    order = blocks[0]["serialization"]["ref"]["order"]
    assert torch.equal(torch.sort(order).values, torch.arange(n3))
    torch.testing.assert_close(run.output["spot_matching_scores"][0], blocks[0]["matching_scores"][0])
    assert st["coarse_matching"]["scores"].shape == (n2, run.pyramid["src"]["lengths"][2])
    assert blocks[2]["compatibility"]["ref"].shape == (1, n2) and blocks[0]["seeds"]["ref"].shape[0] == 1
    torch.testing.assert_close(st["transform"], run.output["transform"], rtol=0, atol=0)
    torch.testing.assert_close(st["refined_transform"], run.output["refined_transform"], rtol=0, atol=0)
    assert run.output["refined_transform"].dtype == torch.float64
    flat = ur.flatten_stages({k: v for k, v in st.items() if k != "info"})
    assert all(torch.isfinite(v).all() for v in flat.values() if v.is_floating_point())


def test_mtpcr_fast_and_slow_mamba_paths_and_a_fed_pyramid_agree(mtpcr_run):
    model, _, (ref, src, T), run, _ = mtpcr_run
    slow = ur.run_upstream(model, ref, src, T, mamba_path="slow", pyramid=run.pyramid)
    assert slow.stages["info"]["pyramid_fed"]
    a, b = ur.flatten_stages(run.output), ur.flatten_stages(slow.output)
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=1e-12, atol=1e-12, msg=key)


def test_checkpoint_in_upstream_format_loads_with_weights_only(mtpcr_run, tmp_path):
    model, cfg, _, _, _ = mtpcr_run
    path = ur.save_upstream_checkpoint(model, tmp_path / "mtpcr.pth.tar", cfg=cfg, epoch=2, iteration=9)
    state = torch.load(path, weights_only=True)
    assert {"epoch", "iteration", "model", "optimizer", "scheduler"} <= set(state)
    assert state["epoch"] == 2 and state["iteration"] == 9
    fresh, _ = ur.build_upstream_model(MTPCR_DIR, "mtpcr", "3dmatch", width="reduced", seed=1)
    fresh.load_state_dict(state["model"], strict=True)
    for (k, v), (k2, v2) in zip(model.state_dict().items(), fresh.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)
    rows = ur.state_dict_layout(model)
    assert len(rows) == 558 and rows[0][0] == "backbone.encoder1_1.KPConv.weights"


def test_mtpcr_full_3dmatch_layout_matches_the_reference_count():
    _needs(MTPCR_DIR, "models/models/mtpcr.py")
    model, _ = ur.build_upstream_model(MTPCR_DIR, "mtpcr", "3dmatch", width="full", dtype=torch.float32)
    rows = ur.state_dict_layout(model)
    assert len(rows) == 558  # 557 parameters + the div_term buffer
    assert sum(p.numel() for p in model.parameters()) == 8_766_707
    assert sum(r[2] for r in rows) == 8_766_707 + 64


def test_cast_kitti_reduced_runs():
    _needs(CAST_DIR, "models/models/cast.py")
    model, cfg = ur.build_upstream_model(CAST_DIR, "cast", "kitti", width="reduced")
    ref, src, T = ur.synthetic_pair("kitti", 800, seed=4)
    run = ur.run_upstream(model, ref, src, T)
    assert type(model).__name__ == "CAST" and len(run.pyramid["src"]["points"]) == 5
    assert "serialization" not in run.stages["coarse"]["blocks"][0]
    assert run.output["refined_transform"].shape == (4, 4)
    assert torch.isfinite(run.output["refined_transform"]).all()


def test_bad_arguments_fail_with_a_named_argument(tmp_path):
    with pytest.raises(ValueError, match="kind"):
        ur.load_upstream(tmp_path, "geotransformer")
    with pytest.raises(FileNotFoundError, match="upstream_dir"):
        ur.load_upstream(tmp_path, "mtpcr")
    with pytest.raises(ValueError, match="preset"):
        ur.synthetic_pair("eth")
    with pytest.raises(TypeError, match="model"):
        ur.run_upstream(torch.nn.Linear(1, 1), np.zeros((5, 3)), np.zeros((5, 3)))


def test_group_norm_patch_builds_a_small_network_and_is_undone():
    _needs(MTPCR_DIR, "models/models/mtpcr.py")
    ur.load_upstream(MTPCR_DIR, "mtpcr")
    wrapper = ur._LOADED[(str(MTPCR_DIR.resolve()), "mtpcr")].modules["models.kpconv.modules"].GroupNorm
    original = wrapper.__init__
    small = {"init_dim": 8, "input_dim_f": 64, "input_dim_c": 128}
    model, cfg = ur.build_upstream_model(MTPCR_DIR, "mtpcr", "3dmatch", overrides=small, group_norm=4)
    assert wrapper.__init__ is original and cfg.pcreg_runner.group_norm == 4
    groups = {m.num_groups for m in model.modules() if isinstance(m, torch.nn.GroupNorm)}
    assert groups == {4} and model.backbone.encoder1_1.KPConv.weights.shape == (15, 1, 8)
    ref, src, T = ur.synthetic_pair("3dmatch", 400, seed=5)
    run = ur.run_upstream(model, ref, src, T)
    assert torch.isfinite(run.output["refined_transform"]).all()
    with pytest.raises(ValueError, match="group_norm"):
        ur.build_upstream_model(MTPCR_DIR, "mtpcr", "3dmatch", overrides=small, group_norm=0)


def test_load_upstream_file_runs_the_data_loaders_with_the_standins(tmp_path):
    _needs(MTPCR_DIR, "models/models/mtpcr.py")
    before = set(sys.modules)
    kitti = ur.load_upstream_file(MTPCR_DIR, "mtpcr", "data/kitti_data.py")
    leaked = sorted(n for n in set(sys.modules) - before
                    if n.split(".")[0] in ("models", "data", "MinkowskiEngine", "pytorch3d"))
    assert leaked == [] and str(MTPCR_DIR.resolve()) not in sys.path
    pts = np.array([[5.0, 0, 0, 0], [5.05, 0, 0, 0], [0.5, 0, 0, 0], [0, 6.0, 0, 0], [0, 7.0, -4.0, 0]], np.float32)
    pts.tofile(tmp_path / "scan.bin")
    out = kitti.read_kitti_bin_voxel(str(tmp_path / "scan.bin"), npoints=10, voxel_size=0.2)
    # one point per 0.2 voxel (first occurrence), then range > 3 m and z > -3.5
    assert out.tolist() == [[5.0, 0.0, 0.0], [0.0, 6.0, 0.0]]
    with pytest.raises(FileNotFoundError, match="relative_path"):
        ur.load_upstream_file(MTPCR_DIR, "mtpcr", "../outside.py")
