"""SpotGuidedCoarseMatching: frozen defaults, and the upstream options against a plain re-implementation of the
authors' coarse modules (MT-PCR's SpotGuidedGeoMamba, CAST's SpotGuidedGeoTransformer).

The reference below is written from the semantics of the authors' code, on a state dict with the authors' names
(obtained from pcreg's with :func:`to_upstream`, the mapping of /tmp/up/notes/coarse_keys.md). It follows their
forward step by step: projections, node linear cross-attention, then per block serialize -> Mamba layer (or
geometric self-attention) -> unserialize -> cross-attention -> up-fusion -> down-fusion (from the node features
before the up-fusion) -> dual softmax -> compatibility, seeds, spots -> consistency-aware -> spot-guided attention.
"""

from __future__ import annotations

import math
import re

import pytest
import torch
import torch.nn.functional as F

from pcreg.nn.coarse import DOWN_FUSIONS, DOWN_WEIGHTS, UPSTREAM_OPTIONS, SpotGuidedCoarseMatching

from .test_mamba import checksum, key_hash, mamba_ref, param_sum, world_zorder_ref

D64 = torch.float64


# ---------------------------------------------------------------------------------------------------------
# defaults: frozen before the upstream options existed


def _small_inputs(seed=1, dtype=D64):
    g = torch.Generator().manual_seed(seed)

    def r(*s):
        return torch.rand(*s, generator=g, dtype=dtype)

    def n(*s):
        return torch.randn(*s, generator=g, dtype=dtype)

    return (r(9, 3) * 2, n(9, 16), r(7, 3) * 2, n(7, 16), r(40, 3) * 2, n(40, 8), r(33, 3) * 2, n(33, 8))


# (state-dict size and name/shape hash, parameter sum, checksums of target_feats, source_feats, the two score
# matrices, target and source compatibility), from the code before this change
FROZEN = {
    "hybrid": ((186, "51a172a6997d5e9f"), 2234.2264068650547, [
        (1.8005122655903416, 504.63009090590504), (2.127157388575571, 415.7349830604614),
        (0.3867840202987637, 4.066640667811838), (-0.060106768004306615, 3.067611559879013),
        (0.041951165747978, 4.568148223823675), (0.04428556931177097, 3.92184334553584)]),
    "geometric": ((192, "710b5f9ad395e985"), 504.719662910662, [
        (-0.9640375022101744, 504.575437748481), (-1.4168580313474273, 407.3799978431591),
        (0.796016392610754, 2.607081963740428), (0.350289736455763, 2.5607796949164583),
        (-0.12783933906925365, 4.557232040997527), (0.03944728633384389, 3.7933777081971964)]),
    "transformer": ((184, "aa47add6b37dc5e8"), 504.40565985297326, [
        (0.9636160891038656, 538.5892428904453), (0.6553686725014863, 431.7580399395605),
        (-0.3161857922643397, 3.2478603819023286), (0.22850859818561903, 2.843716982275372),
        (0.225453282180182, 4.347169546941906), (0.19679708693323167, 4.391979329874992)]),
    "mamba": ((154, "f736651527d242cf"), 2160.838792227558, [
        (0.1822210621276259, 515.7872161613693), (0.15830618943745733, 420.554700833077),
        (0.048087489826541846, 3.051077739433694), (0.2973482004441343, 2.282826084210467),
        (-0.03989853386547005, 4.518250045457442), (0.027260931510426474, 3.8622326878091218)]),
}

#: full-size modules (superpoint_dim 1024, node_dim 512): state-dict hash and parameter sum
FROZEN_FULL = {"hybrid": ((269, "f7e916e7b5c5c5ec"), 26442.088443177418),
               "geometric": ((276, "c82c997bbef50a83"), 5667.4015140541605)}


@pytest.mark.parametrize("block", sorted(FROZEN))
def test_defaults_unchanged(block):
    torch.manual_seed(0)
    m = SpotGuidedCoarseMatching(16, 8, d_model=16, num_heads=2, num_blocks=2, group_norm=4, block=block,
                                 orders=["z", "hilbert"]).double().eval()
    keys, psum, outs = FROZEN[block]
    assert key_hash(m) == keys
    assert param_sum(m) == pytest.approx(psum, rel=1e-12)
    with torch.no_grad():
        o = m(*_small_inputs())
    got = [checksum(t) for t in (o.target_feats, o.source_feats, *o.spot_scores, o.target_compatibility,
                                 o.source_compatibility)]
    # not bitwise: numba's fast-math scan may round differently with the memory layout (about 1e-15)
    for g, e in zip(got, outs):
        assert g == pytest.approx(e, rel=1e-10, abs=1e-10)


