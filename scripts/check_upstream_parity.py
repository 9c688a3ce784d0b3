#!/usr/bin/env python
"""Stage-by-stage parity of pcreg's MT-PCR presets with the authors' code (CPU, float64).

For each preset (``3dmatch`` and ``kitti``: an1iu/MT-PCR; ``cast-3dmatch`` and ``cast-kitti``:
RenlangHuang/CAST) this script

1. builds the authors' network from the checkout the user names (``--upstream`` for MT-PCR,
   ``--cast-upstream`` for CAST), with seeded random weights, in float64, and saves it as a checkpoint in
   the authors' format (``scripts/upstream_runner.py``: stand-ins for pytorch3d, MinkowskiEngine,
   mamba-ssm and causal-conv1d; nothing of upstream is copied into pcreg, and pcreg never imports it);
2. loads that checkpoint into pcreg with :func:`pcreg.models.upstream.load_upstream` (the preset's tree,
   with the same reduced widths as the upstream network when ``--width reduced``), in float64, eval mode;
3. makes a real pair: two partial views cut from the indoor laser sweep
   ``$PCREG_DATA/indoor/octomap_scan_m.npy`` (OctoMap's example sweep in metres, 3DMatch scale;
   ``PCREG_DATA`` defaults to ``/work/shared/data``) for the 3DMatch presets, the
   bundled LiDAR pair :func:`pcreg.data.load_lidar_pair` for the KITTI presets (a synthetic scene from the
   runner when the data is missing); level 0 is the authors' data voxel (Open3D ``voxel_down_sample`` /
   first point per voxel) and a seeded ``--points`` subset per cloud;
4. runs upstream on it, converts upstream's pyramid into pcreg's packed ``[target; source]``
   :class:`~pcreg.nn.backbone.Pyramid` (pad index = the packed level size) and the detector
   neighbourhoods exactly as upstream's ``knn_group`` builds them (``knn_points`` K=32 from level 2 into
   level 1, ties to the lower index), and runs pcreg's forward on them;
5. compares every stage in float64: max relative error ``max|a - b| / max(max|b|, tiny)`` (b = upstream)
   within ``1e-6``, index sets (coarse correspondences, kept keypoints, keypoint candidates, seeds)
   identical; prints a table and exits 1 when a stage is outside the tolerance. The last line reads
   ``parity: ok`` or ``parity: FAILED <preset:stage ...>``;
6. compares pcreg's own preprocessing (:meth:`pcreg.models.MTPCR.preprocess`) with the authors' (their
   data loader's voxelization, ``data/indoor_data.py`` / ``data/kitti_data.py``, run from the checkout,
   then their ``model.preprocess``) on the same raw pair: point counts, point-set and neighbour-set
   agreement per level, and the same for pcreg's :func:`~pcreg.nn.backbone.build_pyramid` fed upstream's
   level 0, with the reasons for any difference.

RANSAC: the authors' 3DMatch configuration runs Open3D RANSAC at inference, which is random. Upstream runs
with ``cfg.model.ransac = False`` and pcreg with ``inference__pose="svd"``; the table says so.

Reduced widths (``--width reduced``, the default): upstream ``cfg.model`` gets the runner's
:data:`REDUCED_OVERRIDES` (``hidden_dim 32, output_dim 32, desc_dim 16, num_heads 4``), pcreg the same
widths by :meth:`~pcreg.models.MTPCRConfig.replace` (:func:`pcreg_overrides`: ``coarse__d_model``,
``coarse__coarse_dim``, ``fine__descriptor_dim``, ``coarse__num_heads``).

The fixture (``--write-fixture tests/models/data/upstream_fixture.npz``) is a *reduced-width upstream
configuration* small enough to ship (under 5 MB with its checkpoint). Its network patches upstream in this
harness only, while the network is constructed:

* every upstream ``GroupNorm`` (``models/kpconv/modules.py``, whose blocks hard-code ``group_norm=32``) gets
  :data:`FIXTURE_GROUP_NORM` groups (``build_upstream_model(group_norm=...)``); pcreg's tree then has
  ``backbone__group_norm`` and ``coarse__group_norm`` = that count (the keypoint blocks follow);
* ``cfg.model.init_dim`` = :data:`FIXTURE_INIT_DIM` with the widths upstream ties to it
  (``input_dim_f = 8 init_dim``, ``input_dim_c = 2 init_dim 2**(L-1)``), on top of the reduced widths; pcreg:
  ``backbone__init_dim``, ``backbone__output_dim = 4 init_dim``, ``keypoints__embed_dim`` and
  ``keypoints__descriptor_dim`` = ``init_dim``.

Nothing else is patched: the network computes upstream's function at those widths. The weights are rounded to
float32 before the upstream run (the checkpoint is float32, like the authors' files), so the stages are float64
results of exactly the weights the test loads. ``upstream_fixture.npz`` holds the pcreg configuration
(``MTPCRConfig.to_dict()`` JSON), upstream's pyramid of a 500-point pair (the bundled LiDAR pair, cropped and scaled: :data:`FIXTURE_CROP`; per cloud,
upstream's layout, float64), the detector neighbourhoods and every stage of the table (those over
:data:`FIXTURE_FLOAT32_ABOVE` values stored in float32, a relative storage error of at most 6e-8, inside the
1e-6 tolerance; the others in float64); ``upstream_fixture.pth`` is the checkpoint in upstream's format (the
``model`` state dict with every upstream key, float32, and ``epoch`` / ``iteration``; the optimizer and scheduler
entries are left out).

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python scripts/check_upstream_parity.py --upstream /tmp/up/mtpcr \\
        --cast-upstream /tmp/up/cast [--presets 3dmatch kitti cast-3dmatch cast-kitti] [--points 2000] \\
        [--seed 0] [--width reduced|full] [--write-fixture tests/models/data/upstream_fixture.npz]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

HERE = Path(__file__).resolve().parent


def _import_runner():
    """scripts/upstream_runner.py (next to this file), without leaving scripts/ on sys.path."""
    if "upstream_runner" in sys.modules:
        return sys.modules["upstream_runner"]
    sys.path.insert(0, str(HERE))
    try:
        import upstream_runner
    finally:
        sys.path.remove(str(HERE))
    return upstream_runner


ur = _import_runner()

PRESETS = {"3dmatch": ("mtpcr", "3dmatch"), "kitti": ("mtpcr", "kitti"),
           "cast-3dmatch": ("cast", "3dmatch"), "cast-kitti": ("cast", "kitti")}
"""pcreg preset -> (upstream kind, upstream config)."""

RTOL = 1e-6
"""Tolerance on the max relative error of every float stage."""

TINY = 1e-30

FIXTURE_CROP, FIXTURE_SCALE = 12.0, 0.1
"""The fixture's pair: the bundled LiDAR frames within 12 m of the sensor, scaled by 0.1 (a 1.2 m scene)."""
INDOOR_SCAN = Path(os.environ.get("PCREG_DATA", "/work/shared/data")) / "indoor" / "octomap_scan_m.npy"

FIXTURE_INIT_DIM = 8
"""``init_dim`` of the fixture network (upstream's is 64)."""

FIXTURE_GROUP_NORM = 4
"""GroupNorm groups of the fixture network (upstream hard-codes 32)."""

FIXTURE_POINTS = 500
"""Points per cloud of the fixture pair."""

FIXTURE_FLOAT32_ABOVE = 4096
"""Fixture stages with more values than this are stored in float32 (to fit 5 MB), the others in float64."""

"""Ball radius and offset (m) of the fixture pair's two views (smaller than the parity run's 2.2 / 1.0)."""

NUM_LEVELS = {"3dmatch": 4, "kitti": 5}

_PCREG_FIELDS = {"hidden_dim": ("coarse__d_model",), "output_dim": ("coarse__coarse_dim",),
                 "desc_dim": ("fine__descriptor_dim",), "num_heads": ("coarse__num_heads",),
                 "init_dim": ("backbone__init_dim", "keypoints__embed_dim", "keypoints__descriptor_dim")}
"""Upstream ``cfg.model`` width -> the pcreg options that hold it."""


# ----------------------------------------------------------------------------------------------------------
# configurations


def upstream_overrides(dataset: str, width: str, init_dim: int | None = None) -> dict[str, Any]:
    """``cfg.model`` overrides of upstream's network (on top of the runner's ``width``)."""
    out: dict[str, Any] = {}
    if init_dim is not None:
        levels = NUM_LEVELS[dataset]
        out.update(init_dim=init_dim, input_dim_f=8 * init_dim, input_dim_c=2 * init_dim * 2 ** (levels - 1))
    return out


