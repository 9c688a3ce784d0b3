"""Loading the authors' checkpoints (MT-PCR, CAST) into pcreg's network: mapping, strictness, every error.

No code of the authors is used here: their state-dict layouts (key names and shapes, facts of their modules)
are the text files of ``tests/models/data``, and the map from pcreg's names back to theirs is written again
below, independently of :mod:`pcreg.models.upstream`.
"""

from __future__ import annotations

import math
import pickle
import re
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from pcreg.exceptions import UnsafePickleError
from pcreg.models import MTPCR, PRESETS, MTPCRConfig
from pcreg.models import upstream as up
from pcreg.models.upstream import (
    UNUSED_BY_DESIGN,
    UPSTREAM_PRESETS,
    convert_upstream_state_dict,
    load_upstream,
    read_upstream_checkpoint,
)

DATA = Path(__file__).parent / "data"
NETWORK = {"3dmatch": ("mtpcr", "3dmatch"), "kitti": ("mtpcr", "kitti"), "cast-3dmatch": ("cast", "3dmatch"),
           "cast-kitti": ("cast", "kitti")}
ALL = list(NETWORK)


# ---------------------------------------------------------------------------------------------------------
# the authors' layouts and a synthetic checkpoint built from them


def layout(preset: str) -> list[tuple[str, tuple[int, ...]]]:
    """(key, shape) rows of the authors' state dict; ``{0,1,2}`` in a key is one row per index."""
    net, ds = NETWORK[preset]
    rows = []
    for line in (DATA / f"upstream_layout_{net}_{ds}.txt").read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        key, shape = line.split()
        dims = () if shape == "-" else tuple(int(x) for x in shape.split("x"))
        m = re.search(r"\{([\d,]+)\}", key)
        for i in m.group(1).split(",") if m else [None]:
            rows.append((key if i is None else key[: m.start()] + i + key[m.end():], dims))
    return rows


def div_term(d: int) -> torch.Tensor:
    """The authors' sinusoid frequencies (a fact of their SinusoidalPositionalEmbedding), float32."""
    return torch.exp(torch.arange(0, d, 2, dtype=torch.float32) * (-math.log(10000.0) / d))


def synthetic(preset: str, seed: int = 0, dtype: torch.dtype = torch.float32) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    out = {k: torch.randn(s, generator=g, dtype=dtype) for k, s in layout(preset)}
    for k in out:
        if k.endswith(".embed.embedding.div_term"):
            out[k] = div_term(2 * out[k].shape[0]).to(dtype)
    return out


@pytest.fixture(scope="module")
def states():
    cache: dict[str, dict[str, torch.Tensor]] = {}

    def get(preset: str) -> dict[str, torch.Tensor]:
        if preset not in cache:
            cache[preset] = synthetic(preset)
        return dict(cache[preset])  # a new dict each time: tests replace entries, never edit tensors

    return get


@pytest.fixture(scope="module")
def pcreg_states():
    cache: dict[str, dict[str, torch.Tensor]] = {}

    def get(preset: str) -> dict[str, torch.Tensor]:
        if preset not in cache:
            torch.manual_seed(1)
            cache[preset] = MTPCR(PRESETS[preset]).state_dict()
        return cache[preset]

    return get


# ---------------------------------------------------------------------------------------------------------
# pcreg's names -> the authors' (written from the key notes of each stage, not from pcreg.models.upstream)


def _unary(rest: str) -> str:  # pcreg UnaryBlock -> authors' UnaryBlock
    return re.sub(r"^linear\.", "mlp.", re.sub(r"^norm\.", "norm.norm.", rest))


def _residual(rest: str) -> str:
    for ours, theirs in (("conv.conv.", "KPConv."), ("conv.norm.", "norm.norm.")):
        if rest.startswith(ours):
            return theirs + rest[len(ours):]
    m = re.fullmatch(r"(unary1|unary2|shortcut)\.(.*)", rest)
    return ("unary_shortcut" if m.group(1) == "shortcut" else m.group(1)) + "." + _unary(m.group(2))


_LAYER = ((r"attention\.proj_([qkvp])\.", r"attention.attention.proj_\1."),
          (r"attention\.proj_out\.", "attention.linear."),
          (r"norm\.", "attention.norm."), (r"ffn\.", "output."))
_SPARSE = ((r"attention\.proj_([qkv])\.", r"proj_\1."), (r"attention\.proj_out\.", "linear."), (r"norm\.", "norm."),
           (r"ffn\.", "output."))
_MAMBA = ((r"blocks\.0\.mixer\.", "mamba.mamba."), (r"blocks\.0\.proj\.", "linear."), (r"blocks\.0\.norm\.", "norm."),
          (r"ffns\.0\.fc1\.", "output.expand."), (r"ffns\.0\.fc2\.", "output.squeeze."),
          (r"ffns\.0\.norm\.", "output.norm."))


def _first(rules, rest: str) -> str:
    for pattern, replacement in rules:
        m = re.match(pattern, rest)
        if m:
            return m.expand(replacement) + rest[m.end():]
    raise KeyError(rest)