@pytest.mark.parametrize("block", sorted(FROZEN_FULL))
def test_full_size_default_state_dict_unchanged(block):
    torch.manual_seed(0)
    m = SpotGuidedCoarseMatching(1024, 512, block=block)
    keys, psum = FROZEN_FULL[block]
    assert key_hash(m) == keys
    assert param_sum(m) == pytest.approx(psum, rel=1e-12)
    assert not any(k.endswith("linear.bias") for k in m.state_dict())  # fusion blocks are bias-free by default


def test_signature():
    import inspect

    params = inspect.signature(SpotGuidedCoarseMatching).parameters
    defaults = {k: p.default for k, p in params.items() if p.default is not inspect.Parameter.empty}
    assert defaults == dict(
        d_model=128, num_heads=4, num_blocks=3, block="hybrid", cross_attention="full", orders=("z", "z", "z"),
        grid_size=0.02, depth=16, order_indicator=False, sigma_c=0.15, num_seeds=48, seed_threshold=0.3,
        seed_criterion="above", spot_neighbors=12, spots=4, spot_k=12, sigma_d=0.2, sigma_a=15.0, angle_k=3,
        group_norm=32, dropout=0.0, backend="auto", mamba_layer="pre-norm", mamba_init="rescaled",
        cell_alignment="cloud", down_fusion="after-up", linear_eps=1e-6, fusion_bias=False, down_weights="clamp",
        empty_seeds="zero")
    assert set(UPSTREAM_OPTIONS) <= set(defaults)
    assert all(UPSTREAM_OPTIONS[k] != defaults[k] for k in UPSTREAM_OPTIONS)
    assert DOWN_FUSIONS == ("after-up", "before-up") and DOWN_WEIGHTS == ("clamp", "eps")


def test_option_errors():
    kw = dict(d_model=16, num_heads=2, num_blocks=1, group_norm=4)
    with pytest.raises(ValueError, match="down_fusion must be one of 'after-up', 'before-up'"):
        SpotGuidedCoarseMatching(8, 8, down_fusion="before", **kw)
    with pytest.raises(ValueError, match="down_weights must be one of 'clamp', 'eps'"):
        SpotGuidedCoarseMatching(8, 8, down_weights="inverse", **kw)
    with pytest.raises(ValueError, match="empty_seeds must be one of 'zero', 'bias'"):
        SpotGuidedCoarseMatching(8, 8, empty_seeds=None, **kw)
    with pytest.raises(TypeError, match="fusion_bias must be True or False"):
        SpotGuidedCoarseMatching(8, 8, fusion_bias="yes", **kw)
    with pytest.raises(ValueError, match="mamba_layer must be one of"):
        SpotGuidedCoarseMatching(8, 8, mamba_layer="post", **kw)
    with pytest.raises(ValueError, match="cell_alignment must be one of"):
        SpotGuidedCoarseMatching(8, 8, cell_alignment="grid", **kw)
    with pytest.raises(TypeError, match="spot_neighbors|unexpected keyword argument 'k'"):
        SpotGuidedCoarseMatching(8, 8, k=12, **kw)