def pcreg_overrides(width: str, init_dim: int | None = None, group_norm: int | None = None) -> dict[str, Any]:
    """``MTPCRConfig.replace`` keywords giving pcreg the widths of the upstream network (plus pose="svd")."""
    upstream = dict(ur.REDUCED_OVERRIDES) if width == "reduced" else {}
    upstream.pop("ransac", None)
    if init_dim is not None:
        upstream["init_dim"] = init_dim
    out: dict[str, Any] = {"inference__pose": "svd"}
    for name, value in upstream.items():
        for field in _PCREG_FIELDS[name]:
            out[field] = value
    if init_dim is not None:
        out["backbone__output_dim"] = 4 * init_dim
    if group_norm is not None:
        out["backbone__group_norm"] = group_norm
        out["coarse__group_norm"] = group_norm
    return out


def pcreg_config(preset: str, width: str, init_dim: int | None = None, group_norm: int | None = None):
    from pcreg.models import MTPCRConfig

    return MTPCRConfig.preset(preset).replace(**pcreg_overrides(width, init_dim, group_norm))


# ----------------------------------------------------------------------------------------------------------
# pairs


def _rotation(rng: np.random.Generator, degrees: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = math.radians(degrees)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * k @ k


def raw_pair(dataset: str, seed: int = 0, radius: float = 2.2, offset: float = 1.0, *,
             synthetic: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """A real raw pair ``(target, source, T_target_source, description)`` at the dataset's scale (float64).

    3DMatch: two overlapping balls (``radius``, centres ``offset`` apart) of the indoor sweep
    ``octomap_scan_m.npy``, every scan point in at most one view (a random half each), 3 mm noise, the source
    moved by 25 deg about a random axis and about 0.3 m. KITTI: the bundled LiDAR pair
    (``pcreg.data.load_lidar_pair``). With ``synthetic`` (the fixture, which stores only data pcreg already
    bundles): that LiDAR pair cropped and scaled to 3DMatch's size. A runner synthetic scene when the data is
    missing.
    """
    rng = np.random.default_rng(seed)
    if synthetic:  # the fixture: the LiDAR pair bundled with pcreg (MIT), a crop scaled to 3DMatch's size
        from pcreg.data import load_lidar_pair

        pair = load_lidar_pair()
        keep = lambda p: p[np.linalg.norm(p, axis=1) < FIXTURE_CROP]  # noqa: E731
        T = np.asarray(pair.T_target_source, np.float64).copy()
        T[:3, 3] *= FIXTURE_SCALE
        return (keep(np.asarray(pair.target, np.float64)) * FIXTURE_SCALE,
                keep(np.asarray(pair.source, np.float64)) * FIXTURE_SCALE, T,
                f"the bundled LiDAR pair within {FIXTURE_CROP:g} m of the sensor, scaled by {FIXTURE_SCALE:g} "
                "(3DMatch's size)")
    if dataset == "kitti":
        try:
            from pcreg.data import load_lidar_pair

            pair = load_lidar_pair()
            return (np.asarray(pair.target, np.float64), np.asarray(pair.source, np.float64),
                    np.asarray(pair.T_target_source, np.float64), "pcreg.data.load_lidar_pair() (real LiDAR frames)")
        except Exception as exc:  # pragma: no cover - the pair is bundled
            ref, src, T = ur.synthetic_pair("kitti", 20000, seed)
            return ref, src, T, f"runner synthetic street scene (LiDAR pair unavailable: {exc})"
    if not INDOOR_SCAN.is_file():
        ref, src, T = ur.synthetic_pair("3dmatch", 20000, seed)
        return ref, src, T, "runner synthetic room corner (indoor scan unavailable)"
    scan = np.load(INDOOR_SCAN).astype(np.float64)
    dist = np.linalg.norm(scan, axis=1)
    centre = np.median(scan[(dist > 1.5) & (dist < 4.0)], axis=0)
    shift = np.array([offset, 0.0, 0.0])
    half = rng.random(len(scan)) < 0.5
    a = scan[half & (np.linalg.norm(scan - centre, axis=1) < radius)]
    b = scan[~half & (np.linalg.norm(scan - (centre + shift), axis=1) < radius)]
    a = a + rng.normal(scale=0.003, size=a.shape)
    b = b + rng.normal(scale=0.003, size=b.shape)
    R, t = _rotation(rng, 25.0), rng.normal(size=3) * 0.3 / math.sqrt(3)
    T = np.eye(4)  # target = source @ R.T + t, so source = (target - t) @ R
    T[:3, :3], T[:3, 3] = R, t
    source = (b - t) @ R
    return a, source, T, (f"two partial views ({radius:g} m balls {offset:g} m apart) of {INDOOR_SCAN.name} (real "
                          f"indoor laser sweep, m), disjoint points, 3 mm noise, source moved 25 deg / ~0.3 m")


def _open3d_voxel(points: np.ndarray, voxel: float) -> np.ndarray:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    return np.asarray(pcd.voxel_down_sample(voxel).points)


def _first_per_voxel(points: np.ndarray, voxel: float) -> np.ndarray:
    _, first = np.unique(np.floor(points / voxel).astype(np.int64), axis=0, return_index=True)
    return points[np.sort(first)]


def level0(points: np.ndarray, dataset: str, data_voxel: float, n_points: int, rng: np.random.Generator) -> np.ndarray:
    """The authors' data voxelization (Open3D on 3DMatch, first point per voxel on KITTI), float32-rounded as
    their loaders return it, then a seeded subset of ``n_points``."""
    vox = _open3d_voxel(points, data_voxel) if dataset == "3dmatch" else _first_per_voxel(points, data_voxel)
    vox = vox.astype(np.float32).astype(np.float64)
    if len(vox) > n_points:
        vox = vox[np.sort(rng.choice(len(vox), n_points, replace=False))]
    return vox


# ----------------------------------------------------------------------------------------------------------
# pyramid conversion


def _pack(ref_idx: torch.Tensor, src_idx: torch.Tensor, n_ref: int, n_src: int) -> torch.Tensor:
    """Two per-cloud index arrays into one packed ``[ref; src]`` array: pad (``>= n`` or < 0) -> n_ref + n_src."""
    total = n_ref + n_src
    r = ref_idx.long()
    s = src_idx.long()
    r = torch.where((r >= n_ref) | (r < 0), torch.full_like(r, total), r)
    s = torch.where((s >= n_src) | (s < 0), torch.full_like(s, total), s + n_ref)
    return torch.cat([r, s], dim=0)


def to_pcreg_pyramid(pyramid: dict):
    """Upstream's two per-cloud pyramids (``UpstreamRun.pyramid``) as pcreg's packed ``[target; source]`` one.

    Points are concatenated per level; every neighbour / subsampling index is shifted into the packed level
    and its padding (upstream: the cloud's size, the shadow point) becomes the packed size of the support
    level. Upstream has no level-0 upsampling (its decoder stops at level 1); pcreg's is computed the same way
    (``knn_points`` K=1 of level 0 into level 1), for completeness only.
    """
    from pcreg.nn.backbone import Pyramid

    ref, src = pyramid["ref"], pyramid["src"]
    levels = len(ref["points"])
    pts = [torch.cat([torch.as_tensor(ref["points"][i]), torch.as_tensor(src["points"][i])]).double()
           for i in range(levels)]
    n = [(int(len(ref["points"][i])), int(len(src["points"][i]))) for i in range(levels)]
    lengths = [torch.tensor(c, dtype=torch.long) for c in n]
    neighbors = [_pack(torch.as_tensor(ref["neighbors"][i]), torch.as_tensor(src["neighbors"][i]), *n[i])
                 for i in range(levels)]
    subsampling = [_pack(torch.as_tensor(ref["subsampling"][i]), torch.as_tensor(src["subsampling"][i]), *n[i])
                   for i in range(levels - 1)]
    upsampling = []
    for i in range(levels - 1):
        ups = []
        for side in (ref, src):
            u = side["upsampling"][i] if i < len(side["upsampling"]) else None
            if u is None:
                p0, p1 = torch.as_tensor(side["points"][i]).double(), torch.as_tensor(side["points"][i + 1]).double()
                u = ur.knn_points(p0[None], p1[None], K=1).idx[0]
            ups.append(torch.as_tensor(u).long().reshape(-1, 1))
        upsampling.append(torch.cat([ups[0], ups[1] + n[i + 1][0]]))
    radii = [float(r) for r in ref.get("radii", [0.0] * levels)]
    return Pyramid(pts, lengths, neighbors, subsampling, upsampling, radii)


def detector_neighbors(pyramid: dict, k: int = 32) -> tuple[torch.Tensor, torch.Tensor]:
    """Each node's ``k`` nearest level-1 points per cloud, as upstream's ``knn_group`` finds them.

    ``knn_points(level 2, level 1, K=k)``: the runner's stand-in for pytorch3d, the function upstream's detector
    called in the run (sorted by squared distance summed over x, y, z in order; ties to the lower index).
    """
    out = []
    for side in ("ref", "src"):
        nodes = torch.as_tensor(pyramid[side]["points"][2]).double()
        dense = torch.as_tensor(pyramid[side]["points"][1]).double()
        if dense.shape[0] < k:
            raise ValueError(f"{side}: level 1 has {dense.shape[0]} points, fewer than the detector's k={k} "
                             "(upstream would then gather point 0; use more points)")
        out.append(ur.knn_points(nodes[None], dense[None], K=k).idx[0])
    return out[0], out[1]


def pcreg_inputs(pyramid: dict, k: int = 32, neighbors: tuple | None = None):
    from pcreg.models import MTPCRInputs

    pyr = to_pcreg_pyramid(pyramid)
    nb = neighbors if neighbors is not None else detector_neighbors(pyramid, k)
    nt, ns = int(pyr.lengths[0][0]), int(pyr.lengths[0][1])
    return MTPCRInputs(pyr, (torch.as_tensor(nb[0]).long(), torch.as_tensor(nb[1]).long()),
                       np.arange(nt), np.arange(ns))


# ----------------------------------------------------------------------------------------------------------
# stages

CLOUDS = (("target", "ref"), ("source", "src"))
EXACT = "exact"


def _rows_lookup(rows: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """Index of each row of ``rows`` (..., 3) in ``table`` (n, 3), by exact equality (-1 when absent)."""
    index = {tuple(r): i for i, r in reversed(list(enumerate(table.double().tolist())))}
    flat = rows.reshape(-1, rows.shape[-1]).double().tolist()
    return torch.tensor([index.get(tuple(r), -1) for r in flat], dtype=torch.long).reshape(rows.shape[:-1])


def _sq(x: torch.Tensor) -> torch.Tensor:
    """Drop the leading batch axes of size 1 that upstream keeps."""
    x = x.detach()
    while x.dim() > 1 and x.shape[0] == 1:
        x = x[0]
    return x


def upstream_stages(run, kind: str, levels: int, blocks: int) -> dict[str, torch.Tensor]:
    """The canonical stages (pcreg's names: target / source) of an upstream run (ref / src)."""
    st = run.stages
    out: dict[str, torch.Tensor] = {}
    for c, u in CLOUDS:
        bb = st["backbone"][u]
        for j in range(1, levels):
            out[f"backbone.level{j}.{c}"] = _sq(bb["feats"][j - 1])
        out[f"keypoints.{c}"] = _sq(bb["keypoints"])
        out[f"sigma.{c}"] = _sq(bb["sigma"]).reshape(-1)
        out[f"descriptors.{c}"] = _sq(bb["desc"])
    co = st["coarse"]
    for c, u in CLOUDS:
        out[f"coarse.superpoint_proj.{c}"] = _sq(co["in_proj"][f"{u}_nodes"])
        out[f"coarse.node_proj.{c}"] = _sq(co["in_proj"][f"{u}_semidense"])
        if "embedding" in co and kind == "cast":
            out[f"coarse.embedding.{c}"] = _sq(co["embedding"][u])
        lc = co["linear_cross"][u]
        out[f"coarse.node_cross.{c}"] = _sq(lc[0] if isinstance(lc, (tuple, list)) else lc)
    for b, blk in enumerate(co["blocks"]):
        for c, u in CLOUDS:
            for name in ("self", "cross", "up", "down", "consistency", "spot_guided"):
                v = blk[name][u]
                out[f"coarse.block{b}.{name}.{c}"] = _sq(v[0] if isinstance(v, (tuple, list)) else v)
            out[f"coarse.block{b}.compatibility.{c}"] = _sq(blk["compatibility"][u]).reshape(-1)
            out[f"coarse.block{b}.seeds.{c}"] = torch.sort(_sq(blk["seeds"][u]).reshape(-1).long()).values
        out[f"coarse.block{b}.scores"] = _sq(blk["matching_scores"])
    for c, u in CLOUDS:
        out[f"coarse.output.{c}"] = _sq(co["output"][u])
        if "overlap" in st:
            out[f"overlap.{c}"] = _sq(st["overlap"][u]).reshape(-1)
        out[f"coarse_proj.{c}"] = _sq(st["coarse_feats"][u])
    cm = st["coarse_matching"]
    out["coarse_scores"] = _sq(cm["scores"])
    corr = torch.stack([cm["ref_indices"].long(), cm["src_indices"].long()], dim=1)
    out["coarse_correspondences"] = _sorted_pairs(corr)
    anchors = st["consistency_filter"]["ref_corres_xyz"].detach()
    out["keypoint_correspondences"] = _rows_lookup(anchors, out["keypoints.target"])
    cand = st["keypoint_matching"]["inputs"]["src_knn_kpts"].detach()
    out["keypoint_candidates"] = _rows_lookup(cand, out["keypoints.source"])
    out["anchor_points"] = anchors
    out["candidate_points"] = cand
    out["matching_logits"] = _sq(st["keypoint_matching"]["match_logits"])
    out["virtual_points"] = _sq(st["keypoint_matching"]["src_corres_xyz"])
    out["correspondence_features"] = _sq(st["corres_embedding"])
    out["inlier_weights"] = _sq(st["consistency_filter"]["corr_weight"]).reshape(-1)
    out["pose_weights"] = _sq(st["svd"][0]["weights"]).reshape(-1)  # after the RANSAC filter when it is on
    out["initial_transform"] = _sq(st["svd"][0]["transform"])
    out["fine.descriptors.target"] = _sq(st["fine"]["ref_desc"])
    out["fine.descriptors.source"] = _sq(st["fine"]["src_desc"])
    out["fine.dense_target"] = _sq(st["fine"]["ref_corres"])
    out["fine.dense_weights"] = _sq(st["fine"]["weight"]).reshape(-1)
    out["transform"] = _sq(st["refined_transform"])
    return {k: v.detach().clone() for k, v in out.items()}


def _sorted_pairs(pairs: torch.Tensor) -> torch.Tensor:
    pairs = pairs.long().reshape(-1, 2)
    if pairs.shape[0] == 0:
        return pairs
    key = pairs[:, 0] * (int(pairs[:, 1].max()) + 1) + pairs[:, 1]
    return pairs[torch.argsort(key)]


EXACT_STAGES = ("coarse_correspondences", "keypoint_correspondences", "keypoint_candidates")


def is_exact(stage: str) -> bool:
    return stage in EXACT_STAGES or ".seeds." in stage


@contextlib.contextmanager
def _record_seeds(store: list):
    """Record pcreg's seed selection (``pcreg.nn.coarse.select_seeds``, a function) during a forward."""
    import pcreg.nn.coarse as coarse_module

    original = coarse_module.select_seeds

    def wrapper(*args, **kwargs):
        out = original(*args, **kwargs)
        store.append(out)
        return out

    coarse_module.select_seeds = wrapper
    try:
        yield
    finally:
        coarse_module.select_seeds = original


def pcreg_stages(model, inputs) -> tuple[dict[str, torch.Tensor], Any]:
    """Run pcreg's forward (no grad) and return its canonical stages and the :class:`MTPCROutput`."""
    calls: dict[str, list] = {}
    co = model.coarse
    stack = co.superpoint_stack
    modules = {"backbone": model.backbone, "superpoint_proj": co.superpoint_proj, "node_proj": co.node_proj,
               "node_cross": co.node_cross, "coarse_proj": model.coarse_proj,
               "kp_feature": model.keypoint_matching.feature, "fine_proj": model.fine_matching.proj}
    if stack.embedding is not None:
        modules["embedding"] = stack.embedding
    for b, blk in enumerate(stack.blocks):
        modules[f"self{b}"] = blk.self_stage
        modules[f"block{b}"] = blk
        modules[f"up{b}"] = co.up_outer[b]
        modules[f"down{b}"] = co.down_outer[b]
        modules[f"seed{b}"] = co.seed_attention[b]
        modules[f"spot{b}"] = co.spot_attention[b]
    handles = []
    for name, mod in modules.items():
        calls[name] = []
        handles.append(mod.register_forward_hook(lambda m, a, o, _n=name: calls[_n].append(o)))
    seeds: list = []
    try:
        with torch.no_grad(), _record_seeds(seeds):
            out = model(inputs)
    finally:
        for h in handles:
            h.remove()
    pyr = inputs.pyramid
    levels = pyr.num_stages

    def split(level: int, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        nt = int(pyr.lengths[level][0])
        return x[:nt], x[nt:]

    def one(x):
        return _sq(x[0] if isinstance(x, (tuple, list)) else x)

    st: dict[str, torch.Tensor] = {}
    feats = calls["backbone"][0]
    for j in range(1, levels):
        t, s = split(j, feats[j - 1])
        st[f"backbone.level{j}.target"], st[f"backbone.level{j}.source"] = t, s
    for c in ("target", "source"):
        st[f"keypoints.{c}"] = getattr(out, f"{c}_keypoints")
        st[f"sigma.{c}"] = getattr(out, f"{c}_sigma").reshape(-1)
        st[f"descriptors.{c}"] = getattr(out, f"{c}_descriptors")
    for i, c in enumerate(("target", "source")):
        st[f"coarse.superpoint_proj.{c}"] = one(calls["superpoint_proj"][i])
        st[f"coarse.node_proj.{c}"] = one(calls["node_proj"][i])
        if "embedding" in calls:
            st[f"coarse.embedding.{c}"] = one(calls["embedding"][i])
        st[f"coarse.node_cross.{c}"] = one(calls["node_cross"][i])
    for b in range(len(stack.blocks)):
        blk_out = calls[f"block{b}"][0]
        for i, c in enumerate(("target", "source")):
            st[f"coarse.block{b}.self.{c}"] = one(calls[f"self{b}"][i])
            st[f"coarse.block{b}.cross.{c}"] = _sq(blk_out[i])
            st[f"coarse.block{b}.up.{c}"] = one(calls[f"up{b}"][i])
            st[f"coarse.block{b}.down.{c}"] = one(calls[f"down{b}"][i])
            st[f"coarse.block{b}.consistency.{c}"] = one(calls[f"seed{b}"][i])
            st[f"coarse.block{b}.spot_guided.{c}"] = one(calls[f"spot{b}"][i])
            st[f"coarse.block{b}.compatibility.{c}"] = getattr(out, f"{c}_compatibility")[:, b]
            idx, pad = seeds[2 * b + i]
            st[f"coarse.block{b}.seeds.{c}"] = torch.sort(idx[~pad].reshape(-1).long()).values
        st[f"coarse.block{b}.scores"] = out.spot_scores[b]
    for i, c in enumerate(("target", "source")):
        if out.target_overlap is not None:
            st[f"overlap.{c}"] = getattr(out, f"{c}_overlap").reshape(-1)
        st[f"coarse_proj.{c}"] = one(calls["coarse_proj"][i])
    st["coarse_scores"] = out.coarse_scores
    st["coarse_correspondences"] = _sorted_pairs(out.coarse_correspondences)
    st["keypoint_correspondences"] = out.keypoint_indices.long()
    st["keypoint_candidates"] = _rows_lookup(out.candidate_points, out.source_keypoints)
    st["anchor_points"] = out.anchor_points
    st["candidate_points"] = out.candidate_points
    st["matching_logits"] = out.matching_logits
    st["virtual_points"] = out.virtual_points
    st["correspondence_features"] = one(calls["kp_feature"][0])
    st["inlier_weights"] = torch.sigmoid(out.inlier_logits).reshape(-1)
    st["pose_weights"] = out.inlier_weights.reshape(-1)
    st["initial_transform"] = out.initial_transform
    st["fine.descriptors.target"] = one(calls["fine_proj"][0])
    st["fine.descriptors.source"] = one(calls["fine_proj"][1])
    st["fine.dense_target"] = out.dense_target
    st["fine.dense_weights"] = out.dense_weights.reshape(-1)
    st["transform"] = out.transform
    return st, out


def _coarse_output_hook(model, store: dict):
    def hook(module, args, output):
        store["target"], store["source"] = output.target_feats, output.source_feats
    return model.coarse.register_forward_hook(hook)


def run_pcreg(model, inputs) -> tuple[dict[str, torch.Tensor], Any]:
    """:func:`pcreg_stages` plus the coarse module's own output."""
    store: dict = {}
    handle = _coarse_output_hook(model, store)
    try:
        st, out = pcreg_stages(model, inputs)
    finally:
        handle.remove()
    st["coarse.output.target"], st["coarse.output.source"] = _sq(store["target"]), _sq(store["source"])
    return {k: v.detach() for k, v in st.items() if v is not None}, out


# ----------------------------------------------------------------------------------------------------------
# comparison


@dataclass
class Row:
    preset: str
    stage: str
    shape: str
    abs_err: float | None
    rel_err: float | None
    ok: bool
    note: str = ""


def _shape(x: torch.Tensor | None) -> str:
    if x is None:
        return "-"
    return "x".join(str(s) for s in x.shape) if x.dim() else "scalar"


def compare(preset: str, reference: dict[str, torch.Tensor], got: dict[str, torch.Tensor],
            rtol: float = RTOL) -> list[Row]:
    """One row per reference stage: float stages by max relative error, index stages by identity."""
    rows = []
    for stage, ref in reference.items():
        ref = torch.as_tensor(ref)
        mine = got.get(stage)
        if mine is None:
            rows.append(Row(preset, stage, _shape(ref), None, None, False, "missing on the pcreg side"))
            continue
        mine = torch.as_tensor(mine).detach().cpu()
        if is_exact(stage):
            same = tuple(mine.shape) == tuple(ref.shape) and torch.equal(mine.long(), ref.long())
            note = f"identical ({ref.shape[0]})" if same else _set_diff(stage, ref, mine)
            rows.append(Row(preset, stage, _shape(ref), None, None, same, note))
            continue
        if mine.numel() == ref.numel() and tuple(mine.shape) != tuple(ref.shape):
            mine = mine.reshape(ref.shape)
        if tuple(mine.shape) != tuple(ref.shape):
            rows.append(Row(preset, stage, _shape(ref), None, None, False, f"shape differs: pcreg {_shape(mine)}"))
            continue
        a, b = mine.double(), ref.double()
        if a.numel() == 0:
            rows.append(Row(preset, stage, _shape(ref), 0.0, 0.0, True, "empty"))
            continue
        err = float((a - b).abs().max())
        scale = max(float(b.abs().max()), TINY)
        rel = err / scale
        finite = bool(torch.isfinite(a).all()) and bool(torch.isfinite(b).all())
        rows.append(Row(preset, stage, _shape(ref), err, rel, finite and rel <= rtol, "" if finite else "not finite"))
    return rows


def _set_diff(stage: str, ref: torch.Tensor, mine: torch.Tensor) -> str:
    if ref.dim() == 2 and ref.shape[-1] == 2:
        a = {tuple(r) for r in ref.tolist()}
        b = {tuple(r) for r in mine.reshape(-1, 2).tolist()}
        return f"differ: {len(a & b)} common, {len(b - a)} only pcreg, {len(a - b)} only upstream"
    if ref.dim() == 1:
        a, b = set(ref.tolist()), set(mine.reshape(-1).tolist())
        return f"differ: {len(a & b)} common, {len(b - a)} only pcreg, {len(a - b)} only upstream"
    if tuple(ref.shape) == tuple(mine.shape):
        return f"differ in {int((ref != mine).any(-1).sum())} of {ref.shape[0]} rows"
    return f"differ: shape pcreg {_shape(mine)}"


def print_table(rows: list[Row], out=sys.stdout) -> None:
    w = max(len(r.stage) for r in rows) if rows else 10
    print(f"{'preset':<13} {'stage':<{w}} {'shape':<14} {'max abs err':>11} {'max rel err':>11}  ok", file=out)
    for r in rows:
        a = "-" if r.abs_err is None else f"{r.abs_err:.2e}"
        e = "-" if r.rel_err is None else f"{r.rel_err:.2e}"
        print(f"{r.preset:<13} {r.stage:<{w}} {r.shape:<14} {a:>11} {e:>11}  {'ok' if r.ok else 'FAIL'}"
              f"{'  ' + r.note if r.note else ''}", file=out)


# ----------------------------------------------------------------------------------------------------------
# loading pcreg


def load_pcreg(checkpoint: Path, config):
    """pcreg's MT-PCR from an upstream checkpoint, through :mod:`pcreg.models.upstream`, float64, eval."""
    from pcreg.models import upstream as up

    return up.load_upstream(checkpoint, config, dtype=torch.float64).eval()


# ----------------------------------------------------------------------------------------------------------
# preprocessing comparison


def _match_points(a: np.ndarray, b: np.ndarray, tol: float) -> tuple[np.ndarray, int]:
    """For each row of ``a`` the index of an identical (within ``tol``) row of ``b`` (mutual), else -1."""
    from scipy.spatial import cKDTree

    if len(a) == 0 or len(b) == 0:
        return np.full(len(a), -1), 0
    d_ab, i_ab = cKDTree(b).query(a)
    d_ba, i_ba = cKDTree(a).query(b)
    ok = (d_ab <= tol) & (i_ba[i_ab] == np.arange(len(a)))
    match = np.where(ok, i_ab, -1)
    return match, int(ok.sum())


def _neighbour_agreement(nb_a: np.ndarray, nb_b: np.ndarray, match_q: np.ndarray, match_s: np.ndarray,
                         n_sa: int, n_sb: int) -> tuple[int, int]:
    """How many matched queries have the same neighbour set (a's indices mapped into b's)."""
    same = total = 0
    for qa, qb in enumerate(match_q):
        if qb < 0:
            continue
        total += 1
        sa = {int(match_s[j]) if match_s[j] >= 0 else -2 for j in nb_a[qa] if 0 <= j < n_sa}
        sb = {int(j) for j in nb_b[qb] if 0 <= j < n_sb}
        same += sa == sb
    return same, total


def _split_pcreg_pyramid(pyr) -> dict:
    """pcreg's packed Pyramid as two per-cloud pyramids with local indices (padding = the cloud's size)."""
    out = {}
    levels = pyr.num_stages
    for ci, side in enumerate(("ref", "src")):
        d: dict[str, list] = {"points": [], "neighbors": [], "subsampling": [], "upsampling": []}
        for i in range(levels):
            nt, ns = int(pyr.lengths[i][0]), int(pyr.lengths[i][1])
            lo, n = (0, nt) if ci == 0 else (nt, ns)
            d["points"].append(pyr.points[i][lo:lo + n].double().numpy())

            def local(idx, sup_lo, sup_n):
                idx = idx.numpy().copy()
                bad = (idx < sup_lo) | (idx >= sup_lo + sup_n)
                idx = idx - sup_lo
                idx[bad] = sup_n
                return idx

            d["neighbors"].append(local(pyr.neighbors[i][lo:lo + n], lo, n))
            if i < levels - 1:
                qt, qs = int(pyr.lengths[i + 1][0]), int(pyr.lengths[i + 1][1])
                qlo, qn = (0, qt) if ci == 0 else (qt, qs)
                d["subsampling"].append(local(pyr.subsampling[i][qlo:qlo + qn], lo, n))
        out[side] = d
    return out


def _np_pyramid(p: dict) -> dict:
    return {k: [None if v is None else torch.as_tensor(v).numpy() for v in p[k]]
            for k in ("points", "neighbors", "subsampling")}


def compare_pyramids(mine: dict, theirs: dict, tol: float = 1e-9) -> list[dict]:
    """Per cloud and level: counts, point-set agreement, neighbour and subsampling set agreement."""
    rows = []
    for side, cloud in (("ref", "target"), ("src", "source")):
        a, b = mine[side], theirs[side]
        matches = []
        for i in range(len(b["points"])):
            pa, pb = a["points"][i], b["points"][i]
            match, n_match = _match_points(pa, pb, tol)
            matches.append(match)
            same_order = len(pa) == len(pb) and n_match == len(pa) and bool((match == np.arange(len(pa))).all())
            if same_order:
                points = "identical (same order)"
            elif len(pa) == len(pb) and n_match == len(pa):
                points = "same set, other order"
            else:
                points = f"differ: {n_match} common"
            same, total = _neighbour_agreement(a["neighbors"][i], b["neighbors"][i], match, match, len(pa), len(pb))
            row = {"cloud": cloud, "level": i, "pcreg": len(pa), "upstream": len(pb), "points": points,
                   "neighbours": f"{same}/{total}" if total else "-"}
            if i > 0:
                same_s, total_s = _neighbour_agreement(a["subsampling"][i - 1], b["subsampling"][i - 1], match,
                                                       matches[i - 1], len(a["points"][i - 1]),
                                                       len(b["points"][i - 1]))
                row["subsampling"] = f"{same_s}/{total_s}" if total_s else "-"
            else:
                row["subsampling"] = "-"
            rows.append(row)
    return rows


def upstream_loader(upstream_dir: str, kind: str, dataset: str, points: np.ndarray, cfg, seed: int,
                    workdir: Path) -> np.ndarray:
    """The authors' data loader on ``points`` (written to the file format it reads), float32 as it returns."""
    if dataset == "3dmatch":
        import open3d as o3d

        mod = ur.load_upstream_file(upstream_dir, kind, "data/indoor_data.py")
        path = workdir / "cloud.ply"
        o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)))
        np.random.seed(seed)
        return np.asarray(mod.read_3dmatch_bin_voxel(str(path), cfg.data.npoints, cfg.data.voxel_size))
    mod = ur.load_upstream_file(upstream_dir, kind, "data/kitti_data.py")
    path = workdir / "cloud.bin"
    np.concatenate([points, np.zeros((len(points), 1))], 1).astype(np.float32).tofile(path)
    np.random.seed(seed)
    return np.asarray(mod.read_kitti_bin_voxel(str(path), cfg.data.npoints, cfg.data.voxel_size))


def upstream_preprocess(model, points: np.ndarray) -> dict:
    """Upstream's ``model.preprocess`` (with the runner's stand-ins) as numpy lists."""
    with ur.upstream_runtime(torch.float64), torch.no_grad():
        pts, nbrs, subs, ups = model.preprocess(torch.as_tensor(points, dtype=torch.float64))
    return {"points": [p.numpy() for p in pts], "neighbors": [n.numpy() for n in nbrs],
            "subsampling": [s.numpy() for s in subs]}


def preprocessing_report(preset: str, upstream_dir: str, kind: str, dataset: str, up_model, up_cfg, pcreg_model,
                         target: np.ndarray, source: np.ndarray, seed: int) -> tuple[list[str], bool]:
    """Section 6: pcreg's preprocess against upstream's data loader + model.preprocess on the same raw pair."""
    from pcreg.nn.backbone import build_pyramid

    lines = []
    with tempfile.TemporaryDirectory() as tmp:
        up_t = upstream_loader(upstream_dir, kind, dataset, target, up_cfg, seed, Path(tmp))
        up_s = upstream_loader(upstream_dir, kind, dataset, source, up_cfg, seed + 1, Path(tmp))
    theirs = {"ref": upstream_preprocess(up_model, up_t), "src": upstream_preprocess(up_model, up_s)}
    inputs = pcreg_model.preprocess(source, target, random_state=seed)
    mine = _split_pcreg_pyramid(inputs.pyramid)
    cfg = pcreg_model.config
    lines.append(f"[{preset}] preprocessing, raw pair {len(target)} / {len(source)} points: upstream loader "
                 f"({'Open3D voxel_down_sample' if dataset == '3dmatch' else 'ME sparse_quantize (first point)'} "
                 f"at {up_cfg.data.voxel_size}, npoints {up_cfg.data.npoints}) + model.preprocess, vs pcreg "
                 f"MTPCR.preprocess (level-0 voxel {cfg.voxel_size}, max_points {cfg.backbone.max_points})")
    rows = compare_pyramids(mine, theirs)
    lines += _format_pyramid_rows(rows)
    # pcreg's pyramid builder fed upstream's own level 0
    lvl0 = np.concatenate([theirs["ref"]["points"][0], theirs["src"]["points"][0]])
    pyr = build_pyramid(lvl0, [len(theirs["ref"]["points"][0]), len(theirs["src"]["points"][0])],
                        **cfg.backbone.pyramid_kwargs())
    mine_b = _split_pcreg_pyramid(pyr)
    rows_b = compare_pyramids(mine_b, theirs)
    lines.append(f"[{preset}] pcreg build_pyramid fed upstream's level 0 (the model.preprocess part alone):")
    lines += _format_pyramid_rows(rows_b)
    identical_b = all(r["points"].startswith("identical") and _full(r["neighbours"]) and _full(r["subsampling"])
                      for r in rows_b)
    same_idx, err = _exact_pyramid(mine_b, theirs)
    verdict = ("every neighbour / subsampling index array identical, points within "
               f"{err:.1e} (voxel means summed in another order than MinkowskiEngine's sum x * (1/n))"
               if same_idx else ("the same point and neighbour sets, index arrays ordered differently" if identical_b
                                 else "DIFFERENT"))
    lines.append(f"[{preset}] build_pyramid vs upstream model.preprocess on the same level 0: {verdict}")
    lines += _preprocessing_notes(dataset, kind, rows, up_t, up_s, target, source, cfg, up_cfg)
    return lines, identical_b


def _full(s: str) -> bool:
    if s == "-":
        return True
    a, b = s.split("/")
    return a == b


def _exact_pyramid(mine: dict, theirs: dict) -> tuple[bool, float]:
    """(every index array equal, max |point difference|) of two per-cloud pyramids of the same shapes."""
    same, err = True, 0.0
    for side in ("ref", "src"):
        for key in ("points", "neighbors", "subsampling"):
            for x, y in zip(mine[side][key], theirs[side][key]):
                x, y = np.asarray(x), np.asarray(y)
                if x.shape != y.shape:
                    return False, math.inf
                if key == "points":
                    err = max(err, float(np.abs(x - y).max(initial=0.0)))
                else:
                    same &= bool(np.array_equal(x, y))  # both pad with the support cloud's size
    return same, err


def _format_pyramid_rows(rows: list[dict]) -> list[str]:
    out = [f"    {'cloud':<7} {'level':>5} {'pcreg':>7} {'upstream':>8}  {'points':<26} {'neighbour sets':>15} "
           f"{'subsampling sets':>17}"]
    for r in rows:
        out.append(f"    {r['cloud']:<7} {r['level']:>5} {r['pcreg']:>7} {r['upstream']:>8}  {r['points']:<26} "
                   f"{r['neighbours']:>15} {r['subsampling']:>17}")
    return out


def _grid_means(points: np.ndarray, origin: np.ndarray, voxel: float) -> np.ndarray:
    """Voxel means of ``points`` on the grid ``floor((p - origin) / voxel)``, in first-occurrence order."""
    keys = np.floor((points - origin) / voxel).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    sums = np.zeros((len(first), 3))
    np.add.at(sums, rank[inverse], points)
    return sums / np.bincount(rank[inverse])[:, None]


def _preprocessing_notes(dataset, kind, rows, up_t, up_s, target, source, cfg, up_cfg) -> list[str]:
    notes = ["    why:"]
    if dataset == "3dmatch":
        notes.append("    - level 0: upstream's loader is Open3D voxel_down_sample (grid anchored at "
                     "min_bound - voxel/2, voxel means, output in Open3D's hash-map order) then np.random.choice(npoints) when the cloud "
                     "is larger, float32; pcreg's preprocess averages voxels on a grid anchored at the cloud's minimum "
                     "corner (pcreg.ops.grid_subsample), in first-occurrence order, float64, and its max_points subset "
                     "is its own seeded generator (sorted). So the voxel sets differ (half a voxel of grid offset) and "
                     "so does the order; every level above inherits it.")
    else:
        notes.append("    - level 0: upstream's KITTI loader keeps one raw point per 0.2/0.3 voxel (ME sparse_quantize "
                     "on floor(p / voxel), first point here, arbitrary in real ME), then the npoints nearest to the "
                     "sensor, then drops points within 3 m of the sensor or below z = -3.5; pcreg's preprocess "
                     "averages each voxel (barycentres, grid at the cloud's minimum corner) and applies neither the "
                     "range sort nor the two filters.")
    voxel = float(up_cfg.data.voxel_size)
    for name, raw, loaded in (("target", target, up_t), ("source", source, up_s)):
        line = f"    - {name}: upstream's loader kept {len(loaded)} of {len(raw)} raw points"
        if dataset == "3dmatch":
            o3d_pts = _open3d_voxel(raw, voxel)
            shifted = _grid_means(raw, raw.min(0) - voxel / 2, voxel)
            at_min = _grid_means(raw, raw.min(0), voxel)
            m_shift, n_shift = _match_points(o3d_pts, shifted, 1e-9)
            _, n_min = _match_points(o3d_pts, at_min, 1e-9)
            in_order = n_shift == len(o3d_pts) == len(shifted) and bool((m_shift == np.arange(len(m_shift))).all())
            line += (f"; Open3D made {len(o3d_pts)} voxels: voxel means on a grid at min - voxel/2 reproduce "
                     f"{n_shift} of them ({'in first-occurrence order' if in_order else 'in another order'}), "
                     f"a grid at the minimum corner (pcreg's) {n_min} of its {len(at_min)}")
        else:
            keys = np.floor(raw.astype(np.float32) / np.float32(voxel))
            n_vox = len(np.unique(keys, axis=0))
            line += (f"; {n_vox} ME voxels before the range selection and filters, "
                     f"{len(_grid_means(raw, raw.min(0), voxel))} voxels on pcreg's grid (at the minimum corner)")
        notes.append(line)
    notes.append("    - levels >= 1: upstream voxel-averages the previous level with MinkowskiEngine on "
                 "floor(p / voxel) (GPU hash order: not reproducible; the runner's stand-in uses first occurrence, as pcreg's "
                 "subsample_origin='zero'); neighbours are the first K in index order (ball_query), so a different "
                 "level-0 order changes the neighbour sets wherever a ball holds more than the limit.")
    notes.append("    - the parity table above feeds upstream's own pyramid to pcreg, so it is not affected.")
    return notes


# ----------------------------------------------------------------------------------------------------------
# one preset


@dataclass
class PresetResult:
    rows: list[Row]
    info: list[str]
    preprocessing: list[str]
    data: dict | None = None


def round_weights(model, dtype=torch.float32) -> None:
    """Round every floating-point weight of ``model`` to ``dtype`` in place (the model keeps its own dtype)."""
    with torch.no_grad():
        for t in list(model.parameters()) + list(model.buffers()):
            if t.is_floating_point():
                t.copy_(t.to(dtype).to(t.dtype))


def run_preset(preset: str, upstream_dir: str, *, width: str, points: int, seed: int, workdir: Path,
               init_dim: int | None = None, group_norm: int | None = None, float32_weights: bool = False,
               preprocessing: bool = True, keep: bool = False, ransac_filter: bool = True,
               pair_geometry: tuple[float, float] | None = None, synthetic: bool = False) -> PresetResult:
    kind, dataset = PRESETS[preset]
    info = []
    t0 = time.perf_counter()
    up_model, up_cfg = ur.build_upstream_model(upstream_dir, kind, dataset, width=width, seed=seed,
                                               overrides=upstream_overrides(dataset, width, init_dim),
                                               group_norm=group_norm)
    if float32_weights:
        round_weights(up_model)
    ckpt = ur.save_upstream_checkpoint(up_model, workdir / f"{preset}.pth", cfg=up_cfg,
                                       dtype=torch.float32 if float32_weights else None)
    config = pcreg_config(preset, width, init_dim, group_norm)
    model = load_pcreg(ckpt, config)
    t_build = time.perf_counter() - t0
    n_values = sum(v.numel() for v in up_model.state_dict().values())
    patch = f", group_norm={group_norm} (harness patch)" if group_norm else ""
    info.append(f"[{preset}] upstream {kind} config/{dataset}.json, width={width}, overrides "
                f"{dict(up_cfg.pcreg_runner.overrides)}{patch}"
                f": {n_values:,} values; checkpoint {ckpt.name} loaded by pcreg.models.upstream.load_upstream "
                f"({t_build:.1f} s)")
    target_raw, source_raw, T, description = raw_pair(dataset, seed, *(pair_geometry or ()), synthetic=synthetic)
    rng = np.random.default_rng(seed + 1)
    data_voxel = float(up_cfg.data.voxel_size)
    target = level0(target_raw, dataset, data_voxel, points, rng)
    source = level0(source_raw, dataset, data_voxel, points, rng)
    info.append(f"[{preset}] pair: {description}; level 0 = data voxel {data_voxel} + seeded subset: "
                f"{len(target)} target / {len(source)} source points")
    t1 = time.perf_counter()
    run = ur.run_upstream(up_model, target, source, T)
    t_up = time.perf_counter() - t1
    levels = len(run.pyramid["ref"]["points"])
    blocks = int(up_cfg.model.blocks)
    reference = upstream_stages(run, kind, levels, blocks)
    inputs = pcreg_inputs(run.pyramid, config.keypoints.detector_k)
    t2 = time.perf_counter()
    got, out = run_pcreg(model, inputs)
    t_pc = time.perf_counter() - t2
    info.append(f"[{preset}] pyramid target {run.pyramid['ref']['lengths']}, source {run.pyramid['src']['lengths']}; "
                f"{reference['coarse_correspondences'].shape[0]} coarse / {reference['anchor_points'].shape[0]} "
                f"keypoint correspondences; forward upstream {t_up:.1f} s, pcreg {t_pc:.1f} s")
    rows = compare(preset, reference, got)
    if dataset == "3dmatch" and ransac_filter:
        extra, note = ransac_filter_check(preset, up_model, up_cfg, model, config, run, reference, inputs, target,
                                          source, T, kind, levels, blocks)
        rows += extra
        info.append(note)
    pre = []
    if preprocessing:
        try:
            pre, _ = preprocessing_report(preset, upstream_dir, kind, dataset, up_model, up_cfg, model, target_raw,
                                          source_raw, seed)
        except Exception as exc:  # report, do not hide the parity table
            pre = [f"[{preset}] preprocessing comparison failed: {type(exc).__name__}: {exc}"]
    data = None
    if keep:
        data = {"config": config, "checkpoint": ckpt, "pyramid": run.pyramid, "reference": reference,
                "detector_neighbors": tuple(t.clone() for t in inputs.detector_neighbors), "gt": T,
                "rows": rows}
    return PresetResult(rows, info, pre, data)


RANSAC_STAGES = ("pose_weights", "initial_transform", "fine.dense_target", "fine.dense_weights", "transform")


def ransac_filter_check(preset, up_model, up_cfg, model, config, run, reference, inputs, target, source, T, kind,
                        levels, blocks) -> tuple[list[Row], str]:
    """The RANSAC *filter* path with RANSAC itself replaced by one fixed pose on both sides.

    RANSAC is random (Open3D's, multithreaded, on upstream's side; pcreg's seeded one on pcreg's), so both are
    given the same pose, upstream's initial transform of the main run: upstream's
    ``registration_ransac_based_on_correspondence`` (with ``model.ransac = True`` and ``ransac_filter`` from its
    config, 0.1) and pcreg's ``MTPCR._coarse_ransac`` (with ``inference__pose="ransac"``) return it. Then the
    keypoint correspondences farther than ``ransac_filter`` under that pose get weight 0 on both sides before the
    SVD; the stages from those weights on are compared (rows ``ransac-filter:<stage>``).
    """
    fixed = reference["initial_transform"].clone()
    # the filter distance: the configured one (0.1 m) when it keeps at least half of the correspondences under
    # that pose, else a value between two residuals that keeps about half (an untrained network's virtual
    # points are far from its anchors; fewer than 3 kept weights is the degenerate case, reported apart)
    anchors, virtual = reference["anchor_points"], reference["virtual_points"]
    residual = torch.sort((anchors - (virtual @ fixed[:3, :3].T + fixed[:3, 3])).norm(dim=1)).values
    threshold = float(up_cfg.model.ransac_filter)
    if len(residual) >= 6 and int((residual < threshold).sum()) < len(residual) // 2:
        h = len(residual) // 2
        threshold = float(0.5 * (residual[h - 1] + residual[h]))
    entry = ur._entry_for(up_model)
    mod = entry.model_module
    with contextlib.ExitStack() as stack:
        stack.enter_context(ur._set_attr(mod, "registration_ransac_based_on_correspondence",
                                         lambda *a, **k: fixed.clone()))
        stack.enter_context(ur._set_attr(up_model, "ransac", True))
        stack.enter_context(ur._set_attr(up_model, "ransac_filter", threshold))
        run2 = ur.run_upstream(up_model, target, source, T, pyramid=run.pyramid)
        stack.enter_context(ur._set_attr(model, "config", config.replace(inference__pose="ransac",
                                                                          inference__ransac_filter=threshold
                                                                          / config.backbone.voxel_size)))
        stack.enter_context(ur._set_attr(model, "_coarse_ransac", lambda *a, **k: fixed.to(torch.float64)))
        got2, _ = run_pcreg(model, inputs)
    ref2 = upstream_stages(run2, kind, levels, blocks)
    rows = compare(preset, {f"ransac-filter:{k}": ref2[k] for k in RANSAC_STAGES},
                   {f"ransac-filter:{k}": got2[k] for k in RANSAC_STAGES})
    kept = int((ref2["pose_weights"] > 0).sum())
    return rows, (f"[{preset}] RANSAC filter check: both RANSACs replaced by one fixed pose (upstream's initial "
                  f"transform), filter distance {threshold:.4g} m (config {float(up_cfg.model.ransac_filter)} m "
                  f"keeps {int((residual < float(up_cfg.model.ransac_filter)).sum())}): {kept} of "
                  f"{ref2['pose_weights'].numel()} keypoint correspondences keep their weight")


# ----------------------------------------------------------------------------------------------------------
# fixture


def write_fixture(path: Path, upstream_dir: str, *, seed: int, preset: str = "3dmatch",
                  points: int = FIXTURE_POINTS) -> tuple[list[str], bool]:
    """Write ``path`` (.npz) and its checkpoint (``path`` with suffix .pth) from a run of the fixture network."""
    path = Path(path)
    with tempfile.TemporaryDirectory() as tmp:
        res = run_preset(preset, upstream_dir, width="reduced", points=points, seed=seed, workdir=Path(tmp),
                         init_dim=FIXTURE_INIT_DIM, group_norm=FIXTURE_GROUP_NORM, float32_weights=True,
                         preprocessing=False, keep=True, ransac_filter=False, synthetic=True)
        d = res.data
        ckpt_path = path.with_suffix(".pth")
        path.parent.mkdir(parents=True, exist_ok=True)
        state = torch.load(d["checkpoint"], weights_only=True)
        state.pop("optimizer", None)  # not needed to load the weights; keeps the file small
        state.pop("scheduler", None)
        torch.save(state, ckpt_path)
    arrays: dict[str, np.ndarray] = {
        "config_json": np.array(json.dumps(d["config"].to_dict())),
        "preset": np.array(preset),
        "checkpoint": np.array(ckpt_path.name),
        "gt_transform": np.asarray(d["gt"], np.float64),
        "rtol": np.array(RTOL),
    }
    for side in ("ref", "src"):
        p = d["pyramid"][side]
        for i, v in enumerate(p["points"]):
            arrays[f"pyramid/{side}/points/{i}"] = torch.as_tensor(v).double().numpy()
        for key in ("neighbors", "subsampling", "upsampling"):
            for i, v in enumerate(p[key]):
                if v is not None:
                    arrays[f"pyramid/{side}/{key}/{i}"] = torch.as_tensor(v).numpy().astype(np.int32)
    for side, nb in zip(("target", "source"), d["detector_neighbors"]):
        arrays[f"detector_neighbors/{side}"] = nb.numpy().astype(np.int32)
    for key, v in d["reference"].items():
        v = v.detach().cpu()
        if not v.is_floating_point():
            arrays[f"stage/{key}"] = v.numpy().astype(np.int32)
        else:  # large stages in float32 (a relative storage error <= 6e-8, inside RTOL), the rest in float64
            arrays[f"stage/{key}"] = v.double().numpy().astype(np.float32 if v.numel() > FIXTURE_FLOAT32_ABOVE
                                                                else np.float64)
    np.savez_compressed(path, **arrays)
    failed = [r.stage for r in d["rows"] if not r.ok]
    size = path.stat().st_size + ckpt_path.stat().st_size
    lines = res.info + [f"fixture: {path} ({path.stat().st_size / 1e6:.2f} MB) + {ckpt_path.name} "
                        f"({ckpt_path.stat().st_size / 1e6:.2f} MB) = {size / 1e6:.2f} MB; {len(d['reference'])} "
                        f"stages; pcreg on it: {'all stages ok' if not failed else 'FAILED ' + ' '.join(failed)}"]
    return lines, not failed


def load_fixture(path: Path) -> dict:
    """Read a fixture written by :func:`write_fixture` (no upstream code needed)."""
    from pcreg.models import MTPCRConfig

    path = Path(path)
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    pyramid: dict = {"ref": {}, "src": {}}
    for side in ("ref", "src"):
        for key in ("points", "neighbors", "subsampling", "upsampling"):
            items = sorted((int(k.rsplit("/", 1)[1]), v) for k, v in arrays.items()
                           if k.startswith(f"pyramid/{side}/{key}/"))
            lst = [torch.from_numpy(v.astype(np.int64) if key != "points" else v) for _, v in items]
            if key == "upsampling":
                lst = [None] + lst  # upstream has no level-0 upsampling
            pyramid[side][key] = lst
    stages = {k[len("stage/"):]: torch.from_numpy(v.astype(np.int64) if v.dtype.kind in "iu" else v)
              for k, v in arrays.items() if k.startswith("stage/")}
    neighbors = tuple(torch.from_numpy(arrays[f"detector_neighbors/{s}"].astype(np.int64))
                      for s in ("target", "source"))
    return {"config": MTPCRConfig.from_dict(json.loads(str(arrays["config_json"]))),
            "checkpoint": path.with_name(str(arrays["checkpoint"])), "pyramid": pyramid, "stages": stages,
            "detector_neighbors": neighbors, "preset": str(arrays["preset"]), "rtol": float(arrays["rtol"])}


# ----------------------------------------------------------------------------------------------------------
# command line


def first_failure(rows: list[Row]) -> str | None:
    for r in rows:
        if not r.ok:
            return r.stage
    return None


STAGE_GROUPS = (
    ("backbone features, every level", ("backbone.",)),
    ("keypoints, sigmas, descriptors", ("keypoints.", "sigma.", "descriptors.")),
    ("input projections, node cross-attention, geometric embedding (CAST)", ("coarse.superpoint_proj", "coarse.node_proj", "coarse.node_cross",
                                                  "coarse.embedding")),
    ("superpoints after each block (self, cross, down-fusion)", ("coarse.block{}.self", "coarse.block{}.cross",
                                                                 "coarse.block{}.down")),
    ("nodes after each block (up-fusion, consistency-aware, spot-guided)", ("coarse.block{}.up",
                                                                            "coarse.block{}.consistency",
                                                                            "coarse.block{}.spot_guided")),
    ("compatibility and scores per block", ("coarse.block{}.compatibility", "coarse.block{}.scores")),
    ("overlap, output projection, coarse scores", ("coarse.output", "overlap.", "coarse_proj.", "coarse_scores")),
    ("keypoint matching (anchors, candidates, logits, virtual points)", ("anchor_points", "candidate_points",
                                                                         "matching_logits", "virtual_points",
                                                                         "correspondence_features")),
    ("inlier weights", ("inlier_weights", "pose_weights")),
    ("initial transform", ("initial_transform",)),
    ("fine descriptors, dense correspondences and weights", ("fine.",)),
    ("final transform", ("transform",)),
    ("RANSAC filter path (both sides given one pose)", ("ransac-filter:",)),
)
"""Rows of the Markdown report: a title and the stage-name prefixes it gathers (``{}``: a block index)."""


def _group_of(stage: str) -> str | None:
    import re

    name = re.sub(r"block\d+", "block{}", stage)
    for title, prefixes in STAGE_GROUPS:
        if any(name == p or name.startswith(p) for p in prefixes):
            return title
    return None


def markdown_report(rows: list[Row], presets: list[str], args: argparse.Namespace, command: str) -> str:
    """The parity table as Markdown: the largest relative error of each stage group, per preset."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from _common import git_revision, machine_description, markdown_table

    header = ["stages", *presets]
    table = []
    for title, _ in STAGE_GROUPS:
        cells, seen = [], False
        for p in presets:
            mine = [r for r in rows if r.preset == p and _group_of(r.stage) == title and not is_exact(r.stage)]
            worst = max((r.rel_err for r in mine if r.rel_err is not None), default=None)
            seen |= bool(mine)
            cells.append("-" if worst is None else f"{worst:.1e}" + ("" if all(r.ok for r in mine) else " FAIL"))
        if seen:
            table.append([title, *cells])
    exact = []
    for p in presets:
        sets = [r for r in rows if r.preset == p and is_exact(r.stage)]
        exact.append(f"{sum(r.ok for r in sets)}/{len(sets)} identical")
    table.append(["index sets (coarse correspondences, kept keypoints, candidates, seeds)", *exact])
    failed = [f"{r.preset}:{r.stage}" for r in rows if not r.ok]
    import datetime

    return "\n".join([
        "Largest relative error `max|pcreg - authors| / max|authors|` per group of stages (float64, CPU), "
        f"{args.width} width, {args.points} points per cloud, seeded random weights saved as the authors' "
        "checkpoint and loaded with `pcreg.models.upstream.load_upstream`; both networks fed the authors' pyramid. "
        "RANSAC off on both sides (the authors' is Open3D's, random); its filter path compared with one given pose.",
        "",
        markdown_table(header, table),
        "",
        f"Result: {'parity: ok' if not failed else 'parity: FAILED ' + ' '.join(failed)}. "
        f"Machine: {machine_description()}; revision {git_revision()}; {datetime.date.today().isoformat()}; "
        f"command: `python scripts/check_upstream_parity.py {command}`.",
        "",
    ])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--upstream", required=True, help="checkout of an1iu/MT-PCR (presets 3dmatch, kitti)")
    parser.add_argument("--cast-upstream", help="checkout of RenlangHuang/CAST (presets cast-3dmatch, cast-kitti)")
    parser.add_argument("--presets", nargs="*", choices=sorted(PRESETS), default=None,
                        help="default: 3dmatch kitti, plus cast-3dmatch cast-kitti with --cast-upstream "
                             "(an empty list with --write-fixture: only the fixture)")
    parser.add_argument("--points", type=int, default=2000, help="level-0 points per cloud (default 2000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--width", choices=("reduced", "full"), default="reduced")
    parser.add_argument("--no-preprocessing", action="store_true", help="skip the preprocessing comparison")
    parser.add_argument("--write-fixture", metavar="PATH", help="also write the CI fixture (.npz + .pth beside it)")
    parser.add_argument("--report", metavar="OUT.md", help="also write the parity table as Markdown (atomically)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.points < 200:
        parser.error("--points must be >= 200")
    presets = args.presets if args.presets is not None else (
        ["3dmatch", "kitti"] + (["cast-3dmatch", "cast-kitti"] if args.cast_upstream else []))
    if not presets and not args.write_fixture:
        parser.error("--presets needs at least one preset (or --write-fixture)")
    folders = {"mtpcr": args.upstream, "cast": args.cast_upstream}
    for p in presets:
        if folders[PRESETS[p][0]] is None:
            parser.error(f"preset {p} needs --cast-upstream (a RenlangHuang/CAST checkout)")
    print("upstream: cfg.model.ransac = False (the 3DMatch config's Open3D RANSAC is random); pcreg: "
          "inference__pose='svd'. float64 on the CPU; b = upstream in max|a - b| / max|b|; tolerance "
          f"{RTOL:g}; index sets must be identical.")
    rows: list[Row] = []
    info: list[str] = []
    pre: list[str] = []
    with tempfile.TemporaryDirectory() as tmp:
        for p in presets:
            try:
                res = run_preset(p, folders[PRESETS[p][0]], width=args.width, points=args.points, seed=args.seed,
                                 workdir=Path(tmp), preprocessing=not args.no_preprocessing)
            except Exception as exc:
                import traceback

                traceback.print_exc()
                rows.append(Row(p, "run", "-", None, None, False, f"{type(exc).__name__}: {exc}"))
                continue
            rows += res.rows
            info += res.info
            pre += res.preprocessing
    for line in info:
        print(line)
    print()
    print_table(rows)
    print()
    for p in presets:
        mine = [r for r in rows if r.preset == p]
        first = first_failure(mine)
        worst = max((r for r in mine if r.rel_err is not None), key=lambda r: r.rel_err, default=None)
        n_exact = sum(is_exact(r.stage) for r in mine)
        print(f"[{p}] {len(mine)} stages compared ({n_exact} index sets); "
              + ("all within tolerance" if first is None else f"first stage outside tolerance: {first}")
              + (f"; largest relative error {worst.rel_err:.1e} ({worst.stage})" if worst is not None else ""))
    if pre:
        print()
        for line in pre:
            print(line)
    if args.write_fixture:
        print()
        lines, fixture_ok = write_fixture(Path(args.write_fixture), args.upstream, seed=args.seed)
        for line in lines:
            print(line)
        if not fixture_ok:
            rows.append(Row("fixture", "pcreg on the fixture", "-", None, None, False))
    failed = [f"{r.preset}:{r.stage}" for r in rows if not r.ok]
    if args.report:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
        from _common import write_text_atomic

        command = (f"--upstream MTPCR_CHECKOUT{' --cast-upstream CAST_CHECKOUT' if args.cast_upstream else ''} "
                   f"--presets {' '.join(presets)} --width {args.width} --points {args.points} --seed {args.seed}")
        write_text_atomic(Path(args.report), markdown_report(rows, presets, args, command))
        print(f"\nwrote {args.report}")
    print()
    print("parity: ok" if not failed else "parity: FAILED " + " ".join(failed))
    return 0 if not failed else 1


if __name__ == "__main__":
    sys.exit(main())