def upstream_name(key: str, preset: str) -> str:
    net, _ = NETWORK[preset]
    root = "mamba" if net == "mtpcr" else "transformer"
    stages = PRESETS[preset].backbone.num_stages
    if m := re.fullmatch(r"backbone\.stem_conv\.conv\.(.*)", key):
        return f"backbone.encoder1_1.KPConv.{m.group(1)}"
    if m := re.fullmatch(r"backbone\.stem_conv\.norm\.(.*)", key):
        return f"backbone.encoder1_1.norm.norm.{m.group(1)}"
    if m := re.fullmatch(r"backbone\.stem_res\.(.*)", key):
        return "backbone.encoder1_2." + _residual(m.group(1))
    if m := re.fullmatch(r"backbone\.encoders\.(\d+)\.(\d+)\.(.*)", key):
        return f"backbone.encoder.{m.group(1)}.{m.group(2)}." + _residual(m.group(3))
    if m := re.fullmatch(r"backbone\.decoders\.(\d+)\.(.*)", key):
        return f"backbone.decoder.{stages - 3 - int(m.group(1))}.unary." + _unary(m.group(2))
    detector = {"embed1": "backbone.detector.convs.0.", "embed2": "backbone.detector.convs.1.",
                "sigma_unary": "backbone.detector.mlp.0.", "desc1": "backbone.desc_extractor.mlp.0.",
                "desc2": "backbone.desc_extractor.mlp.1."}
    if m := re.fullmatch(r"detector\.(\w+)\.(.*)", key):
        if m.group(1) == "sigma_linear":
            return f"backbone.detector.mlp.1.{m.group(2)}"
        return detector[m.group(1)] + _unary(m.group(2))
    if m := re.fullmatch(r"coarse\.(superpoint|node)_proj\.(.*)", key):
        return f"{root}.in_proj{1 if m.group(1) == 'superpoint' else 2}.{m.group(2)}"
    if m := re.fullmatch(r"coarse\.node_cross\.(.*)", key):
        return f"{root}.linear_cross_attention." + _first(_LAYER, m.group(1))
    if m := re.fullmatch(r"coarse\.superpoint_stack\.embedding\.(.*)", key):
        return f"{root}.embed.{m.group(1)}"
    if m := re.fullmatch(r"coarse\.superpoint_stack\.blocks\.(\d+)\.self_stage\.(.*)", key):
        return f"{root}.self_attentions.{m.group(1)}." + _first(_MAMBA if net == "mtpcr" else _LAYER, m.group(2))
    if m := re.fullmatch(r"coarse\.superpoint_stack\.blocks\.(\d+)\.cross_stage\.(.*)", key):
        return f"{root}.cross_attentions.{m.group(1)}." + _first(_LAYER, m.group(2))
    if m := re.fullmatch(r"coarse\.(up|down)_inner\.(\d+)\.(\d+)\.(.*)", key):
        return f"{root}.{m.group(1)}sampling.{m.group(2)}.unary.{m.group(3)}." + _unary(m.group(4))
    if m := re.fullmatch(r"coarse\.(up|down)_outer\.(\d+)\.(.*)", key):
        return f"{root}.{m.group(1)}sampling.{m.group(2)}.output." + _unary(m.group(3))
    if m := re.fullmatch(r"coarse\.(seed|spot)_attention\.(\d+)\.(.*)", key):
        name = "consistency_aware_attentions" if m.group(1) == "seed" else "spot_guided_attentions"
        return f"{root}.{name}.{m.group(2)}." + _first(_SPARSE, m.group(3))
    if m := re.fullmatch(r"coarse_proj\.(.*)", key):
        return f"out_proj.{m.group(1)}"
    if m := re.fullmatch(r"overlap_head\.([01])\.(.*)", key):
        return f"overlap_head.{m.group(1)}." + _unary(m.group(2))
    if m := re.fullmatch(r"keypoint_matching\.feature\.(.*)", key):
        return "corres_embedding." + _unary(m.group(1))
    if m := re.fullmatch(r"inlier_filter\.(.*)", key):
        rest = m.group(1)
        for pattern, replacement in ((r"input\.", "layer."), (r"unaries\.(\d+)\.", None),
                                     (r"attentions\.(\d+)\.proj_out\.", r"attns.\1.linear."),
                                     (r"attentions\.(\d+)\.proj_", r"attns.\1.attention.proj_"),
                                     (r"norms\.(\d+)\.", r"attns.\1.norm.")):
            if n := re.match(pattern, rest):
                if replacement is None:
                    return f"consistency_filter.mlps.{n.group(1)}." + _unary(rest[n.end():])
                return "consistency_filter." + n.expand(replacement) + rest[n.end():]
        return f"consistency_filter.{rest}"  # sigma_spat, classifier.{0,2,4}
    if m := re.fullmatch(r"fine_matching\.proj\.(.*)", key):
        return f"descriptor.{m.group(1)}"
    if key.startswith(("overlap_head.2.", "keypoint_matching.", "fine_matching.W")):
        return key
    raise KeyError(key)