def test_fusion_bias_and_down_options():
    torch.manual_seed(0)
    m = SpotGuidedCoarseMatching(16, 8, d_model=16, num_heads=2, num_blocks=2, group_norm=4, fusion_bias=True)
    biases = [k for k in m.state_dict() if re.fullmatch(r"(up|down)_(inner\.\d\.\d|outer\.\d)\.linear\.bias", k)]
    assert len(biases) == 2 * 2 * 3
    b = m.up_inner[0][0].linear.bias.detach()
    assert float(b.abs().max()) <= 1 / 4 and float(b.abs().max()) > 0  # U(-1/sqrt(16), 1/sqrt(16))
    # down weights: 1/(d^2 + 1e-8) from coordinate differences, normalised
    sp, nd = torch.rand(5, 3, dtype=D64), torch.rand(30, 3, dtype=D64)
    m.down_weights = "eps"
    idx, w = m._down_weights(sp, nd)
    raw = 1 / ((nd[idx] - sp[:, None]).pow(2).sum(-1) + 1e-8)
    torch.testing.assert_close(w, raw / raw.sum(1, keepdim=True), rtol=1e-14, atol=0)
    d2 = torch.cdist(sp, nd).pow(2)
    assert torch.equal(idx.sort(1).values, d2.topk(4, dim=1, largest=False).indices.sort(1).values)
    m.down_weights = "clamp"
    idx2, w2 = m._down_weights(sp, sp)  # a superpoint on a node: weight 1/1e-12 dominates
    assert torch.allclose(w2[:, 0], torch.ones(5, dtype=D64))


# ---------------------------------------------------------------------------------------------------------
# pcreg state dict -> the authors' names (the table of /tmp/up/notes/coarse_keys.md)

_TRANSFORMER_LAYER = [  # pcreg TransformerLayer-like suffix -> CAST TransformerLayer suffix
    (r"attention\.proj_(q|k|v|p)\.", r"attention.attention.proj_\1."),
    (r"attention\.proj_out\.", "attention.linear."),
    (r"norm\.", "attention.norm."),
    (r"ffn\.(expand|squeeze|norm)\.", r"output.\1."),
]
_SPARSE_LAYER = [  # pcreg Spot/ConsistencyAware layer -> CAST SparseTransformerLayer
    (r"attention\.proj_(q|k|v)\.", r"proj_\1."),
    (r"attention\.proj_out\.", "linear."),
    (r"norm\.", "norm."),
    (r"ffn\.(expand|squeeze|norm)\.", r"output.\1."),
]
_MAMBA_LAYER = [  # pcreg MambaEncoder (one post-norm layer) -> MT-PCR RPEMambaLayer
    (r"blocks\.0\.mixer\.", "mamba.mamba."),
    (r"blocks\.0\.proj\.", "linear."),
    (r"blocks\.0\.norm\.", "norm."),
    (r"ffns\.0\.fc1\.", "output.expand."),
    (r"ffns\.0\.fc2\.", "output.squeeze."),
    (r"ffns\.0\.norm\.", "output.norm."),
]
_UNARY = [(r"linear\.", "mlp."), (r"norm\.", "norm.norm.")]


def _apply(rules, rest, key):
    for pat, rep in rules:
        m = re.match(pat, rest)
        if m:
            return m.expand(rep) + rest[m.end():]
    raise KeyError(key)


def upstream_key(key: str, root: str = "mamba") -> str:
    """The authors' name of a pcreg key of SpotGuidedCoarseMatching (with the upstream options on)."""
    simple = {"superpoint_proj.": "in_proj1.", "node_proj.": "in_proj2.", "superpoint_stack.embedding.": "embed."}
    for p, q in simple.items():
        if key.startswith(p):
            return f"{root}.{q}{key[len(p):]}"
    if key.startswith("node_cross."):
        return f"{root}.linear_cross_attention." + _apply(_TRANSFORMER_LAYER, key[len("node_cross."):], key)
    m = re.match(r"(up|down)_(inner\.(\d+)\.(\d+)|outer\.(\d+))\.(.*)", key)
    if m:
        side = "upsampling" if m.group(1) == "up" else "downsampling"
        where = f"{m.group(3)}.unary.{m.group(4)}" if m.group(3) is not None else f"{m.group(5)}.output"
        return f"{root}.{side}.{where}." + _apply(_UNARY, m.group(6), key)
    m = re.match(r"superpoint_stack\.blocks\.(\d+)\.(self_stage|cross_stage)\.(.*)", key)
    if m:
        i, stage, rest = m.groups()
        if stage == "cross_stage":
            return f"{root}.cross_attentions.{i}." + _apply(_TRANSFORMER_LAYER, rest, key)
        rules = _MAMBA_LAYER if rest.startswith(("blocks.", "ffns.")) else _TRANSFORMER_LAYER
        return f"{root}.self_attentions.{i}." + _apply(rules, rest, key)
    m = re.match(r"(seed_attention|spot_attention)\.(\d+)\.(.*)", key)
    if m:
        name = "consistency_aware_attentions" if m.group(1) == "seed_attention" else "spot_guided_attentions"
        return f"{root}.{name}.{m.group(2)}." + _apply(_SPARSE_LAYER, m.group(3), key)
    raise KeyError(key)


