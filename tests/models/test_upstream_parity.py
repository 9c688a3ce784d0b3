"""pcreg's MT-PCR against a stored run of the authors' network, stage by stage (no upstream code needed).

The fixture (``tests/models/data/upstream_fixture.npz`` and its checkpoint ``upstream_fixture.pth``) is written
by ``scripts/check_upstream_parity.py --write-fixture`` from a reduced-width upstream MT-PCR (an1iu/MT-PCR,
3DMatch configuration; its docstring lists the widths and the harness-only GroupNorm patch): the checkpoint in
the authors' format, the exact pcreg configuration it corresponds to, upstream's pyramid of a small real pair and
upstream's output at every stage. Here pcreg loads the checkpoint through :mod:`pcreg.models.upstream`, runs on
that pyramid, and must reproduce every stage (max relative error within the stored tolerance, 1e-6; the coarse
correspondences, the kept keypoints, their candidates and the seeds identical).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parents[2]
FIXTURE = Path(__file__).resolve().parent / "data" / "upstream_fixture.npz"


def _load_script():
    name = "check_upstream_parity"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / "check_upstream_parity.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


cp = _load_script()


@pytest.fixture(scope="module")
def fixture():
    return cp.load_fixture(FIXTURE)


@pytest.fixture(scope="module")
def pcreg_run(fixture):
    from pcreg.models.upstream import load_upstream

    torch.set_num_threads(1)
    model = load_upstream(fixture["checkpoint"], fixture["config"], dtype=torch.float64)
    inputs = cp.pcreg_inputs(fixture["pyramid"], neighbors=fixture["detector_neighbors"])
    stages, out = cp.run_pcreg(model, inputs)
    return model, inputs, stages, out


def test_fixture_files_are_small_and_in_the_authors_format(fixture):
    ckpt = fixture["checkpoint"]
    assert FIXTURE.stat().st_size + ckpt.stat().st_size <= 5_000_000
    state = torch.load(ckpt, weights_only=True)
    keys = state["model"]
    assert "backbone.encoder1_1.KPConv.weights" in keys and "mamba.in_proj1.weight" in keys
    assert "mamba.order_indicator.0.weight" in keys  # every upstream key, also the unused ones
    assert all(v.dtype == torch.float32 for v in keys.values() if v.is_floating_point())
    cfg = fixture["config"]
    assert cfg.coarse.block == "hybrid" and cfg.inference.pose == "svd" and cfg.backbone.group_norm == 4


def test_pyramid_conversion_follows_pcreg_conventions(fixture, pcreg_run):
    _, inputs, _, _ = pcreg_run
    pyr, up = inputs.pyramid, fixture["pyramid"]
    for i in range(pyr.num_stages):
        nt, ns = (len(up["ref"]["points"][i]), len(up["src"]["points"][i]))
        assert pyr.lengths[i].tolist() == [nt, ns]
        assert int(pyr.neighbors[i].max()) <= nt + ns  # padding: the packed level's size
        assert torch.equal(pyr.points[i][:nt], up["ref"]["points"][i])
        ref_nb = pyr.neighbors[i][:nt]
        up_nb = up["ref"]["neighbors"][i]
        assert torch.equal(ref_nb[up_nb < nt], up_nb[up_nb < nt]) and bool((ref_nb[up_nb >= nt] == nt + ns).all())
        src_nb = pyr.neighbors[i][nt:]
        up_nb = up["src"]["neighbors"][i]
        assert torch.equal(src_nb[up_nb < ns], up_nb[up_nb < ns] + nt) and bool((src_nb[up_nb >= ns] == nt + ns).all())
    # the detector neighbourhoods as upstream's knn_group finds them (ties to the lower index)
    again = cp.detector_neighbors(up, fixture["config"].keypoints.detector_k)
    for a, b in zip(again, fixture["detector_neighbors"]):
        assert torch.equal(a, b)


def test_every_stage_matches_the_authors_network(fixture, pcreg_run):
    _, _, stages, out = pcreg_run
    rows = cp.compare(fixture["preset"], fixture["stages"], stages, rtol=fixture["rtol"])
    assert len(rows) == len(fixture["stages"]) >= 90
    bad = [f"{r.stage} ({r.note or f'rel {r.rel_err:.1e}'})" for r in rows if not r.ok]
    assert not bad, f"{len(bad)} stage(s) differ from the authors' network: {bad[:10]}"
    exact = [r for r in rows if cp.is_exact(r.stage)]
    assert {r.stage for r in exact} >= {"coarse_correspondences", "keypoint_correspondences", "keypoint_candidates"}
    assert out.converged and fixture["stages"]["coarse_correspondences"].shape[0] > 0


def test_the_comparison_is_not_vacuous(fixture, pcreg_run):
    """A stage off by 1e-5 relative, or one coarse correspondence less, fails the comparison."""
    _, _, stages, _ = pcreg_run
    changed = dict(stages)
    changed["fine.descriptors.target"] = stages["fine.descriptors.target"] * (1.0 + 1e-5)
    changed["coarse_correspondences"] = stages["coarse_correspondences"][1:]
    rows = {r.stage: r for r in cp.compare("fixture", fixture["stages"], changed, rtol=fixture["rtol"])}
    assert not rows["fine.descriptors.target"].ok and np.isfinite(rows["fine.descriptors.target"].rel_err)
    assert not rows["coarse_correspondences"].ok and "only upstream" in rows["coarse_correspondences"].note
    assert rows["coarse_scores"].ok


def test_the_fixture_config_is_the_script_mapping_of_the_upstream_widths(fixture):
    assert cp.pcreg_overrides("reduced") == {"inference__pose": "svd", "coarse__d_model": 32, "coarse__coarse_dim": 32,
                                             "fine__descriptor_dim": 16, "coarse__num_heads": 4}
    cfg = cp.pcreg_config("3dmatch", "reduced", init_dim=cp.FIXTURE_INIT_DIM, group_norm=cp.FIXTURE_GROUP_NORM)
    assert cfg.to_dict() == fixture["config"].to_dict()
    assert cp.upstream_overrides("3dmatch", "reduced", init_dim=8) == {"init_dim": 8, "input_dim_f": 64,
                                                                       "input_dim_c": 128}