def expected_unused(preset: str) -> set[str]:
    net, _ = NETWORK[preset]
    root = "mamba" if net == "mtpcr" else "transformer"
    wb = ("weight", "bias")
    keys = {f"{root}.consistency_aware_attentions.{i}.rpe.linear.{s}" for i in range(3) for s in wb}
    keys.add(f"{root}.embed.embedding.div_term")
    if net == "mtpcr":
        keys |= {f"mamba.order_indicator.{j}.{s}" for j in (0, 2) for s in wb}
        keys |= {f"mamba.embed.proj_{x}.{s}" for x in "da" for s in wb}
    return keys


def to_upstream(pcreg_state: dict[str, torch.Tensor], preset: str, seed: int = 5) -> dict[str, torch.Tensor]:
    """pcreg's state dict under the authors' names, plus the unused tensors an authors' file also holds."""
    out = {upstream_name(k, preset): v for k, v in pcreg_state.items()}
    shapes = dict(layout(preset))
    g = torch.Generator().manual_seed(seed)
    for k in expected_unused(preset):
        out[k] = div_term(2 * shapes[k][0]) if k.endswith("div_term") else torch.randn(shapes[k], generator=g)
    return out


# ---------------------------------------------------------------------------------------------------------
# the mapping


def test_upstream_presets_and_unused_patterns():
    assert set(UPSTREAM_PRESETS) == set(NETWORK)
    for name, u in UPSTREAM_PRESETS.items():
        assert (u.network, u.dataset) == NETWORK[name]
        assert u.coarse_prefix == ("mamba." if u.network == "mtpcr" else "transformer.")
        assert u.num_stages == PRESETS[name].backbone.num_stages
        assert PRESETS[name].coarse.block == ("hybrid" if u.network == "mtpcr" else "geometric")
    assert set(UNUSED_BY_DESIGN) == {"mamba.order_indicator.*", "mamba.embed.*", "*.embed.embedding.div_term",
                                     "*.consistency_aware_attentions.{i}.rpe.linear.*"}
    assert all(isinstance(r, str) and len(r) > 40 for r in UNUSED_BY_DESIGN.values())


@pytest.mark.parametrize("preset, tensors", [("3dmatch", 558), ("kitti", 595), ("cast-3dmatch", 551),
                                             ("cast-kitti", 588)])
def test_layouts_and_the_independent_map_cover_each_other(preset, tensors, pcreg_states):
    rows = layout(preset)
    assert len(rows) == len({k for k, _ in rows}) == tensors
    shapes = dict(rows)
    ours = pcreg_states(preset)
    theirs = {upstream_name(k, preset): k for k in ours}
    assert len(theirs) == len(ours)  # one to one
    assert set(theirs) | expected_unused(preset) == set(shapes)
    assert not set(theirs) & expected_unused(preset)
    for u, k in theirs.items():
        assert tuple(ours[k].shape) == shapes[u], (u, k)
    assert len(expected_unused(preset)) == (15 if NETWORK[preset][0] == "mtpcr" else 7)


#: spot checks by name (pcreg key <- authors' key), per network and dataset
SPOT = {
    "backbone.stem_conv.conv.weights": "backbone.encoder1_1.KPConv.weights",
    "backbone.stem_conv.conv.kernel_points": "backbone.encoder1_1.KPConv.kernel_points",
    "backbone.stem_res.shortcut.norm.bias": "backbone.encoder1_2.unary_shortcut.norm.norm.bias",
    "backbone.encoders.1.2.conv.conv.kernel_points": "backbone.encoder.1.2.KPConv.kernel_points",
    "backbone.encoders.0.1.conv.norm.weight": "backbone.encoder.0.1.norm.norm.weight",
    "detector.desc1.linear.weight": "backbone.desc_extractor.mlp.0.mlp.weight",
    "detector.sigma_linear.bias": "backbone.detector.mlp.1.bias",
    "coarse.superpoint_proj.weight": "{root}.in_proj1.weight",
    "coarse.superpoint_stack.blocks.2.cross_stage.attention.proj_q.weight":
        "{root}.cross_attentions.2.attention.attention.proj_q.weight",
    "coarse.superpoint_stack.blocks.0.cross_stage.attention.proj_out.bias":
        "{root}.cross_attentions.0.attention.linear.bias",
    "coarse.up_inner.1.0.linear.weight": "{root}.upsampling.1.unary.0.mlp.weight",
    "coarse.down_outer.2.norm.bias": "{root}.downsampling.2.output.norm.norm.bias",
    "coarse.seed_attention.1.attention.proj_k.weight": "{root}.consistency_aware_attentions.1.proj_k.weight",
    "coarse.spot_attention.2.ffn.squeeze.weight": "{root}.spot_guided_attentions.2.output.squeeze.weight",
    "inlier_filter.classifier.4.weight": "consistency_filter.classifier.4.weight",
    "inlier_filter.attentions.1.proj_out.weight": "consistency_filter.attns.1.linear.weight",
    "inlier_filter.sigma_spat": "consistency_filter.sigma_spat",
    "keypoint_matching.feature.linear.bias": "corres_embedding.mlp.bias",
    "fine_matching.proj.weight": "descriptor.weight",
    "coarse_proj.weight": "out_proj.weight",
}
SPOT_MTPCR = {
    "coarse.superpoint_stack.blocks.1.self_stage.blocks.0.mixer.A_log": "mamba.self_attentions.1.mamba.mamba.A_log",
    "coarse.superpoint_stack.blocks.0.self_stage.blocks.0.mixer.out_proj.weight":
        "mamba.self_attentions.0.mamba.mamba.out_proj.weight",
    "coarse.superpoint_stack.blocks.2.self_stage.blocks.0.proj.weight": "mamba.self_attentions.2.linear.weight",
    "coarse.superpoint_stack.blocks.2.self_stage.ffns.0.fc1.weight": "mamba.self_attentions.2.output.expand.weight",
}
SPOT_CAST = {
    "coarse.superpoint_stack.blocks.0.self_stage.attention.proj_p.weight":
        "transformer.self_attentions.0.attention.attention.proj_p.weight",
    "coarse.superpoint_stack.embedding.proj_a.bias": "transformer.embed.proj_a.bias",
}