def to_upstream(module: SpotGuidedCoarseMatching, root: str = "mamba") -> dict[str, torch.Tensor]:
    return {upstream_key(k, root): v for k, v in module.state_dict().items()}


def upstream_key_names(root: str, blocks: int, geometric: bool, mamba: bool) -> set[str]:
    """Every key of the authors' coarse module, from its constructor (without the embedding's buffer)."""
    wb = (".weight", ".bias")
    tl = [f"attention.attention.proj_{x}{s}" for x in "qkv" for s in wb] + [f"attention.{x}{s}" for x in
          ("linear", "norm") for s in wb] + [f"output.{x}{s}" for x in ("expand", "squeeze", "norm") for s in wb]
    sparse = [f"proj_{x}{s}" for x in "qkv" for s in wb] + [f"{x}{s}" for x in ("linear", "norm") for s in wb] + \
        [f"output.{x}{s}" for x in ("expand", "squeeze", "norm") for s in wb]
    unary = [f"mlp{s}" for s in wb] + [f"norm.norm{s}" for s in wb]
    keys = {f"{root}.in_proj{j}{s}" for j in (1, 2) for s in wb}
    keys |= {f"{root}.linear_cross_attention.{k}" for k in tl}
    if geometric or mamba:  # MT-PCR builds the embedding too (its layer ignores it)
        keys |= {f"{root}.embed.proj_{x}{s}" for x in "da" for s in wb}
    if mamba:
        keys |= {f"{root}.order_indicator.{j}{s}" for j in (0, 2) for s in wb}
    for i in range(blocks):
        for side in ("upsampling", "downsampling"):
            keys |= {f"{root}.{side}.{i}.{w}.{k}" for w in ("unary.0", "unary.1", "output") for k in unary}
        keys |= {f"{root}.cross_attentions.{i}.{k}" for k in tl}
        keys |= {f"{root}.spot_guided_attentions.{i}.{k}" for k in sparse}
        keys |= {f"{root}.consistency_aware_attentions.{i}.{k}" for k in sparse}
        keys |= {f"{root}.consistency_aware_attentions.{i}.rpe.linear{s}" for s in wb}
        if mamba:
            mix = ["in_proj.weight", "conv1d.weight", "conv1d.bias", "x_proj.weight", "dt_proj.weight", "dt_proj.bias",
                   "A_log", "D", "out_proj.weight"]
            keys |= {f"{root}.self_attentions.{i}.mamba.mamba.{k}" for k in mix}
            keys |= {f"{root}.self_attentions.{i}.{x}{s}" for x in ("linear", "norm") for s in wb}
            keys |= {f"{root}.self_attentions.{i}.output.{x}{s}" for x in ("expand", "squeeze", "norm") for s in wb}
        else:
            keys |= {f"{root}.self_attentions.{i}.{k}" for k in tl}
            keys |= {f"{root}.self_attentions.{i}.attention.attention.proj_p{s}" for s in wb}
    return keys


#: authors' keys without a pcreg counterpart, by design (see the notes)
def unused_upstream_keys(root: str, blocks: int, mamba: bool) -> set[str]:
    keys = {f"{root}.consistency_aware_attentions.{i}.rpe.linear{s}" for i in range(blocks) for s in (".weight", ".bias")}
    if mamba:
        keys |= {f"{root}.embed.proj_{x}{s}" for x in "da" for s in (".weight", ".bias")}
        keys |= {f"{root}.order_indicator.{j}{s}" for j in (0, 2) for s in (".weight", ".bias")}
    return keys


@pytest.mark.parametrize("block, root", [("hybrid", "mamba"), ("geometric", "transformer")])
def test_key_mapping_covers_the_authors_module(block, root):
    m = SpotGuidedCoarseMatching(1024, 512, block=block, **UPSTREAM_OPTIONS)
    mapped = to_upstream(m, root)
    assert len(mapped) == len(m.state_dict())  # one-to-one
    mamba = block == "hybrid"
    expected = upstream_key_names(root, 3, geometric=not mamba, mamba=mamba)
    assert set(mapped) == expected - unused_upstream_keys(root, 3, mamba)
    shapes = {k: tuple(v.shape) for k, v in mapped.items()}
    assert shapes[f"{root}.in_proj1.weight"] == (128, 1024) and shapes[f"{root}.in_proj2.weight"] == (128, 512)
    if mamba:
        p = f"{root}.self_attentions.0.mamba.mamba."
        assert shapes[p + "in_proj.weight"] == (512, 128) and shapes[p + "conv1d.weight"] == (256, 1, 4)
        assert shapes[p + "x_proj.weight"] == (8 + 32, 256) and shapes[p + "dt_proj.weight"] == (256, 8)
        assert shapes[p + "A_log"] == (256, 16) and shapes[p + "out_proj.weight"] == (128, 256)
        assert shapes[f"{root}.self_attentions.0.output.expand.weight"] == (256, 128)


# ---------------------------------------------------------------------------------------------------------
# the reference (authors' semantics, authors' names)


def _lin(U, x, name):
    return F.linear(x, U[name + ".weight"], U.get(name + ".bias"))


def _ln(U, x, name):
    return F.layer_norm(x, x.shape[-1:], U[name + ".weight"], U[name + ".bias"], 1e-5)


def _output(U, x, name):
    return _ln(U, x + _lin(U, F.relu(_lin(U, x, name + ".expand")), name + ".squeeze"), name + ".norm")


def _unary(U, x, name, groups):
    y = _lin(U, x, name + ".mlp")
    y = F.group_norm(y.T[None], groups, U[name + ".norm.norm.weight"], U[name + ".norm.norm.bias"], 1e-5)[0].T
    return F.leaky_relu(y, 0.1)


def _split(x, h):
    return x.view(x.shape[0], h, -1).transpose(0, 1)  # (H, N, D)


def _attention_layer(U, x, mem, name, h, pos=None):
    """CAST TransformerLayer / RPETransformerLayer (``pos``: the (N, N, C) embedding) on one cloud."""
    a = name + ".attention.attention"
    q, k, v = (_split(_lin(U, t, f"{a}.proj_{c}"), h) for t, c in ((x, "q"), (mem, "k"), (mem, "v")))
    logits = q @ k.transpose(1, 2)
    if pos is not None:
        p = _lin(U, pos, f"{a}.proj_p").view(pos.shape[0], pos.shape[1], h, -1)  # (N, M, H, D)
        logits = logits + torch.einsum("hnd,nmhd->hnm", q, p)
    w = torch.softmax(logits / math.sqrt(q.shape[-1]), dim=-1)
    out = (w @ v).transpose(0, 1).reshape(x.shape[0], -1)
    return _output(U, _ln(U, _lin(U, out, name + ".attention.linear") + x, name + ".attention.norm"), name + ".output")


def _linear_attention_layer(U, x, mem, name, h):
    a = name + ".attention.attention"
    q, k, v = (_split(_lin(U, t, f"{a}.proj_{c}"), h) for t, c in ((x, "q"), (mem, "k"), (mem, "v")))
    q, k = F.elu(q) + 1.0, F.elu(k) + 1.0
    out = (q @ (k.transpose(1, 2) @ v)) / (q @ k.sum(1)[..., None] + 1e-4)
    out = out.transpose(0, 1).reshape(x.shape[0], -1)
    return _output(U, _ln(U, _lin(U, out, name + ".attention.linear") + x, name + ".attention.norm"), name + ".output")


def _sparse_layer(U, x, mem, idx, mask, name, h):
    """CAST SparseTransformerLayer: query i attends to mem[idx[i]], logits - 1e6 (1 - mask)."""
    q = _split(_lin(U, x, name + ".proj_q"), h)  # (H, N, D)
    d = q.shape[-1]
    kk = _lin(U, mem, name + ".proj_k")[idx].view(idx.shape[0], idx.shape[1], h, d)  # (N, S, H, D)
    vv = _lin(U, mem, name + ".proj_v")[idx].view(idx.shape[0], idx.shape[1], h, d)
    logits = torch.einsum("hnd,nshd->hns", q, kk) / math.sqrt(q.shape[-1])
    if mask is not None:
        logits = logits - 1e6 * (1.0 - mask[None])
    w = torch.softmax(logits, dim=-1)
    out = torch.einsum("hns,nshd->nhd", w, vv).reshape(x.shape[0], -1)
    return _output(U, _ln(U, _lin(U, out, name + ".linear") + x, name + ".norm"), name + ".output")