@pytest.mark.parametrize("preset", ALL)
def test_every_pcreg_tensor_gets_its_source_and_loads_strictly(preset, states):
    state = states(preset)
    out = convert_upstream_state_dict(state, preset)
    model = MTPCR(PRESETS[preset])
    assert list(out) == list(model.state_dict())
    for k, v in out.items():
        src = state[upstream_name(k, preset)]
        assert v.dtype == torch.float32 and torch.equal(v, src), k
    root = UPSTREAM_PRESETS[preset].coarse_prefix[:-1]
    spots = {**SPOT, **(SPOT_MTPCR if NETWORK[preset][0] == "mtpcr" else SPOT_CAST)}
    last = "decoder.1" if NETWORK[preset][1] == "3dmatch" else "decoder.2"  # theirs coarse to fine
    spots["backbone.decoders.0.linear.weight"] = f"backbone.{last}.unary.mlp.weight"
    spots["backbone.decoders.1.norm.weight"] = f"backbone.{'decoder.0' if last == 'decoder.1' else 'decoder.1'}" \
                                               ".unary.norm.norm.weight"
    if PRESETS[preset].coarse.use_overlap_head:
        spots["overlap_head.0.linear.weight"] = "overlap_head.0.mlp.weight"
        spots["overlap_head.2.bias"] = "overlap_head.2.bias"
    for k, u in spots.items():
        assert torch.equal(out[k], state[u.format(root=root)]), (k, u)
    result = model.load_state_dict(out, strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    for k, v in model.state_dict().items():
        assert torch.equal(v, state[upstream_name(k, preset)]), k


@pytest.mark.parametrize("preset", ALL)
def test_round_trip_pcreg_to_authors_to_pcreg(preset, pcreg_states):
    ours = pcreg_states(preset)
    back = convert_upstream_state_dict(to_upstream(ours, preset), preset)
    assert list(back) == list(ours)
    for k, v in ours.items():
        assert torch.equal(back[k], v), k


def test_values_are_cast_to_the_pcreg_dtype_and_the_global_generator_is_untouched(states):
    state = synthetic("cast-3dmatch", dtype=torch.float64)
    before = torch.get_rng_state()
    out = convert_upstream_state_dict(state, "cast-3dmatch")
    assert torch.equal(torch.get_rng_state(), before)
    for k, v in out.items():
        assert v.dtype == torch.float32
        assert torch.equal(v, state[upstream_name(k, "cast-3dmatch")].float()), k


def test_reduced_widths_load_into_a_preset_with_those_sizes(states):
    # a network trained with other sizes (the authors' json allows it): shrink d_model to 64 everywhere
    cfg = MTPCRConfig.preset("cast-3dmatch", coarse__d_model=64)
    ours = MTPCR(cfg).state_dict()
    theirs = {upstream_name(k, "cast-3dmatch"): v for k, v in ours.items()}
    theirs["transformer.embed.embedding.div_term"] = div_term(64)
    for i in range(3):
        theirs[f"transformer.consistency_aware_attentions.{i}.rpe.linear.weight"] = torch.zeros(32, 3)
        theirs[f"transformer.consistency_aware_attentions.{i}.rpe.linear.bias"] = torch.zeros(32)
    out = convert_upstream_state_dict(theirs, cfg)
    assert all(torch.equal(out[k], v) for k, v in ours.items())
    with pytest.raises(ValueError, match=r"shape mismatch.*coarse\.d_model=64 \(configuration: 128\).*"
                                         r"MTPCRConfig\.preset\('cast-3dmatch', coarse__d_model=64\)"):
        convert_upstream_state_dict(theirs, "cast-3dmatch")


# ---------------------------------------------------------------------------------------------------------
# load_upstream on real files


def _write(path: Path, state: dict, **extra) -> Path:
    torch.save({"epoch": 3, "iteration": 1200, "model": state,
                "optimizer": {"state": {}, "param_groups": [{"lr": 1e-4, "params": [0, 1]}]},
                "scheduler": {"step_size": 5, "gamma": 0.9, "last_epoch": 3}, **extra}, path)
    return path


@pytest.mark.parametrize("preset", ["3dmatch", "cast-kitti"])
def test_load_upstream_reads_a_checkpoint_and_loads_it_strictly(preset, states, tmp_path):
    state = states(preset)
    path = _write(tmp_path / f"{preset}.pth.tar", state)
    model = load_upstream(path, preset)
    assert isinstance(model, MTPCR) and not model.training
    assert model.config == PRESETS[preset]
    for k, v in model.state_dict().items():
        assert torch.equal(v, state[upstream_name(k, preset)]), k
    again = MTPCR.from_upstream(str(path), preset)
    assert all(torch.equal(a, b) for a, b in zip(again.state_dict().values(), model.state_dict().values()))


def test_load_upstream_in_float64_keeps_the_float32_values_exactly(states, tmp_path):
    state = states("3dmatch")
    path = _write(tmp_path / "m.pth", state)
    model = load_upstream(path, MTPCRConfig.preset("3dmatch", inference__pose="svd"), dtype=torch.float64)
    for k, v in model.state_dict().items():
        assert v.dtype == torch.float64 and torch.equal(v, state[upstream_name(k, "3dmatch")].double()), k
    assert model.config.inference.pose == "svd"


def test_read_upstream_checkpoint_returns_the_model_entry_only(tmp_path):
    sd = {"a.weight": torch.ones(2, 3), "b": torch.zeros(())}
    path = _write(tmp_path / "c.pth.tar", sd)
    got = read_upstream_checkpoint(path)
    assert list(got) == ["a.weight", "b"] and torch.equal(got["a.weight"], sd["a.weight"])
    legacy = tmp_path / "legacy.pth"
    torch.save({"model": sd}, legacy, _use_new_zipfile_serialization=False)
    assert list(read_upstream_checkpoint(str(legacy))) == ["a.weight", "b"]


# ---------------------------------------------------------------------------------------------------------
# errors of the file


class Opaque:
    """A class pcreg must never rebuild from a file."""

    def __init__(self) -> None:
        self.x = 1


def _small(tmp_path: Path, name: str = "small.pth.tar", legacy: bool = False) -> Path:
    path = tmp_path / name
    state = {"model": {f"w{i}": torch.randn(64, 64) for i in range(4)}, "epoch": 1}
    torch.save(state, path, _use_new_zipfile_serialization=not legacy)
    return path


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no upstream checkpoint at '.*nothing\.pth\.tar'"):
        read_upstream_checkpoint(tmp_path / "nothing.pth.tar")
    with pytest.raises(FileNotFoundError, match="no upstream checkpoint"):
        load_upstream(tmp_path / "nothing.pth.tar", "3dmatch")
    with pytest.raises(ValueError, match="is a directory, not a checkpoint file"):
        read_upstream_checkpoint(tmp_path)
    with pytest.raises(TypeError, match="path must be a str or os.PathLike"):
        read_upstream_checkpoint(3)


@pytest.mark.parametrize("legacy", [False, True], ids=["zip", "legacy"])
@pytest.mark.parametrize("fraction", [0.5, 0.97, 0.02])
def test_truncated_copy_of_a_real_file(tmp_path, legacy, fraction):
    full = _small(tmp_path, legacy=legacy).read_bytes()
    cut = tmp_path / "cut.pth.tar"
    cut.write_bytes(full[: max(5, int(len(full) * fraction))])
    with pytest.raises(ValueError, match=r"cut\.pth\.tar.*(truncated|corrupted)") as info:
        read_upstream_checkpoint(cut)
    assert "again" in str(info.value)
    assert not isinstance(info.value, UnsafePickleError)


def test_empty_text_zip_and_plain_pickle_files(tmp_path):
    (tmp_path / "empty.pth").write_bytes(b"")
    with pytest.raises(ValueError, match=r"'.*empty\.pth' is empty \(0 bytes\).*again"):
        read_upstream_checkpoint(tmp_path / "empty.pth")
    (tmp_path / "notes.pth").write_text("these are not weights")
    with pytest.raises(ValueError, match=r"notes\.pth' is not a torch\.save file.*b'thes'"):
        read_upstream_checkpoint(tmp_path / "notes.pth")
    with zipfile.ZipFile(tmp_path / "archive.zip", "w") as z:
        z.writestr("weights/readme.txt", "hi")
    with pytest.raises(ValueError, match=r"zip archive but not a torch\.save file"):
        read_upstream_checkpoint(tmp_path / "archive.zip")
    (tmp_path / "plain.pkl").write_bytes(pickle.dumps({"model": {"w": [1.0, 2.0]}}))
    with pytest.raises(ValueError, match=r"plain\.pkl' is a plain pickle, not a torch\.save file"):
        read_upstream_checkpoint(tmp_path / "plain.pkl")


@pytest.mark.parametrize("payload, needs", [
    (lambda: {"model": {"w": torch.ones(2)}, "args": Opaque()}, "Opaque"),
    (lambda: {"model": {"w": np.ones(3)}}, "numpy"),
])
def test_a_file_that_needs_unpickling_is_refused(tmp_path, payload, needs):
    path = tmp_path / "objects.pth.tar"
    torch.save(payload(), path)
    with pytest.raises(UnsafePickleError, match=rf"objects\.pth\.tar.*{needs}.*never unpickles.*torch\.save"):
        read_upstream_checkpoint(path)
    with pytest.raises(ValueError, match="never unpickles"):  # UnsafePickleError is a ValueError
        load_upstream(path, "3dmatch")


def test_a_pickled_object_in_legacy_format_is_refused(tmp_path):
    path = tmp_path / "old.pth"
    torch.save({"model": {"w": torch.ones(2)}, "cfg": Opaque()}, path, _use_new_zipfile_serialization=False)
    with pytest.raises(UnsafePickleError, match="Opaque.*never unpickles"):
        read_upstream_checkpoint(path)


@pytest.mark.parametrize("content, message", [
    ([torch.ones(2)], r"holds a list, not the dict of an authors' checkpoint"),
    (torch.ones(3), r"holds a Tensor, not the dict"),
    ({"epoch": 1, "optimizer": {}}, r"has no 'model' entry \(its 2 entries start with \['epoch', 'optimizer'\]\)"),
    ({"backbone.x.weight": torch.ones(2)}, r"no 'model' entry.*bare state dict.*torch\.save\(\{'model'"),
    ({"model": [torch.ones(2)]}, r"the 'model' entry is a list, not a state dict"),
    ({"model": {}}, r"the 'model' entry is empty"),
    ({"model": {"a": torch.ones(1), "b": 1.5, "c": "x"}}, r"2 value\(s\) of the 'model' entry are not tensors: "
                                                          r"'b' \(float\), 'c' \(str\)"),
    ({"model": {1: torch.ones(1)}}, r"1 key\(s\) that are not strings"),
])
def test_contents_that_are_not_a_checkpoint(tmp_path, content, message):
    path = tmp_path / "odd.pth"
    torch.save(content, path)
    with pytest.raises(ValueError, match=rf"'.*odd\.pth'.*{message}"):
        read_upstream_checkpoint(path)


# ---------------------------------------------------------------------------------------------------------
# errors of the fit, before any tensor is mapped


def _no_build(monkeypatch):
    def refuse(config):
        raise AssertionError("the network was built before the checkpoint was checked")

    monkeypatch.setattr(up, "_build", refuse)


def test_geotransformer_and_other_networks_are_recognised(monkeypatch):
    _no_build(monkeypatch)
    geo = {"backbone.encoder1_1.conv.weights": torch.ones(15, 1, 64), "transformer.in_proj.weight": torch.ones(2, 2),
           "transformer.embedding.proj_d.weight": torch.ones(2, 2), "optimal_transport.alpha": torch.ones(())}
    with pytest.raises(ValueError, match=r"GeoTransformer checkpoint \(qinzheng93/GeoTransformer.*"
                                         r"'optimal_transport\.alpha'.*MT-PCR.*CAST.*only"):
        convert_upstream_state_dict(geo, "cast-3dmatch")
    with pytest.raises(ValueError, match=r"not an MT-PCR or CAST checkpoint.*\['fc', 'head'\]"):
        convert_upstream_state_dict({"fc.weight": torch.ones(2, 2), "head.bias": torch.ones(2)}, "3dmatch")


def test_pcreg_state_dict_is_not_an_authors_checkpoint(pcreg_states, monkeypatch):
    _no_build(monkeypatch)
    with pytest.raises(ValueError, match=r"pcreg's own MTPCR.*load_state_dict"):
        convert_upstream_state_dict(pcreg_states("3dmatch"), "3dmatch")


@pytest.mark.parametrize("file, preset, message", [
    ("3dmatch", "cast-3dmatch", r"an MT-PCR 3DMatch checkpoint \(its coarse module is under 'mamba\.'\) given a "
                                r"CAST configuration \(coarse\.block='geometric'\): use the preset '3dmatch'"),
    ("cast-kitti", "kitti", r"a CAST KITTI checkpoint \(its coarse module is under 'transformer\.'\) given an "
                            r"MT-PCR configuration.*use the preset 'cast-kitti'"),
    ("kitti", "3dmatch", r"MT-PCR KITTI checkpoint \(5 backbone stages.*'backbone\.encoder\.3\.\*'\) given a "
                         r"configuration with backbone\.num_stages=4 \(a 3DMatch preset\?\): use the preset 'kitti'"),
    ("cast-3dmatch", "cast-kitti", r"CAST 3DMatch checkpoint \(4 backbone stages.*num_stages=5 \(a KITTI preset\?\)"
                                   r": use the preset 'cast-3dmatch'"),
    ("3dmatch", "pcreg-3dmatch", r"not upstream-exact: \d+ option\(s\) differ from the authors' code "
                                 r"\(PRESETS\['3dmatch'\]\): .*backbone\.bias=False \(authors': True\).*biases.*"
                                 r"use the preset '3dmatch'"),
    ("3dmatch", "cpu-small", r"not upstream-exact.*use the preset '3dmatch'"),
    ("cast-kitti", "pcreg-kitti", r"a CAST KITTI checkpoint.*given an MT-PCR configuration.*use the preset "
                                  r"'cast-kitti'"),
    ("cast-3dmatch", MTPCRConfig.preset("pcreg-3dmatch", coarse__block="geometric"),
     r"not upstream-exact: \d+ option\(s\) differ from the authors' code \(PRESETS\['cast-3dmatch'\]\).*"
     r"use the preset 'cast-3dmatch'"),
])
def test_the_wrong_preset_is_refused_with_the_right_one_named(file, preset, message, states, monkeypatch):
    state = states(file)
    _no_build(monkeypatch)
    with pytest.raises(ValueError, match=message):
        convert_upstream_state_dict(state, preset)


def test_options_other_than_sizes_and_inference_must_be_the_authors(states, monkeypatch):
    state = states("3dmatch")
    _no_build(monkeypatch)
    for change, shown in [({"coarse__down_fusion": "after-up"}, r"coarse\.down_fusion='after-up' \(authors': "
                                                                r"'before-up'\)"),
                          ({"keypoints__top_k": None}, r"keypoints\.top_k=None \(authors': 4\)"),
                          ({"coarse__block": "mamba"}, r"coarse\.block='mamba' \(authors': 'hybrid'\)"),
                          ({"fine__svd_eps": 0.0}, r"fine\.svd_eps=0\.0 \(authors': 1e-05\)")]:
        with pytest.raises(ValueError, match=rf"not upstream-exact: 1 option\(s\) differ.*{shown}"):
            convert_upstream_state_dict(state, MTPCRConfig.preset("3dmatch", **change))
    with pytest.raises(ValueError, match=r"has an overlap head \('overlap_head\.\*'\) but coarse\.use_overlap_head "
                                         r"is False: use the preset '3dmatch'"):
        convert_upstream_state_dict(state, MTPCRConfig.preset("3dmatch", coarse__use_overlap_head=False))


def test_free_options_load(states):
    cfg = MTPCRConfig.preset("3dmatch", inference__pose="hypotheses", coarse__backend="reference",
                             coarse__mamba_init="rescaled", backbone__kpconv_init="fan_in",
                             backbone__kernel_disposition="fixed", coarse__num_seeds=32)
    out = convert_upstream_state_dict(states("3dmatch"), cfg)
    MTPCR(cfg).load_state_dict(out, strict=True)


def test_both_or_no_coarse_module(states, monkeypatch):
    _no_build(monkeypatch)
    state = states("3dmatch")
    state["transformer.in_proj1.weight"] = torch.ones(2, 2)
    with pytest.raises(ValueError, match=r"both 'mamba\.\*' and 'transformer\.\*'"):
        convert_upstream_state_dict(state, "3dmatch")
    state = {k: v for k, v in states("3dmatch").items() if not k.startswith("mamba.")}
    with pytest.raises(ValueError, match=r"neither 'mamba\.\*' nor 'transformer\.\*'"):
        convert_upstream_state_dict(state, "3dmatch")


# ---------------------------------------------------------------------------------------------------------
# errors of the mapping


def test_an_unexpected_key_is_named_with_the_count(states):
    state = states("3dmatch")
    state["mamba.self_attentions.0.mamba.mamba.in_proj.bias"] = torch.zeros(512)
    state["consistency_filter.extra.weight"] = torch.zeros(3)
    state["mamba.new_module.weight"] = torch.zeros(3)
    with pytest.raises(ValueError, match=r"3 tensor\(s\) of the checkpoint have no pcreg counterpart and are not "
                                         r"unused by design: 'consistency_filter\.extra\.weight', "
                                         r"'mamba\.new_module\.weight', "
                                         r"'mamba\.self_attentions\.0\.mamba\.mamba\.in_proj\.bias'\. Likely cause"):
        convert_upstream_state_dict(state, "3dmatch")


def test_missing_keys_are_named_first_few_and_count(states):
    state = states("cast-3dmatch")
    for k in [k for k in state if k.startswith("transformer.spot_guided_attentions.")]:
        del state[k]
    del state["descriptor.bias"]
    with pytest.raises(ValueError, match=r"49 tensor\(s\) of pcreg's network get no value from it: "
                                         r"'coarse\.spot_attention\.0\.attention\.proj_k\.bias', .* and 44 "
                                         r"more") as info:
        convert_upstream_state_dict(state, "cast-3dmatch")
    assert "have no pcreg counterpart" not in str(info.value)


def test_fewer_blocks_are_explained(states):
    state = {k: v for k, v in states("cast-kitti").items() if ".2." not in k or not k.startswith("transformer.")}
    with pytest.raises(ValueError, match=r"get no value.*coarse\.num_blocks=2 \(configuration: 3\)"):
        convert_upstream_state_dict(state, "cast-kitti")


def test_shape_mismatch_names_key_shapes_and_cause(states):
    state = states("kitti")
    state["descriptor.weight"] = torch.zeros(16, 256)
    state["descriptor.bias"] = torch.zeros(16)
    state["fine_matching.W"] = torch.zeros(16, 16)
    with pytest.raises(ValueError, match=r"3 shape mismatch\(es\) \(checkpoint -> pcreg\): 'fine_matching\.W' "
                                         r"\(16, 16\) -> 'fine_matching\.W' \(32, 32\).*'descriptor\.weight' "
                                         r"\(16, 256\) -> 'fine_matching\.proj\.weight' \(32, 256\).*Likely cause: "
                                         r"the checkpoint was trained with other sizes: fine\.descriptor_dim=16 "
                                         r"\(configuration: 32\); use MTPCRConfig\.preset\('kitti', "
                                         r"fine__descriptor_dim=16\)"):
        convert_upstream_state_dict(state, "kitti")


def test_shape_mismatch_without_a_size_difference(states):
    state = states("3dmatch")
    state["backbone.encoder.2.2.KPConv.kernel_points"] = torch.zeros(16, 3)
    with pytest.raises(ValueError, match=r"'backbone\.encoder\.2\.2\.KPConv\.kernel_points' \(16, 3\) -> "
                                         r"'backbone\.encoders\.2\.2\.conv\.conv\.kernel_points' \(15, 3\)\. Likely "
                                         r"cause: .*modified network, or a KITTI checkpoint with a 3DMatch preset\?"):
        convert_upstream_state_dict(state, "3dmatch")


def test_non_finite_values_and_non_real_dtypes(states):
    state = states("cast-3dmatch")
    bad = state["out_proj.weight"].clone()
    bad[3, 4] = float("nan")
    state["out_proj.weight"] = bad
    with pytest.raises(ValueError, match=r"1 tensor\(s\) of the checkpoint hold NaN or inf: 'out_proj\.weight'"):
        convert_upstream_state_dict(state, "cast-3dmatch")
    state = states("cast-3dmatch")
    state["out_proj.bias"] = torch.ones(256, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"'out_proj\.bias' is torch\.bool, not a real number type"):
        convert_upstream_state_dict(state, "cast-3dmatch")


def test_cast_div_term_is_checked(states):
    state = states("cast-3dmatch")
    state["transformer.embed.embedding.div_term"] = div_term(128) * 1.01
    with pytest.raises(ValueError, match=r"'transformer\.embed\.embedding\.div_term' .* is not the sinusoid "
                                         r"frequencies .* d = coarse\.d_model = 128"):
        convert_upstream_state_dict(state, "cast-3dmatch")
    state = states("3dmatch")  # MT-PCR ignores its embedding: its div_term is not needed at all
    state["mamba.embed.embedding.div_term"] = torch.zeros(64)
    convert_upstream_state_dict(state, "3dmatch")


def test_bad_arguments(states):
    with pytest.raises(TypeError, match="state must be a state dict"):
        convert_upstream_state_dict([1, 2], "3dmatch")
    with pytest.raises(TypeError, match=r"whole checkpoint \(it has a 'model' entry\).*read_upstream_checkpoint"):
        convert_upstream_state_dict({"model": {"a": torch.ones(1)}}, "3dmatch")
    with pytest.raises(ValueError, match="state is empty"):
        convert_upstream_state_dict({}, "3dmatch")
    with pytest.raises(ValueError, match=r"unknown preset 'cast'.*\['3dmatch', 'cast-3dmatch'"):
        convert_upstream_state_dict(states("3dmatch"), "cast")
    with pytest.raises(TypeError, match="config must be an MTPCRConfig or a preset name"):
        convert_upstream_state_dict(states("3dmatch"), {"preset": "3dmatch"})
    with pytest.raises(TypeError, match="dtype must be a floating-point torch.dtype"):
        load_upstream("x.pth", "3dmatch", dtype=torch.int64)
    with pytest.raises(ValueError, match="device: 'gpu0' is not a torch device"):
        load_upstream("x.pth", "3dmatch", device="gpu0")


def test_load_upstream_names_the_file_and_checks_before_building(states, tmp_path, monkeypatch):
    path = _write(tmp_path / "kitti-model.pth.tar", states("kitti"))
    _no_build(monkeypatch)
    with pytest.raises(ValueError, match=r"^'.*kitti-model\.pth\.tar': an MT-PCR KITTI checkpoint .* use the preset "
                                         r"'kitti'"):
        load_upstream(path, "3dmatch")
    with pytest.raises(ValueError, match=r"^'.*kitti-model\.pth\.tar': the configuration is not upstream-exact"):
        load_upstream(path, "pcreg-kitti")


def test_load_upstream_names_the_file_in_mapping_errors(states, tmp_path):
    state = states("cast-3dmatch")
    state["transformer.extra.weight"] = torch.ones(1)
    path = _write(tmp_path / "extra.pth", state)
    with pytest.raises(ValueError, match=r"^'.*extra\.pth': 1 tensor\(s\) of the checkpoint have no pcreg "
                                         r"counterpart.*'transformer\.extra\.weight'"):
        load_upstream(path, "cast-3dmatch")