def _mamba_layer(U, x, name):
    h = _lin(U, mamba_ref(x, U, name + ".mamba.mamba."), name + ".linear")
    return _output(U, _ln(U, h + x, name + ".norm"), name + ".output")


def _sq_dist(a, b):
    return ((a * a).sum(-1)[:, None] - 2.0 * a @ b.T + (b * b).sum(-1)[None, :]).clamp(min=0.0)


def _embedding(U, pts, name, sigma_d, sigma_a, angle_k):
    """GeoTransformer's embedding: sinusoids of d_ij / sigma_d and of the triplet angles (k nearest, self
    skipped), projected, max over the k angles."""
    n, c = pts.shape[0], U[name + ".proj_d.weight"].shape[0]
    diff = pts[None, :, :] - pts[:, None, :]  # p_j - p_i
    dist = diff.norm(dim=-1)
    knn = dist.topk(angle_k + 1, dim=1, largest=False).indices[:, 1:]
    ref = (pts[knn] - pts[:, None])[:, None].expand(n, n, angle_k, 3)
    anc = diff[:, :, None].expand(n, n, angle_k, 3)
    ang = torch.atan2(torch.cross(ref, anc, dim=-1).norm(dim=-1), (ref * anc).sum(-1)) * 180.0 / (sigma_a * math.pi)
    div = torch.exp(torch.arange(0, c, 2, dtype=pts.dtype) * (-math.log(10000.0) / c))

    def sinus(v):
        om = v[..., None] * div
        return torch.stack([torch.sin(om), torch.cos(om)], dim=-1).flatten(-2)

    return _lin(U, sinus(dist / sigma_d), name + ".proj_d") + _lin(U, sinus(ang), name + ".proj_a").max(dim=2).values


def _seeding(compat, conf, num, thr):
    sel = compat < compat.max() * thr
    return (sel.to(conf.dtype) * conf).topk(int(min(int(sel.sum()), num))).indices


def _select_spots(input_knn, memory_knn, conf, match, num_spots):
    scores = conf[input_knn[:, 1:]]
    best = torch.gather(input_knn[:, 1:], 1, scores.topk(num_spots, dim=1).indices)
    anchors = torch.cat([input_knn[:, :1], best], dim=1)
    spots = memory_knn[match[anchors]].flatten(1)
    hit = torch.zeros(input_knn.shape[0], memory_knn.shape[0], dtype=torch.float32)
    hit.scatter_(1, spots, 1.0)
    mask, idx = hit.topk(min(spots.shape[1], memory_knn.shape[0]), dim=1)
    return mask.to(conf.dtype), idx


def reference_coarse(U, root, block, t_sp, t_spf, s_sp, s_spf, t_nd, t_ndf, s_nd, s_ndf, *, heads, blocks, groups,
                     sigma_c=0.15, seed_num=48, seed_threshold=0.3, k=12, spots=4, spot_k=12, down_k=4,
                     sigma_d=0.2, sigma_a=15.0, angle_k=3):
    """The authors' coarse module (ref = target, src = source), one pair, on upstream-named weights ``U``."""
    r = lambda n: f"{root}.{n}"  # noqa: E731
    kk = max(k + 1, spot_k)
    ref_d, src_d = _sq_dist(t_nd, t_nd), _sq_dist(s_nd, s_nd)
    ref_idx, src_idx = ref_d.topk(kk, largest=False).indices, src_d.topk(kk, largest=False).indices
    ref_up, src_up = _sq_dist(t_nd, t_sp).argmin(1), _sq_dist(s_nd, s_sp).argmin(1)
    ref_down = _sq_dist(t_sp, t_nd).topk(down_k, largest=False).indices
    src_down = _sq_dist(s_sp, s_nd).topk(down_k, largest=False).indices
    rc, sc = _lin(U, t_spf, r("in_proj1")), _lin(U, s_spf, r("in_proj1"))
    rf, sf = _lin(U, t_ndf, r("in_proj2")), _lin(U, s_ndf, r("in_proj2"))
    if block == "geometric":
        emb = [_embedding(U, p, r("embed"), sigma_d, sigma_a, angle_k) for p in (t_sp, s_sp)]
    new_rf = _linear_attention_layer(U, rf, sf, r("linear_cross_attention"), heads)
    new_sf = _linear_attention_layer(U, sf, rf, r("linear_cross_attention"), heads)

    def down(i, q_feats, s_feats, q_pts, s_pts, idx):
        w = 1.0 / ((s_pts[idx] - q_pts[:, None]).pow(2).sum(-1) + 1e-8)
        w = w / w.sum(-1, keepdim=True)
        lat = (s_feats[idx] * w[..., None]).sum(1)
        name = r(f"downsampling.{i}")
        lat = _unary(U, _unary(U, lat, name + ".unary.0", groups), name + ".unary.1", groups)
        return _unary(U, lat + q_feats, name + ".output", groups)

    def up(i, query, support, idx):
        name = r(f"upsampling.{i}")
        lat = _unary(U, _unary(U, support[idx], name + ".unary.0", groups), name + ".unary.1", groups)
        return _unary(U, lat + query, name + ".output", groups)

    scores, rcomp, scomp = [], [], []
    for i in range(blocks):
        sa = r(f"self_attentions.{i}")
        if block == "geometric":
            rc, sc = _attention_layer(U, rc, rc, sa, heads, emb[0]), _attention_layer(U, sc, sc, sa, heads, emb[1])
        else:
            outs = []
            for feats, pts in ((rc, t_sp), (sc, s_sp)):
                order = world_zorder_ref(pts, 0.02)
                h = _mamba_layer(U, feats[order], sa)
                o = torch.empty_like(h)
                o[order] = h
                outs.append(o)
            rc, sc = outs
        ca = r(f"cross_attentions.{i}")
        new_rc, new_sc = _attention_layer(U, rc, sc, ca, heads), _attention_layer(U, sc, rc, ca, heads)
        rf, sf = up(i, new_rf, new_rc, ref_up), up(i, new_sf, new_sc, src_up)
        rc = down(i, new_rc, new_rf, t_sp, t_nd, ref_down)  # node features from before the up-fusion
        sc = down(i, new_sc, new_sf, s_sp, s_nd, src_down)
        logits = rf @ sf.T
        s = torch.softmax(logits, dim=1) * torch.softmax(logits, dim=0)
        scores.append(s)
        per_side = []
        for smat, da, db, knn_a, knn_b in ((s, ref_d, src_d, ref_idx, src_idx), (s.T, src_d, ref_d, src_idx, ref_idx)):
            conf, match = smat.max(dim=1)
            compat = torch.relu(1.0 - (da - db[match][:, match]).abs() / sigma_c).mean(1)
            conf = conf * compat
            seeds = _seeding(compat, conf, seed_num, seed_threshold)
            mask, idx = _select_spots(knn_a[:, : k + 1], knn_b[:, :spot_k], conf, match, spots)
            per_side.append((compat, seeds, mask, idx))
        rcomp.append(per_side[0][0])
        scomp.append(per_side[1][0])
        cons = r(f"consistency_aware_attentions.{i}")
        rs, ss = per_side[0][1], per_side[1][1]
        rf = _sparse_layer(U, rf, rf, rs[None].expand(rf.shape[0], -1), None, cons, heads)
        sf = _sparse_layer(U, sf, sf, ss[None].expand(sf.shape[0], -1), None, cons, heads)
        spot = r(f"spot_guided_attentions.{i}")
        new_rf = _sparse_layer(U, rf, sf, per_side[0][3], per_side[0][2], spot, heads)
        new_sf = _sparse_layer(U, sf, rf, per_side[1][3], per_side[1][2], spot, heads)
    return new_rf, new_sf, scores, torch.stack(rcomp, 1), torch.stack(scomp, 1)


def _pair(seed=0):
    g = torch.Generator().manual_seed(seed)
    t_nd, s_nd = torch.rand(70, 3, generator=g, dtype=D64) * 1.2, torch.rand(64, 3, generator=g, dtype=D64) * 1.2 + 0.3
    t_sp, s_sp = torch.rand(12, 3, generator=g, dtype=D64) * 1.2, torch.rand(10, 3, generator=g, dtype=D64) * 1.2 + 0.3
    return (t_sp, torch.randn(12, 24, generator=g, dtype=D64), s_sp, torch.randn(10, 24, generator=g, dtype=D64),
            t_nd, torch.randn(70, 20, generator=g, dtype=D64), s_nd, torch.randn(64, 20, generator=g, dtype=D64))


def _module(block, **kw):
    torch.manual_seed(0)
    m = SpotGuidedCoarseMatching(24, 20, d_model=32, num_heads=4, num_blocks=2, group_norm=8, block=block,
                                 backend="reference", **kw).double().eval()
    with torch.no_grad():  # non-trivial norms and biases everywhere
        for name, p in m.named_parameters():
            if "norm" in name or name.endswith("bias"):
                p.add_(0.2 * torch.randn_like(p))
    return m


def _compare(m, U, root, block, x, threshold=0.3, tol=1e-9):
    with torch.no_grad():
        out = m(*x)
    ref = reference_coarse(U, root, block, *x, heads=4, blocks=2, groups=8, seed_threshold=threshold)
    pairs = [(out.target_feats, ref[0]), (out.source_feats, ref[1]), *zip(out.spot_scores, ref[2]),
             (out.target_compatibility, ref[3]), (out.source_compatibility, ref[4])]
    return max(float((a - b).abs().max()) for a, b in pairs), tol


@pytest.mark.parametrize("block, root", [("hybrid", "mamba"), ("geometric", "transformer")])
@pytest.mark.parametrize("threshold", [0.3, 1e-9])  # 1e-9: no node qualifies as a seed
def test_upstream_options_compute_the_authors_module(block, root, threshold):
    m = _module(block, seed_threshold=threshold, **UPSTREAM_OPTIONS)
    U = to_upstream(m, root)
    x = _pair()
    err, tol = _compare(m, U, root, block, x, threshold)
    assert err < tol, err


@pytest.mark.parametrize("option", ["cell_alignment", "down_fusion", "linear_eps", "down_weights", "empty_seeds",
                                    "seed_criterion"])
def test_each_upstream_option_is_needed(option):
    """Back to pcreg's default, one option at a time, the module no longer computes the authors' function."""
    import inspect

    default = inspect.signature(SpotGuidedCoarseMatching).parameters[option].default
    threshold = 1e-9 if option == "empty_seeds" else 0.3
    up = _module("hybrid", seed_threshold=threshold, **UPSTREAM_OPTIONS)
    U = to_upstream(up, "mamba")
    off = _module("hybrid", seed_threshold=threshold, **{**UPSTREAM_OPTIONS, option: default})
    off.load_state_dict(up.state_dict())
    err, tol = _compare(off, U, "mamba", "hybrid", _pair(), threshold)
    assert err > 20 * tol, (option, err)


def test_before_up_fusion_reads_the_block_input():
    """down_fusion: the superpoints average the nodes' features from before (authors) or after (pcreg) the
    up-fusion; with one block and no seeds the difference is only there."""
    torch.manual_seed(0)
    m = SpotGuidedCoarseMatching(24, 20, d_model=32, num_heads=4, num_blocks=1, group_norm=8, block="transformer",
                                 down_fusion="before-up").double().eval()
    x = _pair(1)
    seen = {}

    def grab(name):
        def hook(mod, inp, out):
            seen.setdefault(name, []).append(inp[0].detach().clone())
        return hook

    m.down_inner[0][0].register_forward_hook(grab("down"))
    m.up_outer[0].register_forward_hook(grab("up"))
    with torch.no_grad():
        m(*x)
        # recompute the node features the block started with
        f_t = m.node_cross(m.node_proj(x[5])[None], m.node_proj(x[7])[None])[0]
        idx, w = m._down_weights(x[0], x[4])
    torch.testing.assert_close(seen["down"][0], (f_t[idx] * w[..., None]).sum(1), rtol=1e-12, atol=1e-12)
